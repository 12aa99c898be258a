"""Gymnasium envs over rtrl's Rust envs (``rtrl._rtrl.Core``).

Observations are NumPy arrays handed over by Rust without a copy: a float32 vector (whose
layout ``env.metadata["segments"]`` names) or, for the image pipeline, a dict of that vector
(``floats``) and a ``(depth, side, side)`` uint8 stack of grey frames (``images``). Actions are
float32 vectors in ``[-1, 1]`` (racing: gas, brake, steer). The env steps with the GIL
released.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import weakref
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import _rtrl

PIPELINES = ("lidar", "images")
LIVE_PROFILES = ("sim", "trackmania")


def ids() -> list[str]:
    """The env ids of ``make``, for the built-in tracks (``sim-TRACK-PIPELINE`` also takes
    ``generated-SEED`` for TRACK, and ``sim-PIPELINE`` the track of ``sim={"track": ...}``)."""
    sim = [f"sim-{track}-{p}" for track in _rtrl.BUILT_IN_TRACKS for p in PIPELINES]
    live = [f"live-{profile}-{p}" for profile in LIVE_PROFILES for p in PIPELINES]
    return sim + ["pendulum"] + live


def make(env_id: str, **kwargs: Any) -> RtrlEnv:
    """The env ``env_id`` (see ``ids()``); ``kwargs`` as ``RtrlEnv`` takes them. What the id
    says (track, pipeline, live profile) is a default the keyword arguments may override."""
    world, named = _parse(env_id)
    kwargs = dict(kwargs)
    for section, value in named.items():
        given = kwargs.get(section)
        if isinstance(value, dict) and isinstance(given, dict):
            kwargs[section] = {**value, **given}
        elif given is None:
            kwargs[section] = value
    env_class = LiveEnv if world == "live" else RtrlEnv
    return env_class(world, **kwargs)


def _parse(env_id: str) -> tuple[str, dict[str, Any]]:
    if env_id == "pendulum":
        return "pendulum", {}
    world, _, rest = env_id.partition("-")
    if world == "sim" and rest:
        track, _, pipeline = rest.rpartition("-")
        if pipeline in PIPELINES:
            return "sim", {"pipeline": pipeline, **({"sim": {"track": track}} if track else {})}
    if world == "live" and rest:
        profile, _, pipeline = rest.partition("-")
        if profile in LIVE_PROFILES and pipeline in ("", *PIPELINES):
            return "live", {"pipeline": pipeline or "lidar", "live": {"profile": profile}}
    raise ValueError(
        f"no env {env_id!r}: use sim-TRACK-PIPELINE (TRACK: {', '.join(_rtrl.BUILT_IN_TRACKS)}, "
        f"generated-SEED; PIPELINE: lidar or images), sim-PIPELINE, pendulum or "
        f"live-PROFILE[-PIPELINE] (PROFILE: sim or trackmania)"
    )


class RtrlEnv(gym.Env):
    """An rtrl env: the synthetic racing world (``"sim"``), the pendulum (``"pendulum"``) or a
    live game in the real-time loop (``"live"``, see ``LiveEnv``).

    ``config`` is an rtrl config file (its env sections are used; ``[train] delayed = true``
    wraps the env in the ``[delays]``); every other keyword argument is a config section on top
    of it, as a dict (``sim={"track": "oval", "action_delay": 2}``, ``delays={...}``,
    ``lidar={...}``, ``reward={...}``, ``real_time={...}``, ``live={...}``) or a value
    (``pipeline="images"``). ``delayed=True`` wraps the env in random delays (``delays``'s laws,
    WiFi by default) and passing ``delays`` implies it; the delays of each observation are in
    ``info["delays"]`` (omega, alpha, kappa). ``seed`` seeds the draws before the first seeded
    ``reset``.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        world: str,
        *,
        config: str | os.PathLike | None = None,
        delayed: bool | None = None,
        seed: int = 0,
        **sections: Any,
    ):
        if config is None:
            text, name = "", "(none)"
        else:
            name = os.fspath(config)
            with open(name, encoding="utf-8") as file:
                text = file.read()
        if delayed is None and "delays" in sections:
            delayed = True
        overrides = json.dumps(sections, default=os.fspath)
        self._core = _rtrl.Core(world, text, name, overrides, delayed, seed)
        # A live game's keys go up when the env is collected or the interpreter exits.
        self._closer = weakref.finalize(self, self._core.close)
        spec = self._core.spec()
        self.segments = [(segment, length) for segment, length in spec["segments"]]
        floats = spaces.Box(-np.inf, np.inf, (sum(n for _, n in self.segments),), np.float32)
        if spec["images"] is None:
            self.observation_space = floats
        else:
            depth, side = spec["images"]
            images = spaces.Box(0, 255, (depth, side, side), np.uint8)
            self.observation_space = spaces.Dict({"floats": floats, "images": images})
        self.action_space = spaces.Box(-1.0, 1.0, (spec["action_dim"],), np.float32)
        self.metadata = {**self.metadata, "world": world, "segments": self.segments}
        self._time_step = spec["time_step"]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # Each episode's draws follow from the env's seeded generator, as Gymnasium wants.
        episode_seed = int(self.np_random.integers(2**63))
        floats, images, info = self._core.reset(episode_seed)
        return self._observation(floats, images), info

    def step(self, action):
        action = np.ascontiguousarray(action, dtype=np.float32).reshape(-1)
        floats, images, reward, terminated, truncated, info = self._core.step(action)
        return self._observation(floats, images), reward, terminated, truncated, info

    def close(self):
        self._closer()

    def _observation(self, floats, images):
        return floats if images is None else {"floats": floats, "images": images}

    def time_random_steps(self, steps: int, seed: int = 0) -> float:
        """Seconds ``steps`` steps with uniform random actions take in Rust alone (resetting
        when an episode ends): the baseline of the Python speed benchmark."""
        return self._core.time_random_steps(steps, seed)


class LiveEnv(RtrlEnv):
    """A live game (the ``rtrl sim`` window or TrackMania) in rtrl's real-time loop: ``step``
    returns at the end of the step in flight (20 Hz by default, ``real_time={"time_step":
    ...}``) and starts the next with its action; call it again within the step to stay in
    time. ``wait()`` pauses the game and lets go of every key; ``benchmarks()`` is the loop's
    timing report. Ctrl-C lets go of every key of every open live env before it raises
    ``KeyboardInterrupt``, SIGTERM before it ends the process, and closing the env (or the
    interpreter exiting) does too."""

    def __init__(self, world: str = "live", **kwargs: Any):
        super().__init__(world, **kwargs)
        self.metadata = {**self.metadata, "render_fps": 1.0 / self._time_step}
        _LIVE_ENVS.add(self)
        _release_keys_on_signals()

    def wait(self) -> None:
        """Pauses the world after the step in flight and lets go of its controls; the next
        ``step`` returns that step's observation and restarts the clock."""
        self._core.wait()

    def benchmarks(self) -> dict[str, Any]:
        """The loop's timing so far: steps, mean_period_ms, period_std_ms, jitter_p50_ms,
        jitter_p99_ms, observation_age_p50_ms/_p99_ms, timeouts, timeouts_per_1000, observe_ms,
        send_control_ms, inference_ms, join_ms, omega_counts (continuous capture)."""
        return json.loads(self._core.loop_report())


_LIVE_ENVS: weakref.WeakSet[LiveEnv] = weakref.WeakSet()
_previous_handlers: dict[int, Any] = {}


def _release_keys_on_signals() -> None:
    """Puts ``_on_signal`` before the SIGINT and SIGTERM handlers in place (once, from the main
    thread)."""
    if _previous_handlers or threading.current_thread() is not threading.main_thread():
        return
    for signum in (signal.SIGINT, signal.SIGTERM):
        _previous_handlers[signum] = signal.getsignal(signum)
        signal.signal(signum, _on_signal)


def _release_every_key() -> None:
    for env in list(_LIVE_ENVS):
        try:
            env.wait()
        except Exception:  # noqa: BLE001 — closed already, or in use: it lets go when it ends
            pass


def _on_signal(signum, frame):
    """Every open live env lets go of its keys, then the signal does what it did before:
    Ctrl-C raises ``KeyboardInterrupt`` (or runs the script's own handler); SIGTERM ends the
    process as SIGTERM does (or runs the script's own handler)."""
    _release_every_key()
    previous = _previous_handlers.get(signum)
    if callable(previous):
        return previous(signum, frame)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    if previous == signal.SIG_IGN:
        return None
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)
    return None
