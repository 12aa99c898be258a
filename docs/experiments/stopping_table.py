#!/usr/bin/env python3
"""How often runs stop: per run, its evaluations' returns (one per evaluation, the mean of its
laps), how many evaluation episodes stopped (ended by the no-progress rule within 100 steps,
having earned under 2), and the share of stopped training episodes in the run's last 2,000
steps.

    python3 docs/experiments/stopping_table.py runs/stopping/*
"""
import json
import sys
from pathlib import Path


def stopped(episode):
    return episode["length"] <= 100 and not episode["finished"] and episode["episode_return"] < 2


def row(run):
    episodes = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    evaluations = {}
    for episode in episodes:
        if episode["evaluation"]:
            evaluations.setdefault(episode["env_steps"], []).append(episode)
    returns = " ".join(
        f"{sum(e['episode_return'] for e in laps) / len(laps):.0f}"
        for _, laps in sorted(evaluations.items())
    )
    stopped_evaluations = sum(stopped(e) for laps in evaluations.values() for e in laps)
    total_evaluations = sum(len(laps) for laps in evaluations.values())
    last = max(e["env_steps"] for e in episodes) - 2000
    late = [e for e in episodes if not e["evaluation"] and e["env_steps"] > last]
    late_stopped = sum(stopped(e) for e in late)
    return returns, stopped_evaluations, total_evaluations, late_stopped, len(late)


def main():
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
