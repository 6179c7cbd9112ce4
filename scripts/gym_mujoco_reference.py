#!/usr/bin/env python3
"""Gymnasium v5's locomotion tasks, stepped from a given state with given actions: the reference
that envs/tests/mujoco_gymnasium_parity.rs compares sqt's MuJoCo backend with.

    .venv/bin/python scripts/gym_mujoco_reference.py CASES.json

CASES.json is a list of {"gym_id", "xml_file", "qpos", "qvel", "actions"}. For each case the env
is made with `gymnasium.make(gym_id, xml_file=xml_file)` (its wrappers included, TimeLimit
among them), reset, put into the state with `set_state(qpos, qvel)` (as its own `reset_model`
does), and stepped with the actions (float32, as an agent passes them) until the episode ends
or they run out. Prints one JSON list: per case {"obs0", "steps": [{"obs", "reward",
"terminated", "truncated"}]}.
"""

import json
import sys

import gymnasium as gym
import numpy as np


def run(case):
    env = gym.make(case["gym_id"], xml_file=case["xml_file"])
    env.reset(seed=0)
    base = env.unwrapped
    base.set_state(np.array(case["qpos"], dtype=np.float64), np.array(case["qvel"], dtype=np.float64))
    out = {"obs0": base._get_obs().tolist(), "steps": []}
    for action in case["actions"]:
        obs, reward, terminated, truncated, _ = env.step(np.array(action, dtype=np.float32))
        out["steps"].append(
            {
                "obs": np.asarray(obs, dtype=np.float64).tolist(),
                "reward": float(reward),
                "terminated": bool(terminated),
                "truncated": bool(truncated),
            }
        )
        if terminated or truncated:
            break
    env.close()
    return out


def main():
    with open(sys.argv[1]) as f:
        cases = json.load(f)
    print(json.dumps([run(c) for c in cases]))


if __name__ == "__main__":
    main()
