#!/usr/bin/env python3
"""What a run's replay memory holds (its checkpoint/memory.safetensors): rewards, episode ends
and lengths, how often the car stands still, the actions taken after the random steps, and
whether each transition's next observation is the following one's observation.

    ~/.cache/rtrl/venv-torch-*/bin/python docs/experiments/memory_stats.py runs/live/fresh RUN2 …

Needs torch (the venv `./x setup` makes) for reading; nothing else.
"""
import json
import struct
import sys
import warnings
from pathlib import Path

import torch

warnings.filterwarnings("ignore")


def load(path):
    """The tensors of a safetensors file, by name."""
    data = Path(path).read_bytes()
    (header_len,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + header_len])
    kinds = {"F32": torch.float32, "I64": torch.int64}
    tensors = {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        start, end = entry["data_offsets"]
        raw = bytearray(data[8 + header_len + start : 8 + header_len + end])
        tensors[name] = torch.frombuffer(raw, dtype=kinds[entry["dtype"]]).reshape(entry["shape"])
    return tensors


def quantiles(values, qs):
    return [round(float(torch.quantile(values.float(), q)), 3) for q in qs]


def report(run, start_steps=5000):
    m = load(Path(run) / "checkpoint" / "memory.safetensors")
    fill = int(m["fill"][0])
    rewards, terminals, ends = (m[k][:fill, 0] for k in ("rewards", "terminals", "ends"))
    observations, actions = m["observations"][:fill], m["actions"][:fill]
    boundaries = ((terminals + ends) > 0).nonzero().flatten()
    lengths = (boundaries[1:] - boundaries[:-1]).float()
    speed = observations[:, 0]
    continuing = (ends[:-1] == 0) & (terminals[:-1] == 0)
    chained = (m["next_observations"][: fill - 1] == observations[1:]).all(1)
    later = actions[start_steps:]
    print(f"{run}: {fill} transitions")
    print(f"  rewards: mean {rewards.mean():.3f}, max {rewards.max():.1f}, "
          f"{int((rewards > 50).sum())} finish bonuses, {float((rewards == 0).float().mean()):.1%} zero")
    print(f"  episodes: {len(boundaries)} ends ({int(terminals.sum())} terminal), "
          f"lengths p10/p50/p90 {quantiles(lengths, [0.1, 0.5, 0.9]) if len(lengths) > 1 else '-'}")
    print(f"  standing (speed < 0.02): {float((speed < 0.02).float().mean()):.1%}; "
          f"speed p25/p50/p75 {quantiles(speed, [0.25, 0.5, 0.75])}")
    print(f"  actions after {start_steps} steps: mean {[round(float(x), 3) for x in later.mean(0)]}, "
          f"sd {[round(float(x), 3) for x in later.std(0)]}")
    print(f"  next observation = the following one's, within episodes: "
          f"{float(chained[continuing].float().mean()):.1%}")


if __name__ == "__main__":
    for run in sys.argv[1:]:
        report(run)
