"""The turn-based envs from Python: Gymnasium's checker, seeded determinism, the delay
wrapper's info, settings and errors, observations without copies, the GIL released."""

from __future__ import annotations

import threading
import time

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rtrl

TURN_BASED = [
    *(f"sim-{track}-{pipeline}" for track in rtrl.BUILT_IN_TRACKS for pipeline in ("lidar", "images")),
    "sim-generated-7-lidar",
    "pendulum",
]


@pytest.mark.parametrize("env_id", TURN_BASED)
def test_gymnasiums_checker_passes(env_id):
    env = rtrl.make(env_id)
    check_env(env, skip_render_check=True)
    env.close()


def test_a_delayed_env_passes_the_checker_and_gymnasium_makes_every_registered_id():
    check_env(rtrl.make("sim-oval-lidar", delayed=True), skip_render_check=True)
    check_env(rtrl.make("pendulum", delayed=True), skip_render_check=True)
    registered = [env_id for env_id in gymnasium.registry if env_id.startswith("rtrl/")]
    assert len(registered) == len(rtrl.ids())
    env = gymnasium.make("rtrl/sim-oval-images-v0")
    observation, _ = env.reset(seed=3)
    assert observation["images"].shape == (4, 64, 64) and observation["images"].dtype == np.uint8
    assert observation["floats"].shape == env.observation_space["floats"].shape


def test_spaces_and_segments_describe_the_observation():
    env = rtrl.make("sim-classic-lidar")
    assert env.metadata["segments"] == [("speed", 1), ("lidar", 76), ("actions", 6)]
    assert env.observation_space.shape == (83,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (3,)
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    delayed = rtrl.make("sim-classic-lidar", delays={"action": {"law": "uniform", "low": 1, "high": 2}})
    names = [name for name, _ in delayed.metadata["segments"]]
    assert names[-2:] == ["omega", "kappa"], names


def rollout(env, seed, steps=300):
    """Observations and rewards of `steps` steps with a fixed action sequence."""
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 3)).astype(np.float32)
    actions[:, 0] = np.abs(actions[:, 0])  # mostly forward, so that episodes last
    observation, _ = env.reset(seed=seed)
    seen, rewards = [observation.copy()], []
    for action in actions:
        observation, reward, terminated, truncated, _ = env.step(action)
        seen.append(observation.copy())
        rewards.append(reward)
        if terminated or truncated:
            observation, _ = env.reset()
            seen.append(observation.copy())
    return np.array(seen), np.array(rewards)


def test_the_synthetic_env_is_deterministic_for_a_seed_and_varies_across_seeds():
    # Seeded starts spread 1.5 m sideways, 10° of heading, and random delays: all drawn.
    settings = {"sim": {"start_lateral": 1.5, "start_heading": 10.0}, "delayed": True}
    first = rollout(rtrl.make("sim-oval-lidar", **settings), seed=11)
    again = rollout(rtrl.make("sim-oval-lidar", **settings), seed=11)
    other = rollout(rtrl.make("sim-oval-lidar", **settings), seed=12)
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1])
    assert not np.array_equal(first[0][0], other[0][0]), "another seed, another start"


def test_a_constant_delay_shows_in_info_and_random_ones_stay_in_their_law():
    constant = {"observation": {"law": "constant", "steps": 2}, "action": {"law": "constant", "steps": 3}}
    env = rtrl.make("sim-oval-lidar", delays=constant)
    _, info = env.reset(seed=0)
    assert info["delays"] == {"omega": 0, "alpha": 0, "kappa": 0}
    for step in range(1, 21):
        _, _, _, _, info = env.step(np.array([1.0, 0.0, 0.0], np.float32))
    # ω: the observation's transit; κ: the next action's; α: the applied action's, one older.
    assert info["delays"] == {"omega": 2, "alpha": 4, "kappa": 3}
    wifi = rtrl.make("sim-oval-lidar", delayed=True)
    wifi.reset(seed=0)
    seen, steps = set(), 0
    for _ in range(300):
        _, _, terminated, truncated, info = wifi.step(np.array([1.0, 0.0, 0.0], np.float32))
        steps += 1
        delays = info["delays"]
        if steps > 12:  # past what the reset's observation and action still reach
            assert 1 <= delays["omega"] <= 6 and 1 <= delays["kappa"] <= 6, delays
            assert delays["kappa"] <= delays["alpha"] <= 7, delays  # applied: sent a step earlier
            seen.add(delays["omega"])
        if terminated or truncated:
            wifi.reset()
            steps = 0
    assert len(seen) >= 2, f"the WiFi law draws several delays: {seen}"


def test_settings_come_from_a_config_file_with_keywords_on_top(tmp_path):
    config = tmp_path / "rtrl.toml"
    config.write_text(
        "seed = 3\n[learner]\nhidden = [64]\n[sim]\ntrack = \"oval\"\naction_delay = 2\n"
        "[lidar]\nbeams = 7\n[train]\nsteps = 10\n"
    )
    env = rtrl.make("sim-lidar", config=config)
    assert dict(env.metadata["segments"])["lidar"] == 4 * 7
    # A keyword section replaces only the keys it names.
    env = rtrl.make("sim-lidar", config=config, lidar={"history": 1})
    assert dict(env.metadata["segments"])["lidar"] == 7
    (tmp_path / "delayed.toml").write_text("[train]\ndelayed = true\n")
    env = rtrl.make("sim-oval-lidar", config=tmp_path / "delayed.toml")
    _, info = env.reset(seed=0)
    assert "delays" in info


def test_bad_settings_name_the_key_and_bad_ids_list_the_good_ones(tmp_path):
    with pytest.raises(ValueError, match="unknown field `trak`"):
        rtrl.make("sim-oval-lidar", sim={"trak": "oval"})
    with pytest.raises(ValueError, match="timeout_factor"):
        rtrl.make("sim-oval-lidar", real_time={"timeout_factor": -1.0})
    config = tmp_path / "bad.toml"
    config.write_text("[sim]\ntrack = \"oval\"\n[lidar]\nbeam = 3\n")
    with pytest.raises(ValueError, match=r"(?s)bad\.toml.*line 4.*unknown field `beam`"):
        rtrl.make("sim-lidar", config=config)
    with pytest.raises(ValueError, match="sim-TRACK-PIPELINE"):
        rtrl.make("sim-oval-pixels")
    with pytest.raises(rtrl.EnvError, match="no-such-track"):
        rtrl.make("sim-no-such-track-lidar")


def test_misuse_of_an_env_raises_its_error():
    env = rtrl.make("sim-oval-lidar", sim={"ep_max_length": 3})
    env.reset(seed=0)
    with pytest.raises(rtrl.EnvError, match="action has 2 components, the env takes 3"):
        env.step(np.zeros(2, np.float32))
    for _ in range(3):
        *_, truncated, _ = env.step(np.zeros(3, np.float32))
    assert truncated
    with pytest.raises(rtrl.EnvError, match="call reset first"):
        env.step(np.zeros(3, np.float32))
    env.close()
    env.close()
    with pytest.raises(rtrl.EnvError, match="closed"):
        env.reset()


def test_observations_are_handed_over_without_a_copy():
    env = rtrl.make("sim-oval-images")
    observation, _ = env.reset(seed=0)
    for array in observation.values():
        # The array wraps the vector Rust built (its memory belongs to a Rust container).
        assert not array.flags.owndata and array.base is not None
        assert array.flags.c_contiguous and array.flags.writeable


def test_the_gil_is_released_while_the_env_steps():
    env = rtrl.make("sim-classic-lidar")
    finished = []

    def step_in_rust():
        env.time_random_steps(100_000)  # seconds, all inside one call
        finished.append(time.monotonic())

    stepping = threading.Thread(target=step_in_rust)
    stepping.start()
    time.sleep(0.2)  # the thread is inside Rust by now
    # Python work longer than the interpreter's 5 ms switch interval: were the GIL held, it
    # could run only after the call returned, and the thread would note its end first.
    sum(1 for _ in range(500_000))
    worked = time.monotonic()
    stepping.join()
    assert worked < finished[0], "the main thread ran Python while the env stepped"
