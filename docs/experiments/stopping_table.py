#!/usr/bin/env python3
"""How often runs stop: per run, its evaluations' returns (one per evaluation, the mean of its
laps), how many evaluation episodes stopped (ended by the no-progress rule within 100 steps,
having earned under 2), and the share of stopped training episodes in the run's last 2,000
steps.

    python3 docs/experiments/stopping_table.py runs/stopping/*

With --variants, one row per variant instead (its runs are PREFIX-seed*): how many runs'
latest policy (the last evaluation) finished every lap, how many were stuck (its return under
3), how many saved best policies finished ≥ 90 % of their final laps, and the step of each run's
first finished evaluation (– none).

    python3 docs/experiments/stopping_table.py --variants runs/stopping/oval runs/stopping/oval-penalty
"""
import json
import sys
import tomllib
from pathlib import Path


def stopped(episode):
    return episode["length"] <= 100 and not episode["finished"] and episode["episode_return"] < 2


def row(run):
    episodes = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    laps_of = evaluations(run)
    returns = " ".join(f"{sum(e['episode_return'] for e in laps) / len(laps):.0f}" for laps in laps_of)
    stopped_evaluations = sum(stopped(e) for laps in laps_of for e in laps)
    total_evaluations = sum(len(laps) for laps in laps_of)
    last = max(e["env_steps"] for e in episodes) - 2000
    late = [e for e in episodes if not e["evaluation"] and e["env_steps"] > last]
    late_stopped = sum(stopped(e) for e in late)
    return returns, stopped_evaluations, total_evaluations, late_stopped, len(late)


def evaluations(run):
    """The run's evaluations in order, each a list of its episodes; the final laps of the saved
    policy, logged at the same step as the last evaluation, are left out."""
    episodes = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    per_evaluation = tomllib.loads((run / "config.toml").read_text())["train"]["eval_episodes"]
    by_step = {}
    for episode in episodes:
        if episode["evaluation"]:
            by_step.setdefault(episode["env_steps"], []).append(episode)
    return [laps[:per_evaluation] for _, laps in sorted(by_step.items())]


def variant_row(prefix):
    runs = sorted(
        Path(prefix).parent.glob(Path(prefix).name + "-seed*[0-9]"),
        key=lambda run: int(run.name.rsplit("seed", 1)[1]),
    )
    runs = [run for run in runs if (run / "summary.json").exists()]
    latest_laps = latest_stuck = best_laps = 0
    firsts = []
    for run in runs:
        laps = evaluations(run)
        latest = laps[-1]
        latest_laps += all(e["finished"] for e in latest)
        latest_stuck += sum(e["episode_return"] for e in latest) / len(latest) < 3
        summary = json.loads((run / "summary.json").read_text())
        best_laps += summary["finished"] >= 0.9 * summary["laps"]
        first = next((l[0]["env_steps"] for l in laps if any(e["finished"] for e in l)), None)
        firsts.append("–" if first is None else str(first))
    name = Path(prefix).name
    print(f"| {name} | {len(runs)} | {latest_laps} | {latest_stuck} | {best_laps} | {', '.join(firsts)} |")


def main():
    if sys.argv[1:2] == ["--variants"]:
        print("| variant | runs | latest policy laps | latest policy stuck | best policy laps | first finished evaluation |")
        print("|---|---|---|---|---|---|")
        for prefix in sys.argv[2:]:
            variant_row(prefix)
        return
    print("| run | evaluation returns | evaluation episodes stopped | training episodes stopped, last 2,000 steps |")
    print("|---|---|---|---|")
    for name in sys.argv[1:]:
        run = Path(name)
        if not (run / "episodes.jsonl").exists():
            continue
        returns, stopped_evaluations, total, late_stopped, late = row(run)
        print(f"| {run.name} | {returns} | {stopped_evaluations}/{total} | {late_stopped}/{late} |")


if __name__ == "__main__":
    main()
