"""Step-by-step comparison of sqt's hopper with Gymnasium's Hopper-v5 on MuJoCo.

Not part of CI (it needs MuJoCo). Set up once, outside the repository:
    python3 -m venv /tmp/mjvenv && /tmp/mjvenv/bin/pip install mujoco numpy
    cargo build --release -p sqt-envs --example dump_trajectory
Run from the repository root:
    /tmp/mjvenv/bin/python envs/examples/compare_mujoco.py MUJOCO_HOPPER_XML [TASK.toml]

Both start from qpos0 with zero velocity (Gymnasium's reset with reset_noise_scale=0).
1. Open loop: zero actions, each actuator alone at +-0.5 and +-1, a sine sweep and uniform
   random actions; per sequence the episode length under the Hopper-v5 health rule, the
   return without the healthy bonus, and the largest |difference| of every qpos, qvel and
   reward term while both are healthy (at most 50 steps).
2. Closed loop: an LQR stand controller designed on MuJoCo's linearization at the settled
   pose, run for 1000 steps on MuJoCo (three noisy resets) and on sqt: if sqt is the same
   controlled system, it stands too and earns ~1000.
"""
import subprocess
import sys

import mujoco
import numpy as np

XML = sys.argv[1]
TASK = sys.argv[2] if len(sys.argv) > 2 else "envs/models/hopper.toml"
DUMP = "target/release/examples/dump_trajectory"
DT = 0.008
NAMES = ["x", "z", "pitch", "thigh", "leg", "foot",
         "vx", "vz", "wpitch", "wthigh", "wleg", "wfoot", "reward"]

model = mujoco.MjModel.from_xml_path(XML)
data = mujoco.MjData(model)


def healthy(q, v):
    return q[1] > 0.7 and abs(q[2]) < 0.2 and np.all(np.abs(np.r_[q[2:], v]) < 100)


def mujoco_rollout(actions):
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    rows = [np.r_[data.qpos, data.qvel, 0.0]]
    for a in actions:
        x0 = data.qpos[0]
        data.ctrl[:] = a
        mujoco.mj_step(model, data, nstep=4)
        r = (data.qpos[0] - x0) / DT - 1e-3 * np.sum(np.clip(a, -1, 1) ** 2)
        rows.append(np.r_[data.qpos, data.qvel, r])
    return np.array(rows)


class Sqt:
    """dump_trajectory driven through a pipe: one action in, one state row out."""

    def __init__(self):
        self.p = subprocess.Popen([DUMP, TASK], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, bufsize=1)
        self.row = self._read()

    def _read(self):
        row = np.array([float(c) for c in self.p.stdout.readline().split(",")[1:]])
        # The health rule is off in dump_trajectory, so it pays the healthy bonus every step.
        row[12] -= 1.0
        return row

    def step(self, a):
        self.p.stdin.write(",".join(f"{x:.7f}" for x in a) + "\n")
        self.p.stdin.flush()
        self.row = self._read()
        return self.row

    def close(self):
        self.p.stdin.close()
        self.p.wait()


def sqt_rollout(actions):
    env = Sqt()
    first = env.row.copy()
    first[12] = 0.0
    rows = [first] + [env.step(a).copy() for a in actions]
    env.close()
    return np.array(rows)


def healthy_len(tr):
    for t in range(1, len(tr)):
        if not healthy(tr[t, :6], tr[t, 6:12]):
            return t
    return len(tr) - 1


def sequences(n=50):
    out = {"zero": np.zeros((200, 3))}
    for j in range(3):
        for v in (-1, -0.5, 0.5, 1):
            a = np.zeros((n, 3))
            a[:, j] = v
            out[f"a{j}={v:+}"] = a
    t = np.arange(n) * DT
    out["sine"] = np.stack([np.sin(2 * np.pi * 1.5 * t + k) for k in range(3)], 1)
    out["random"] = np.random.default_rng(0).uniform(-1, 1, (n, 3))
    return out


def open_loop():
    for name, acts in sequences().items():
        a, b = mujoco_rollout(acts), sqt_rollout(acts)
        la, lb = healthy_len(a), healthy_len(b)
        k = min(la, lb, 50)
        d = np.abs(a[1:k + 1] - b[1:k + 1]).max(0)
        print(f"{name:8s} length mujoco {la:3d} sqt {lb:3d} | return without healthy: "
              f"mujoco {a[1:la + 1, 12].sum():7.2f} sqt {b[1:lb + 1, 12].sum():7.2f}")
        print("         max |diff| over " + f"{k} steps: "
              + " ".join(f"{NAMES[i]} {d[i]:.3f}" for i in range(13)))


def lqr_gain():
    def set_obs(o):
        mujoco.mj_resetData(model, data)
        data.qpos[1:] = o[:5]
        data.qvel[:] = o[5:]
        mujoco.mj_forward(model, data)

    def f(o, a):
        set_obs(o)
        data.ctrl[:] = a
        mujoco.mj_step(model, data, nstep=4)
        return np.r_[data.qpos[1:], data.qvel]

    mujoco.mj_resetData(model, data)
    for _ in range(40):
        mujoco.mj_step(model, data, nstep=4)
    x0 = np.r_[data.qpos[1:], np.zeros(6)]
    u0, eps = np.zeros(3), 1e-4
    A = np.stack([(f(x0 + eps * e, u0) - f(x0 - eps * e, u0)) / (2 * eps) for e in np.eye(11)], 1)
    B = np.stack([(f(x0, u0 + eps * e) - f(x0, u0 - eps * e)) / (2 * eps) for e in np.eye(3)], 1)
    Q, R = np.diag([10, 100, 10, 10, 10, 1, 1, 1, 1, 1, 1.0]), np.eye(3)
    P = Q.copy()
    for _ in range(3000):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return x0, K


def closed_loop(steps=1000):
    x0, K = lqr_gain()

    def policy(q, v):
        return np.clip(-K @ (np.r_[q[1:], np.clip(v, -10, 10)] - x0), -1, 1)

    def score(step, q, v):
        ret = 0.0
        for t in range(steps):
            a = policy(q, v)
            x = q[0]
            q, v = step(a)
            ok = healthy(q, v)
            ret += (q[0] - x) / DT - 1e-3 * np.sum(a ** 2) + ok
            if not ok:
                return t + 1, ret
        return steps, ret

    def mj_step(a):
        data.ctrl[:] = a
        mujoco.mj_step(model, data, nstep=4)
        return data.qpos.copy(), data.qvel.copy()

    for seed in range(3):
        rng = np.random.default_rng(seed)
        mujoco.mj_resetData(model, data)
        data.qpos[:] += rng.uniform(-5e-3, 5e-3, 6)
        data.qvel[:] = rng.uniform(-5e-3, 5e-3, 6)
        mujoco.mj_forward(model, data)
        n, r = score(mj_step, data.qpos.copy(), data.qvel.copy())
        print(f"LQR stand, mujoco (reset seed {seed}): length {n} return {r:.1f}")
    env = Sqt()

    def sqt_step(a):
        row = env.step(a)
        return row[:6], row[6:12]

    n, r = score(sqt_step, env.row[:6], env.row[6:12])
    env.close()
    print(f"LQR stand, sqt (no reset noise): length {n} return {r:.1f}")


open_loop()
closed_loop()
