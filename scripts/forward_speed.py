#!/usr/bin/env python3
"""How fast a policy moves forward in its evaluation episodes, from `sqt eval --trace`.

    target/release/sqt eval --run RUN --trace TRACE.jsonl > EVAL.json
    .venv/bin/python scripts/forward_speed.py TRACE.jsonl [--column 22] [--dt 0.015]

A return does not say whether a policy walks: on Humanoid-v5 a step pays 5 for staying up and
only 1.25 per m/s forward, so standing still for 1,000 steps scores about as much as walking
slowly. This reads each step's observation and prints, per episode, its length, the mean of the
root's x velocity and the distance that makes (the velocities summed times `dt`), then the mean
speed over the episodes that ran to the time limit and over all of them.

The defaults are Humanoid-v5's: its observation starts with qpos[2:] (22 values), so column 22
is qvel[0], the free root joint's x velocity in the world frame; dt is the model's timestep
0.003 times frame_skip 5. The reward's forward term uses the centre of mass, not the root, so
the speed here is the torso's, close to but not the same as what the reward pays.
"""

import argparse
import json
from collections import defaultdict


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("trace", help="the JSON-lines file `sqt eval --trace` wrote")
    parser.add_argument("--column", type=int, default=22, help="the observation index of the root's x velocity")
    parser.add_argument("--dt", type=float, default=0.015, help="seconds per env step")
    parser.add_argument("--time-limit", type=int, default=1000, help="the env's episode length limit")
    args = parser.parse_args()

    velocities = defaultdict(list)
    with open(args.trace) as trace:
        for line in trace:
            step = json.loads(line)
            velocities[step["episode"]].append(step["obs"][args.column])
    if not velocities:
        raise SystemExit(f"{args.trace} holds no steps: write it with `sqt eval --run RUN --trace FILE`")

    speeds, full_speeds = [], []
    for episode, vx in sorted(velocities.items()):
        speed = sum(vx) / len(vx)
        speeds.append(speed)
        if len(vx) >= args.time_limit:
            full_speeds.append(speed)
        print(f"episode {episode}: {len(vx)} steps, {speed:.3f} m/s, {sum(vx) * args.dt:.2f} m")
    full = f"{sum(full_speeds) / len(full_speeds):.3f} m/s" if full_speeds else "none"
    print(f"{len(full_speeds)} of {len(speeds)} episodes ran to the time limit: mean speed {full}")
    print(f"all episodes: mean speed {sum(speeds) / len(speeds):.3f} m/s")


if __name__ == "__main__":
    main()
