#!/usr/bin/env python3
"""Gymnasium + MuJoCo env steps/s on one thread, measured the way `benches/envs.rs` measures
sqt's tasks: uniform random actions, a reset with a fresh seed whenever an episode ends, the
env as `gymnasium.make` returns it (its wrappers included). For the same-machine speed ratio
of the locomotion tasks (docs/benchmarks.md).

With `--loop`, MuJoCo's own step loop instead, the floor of any MuJoCo env: the same random
actions and the same episodes (Gymnasium's reset, and its health rule read off the env after
each step), but each step is just `data.ctrl[:] = action` and
`mujoco.mj_step(model, data, frame_skip)`, with no observation, reward or wrapper.

    .venv/bin/python scripts/gym_env_speed.py [--seconds 5] [--tasks hopper ant] [--loop]

(`make` puts numpy, mujoco and gymnasium into .venv.) Prints one JSON line per task:
{"task", "gym_id", "mode" ("gymnasium" or "mj_step loop"), "steps_per_s", "steps"}.
"""

import argparse
import json
import time

import gymnasium as gym
import mujoco

TASKS = {
    "hopper": "Hopper-v5",
    "walker2d": "Walker2d-v5",
    "half-cheetah": "HalfCheetah-v5",
    "swimmer": "Swimmer-v5",
    "ant": "Ant-v5",
    "humanoid": "Humanoid-v5",
}


def steps_per_s(gym_id, seconds, loop):
    env = gym.make(gym_id)
    env.action_space.seed(0)
    seed = 0
    env.reset(seed=seed)
    base = env.unwrapped
    model, data, frame_skip = base.model, base.data, base.frame_skip
    terminates = hasattr(base, "is_healthy")
    limit = env.spec.max_episode_steps

    def run(n):
        nonlocal seed
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                seed += 1
                env.reset(seed=seed)

    def run_loop(n):
        nonlocal seed
        t = 0
        for _ in range(n):
            data.ctrl[:] = env.action_space.sample()
            mujoco.mj_step(model, data, frame_skip)
            t += 1
            if (terminates and not base.is_healthy) or t >= limit:
                seed += 1
                env.reset(seed=seed)
                t = 0

    if loop:
        run = run_loop

    run(1000)  # warm-up, as criterion warms up
    steps, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        run(1000)
        steps += 1000
    return steps / (time.perf_counter() - started), steps


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--tasks", nargs="*", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--loop", action="store_true", help="MuJoCo's own step loop, the floor")
    args = p.parse_args()
    for task in args.tasks:
        rate, steps = steps_per_s(TASKS[task], args.seconds, args.loop)
        mode = "mj_step loop" if args.loop else "gymnasium"
        print(json.dumps({"task": task, "gym_id": TASKS[task], "mode": mode,
                          "steps_per_s": round(rate), "steps": steps}), flush=True)


if __name__ == "__main__":
    main()
