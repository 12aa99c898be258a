#!/usr/bin/env python3
"""What a SAC run's critics think of the start of an episode, against what happened: for the
first observation of each of the last episodes in the replay memory, the twin critics' Q for the
actor's mode tanh(μ), for its samples, for full gas, for idling and for braking, beside the
discounted return the episode actually earned (reward scale and γ from the run's config); then,
along the last of them, every 5th step: the mode, and Q for it, for it steering straight and
for it steering the other way, beside the return earned from there.
Reads checkpoint/learner.safetensors and checkpoint/memory.safetensors of MLP runs (no layer
norm) whose memory has not wrapped round.

    ~/.cache/rtrl/venv-torch-*/bin/python docs/experiments/start_values.py RUN [EPISODES]
"""
import sys
import tomllib
from pathlib import Path

import torch

from memory_stats import load

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # policy/src/shape.rs


def mlp(tensors, prefix, head):
    """The ReLU MLP `prefix.hidden0 …` then the linear `prefix.head` (no ReLU), as a function."""
    hidden = []
    while f"{prefix}.hidden{len(hidden)}.weight" in tensors:
        k = len(hidden)
        hidden.append((tensors[f"{prefix}.hidden{k}.weight"], tensors[f"{prefix}.hidden{k}.bias"]))

    def body(x):
        for weight, bias in hidden:
            x = torch.relu(x @ weight.T + bias)
        return x

    def output(x, name=head):
        return x @ tensors[f"{prefix_of(prefix)}.{name}.weight"].T + tensors[f"{prefix_of(prefix)}.{name}.bias"]

    return body, output


def prefix_of(prefix):
    """The actor's heads sit beside its body (actor.body.hidden0, actor.mean); a critic's head
    inside it (critic.q1.hidden0, critic.q1.out)."""
    return prefix.removesuffix(".body")


def find(tensors, suffix):
    """The one name prefix under which `suffix` is saved (checkpoints may add their own)."""
    names = [name.removesuffix(suffix) for name in tensors if name.endswith(suffix)]
    assert names, f"no tensor ending in {suffix}"
    return sorted(names, key=len)[0]


def main():
    run = Path(sys.argv[1])
    count = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    config = tomllib.loads((run / "config.toml").read_text())
    learner = config.get("learner", {})
    gamma, scale = learner.get("gamma", 0.99), learner.get("reward_scale", 5.0)
    nets = load(run / "checkpoint" / "learner.safetensors")
    memory = load(run / "checkpoint" / "memory.safetensors")
    fill = int(memory["fill"][0])
    observations = memory["observations"][:fill]
    rewards = memory["rewards"][:fill, 0]
    over = (memory["terminals"][:fill, 0] + memory["ends"][:fill, 0]) > 0
    starts = [0] + [i + 1 for i in over.nonzero().flatten().tolist() if i + 1 < fill]
    starts = starts[-count - 1 : -1]  # whole episodes only

    actor_prefix = find(nets, "actor.body.hidden0.weight") + "actor.body"
    actor_body, actor_head = mlp(nets, actor_prefix, "mean")
    critics = []
    for q in ("q1", "q2"):
        prefix = find(nets, f"critic.{q}.hidden0.weight") + f"critic.{q}"
        body, head = mlp(nets, prefix, "out")
        critics.append(lambda x, body=body, head=head: head(body(x)).squeeze(-1))

    def q(observation, action):
        x = torch.cat([observation.expand(len(action), -1), action], -1)
        return torch.stack([critic(x) for critic in critics]).min(0).values

    print(f"{run}: {fill} transitions, the last {len(starts)} episodes' first observations")
    print("| start step | length | return earned (scaled, discounted) | Q(mode) | mode (gas, brake, steer) "
          "| Q(samples) | Q(full gas) | Q(idle) | Q(brake) |")
    print("|---|---|---|---|---|---|---|---|---|")
    torch.manual_seed(0)
    with torch.no_grad():
        for start in starts:
            end = start + int(over[start:].nonzero()[0])
            discounts = gamma ** torch.arange(end - start + 1, dtype=torch.float32)
            earned = float((scale * rewards[start : end + 1] * discounts).sum())
            s = observations[start : start + 1]
            features = actor_body(s)
            mean = actor_head(features)
            log_std = actor_head(features, "log_std").clamp(LOG_STD_MIN, LOG_STD_MAX)
            mode = torch.tanh(mean)
            samples = torch.tanh(mean + log_std.exp() * torch.randn(256, mean.shape[-1]))
            fixed = torch.tensor([[1.0, -1.0, 0.0], [0.0, 0.0, 0.0], [-1.0, 1.0, 0.0]])
            full, idle, brake = q(s, fixed).tolist()
            mode_text = ", ".join(f"{x:.2f}" for x in mode[0].tolist())
            print(f"| {start} | {end - start + 1} | {earned:.1f} | {float(q(s, mode)):.1f} | {mode_text} "
                  f"| {float(q(s, samples).mean()):.1f} | {full:.1f} | {idle:.1f} | {brake:.1f} |")
        print(f"\nalong the episode from step {start} (speed is the observation's first float):")
        print("| step | speed | mode (gas, brake, steer) | Q(mode) | Q(steer 0) | Q(steer −mode) | return earned from here |")
        print("|---|---|---|---|---|---|---|")
        for t in range(start, end + 1, 5):
            s = observations[t : t + 1]
            mode = torch.tanh(actor_head(actor_body(s)))
            straight, opposite = mode.clone(), mode.clone()
            straight[0, 2], opposite[0, 2] = 0.0, -mode[0, 2]
            values = q(s, torch.cat([mode, straight, opposite])).tolist()
            discounts = gamma ** torch.arange(end - t + 1, dtype=torch.float32)
            earned = float((scale * rewards[t : end + 1] * discounts).sum())
            mode_text = ", ".join(f"{x:.2f}" for x in mode[0].tolist())
            print(f"| {t - start} | {float(s[0, 0]):.3f} | {mode_text} | {values[0]:.1f} | {values[1]:.1f} "
                  f"| {values[2]:.1f} | {earned:.1f} |")


if __name__ == "__main__":
    main()
