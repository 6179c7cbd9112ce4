#!/usr/bin/env python3
"""The eager PyTorch TD7 update of the reference code (sfujim/TD7, `TD7.py` and `buffer.py`),
timed the way `sqt bench learner --algo td7` times ours: the Python baseline on the same CPU.

The networks, losses, LAP buffer and update order follow ../shared/reference/algorithms.md §4
(written from the reference code), with the reference's own idioms: modules called one after
the other, two critic heads as separate layers, autograd for every step, `torch.optim.Adam`,
the LAP buffer's cumulative sum over the filled part at every sample and numpy indexing of the
host-side arrays. The replay holds `--replay` random rows (as `sqt bench learner`'s does).

    .venv/bin/python scripts/td7_pytorch_reference.py --obs 17 --act 6 --threads 2

prints one JSON line: updates_per_s, ms_per_update and the GFLOP/s of a plain 256x768x256 f32
matmul measured in the same run (`sgemm_256x768x256_gflops`, as `sqt bench learner` prints).
"""

import argparse
import copy
import json
import time
import warnings

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


def avg_l1_norm(x, eps=1e-8):
    return x / x.abs().mean(-1, keepdim=True).clamp(min=eps)


def lap_huber(x, min_priority=1.0):
    return torch.where(x < min_priority, 0.5 * x.pow(2), min_priority * x).sum(1).mean()


class Actor(nn.Module):
    def __init__(self, state_dim, action_dim, zs_dim=256, hdim=256):
        super().__init__()
        self.l0 = nn.Linear(state_dim, hdim)
        self.l1 = nn.Linear(zs_dim + hdim, hdim)
        self.l2 = nn.Linear(hdim, hdim)
        self.l3 = nn.Linear(hdim, action_dim)

    def forward(self, state, zs):
        a = avg_l1_norm(self.l0(state))
        a = torch.cat([a, zs], 1)
        a = F.relu(self.l1(a))
        a = F.relu(self.l2(a))
        return torch.tanh(self.l3(a))


class Encoder(nn.Module):
    def __init__(self, state_dim, action_dim, zs_dim=256, hdim=256):
        super().__init__()
        self.zs1 = nn.Linear(state_dim, hdim)
        self.zs2 = nn.Linear(hdim, hdim)
        self.zs3 = nn.Linear(hdim, zs_dim)
        self.zsa1 = nn.Linear(zs_dim + action_dim, hdim)
        self.zsa2 = nn.Linear(hdim, hdim)
        self.zsa3 = nn.Linear(hdim, zs_dim)

    def zs(self, state):
        zs = F.elu(self.zs1(state))
        zs = F.elu(self.zs2(zs))
        return avg_l1_norm(self.zs3(zs))

    def zsa(self, zs, action):
        zsa = F.elu(self.zsa1(torch.cat([zs, action], 1)))
        zsa = F.elu(self.zsa2(zsa))
        return self.zsa3(zsa)


class Critic(nn.Module):
    def __init__(self, state_dim, action_dim, zs_dim=256, hdim=256):
        super().__init__()
        self.q01 = nn.Linear(state_dim + action_dim, hdim)
        self.q1 = nn.Linear(2 * zs_dim + hdim, hdim)
        self.q2 = nn.Linear(hdim, hdim)
        self.q3 = nn.Linear(hdim, 1)
        self.q02 = nn.Linear(state_dim + action_dim, hdim)
        self.q4 = nn.Linear(2 * zs_dim + hdim, hdim)
        self.q5 = nn.Linear(hdim, hdim)
        self.q6 = nn.Linear(hdim, 1)

    def forward(self, state, action, zsa, zs):
        sa = torch.cat([state, action], 1)
        embeddings = torch.cat([zsa, zs], 1)
        q1 = avg_l1_norm(self.q01(sa))
        q1 = torch.cat([q1, embeddings], 1)
        q1 = F.elu(self.q1(q1))
        q1 = F.elu(self.q2(q1))
        q1 = self.q3(q1)
        q2 = avg_l1_norm(self.q02(sa))
        q2 = torch.cat([q2, embeddings], 1)
        q2 = F.elu(self.q4(q2))
        q2 = F.elu(self.q5(q2))
        q2 = self.q6(q2)
        return torch.cat([q1, q2], 1)


class LAPBuffer:
    """buffer.py's LAP: priorities in a tensor, rows in numpy arrays."""

    def __init__(self, state_dim, action_dim, rows, batch_size, rng):
        self.batch_size = batch_size
        self.size = rows
        self.state = rng.uniform(-1, 1, (rows, state_dim)).astype(np.float32)
        self.action = rng.uniform(-1, 1, (rows, action_dim)).astype(np.float32)
        self.next_state = rng.uniform(-1, 1, (rows, state_dim)).astype(np.float32)
        self.reward = rng.uniform(-1, 1, (rows, 1)).astype(np.float32)
        self.not_done = (rng.uniform(0, 1, (rows, 1)) > 0.01).astype(np.float32)
        self.priority = torch.ones(rows)
        self.max_priority = 1.0
        self.ind = None

    def sample(self):
        csum = torch.cumsum(self.priority[: self.size], 0)
        val = torch.rand(size=(self.batch_size,)) * csum[-1]
        self.ind = torch.searchsorted(csum, val).cpu().data.numpy()
        return (
            torch.tensor(self.state[self.ind], dtype=torch.float),
            torch.tensor(self.action[self.ind], dtype=torch.float),
            torch.tensor(self.next_state[self.ind], dtype=torch.float),
            torch.tensor(self.reward[self.ind], dtype=torch.float),
            torch.tensor(self.not_done[self.ind], dtype=torch.float),
        )

    def update_priority(self, priority):
        self.priority[self.ind] = priority.reshape(-1).detach()
        self.max_priority = max(float(priority.max()), self.max_priority)

    def reset_max_priority(self):
        self.max_priority = float(self.priority[: self.size].max())


class TD7:
    def __init__(self, state_dim, action_dim, buffer):
        self.actor = Actor(state_dim, action_dim)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic = Critic(state_dim, action_dim)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.critic_target = copy.deepcopy(self.critic)
        self.encoder = Encoder(state_dim, action_dim)
        self.encoder_optimizer = torch.optim.Adam(self.encoder.parameters(), lr=3e-4)
        self.fixed_encoder = copy.deepcopy(self.encoder)
        self.fixed_encoder_target = copy.deepcopy(self.encoder)
        self.replay_buffer = buffer
        self.training_steps = 0
        self.max, self.min = -1e8, 1e8
        self.max_target, self.min_target = 0.0, 0.0

    def train(self):
        self.training_steps += 1
        state, action, next_state, reward, not_done = self.replay_buffer.sample()

        # Encoder.
        with torch.no_grad():
            next_zs = self.encoder.zs(next_state)
        zs = self.encoder.zs(state)
        pred_zs = self.encoder.zsa(zs, action)
        encoder_loss = F.mse_loss(pred_zs, next_zs)
        self.encoder_optimizer.zero_grad()
        encoder_loss.backward()
        self.encoder_optimizer.step()

        # Critic.
        with torch.no_grad():
            fixed_target_zs = self.fixed_encoder_target.zs(next_state)
            noise = (torch.randn_like(action) * 0.2).clamp(-0.5, 0.5)
            next_action = (self.actor_target(next_state, fixed_target_zs) + noise).clamp(-1, 1)
            fixed_target_zsa = self.fixed_encoder_target.zsa(fixed_target_zs, next_action)
            q_target = self.critic_target(
                next_state, next_action, fixed_target_zsa, fixed_target_zs
            ).min(1, keepdim=True)[0]
            q_target = reward + not_done * 0.99 * q_target.clamp(self.min_target, self.max_target)
            self.max = max(self.max, float(q_target.max()))
            self.min = min(self.min, float(q_target.min()))
            fixed_zs = self.fixed_encoder.zs(state)
            fixed_zsa = self.fixed_encoder.zsa(fixed_zs, action)
        q = self.critic(state, action, fixed_zsa, fixed_zs)
        td_loss = (q - q_target).abs()
        critic_loss = lap_huber(td_loss)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()

        # LAP.
        priority = td_loss.max(1)[0].clamp(min=1.0).pow(0.4)
        self.replay_buffer.update_priority(priority)

        # Actor, every 2nd step.
        if self.training_steps % 2 == 0:
            actor = self.actor(state, fixed_zs)
            fixed_zsa = self.fixed_encoder.zsa(fixed_zs, actor)
            q = self.critic(state, actor, fixed_zsa, fixed_zs)
            actor_loss = -q.mean()
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()

        # Hard copies every 250 steps.
        if self.training_steps % 250 == 0:
            self.actor_target.load_state_dict(self.actor.state_dict())
            self.critic_target.load_state_dict(self.critic.state_dict())
            self.fixed_encoder_target.load_state_dict(self.fixed_encoder.state_dict())
            self.fixed_encoder.load_state_dict(self.encoder.state_dict())
            self.replay_buffer.reset_max_priority()
            self.max_target = self.max
            self.min_target = self.min


def sgemm_gflops(m=256, k=768, n=256, iterations=200):
    with torch.no_grad():
        x, w = torch.randn(m, k), torch.randn(k, n)
        out = x @ w
        start = time.perf_counter()
        for _ in range(iterations):
            out = x @ w
        seconds = time.perf_counter() - start
    del out
    return 2 * m * k * n * iterations / seconds / 1e9


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--obs", type=int, default=17)
    p.add_argument("--act", type=int, default=6)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--replay", type=int, default=100_000)
    args = p.parse_args()
    # buffer.py takes float() of the priorities, which carry autograd history (as in TD7.py).
    warnings.filterwarnings("ignore", message="Converting a tensor with requires_grad=True")
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(0)
    buffer = LAPBuffer(args.obs, args.act, args.replay, args.batch, np.random.default_rng(0))
    agent = TD7(args.obs, args.act, buffer)
    for _ in range(args.warmup):
        agent.train()
    start = time.perf_counter()
    for _ in range(args.updates):
        agent.train()
    updates_per_s = args.updates / (time.perf_counter() - start)
    print(
        json.dumps(
            {
                "impl": "pytorch-eager-reference",
                "torch": torch.__version__,
                "algo": "td7",
                "obs": args.obs,
                "act": args.act,
                "batch": args.batch,
                "torch_threads": args.threads,
                "updates": args.updates,
                "updates_per_s": updates_per_s,
                "ms_per_update": 1e3 / updates_per_s,
                "sgemm_256x768x256_gflops": sgemm_gflops(),
            }
        )
    )


if __name__ == "__main__":
    main()
