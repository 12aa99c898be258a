"""Steps per second of rtrl's envs from Python, against the same envs stepped in Rust and a
pure-Python Gymnasium env of the same work.

Each env takes uniform random actions in [-1, 1] and resets when an episode ends. "Python" is
a loop over ``env.step`` of the ``rtrl`` package (actions drawn beforehand, so that only the
env is timed); "Rust" is the same env stepped by ``env.time_random_steps`` without leaving
Rust; "gymnasium" is Gymnasium's own Pendulum-v1, pure Python and NumPy, whose dynamics and
cost rtrl's pendulum implements. Run it after ``./x python``:

    ~/.cache/rtrl/venv-torch-2.13.0/bin/python benches/python_env.py --steps 20000
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import gymnasium
import numpy as np

import rtrl


def python_loop(env, steps: int, seed: int) -> float:
    """Seconds `steps` steps of `env` take in a Python loop."""
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, *env.action_space.shape))
    actions = actions.astype(np.float32)
    env.reset(seed=seed)
    started = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3, help="the median of this many runs")
    parser.add_argument("--json", action="store_true", help="one JSON object per env")
    args = parser.parse_args()

    def rate(seconds: list[float]) -> float:
        return args.steps / statistics.median(seconds)

    rows = []
    for env_id in ["sim-classic-lidar", "sim-classic-images", "pendulum"]:
        env = rtrl.make(env_id)
        from_python = [python_loop(env, args.steps, seed) for seed in range(args.repeats)]
        in_rust = [env.time_random_steps(args.steps, seed) for seed in range(args.repeats)]
        row = {"env": env_id, "python": rate(from_python), "rust": rate(in_rust)}
        if env_id == "pendulum":
            pure = gymnasium.make("Pendulum-v1").unwrapped
            row["gymnasium"] = rate([python_loop(pure, args.steps, s) for s in range(args.repeats)])
        rows.append(row)
        env.close()

    if args.json:
        for row in rows:
            print(json.dumps(row))
        return
    print(f"steps per second, median of {args.repeats} × {args.steps} steps (random actions)")
    print(f"{'env':<20} {'from Python':>12} {'in Rust':>10} {'Python/Rust':>12} {'pure Python':>12}")
    for row in rows:
        pure = f"{row['gymnasium']:>12,.0f}" if "gymnasium" in row else f"{'':>12}"
        print(
            f"{row['env']:<20} {row['python']:>12,.0f} {row['rust']:>10,.0f} "
            f"{row['python'] / row['rust']:>12.2f} {pure}"
        )


if __name__ == "__main__":
    main()
