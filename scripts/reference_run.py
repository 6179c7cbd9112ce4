#!/usr/bin/env python3
"""Runs sfujim's own TD3 or TD7 (`main.py` and the agent files, unchanged) on Gymnasium's
MuJoCo tasks, and writes each evaluation as one JSON line.

    .venv/bin/python scripts/reference_run.py --reference PATH --algo td7 --seed 0 \\
        --steps 100000 --out s0.jsonl [--env Hopper-v5] [--threads 1]

PATH is a checkout of `sfujim/TD7` or `sfujim/TD3` (never copied into this repository). Their
`main.py` is written for the old Gym API (`env.seed`, a 4-tuple `step`, `_max_episode_steps`);
this script puts a `gym` module in front of Gymnasium that speaks it, and runs `main.py` as
its own `__main__` with `--env`, `--seed` and `--max_timesteps`:
- `gym.make` makes the Gymnasium env; `env.seed(s)` seeds its next reset (later resets go on
  from that generator, as old Gym's did); `step` returns `done = terminated or truncated`;
  `_max_episode_steps` is the env's time limit (so `main.py` stores time-limit ends as not
  done, as it does under old Gym).
- Every episode of an evaluation env is logged: an evaluation is `eval_eps` (10) episodes in a
  row, at the training env's step count when it began.

Each output line: `{"env_steps", "mean", "returns", "lengths"}`.
"""

import argparse
import json
import os
import runpy
import sys
import tempfile
import types

import gymnasium


class Log:
    def __init__(self, episodes_per_eval):
        self.train_steps = 0
        self.episodes_per_eval = episodes_per_eval
        self.pending = []
        self.evaluations = []

    def eval_episode(self, ret, length, started_at):
        if not self.pending:
            self.pending_at = started_at
        self.pending.append((ret, length))
        if len(self.pending) == self.episodes_per_eval:
            returns = [r for r, _ in self.pending]
            self.evaluations.append({
                "env_steps": self.pending_at,
                "mean": sum(returns) / len(returns),
                "returns": returns,
                "lengths": [n for _, n in self.pending],
            })
            self.pending = []


class OldGymEnv:
    """A Gymnasium env behind old Gym's API."""

    # The first env `main.py` makes is its training env; every later one evaluates.
    made = 0

    def __init__(self, name, log):
        self.env = gymnasium.make(name)
        self.log = log
        self.training = OldGymEnv.made == 0
        OldGymEnv.made += 1
        self.action_space = self.env.action_space
        self.observation_space = self.env.observation_space
        self._max_episode_steps = self.env.spec.max_episode_steps
        self.next_seed = None
        self.ret, self.length = 0.0, 0

    def seed(self, seed):
        self.next_seed = int(seed)

    def reset(self):
        obs, _ = self.env.reset(seed=self.next_seed)
        self.next_seed = None
        self.ret, self.length = 0.0, 0
        self.started_at = self.log.train_steps
        return obs

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        done = bool(terminated or truncated)
        self.ret += float(reward)
        self.length += 1
        if self.training:
            self.log.train_steps += 1
        elif done:
            self.log.eval_episode(self.ret, self.length, self.started_at)
        return obs, reward, done, info


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--reference", required=True, help="a checkout of sfujim/TD7 or sfujim/TD3")
    p.add_argument("--algo", choices=["td3", "td7"], required=True)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    reference = os.path.abspath(args.reference)
    main_py = os.path.join(reference, "main.py")
    agent_file = {"td3": "TD3.py", "td7": "TD7.py"}[args.algo]
    if not os.path.exists(os.path.join(reference, agent_file)):
        sys.exit(f"{reference} has no {agent_file}: give --reference a checkout of "
                 f"sfujim/{agent_file[:-3]}")
    out = os.path.abspath(args.out)

    import torch
    torch.set_num_threads(args.threads)
    log = Log(episodes_per_eval=10)
    gym = types.ModuleType("gym")
    gym.make = lambda name: OldGymEnv(name, log)
    sys.modules["gym"] = gym
    sys.path.insert(0, reference)
    sys.argv = ["main.py", "--env", args.env, "--seed", str(args.seed),
                "--max_timesteps", str(args.steps)]
    with tempfile.TemporaryDirectory() as work:
        os.chdir(work)  # main.py writes ./results/
        runpy.run_path(main_py, run_name="__main__")
    with open(out, "w") as f:
        for e in log.evaluations:
            f.write(json.dumps(e) + "\n")
    best = max(e["mean"] for e in log.evaluations)
    print(f"{args.algo} seed {args.seed}: {len(log.evaluations)} evaluations, final "
          f"{log.evaluations[-1]['mean']:.1f}, best {best:.1f} -> {out}")


if __name__ == "__main__":
    main()
