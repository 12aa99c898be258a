"""The same SAC and DCAC updates as `rtrl bench --learn`, in PyTorch, for a side-by-side figure.

SAC: observation 83, action 3, two hidden layers of 256, batch 256, a memory of 10,000 random
transitions; twin Q critics with Polyak targets, a tanh-Gaussian actor, fixed alpha, Adam 3e-4;
sampling included. DCAC: the same with a 102-float observation (a 4-action buffer and one-hot
delays appended), twin state-value critics, windows of K = 4 steps with random delays, the
buffer resampled with the policy, the longest valid sub-trajectory and the n-step soft target.
Run it with the torch venv that ./x set up:

    ~/.cache/rtrl/venv-torch-2.13.0/bin/python benches/update_pytorch.py --updates 500
"""

import argparse
import json
import math
import time

import torch
from torch import nn

OBSERVATION, ACTION, HIDDEN, BATCH = 83, 3, 256, 256
WINDOW, DELAYED_OBSERVATION = 4, 83 + 4 * 3 + 3 + 4
BUFFER_END = 83 + 4 * 3  # the delayed env's buffer ends here (oldest action first)


def mlp(inputs, outputs):
    return nn.Sequential(
        nn.Linear(inputs, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
        nn.Linear(HIDDEN, outputs))


class Actor(nn.Module):
    def __init__(self, observation=OBSERVATION):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(observation, HIDDEN), nn.ReLU(),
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


def polyak(pairs, tau):
    with torch.no_grad():
        for target_net, net in pairs:
            for tp, p in zip(target_net.parameters(), net.parameters()):
                tp.mul_(1 - tau).add_(tau * p)


def sac_update_loop():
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
        polyak(((t1, q1), (t2, q2)), tau)

    return update


def dcac_update_loop():
    torch.manual_seed(0)
    actor = Actor(DELAYED_OBSERVATION)
    v1, v2, t1, t2 = (mlp(DELAYED_OBSERVATION, 1) for _ in range(4))
    t1.load_state_dict(v1.state_dict())
    t2.load_state_dict(v2.state_dict())
    actor_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    critic_opt = torch.optim.Adam(list(v1.parameters()) + list(v2.parameters()), lr=3e-4)
    gamma, tau, alpha, scale = 0.99, 0.005, 1.0, 5.0
    size = 10_000
    memory = {
        "o": torch.rand(size, DELAYED_OBSERVATION) * 2 - 1,
        "n": torch.rand(size, DELAYED_OBSERVATION) * 2 - 1,
        "r": torch.rand(size) * 2 - 1, "d": torch.zeros(size),
        "end": (torch.arange(size) % 200 == 199).long(),
        "omega": torch.randint(0, 3, (size,)), "alpha": torch.randint(1, 4, (size,)),
    }
    index = torch.arange(1, WINDOW + 1)
    discounts = gamma ** torch.arange(WINDOW, dtype=torch.float32)

    def v(net, x):
        return net(x).squeeze(-1)

    def value(rewards, log_probs, terminals, next_values, n):
        within = (torch.arange(WINDOW).unsqueeze(0) < n.unsqueeze(1)).float()
        total = (within * discounts * (scale * rewards - alpha * log_probs)).sum(1)
        last = (n - 1).unsqueeze(1)
        bootstrap = next_values.gather(1, last).squeeze(1)
        done = terminals.gather(1, last).squeeze(1)
        return total + gamma ** n.float() * (1 - done) * bootstrap

    def update():
        start = torch.randint(0, size - WINDOW + 1, (BATCH,))
        steps = start.unsqueeze(1) + torch.arange(WINDOW)
        first, nxt = memory["o"][start], memory["n"][steps]
        rewards, terminals = memory["r"][steps], memory["d"][steps]
        ends, omega, alpha_delay = memory["end"][steps], memory["omega"][steps], memory["alpha"][steps]
        unseen = (omega + alpha_delay >= index).long()
        same_episode = ((ends.cumsum(1) - ends) == 0).long()
        n = (unseen * same_episode).cumprod(1).sum(1).clamp(min=1)
        state, resampled, log_probs, states = first, [], [], []
        for i in range(WINDOW):
            action, log_prob = actor.sample(state)
            resampled.append(action)
            log_probs.append(log_prob)
            x = nxt[:, i]
            start_col = BUFFER_END - len(resampled) * ACTION
            state = torch.cat([x[:, :start_col], *resampled, x[:, BUFFER_END:]], 1)
            states.append(state)
        states, log_probs = torch.stack(states, 1), torch.stack(log_probs, 1)
        with torch.no_grad():
            next_values = torch.min(v(t1, states), v(t2, states))
            target = value(rewards, log_probs, terminals, next_values, n)
        critic_loss = 0.5 * ((v(v1, first) - target) ** 2).mean() + 0.5 * ((v(v2, first) - target) ** 2).mean()
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()
        live = torch.min(v(v1, states), v(v2, states))
        actor_loss = -value(rewards, log_probs, terminals, live, n).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        polyak(((t1, v1), (t2, v2)), tau)

    return update


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--updates", type=int, default=500)
    args = parser.parse_args()
    for name, make in (("sac", sac_update_loop), ("dcac", dcac_update_loop)):
        update = make()
        for _ in range(20):
            update()
        started = time.perf_counter()
        for _ in range(args.updates):
            update()
        per_second = args.updates / (time.perf_counter() - started)
        print(json.dumps({"learn": name, "framework": f"pytorch {torch.__version__}",
                          "device": "cpu", "window": WINDOW if name == "dcac" else 1,
                          "updates": args.updates, "updates_per_second": per_second,
                          "threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
