"""Stable-Baselines3's SAC learns to drive the synthetic oval through rtrl's Gymnasium env.

    python examples/sb3_sac_oval.py                          # 12,000 steps, then 5 laps
    python examples/sb3_sac_oval.py --steps 4000 --check     # CI: fails unless the return rises

It trains on ``rtrl.make("sim-oval-lidar")`` (speed, four 19-beam lidar scans and the two
previous actions; one step of action delay, as the live loop has), then compares the learned
policy's evaluation return with uniform random actions' on the same seeded starts.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from stable_baselines3 import SAC

import rtrl


def evaluate(env, policy, episodes: int, seed: int) -> list[float]:
    """Returns of ``episodes`` episodes from seeded starts; ``policy(observation)`` acts."""
    returns = []
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            observation, reward, terminated, truncated, _ = env.step(policy(observation))
            total += reward
            done = terminated or truncated
        returns.append(total)
    return returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=12_000, help="training steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=5, help="evaluation episodes")
    parser.add_argument("--ent-coef", default="0.002", help="SAC's α, or auto (learned)")
    parser.add_argument("--learning-rate", type=float, default=3e-4)
    parser.add_argument("--check", action="store_true", help="fail unless the return rises")
    args = parser.parse_args()
    torch.set_num_threads(1)

    env = rtrl.make("sim-oval-lidar")
    generator = np.random.default_rng(args.seed)
    random_returns = evaluate(
        env, lambda _: generator.uniform(-1, 1, 3).astype(np.float32), args.episodes, 10_000
    )
    # Small networks and batches, as rtrl's own quick oval runs (docs/experiments/stopping.md);
    # α fixed at rtrl's 0.01 over its reward scale of 5.
    ent_coef = args.ent_coef if args.ent_coef == "auto" else float(args.ent_coef)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=args.learning_rate,
        ent_coef=ent_coef,
        learning_starts=600,
        batch_size=64,
        policy_kwargs={"net_arch": [64, 64]},
        seed=args.seed,
        verbose=0,
    )
    started = time.perf_counter()
    model.learn(total_timesteps=args.steps)
    seconds = time.perf_counter() - started
    learned_returns = evaluate(
        env, lambda o: model.predict(o, deterministic=True)[0], args.episodes, 10_000
    )
    laps = sum(r > 100 for r in learned_returns)
    print(f"trained {args.steps} steps in {seconds:.0f} s ({args.steps / seconds:.0f} steps/s)")
    print(f"random actions: mean return {np.mean(random_returns):.2f} {np.round(random_returns, 2)}")
    print(f"SAC's policy:   mean return {np.mean(learned_returns):.2f} {np.round(learned_returns, 2)}")
    print(f"laps finished:  {laps} of {args.episodes}")
    env.close()
    if args.check:
        assert np.mean(learned_returns) > 2 * np.mean(random_returns) + 1, "the return did not rise"


if __name__ == "__main__":
    main()
