"""The same SAC update as `rtrl bench --learn`, in PyTorch, for a side-by-side figure.

Sizes: observation 83, action 3, two hidden layers of 256, batch 256, a memory of 10,000
random transitions; twin Q critics with Polyak targets, a tanh-Gaussian actor, fixed alpha,
Adam 3e-4; sampling included. Run it with the torch venv that ./x set up:

    ~/.cache/rtrl/venv-torch-2.13.0/bin/python benches/sac_update_pytorch.py --updates 500
"""

import argparse
import json
import math
import time

import torch
from torch import nn

OBSERVATION, ACTION, HIDDEN, BATCH = 83, 3, 256, 256


def mlp(inputs, outputs):
    return nn.Sequential(
        nn.Linear(inputs, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
        nn.Linear(HIDDEN, outputs))


class Actor(nn.Module):
    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(OBSERVATION, HIDDEN), nn.ReLU(),
                                  nn.Linear(HIDDEN, HIDDEN), nn.ReLU())
        self.mean = nn.Linear(HIDDEN, ACTION)
        self.log_std = nn.Linear(HIDDEN, ACTION)

    def sample(self, observation):
        features = self.body(observation)
        mean, log_std = self.mean(features), self.log_std(features).clamp(-20, 2)
        noise = torch.randn_like(mean)
        u = mean + log_std.exp() * noise
        log_prob = -0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)
        log_prob -= 2 * (math.log(2) - u - nn.functional.softplus(-2 * u))
        return u.tanh(), log_prob.sum(-1)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--updates", type=int, default=500)
    args = parser.parse_args()
    torch.manual_seed(0)
    actor, q1, q2 = Actor(), mlp(OBSERVATION + ACTION, 1), mlp(OBSERVATION + ACTION, 1)
    t1, t2 = mlp(OBSERVATION + ACTION, 1), mlp(OBSERVATION + ACTION, 1)
    t1.load_state_dict(q1.state_dict())
    t2.load_state_dict(q2.state_dict())
    actor_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    critic_opt = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4)
    gamma, tau, alpha, scale = 0.99, 0.005, 1.0, 5.0
    size = 10_000
    memory = {
        "o": torch.rand(size, OBSERVATION) * 2 - 1, "a": torch.rand(size, ACTION) * 2 - 1,
        "r": torch.rand(size) * 2 - 1, "n": torch.rand(size, OBSERVATION) * 2 - 1,
        "d": torch.zeros(size),
    }

    def q(net, o, a):
        return net(torch.cat([o, a], -1)).squeeze(-1)

    def update():
        k = torch.randint(0, size, (BATCH,))
        o, a, r, n, d = (memory[x][k] for x in "oarnd")
        with torch.no_grad():
            na, nlp = actor.sample(n)
            target = scale * r + gamma * (1 - d) * (torch.min(q(t1, n, na), q(t2, n, na)) - alpha * nlp)
        critic_loss = 0.5 * ((q(q1, o, a) - target) ** 2).mean() + 0.5 * ((q(q2, o, a) - target) ** 2).mean()
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()
        sa, lp = actor.sample(o)
        actor_loss = (alpha * lp - torch.min(q(q1, o, sa), q(q2, o, sa))).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        with torch.no_grad():
            for target_net, net in ((t1, q1), (t2, q2)):
                for tp, p in zip(target_net.parameters(), net.parameters()):
                    tp.mul_(1 - tau).add_(tau * p)

    for _ in range(20):
        update()
    started = time.perf_counter()
    for _ in range(args.updates):
        update()
    per_second = args.updates / (time.perf_counter() - started)
    print(json.dumps({"learn": "sac", "framework": f"pytorch {torch.__version__}", "device": "cpu",
                      "updates": args.updates, "updates_per_second": per_second,
                      "threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
