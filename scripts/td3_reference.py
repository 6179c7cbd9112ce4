#!/usr/bin/env python3
"""sfujim/TD3 (`TD3.py`, `OurDDPG.py`, `utils.py` and `main.py` of the reference code), line
for line in PyTorch, trained on either Gymnasium's MuJoCo task or sqt's rapier task through
`envs/examples/env_server`: the same learner on both engines, to tell a gap in sqt's learner
from a gap in its physics (docs/parity.md, "TD3 on sqt's rapier hopper").

    .venv/bin/pip install numpy "gymnasium[mujoco]"           # once, into the torch venv
    cargo build --release -p sqt-envs --example env_server   # for sqt:
    .venv/bin/python scripts/td3_reference.py --env sqt:hopper --seed 0
    .venv/bin/python scripts/td3_reference.py --env gym:Hopper-v5 --seed 0

The reference's settings: 25,000
uniform random steps, then one update per env step with batch 256, exploration noise 0.1,
target noise 0.2 clipped at 0.5, policy delay 2, tau 0.005, Adam 3e-4, 256-256 networks;
every 5,000 steps the deterministic policy is evaluated over 10 episodes. Prints one JSON line
per evaluation: {"env_steps", "eval_return", "wall_s"}.
"""

import argparse
import copy
import json
import subprocess
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


class Actor(nn.Module):
    def __init__(self, state_dim, action_dim, max_action):
        super().__init__()
        self.l1 = nn.Linear(state_dim, 256)
        self.l2 = nn.Linear(256, 256)
        self.l3 = nn.Linear(256, action_dim)
        self.max_action = max_action

    def forward(self, state):
        a = F.relu(self.l1(state))
        a = F.relu(self.l2(a))
        return self.max_action * torch.tanh(self.l3(a))


class Critic(nn.Module):
    def __init__(self, state_dim, action_dim):
        super().__init__()
        self.l1 = nn.Linear(state_dim + action_dim, 256)
        self.l2 = nn.Linear(256, 256)
        self.l3 = nn.Linear(256, 1)
        self.l4 = nn.Linear(state_dim + action_dim, 256)
        self.l5 = nn.Linear(256, 256)
        self.l6 = nn.Linear(256, 1)

    def forward(self, state, action):
        sa = torch.cat([state, action], 1)
        q1 = F.relu(self.l1(sa))
        q1 = F.relu(self.l2(q1))
        q1 = self.l3(q1)
        q2 = F.relu(self.l4(sa))
        q2 = F.relu(self.l5(q2))
        q2 = self.l6(q2)
        return q1, q2

    def Q1(self, state, action):
        sa = torch.cat([state, action], 1)
        q1 = F.relu(self.l1(sa))
        q1 = F.relu(self.l2(q1))
        return self.l3(q1)


class TD3:
    def __init__(self, state_dim, action_dim, max_action, discount=0.99, tau=0.005,
                 policy_noise=0.2, noise_clip=0.5, policy_freq=2):
        self.actor = Actor(state_dim, action_dim, max_action)
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.critic = Critic(state_dim, action_dim)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.max_action = max_action
        self.discount = discount
        self.tau = tau
        self.policy_noise = policy_noise
        self.noise_clip = noise_clip
        self.policy_freq = policy_freq
        self.total_it = 0

    def select_action(self, state):
        state = torch.FloatTensor(state.reshape(1, -1))
        return self.actor(state).cpu().data.numpy().flatten()

    def train(self, replay_buffer, batch_size=256):
        self.total_it += 1
        state, action, next_state, reward, not_done = replay_buffer.sample(batch_size)
        with torch.no_grad():
            noise = (torch.randn_like(action) * self.policy_noise).clamp(
                -self.noise_clip, self.noise_clip)
            next_action = (self.actor_target(next_state) + noise).clamp(
                -self.max_action, self.max_action)
            target_q1, target_q2 = self.critic_target(next_state, next_action)
            target_q = reward + not_done * self.discount * torch.min(target_q1, target_q2)
        current_q1, current_q2 = self.critic(state, action)
        critic_loss = F.mse_loss(current_q1, target_q) + F.mse_loss(current_q2, target_q)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        if self.total_it % self.policy_freq == 0:
            actor_loss = -self.critic.Q1(state, self.actor(state)).mean()
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            for param, target_param in zip(self.critic.parameters(),
                                           self.critic_target.parameters()):
                target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)
            for param, target_param in zip(self.actor.parameters(),
                                           self.actor_target.parameters()):
                target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)


class DDPGCritic(nn.Module):
    """OurDDPG.py's critic: one head, concat(s, a) -> 256 -> 256 -> 1."""

    def __init__(self, state_dim, action_dim):
        super().__init__()
        self.l1 = nn.Linear(state_dim + action_dim, 256)
        self.l2 = nn.Linear(256, 256)
        self.l3 = nn.Linear(256, 1)

    def forward(self, state, action):
        q = F.relu(self.l1(torch.cat([state, action], 1)))
        q = F.relu(self.l2(q))
        return self.l3(q)


class OurDDPG:
    """sfujim/TD3's OurDDPG.py (the TD3 paper's "Our DDPG", 2021 settings): TD3's actor, one
    critic, no target smoothing, actor and targets updated every iteration."""

    def __init__(self, state_dim, action_dim, max_action, discount=0.99, tau=0.005):
        self.actor = Actor(state_dim, action_dim, max_action)
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.critic = DDPGCritic(state_dim, action_dim)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.discount = discount
        self.tau = tau

    def select_action(self, state):
        state = torch.FloatTensor(state.reshape(1, -1))
        return self.actor(state).cpu().data.numpy().flatten()

    def train(self, replay_buffer, batch_size=256):
        state, action, next_state, reward, not_done = replay_buffer.sample(batch_size)
        target_q = self.critic_target(next_state, self.actor_target(next_state))
        target_q = reward + (not_done * self.discount * target_q).detach()
        current_q = self.critic(state, action)
        critic_loss = F.mse_loss(current_q, target_q)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        actor_loss = -self.critic(state, self.actor(state)).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        for param, target_param in zip(self.critic.parameters(), self.critic_target.parameters()):
            target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)
        for param, target_param in zip(self.actor.parameters(), self.actor_target.parameters()):
            target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)


class ReplayBuffer:
    def __init__(self, state_dim, action_dim, max_size=int(1e6)):
        self.max_size = max_size
        self.ptr = 0
        self.size = 0
        self.state = np.zeros((max_size, state_dim))
        self.action = np.zeros((max_size, action_dim))
        self.next_state = np.zeros((max_size, state_dim))
        self.reward = np.zeros((max_size, 1))
        self.not_done = np.zeros((max_size, 1))

    def add(self, state, action, next_state, reward, done):
        self.state[self.ptr] = state
        self.action[self.ptr] = action
        self.next_state[self.ptr] = next_state
        self.reward[self.ptr] = reward
        self.not_done[self.ptr] = 1. - done
        self.ptr = (self.ptr + 1) % self.max_size
        self.size = min(self.size + 1, self.max_size)

    def sample(self, batch_size):
        ind = np.random.randint(0, self.size, size=batch_size)
        return (torch.FloatTensor(self.state[ind]), torch.FloatTensor(self.action[ind]),
                torch.FloatTensor(self.next_state[ind]), torch.FloatTensor(self.reward[ind]),
                torch.FloatTensor(self.not_done[ind]))


class SeededResets:
    """The reset seeds of one env's stream of episodes, from its seed; `rewind` starts the
    stream again (the reference makes and seeds a fresh evaluation env at every evaluation,
    so each evaluation has the same start states)."""

    def __init__(self, seed):
        self.seed, self.resets = seed, 0

    def next_reset(self):
        self.resets += 1
        return self.resets - 1

    def rewind(self):
        self.resets = 0


class GymEnv(SeededResets):
    """Gymnasium's task; `terminated` is the reference's `done_bool` (a time limit is not
    terminal). Seeded once, at its first reset, as the reference seeds it."""

    def __init__(self, name, seed):
        import gymnasium as gym
        super().__init__(seed)
        self.env = gym.make(name)
        self.obs_dim = self.env.observation_space.shape[0]
        self.act_dim = self.env.action_space.shape[0]
        self.max_action = float(self.env.action_space.high[0])
        self.env.action_space.seed(seed)

    def reset(self):
        first = self.next_reset() == 0
        return self.env.reset(seed=self.seed if first else None)[0]

    def sample_action(self):
        return self.env.action_space.sample()

    def step(self, action):
        obs, reward, terminated, truncated, _ = self.env.step(action)
        return obs, reward, terminated, truncated


class SqtEnv(SeededResets):
    """sqt's task through `env_server` (one line per command); sqt's resets take a seed
    each, so reset k of the stream gets `seed * 100_000 + k`."""

    def __init__(self, name, seed, server):
        super().__init__(seed)
        self.p = subprocess.Popen([server, name], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  text=True, bufsize=1)
        head = self._read()
        self.obs_dim, self.act_dim = int(head[0]), int(head[1])
        self.low = head[2:2 + self.act_dim]
        self.high = head[2 + self.act_dim:]
        self.max_action = float(self.high[0])
        self.rng = np.random.default_rng(seed)

    def _read(self):
        line = self.p.stdout.readline()
        if not line:
            raise RuntimeError("env_server ended; see its message above")
        return np.array([float(c) for c in line.split(",")])

    def _send(self, line):
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def reset(self):
        self._send(f"reset {self.seed * 100_000 + self.next_reset()}")
        return self._read()

    def sample_action(self):
        return self.rng.uniform(self.low, self.high).astype(np.float32)

    def step(self, action):
        self._send(",".join(f"{a:.8g}" for a in action))
        row = self._read()
        return row[3:], row[0], row[1] != 0.0, row[2] != 0.0


def make_env(spec, seed, server):
    kind, name = spec.split(":", 1)
    if kind == "gym":
        return GymEnv(name, seed)
    if kind == "sqt":
        return SqtEnv(name, seed, server)
    raise SystemExit(f"--env {spec}: expected gym:NAME or sqt:NAME")


def evaluate(policy, env, eval_episodes=10):
    env.rewind()
    total = 0.0
    for _ in range(eval_episodes):
        state, done = env.reset(), False
        while not done:
            state, reward, terminated, truncated = env.step(policy.select_action(np.array(state)))
            total += reward
            done = terminated or truncated
    return total / eval_episodes


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", required=True, help="gym:Hopper-v5 or sqt:hopper")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--start-steps", type=int, default=25_000)
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--server", default="target/release/examples/env_server")
    p.add_argument("--policy", choices=("TD3", "OurDDPG"), default="TD3")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    env = make_env(args.env, args.seed, args.server)
    eval_env = make_env(args.env, args.seed + 100, args.server)
    if args.policy == "TD3":
        policy = TD3(env.obs_dim, env.act_dim, env.max_action,
                     policy_noise=0.2 * env.max_action, noise_clip=0.5 * env.max_action)
    else:
        policy = OurDDPG(env.obs_dim, env.act_dim, env.max_action)
    replay = ReplayBuffer(env.obs_dim, env.act_dim)
    started = time.time()

    def report(t):
        r = evaluate(policy, eval_env)
        print(json.dumps({"env_steps": t, "eval_return": round(r, 2),
                          "wall_s": round(time.time() - started, 1)}), flush=True)

    report(0)
    state = env.reset()
    for t in range(args.steps):
        if t < args.start_steps:
            action = env.sample_action()
        else:
            action = (policy.select_action(np.array(state))
                      + np.random.normal(0, env.max_action * 0.1, size=env.act_dim)
                      ).clip(-env.max_action, env.max_action)
        next_state, reward, terminated, truncated = env.step(action)
        replay.add(state, action, next_state, reward, float(terminated))
        state = next_state
        if t >= args.start_steps:
            policy.train(replay, 256)
        if terminated or truncated:
            state = env.reset()
        if (t + 1) % args.eval_every == 0:
            report(t + 1)


if __name__ == "__main__":
    main()
