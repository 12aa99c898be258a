#!/usr/bin/env python3
"""The stability table of runs: per run, when its first evaluation lap finished, the share of
the evaluation laps after it that finished, the lowest share of any later evaluation, and the
best policy's final laps (summary.json) against the limit lap.

    python3 docs/experiments/stability_table.py runs/stability/*
"""
import json
import sys
import tomllib
from pathlib import Path

def evaluations(run):
    """{env_steps: [finished, ...]} of the run's periodic evaluations (the final evaluation of
    the saved policy, the last `final_eval_episodes` lines of a finished run, left out)."""
    episodes = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    episodes = [e for e in episodes if e["evaluation"]]
    if (run / "summary.json").exists():
        config = tomllib.loads((run / "config.toml").read_text())
        episodes = episodes[: -config.get("train", {}).get("final_eval_episodes", 10)]
    laps = {}
    for episode in episodes:
        laps.setdefault(episode["env_steps"], []).append(episode["finished"])
    return laps


def row(run):
    laps = evaluations(run)
    first = next((steps for steps, done in sorted(laps.items()) if any(done)), None)
    later = [done for steps, done in sorted(laps.items()) if first is not None and steps > first]
    finished = sum(sum(done) for done in later)
    total = sum(len(done) for done in later)
    worst = min((sum(done) / len(done) for done in later), default=None)
    summary_path = run / "summary.json"
    final = "running"
    if summary_path.exists():
        s = json.loads(summary_path.read_text())
        # Runs of a delayed env made before 22 December 2026 have no limit lap in their summary.
        ratio = f" = {s['limit_ratio']:.3f} × limit" if s["limit_ratio"] is not None else ""
        lap = f"{s['mean_lap_time']:.2f} s{ratio}" if s["finished"] else "–"
        first_finish = s["first_finish_seconds"]
        first_finish = f"{first_finish / 60:.1f} min" if first_finish is not None else "none"
        final = f"{s['finished']}/{s['laps']}, {lap}; first training finish {first_finish}"
    return first, finished, total, worst, final


def main():
    print("| run | first finished evaluation (step) | later evaluation laps finished | worst later evaluation | saved policy's final laps |")
    print("|---|---|---|---|---|")
    for name in sys.argv[1:]:
        run = Path(name)
        if not (run / "episodes.jsonl").exists():
            continue
        first, finished, total, worst, final = row(run)
        share = f"{finished}/{total} ({100 * finished / total:.0f} %)" if total else "–"
        worst = f"{100 * worst:.0f} %" if worst is not None else "–"
        print(f"| {run.name} | {first or '–'} | {share} | {worst} | {final} |")


if __name__ == "__main__":
    main()
