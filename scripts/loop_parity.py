#!/usr/bin/env python3
"""Drives sfujim's own TD3 or TD7 through its `main.py` loop on the transitions of a traced sqt
run, and compares the two after every update.

    cargo run --release --example loop_trace -- --algo td7 --seed 0 --steps 45000 --out T
    .venv/bin/python scripts/loop_parity.py T --reference PATH_TO_SFUJIM_TD7 [--env-check]

PATH is a checkout of `sfujim/TD7` (`TD7.py`, `buffer.py`) or `sfujim/TD3` (`TD3.py`,
`utils.py`); their files are imported as they are, never copied here. The trace
(`examples/loop_trace.rs`) holds sqt's stored transitions, its sampled slots and target noise
per update, its losses, LAP priorities, value-clip bounds, episode-end decisions and the weights
of every network at chosen updates. The reference starts from sqt's initial weights, adds the
same transitions in the same order as its `main.py` does (its own `done` rule), runs its own
schedule (when to train, how many updates a burst has, checkpoint decisions), and draws its
minibatches and target noise from the trace: sqt's slots replace `searchsorted`'s (TD7) or
`randint`'s (TD3) answer, sqt's ε replaces `randn_like`. Its actions are not replayed: at every
policy step the reference's own deterministic action is set beside the one sqt's actor used.

A semantic difference shows as a jump at one update: a loss, a priority or a weight far outside
the slow drift float rounding gives; or as a disagreement in kind: an update the reference
does not make, a burst of another length, another checkpoint decision, another `done`.
Prints a JSON report; with `--series FILE` also one CSV line per update.
"""

import argparse
import json
import os
import sys
from unittest import mock

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pytorch_parity import (  # noqa: E402
    ENCODER_LAYERS,
    TD7_ACTOR_LAYERS,
    LossRecorder,
    load,
    mlp_params,
    td3_critic_as_sqt,
    td3_load_critic,
    td7_critic_as_sqt,
    td7_load_critic,
)

SCALARS = ("critic_loss", "actor_loss", "encoder_loss", "max_priority", "clip_lo", "clip_hi",
           "stored", "mean_q")


class LoopTrace:
    def __init__(self, path):
        self.path = path
        with open(os.path.join(path, "manifest.json")) as f:
            self.m = json.load(f)
        m = self.m
        o, a = m["obs_dim"], m["act_dim"]
        self.obs_dim, self.act_dim = o, a
        row = np.fromfile(self.file("rows.f32"), "<f4").reshape(-1, 2 * o + a + 3)
        self.obs, self.action = row[:, :o], row[:, o:o + a]
        self.reward = row[:, o + a]
        self.next_obs = row[:, o + a + 1:2 * o + a + 1]
        self.terminated = row[:, -2] == 1.0
        self.truncated = row[:, -1] == 1.0
        self.det = np.fromfile(self.file("det.f32"), "<f4").reshape(-1, a)
        u, b = m["updates"], m["batch_size"]
        self.updates = u
        self.indices = np.fromfile(self.file("indices.u32"), "<u4").reshape(u, b).astype(np.int64)
        self.noise = np.fromfile(self.file("noise.f32"), "<f4").reshape(u, b, a)
        s = np.fromfile(self.file("scalars.f64"), "<f8").reshape(u, len(SCALARS))
        self.scalars = {name: s[:, i] for i, name in enumerate(SCALARS)}
        p = np.fromfile(self.file("priority.f32"), "<f4")
        self.priority = p.reshape(u, b) if p.size else None
        with open(self.file("episodes.jsonl")) as f:
            self.episodes = [json.loads(line) for line in f if line.strip()]

    def file(self, name):
        return os.path.join(self.path, name)

    def weights(self, k, net):
        shapes = self.m["tensors"]
        out, i = [], 0
        while f"w{k}.{net}.{i}" in shapes:
            name = f"w{k}.{net}.{i}"
            data = bytearray(open(self.file(name + ".f32"), "rb").read())
            out.append(torch.frombuffer(data, dtype=torch.float32).clone().view(shapes[name]))
            i += 1
        return out

    def priorities(self, k):
        data = np.fromfile(self.file(f"w{k}.priorities.f32"), "<f4")
        return data


def rel(got, want, floor=1e-12):
    return abs(got - want) / max(abs(want), floor)


class Comparison:
    """Per-update errors, and the first update where each goes past its bound."""

    def __init__(self, bounds):
        self.bounds = bounds
        self.first_over = {}
        self.worst = {}
        self.rows = []
        self.problems = []

    def add(self, k, name, err):
        if err is None or not np.isfinite(err):
            return
        self.worst[name] = max(self.worst.get(name, 0.0), err)
        if err > self.bounds.get(name, float("inf")) and name not in self.first_over:
            self.first_over[name] = {"update": k, "err": err}

    def problem(self, text):
        if len(self.problems) < 50:
            self.problems.append(text)


def weight_errors(ref_nets, ours_nets, init):
    """Per network, ‖ours − ref‖ / ‖ref − init‖ (how far apart the two runs' training moved
    them, relative to how far training moved them) and ‖ours − ref‖ / ‖ref‖."""
    out = {}
    for net, ref_params in ref_nets.items():
        ours = ours_nets[net]
        start = init[net]
        with torch.no_grad():
            diff = sum(float((o - r).pow(2).sum()) for o, r in zip(ours, ref_params, strict=True))
            moved = sum(float((r - s).pow(2).sum())
                        for r, s in zip(ref_params, start, strict=True))
            size = sum(float(r.pow(2).sum()) for r in ref_params)
        out[net] = {"of_update": (diff / max(moved, 1e-30)) ** 0.5,
                    "of_weights": (diff / max(size, 1e-30)) ** 0.5}
    return out


def initial_weights(trace, nets, perturb):
    """sqt's initial weights, each multiplied by (1 + perturb·N(0, 1)) when `perturb` is set:
    the control run, whose distance from the unperturbed one is what float rounding alone
    gives."""
    init = {net: trace.weights(0, net) for net in nets}
    if perturb:
        g = torch.Generator().manual_seed(12345)
        init = {net: [w * (1 + perturb * torch.randn(w.shape, generator=g)) for w in ws]
                for net, ws in init.items()}
    return init


def snapshot(nets):
    return {n: [t.detach().clone() for t in f()] for n, f in nets.items()}


def load_module(reference, name):
    sys.path.insert(0, os.path.abspath(reference))
    try:
        return __import__(name)
    except ImportError as e:
        sys.exit(f"{reference} has no importable {name}.py ({e}): give --reference a checkout "
                 f"of sfujim/TD7 (TD7.py, buffer.py) or sfujim/TD3 (TD3.py, utils.py)")


def policy_rows_check(trace, ref_det, policy_rows):
    """The actions sqt's actor stored against the reference policy's deterministic ones."""
    rows = np.array(policy_rows, dtype=np.int64)
    if rows.size == 0:
        return {}
    stored = trace.action[rows]
    sqt_det = trace.det[rows]
    ref = np.array(ref_det, dtype=np.float64)
    free = np.abs(stored) < 1.0  # the noise was not clipped away
    residual = (stored - ref)[free]
    gap = np.abs(sqt_det - ref).mean(axis=1)
    block = 2000
    return {
        # by blocks of 2,000 policy rows: drift grows smoothly, a semantic difference jumps
        "det_mean_abs_by_block": [float(gap[i:i + block].mean())
                                  for i in range(0, len(gap), block)],
        "policy_rows": int(rows.size),
        "det_sqt_vs_ref_max_abs": float(np.abs(sqt_det - ref).max()),
        "det_sqt_vs_ref_mean_abs": float(np.abs(sqt_det - ref).mean()),
        # the exploration noise, on the first 500 policy rows (before drift parts the two
        # policies): N(0, exploration_noise^2), clipped rows left out
        "early_noise_std": float((stored - ref)[:500][free[:500]].std()),
        "noise_mean": float(residual.mean()),
        "noise_std": float(residual.std()),
        "noise_max_abs": float(np.abs(residual).max()),
    }


class Pit:
    """Where each sampled slot falls in the cumulative priorities (its interval's midpoint, in
    [0, 1)): uniform when slots are drawn in proportion to their priorities, as LAP's are.
    The priorities are the reference's, the same as sqt's only until the two runs drift
    apart, so the test is read on the first `EARLY` updates; over the whole run it is biased
    (slots sqt drew for their high priority need not be high in the reference's)."""

    BINS = 20
    EARLY = 1000

    def __init__(self):
        self.counts = np.zeros(self.BINS, dtype=np.int64)
        self.sampled_p, self.expected_p, self.updates = 0.0, 0.0, 0

    def add(self, priority, ind):
        if self.updates >= self.EARLY:
            return
        p = priority.double()
        csum = torch.cumsum(p, 0)
        total = float(csum[-1])
        i = torch.from_numpy(ind)
        mid = ((csum[i] - p[i] / 2) / total).numpy()
        self.counts += np.bincount(np.minimum((mid * self.BINS).astype(np.int64),
                                              self.BINS - 1), minlength=self.BINS)
        self.sampled_p += float(p[i].mean())
        self.expected_p += float((p * p).sum()) / total
        self.updates += 1

    def report(self):
        n = self.counts.sum()
        if n == 0:
            return {}
        e = n / self.BINS
        return {"updates": self.updates, "draws": int(n), "bins": self.BINS,
                "chi2": float(((self.counts - e) ** 2 / e).sum()),  # ~ 19 +- 6 if uniform
                "sampled_over_expected_priority": self.sampled_p / self.expected_p}


def distributions(trace, policy_rows):
    """The random streams sqt drew against the distributions the reference draws from: the
    trace's values are fed to the reference, so only this can see a wrong distribution."""
    first = policy_rows[0] if policy_rows else len(trace.reward)
    random_actions = trace.action[:first]
    noise = trace.noise.reshape(-1)
    return {
        # uniform on [-1, 1]: mean 0, std 1/sqrt(3) = 0.577
        "random_actions": {"rows": int(first), "mean": float(random_actions.mean()),
                           "std": float(random_actions.std()),
                           "min": float(random_actions.min()),
                           "max": float(random_actions.max())},
        # N(0, policy_noise^2) before its clip
        "target_noise": {"mean": float(noise.mean()), "std": float(noise.std()),
                         "expected_std": trace.m["policy_noise"]},
    }


def dones(trace, max_steps):
    """main.py's `done` (time-limit ends bootstrap) against sqt's `terminated`, row by row."""
    done, ep_t, starts = [], 0, [0]
    for t in range(len(trace.reward)):
        ep_t += 1
        finished = bool(trace.terminated[t] or trace.truncated[t])
        done.append(float(finished) if ep_t < max_steps else 0.0)
        if finished:
            ep_t = 0
            starts.append(t + 1)
    done = np.array(done)
    return done, starts[:-1] if starts[-1] >= len(done) else starts


# ---- TD7 ----

def run_td7(trace, reference, comparison, series, perturb=0.0):
    TD7 = load_module(reference, "TD7")
    m = trace.m
    torch.manual_seed(0)
    torch.set_num_threads(1)
    agent = TD7.Agent(trace.obs_dim, trace.act_dim, m["max_action"])
    hp = agent.hp
    for key, ours in (("batch_size", m["batch_size"]), ("discount", m["discount"]),
                      ("target_policy_noise", m["policy_noise"]), ("noise_clip", m["noise_clip"]),
                      ("policy_freq", m["policy_freq"]),
                      ("exploration_noise", m["exploration_noise"])):
        if abs(getattr(hp, key) - ours) > 1e-12:
            sys.exit(f"the trace has {key} = {ours}, TD7.py {getattr(hp, key)}")
    h, zs = m["hidden_dim"], m["zs_dim"]
    nets = {
        "encoder": lambda: mlp_params(agent.encoder, ENCODER_LAYERS),
        "fixed_encoder": lambda: mlp_params(agent.fixed_encoder, ENCODER_LAYERS),
        "fixed_encoder_target": lambda: mlp_params(agent.fixed_encoder_target, ENCODER_LAYERS),
        "actor": lambda: mlp_params(agent.actor, TD7_ACTOR_LAYERS),
        "actor_target": lambda: mlp_params(agent.actor_target, TD7_ACTOR_LAYERS),
        "critic": lambda: td7_critic_as_sqt(agent.critic, h, zs),
        "critic_target": lambda: td7_critic_as_sqt(agent.critic_target, h, zs),
    }
    init = initial_weights(trace, nets, perturb)
    saved = {}
    for enc in (agent.encoder, agent.fixed_encoder, agent.fixed_encoder_target,
                agent.checkpoint_encoder):
        load(mlp_params(enc, ENCODER_LAYERS), init["encoder"])
    for actor in (agent.actor, agent.actor_target, agent.checkpoint_actor):
        load(mlp_params(actor, TD7_ACTOR_LAYERS), init["actor"])
    for critic in (agent.critic, agent.critic_target):
        td7_load_critic(critic, init["critic"], h, zs)
    rb = agent.replay_buffer
    recorder = LossRecorder()
    original_train = agent.train
    dumped = set(m["dumped"])
    weights = {}
    state = {"k": 0, "stored": 0}
    pit = Pit()

    def searchsorted(csum, val):
        k = state["k"]
        ind = trace.indices[k]
        if ind.max() >= rb.size:
            comparison.problem(f"update {k}: sqt sampled slot {ind.max()} the reference has not "
                               f"stored ({rb.size})")
        return torch.from_numpy(ind)

    def train():
        k = state["k"]
        if k >= trace.updates:
            state["k"] += 1
            return
        comparison.add(k, "stored_rows", float(abs(rb.size - int(trace.scalars["stored"][k]))))
        clip = (agent.min_target, agent.max_target)
        noise = torch.from_numpy(trace.noise[k].copy())
        pit.add(rb.priority[:rb.size], trace.indices[k])
        recorder.losses.clear()
        with mock.patch.object(torch, "randn_like", lambda a: noise / hp.target_policy_noise), \
                mock.patch.object(torch, "searchsorted", searchsorted), \
                mock.patch.object(torch.Tensor, "backward", recorder.backward):
            original_train()
        losses = list(recorder.losses)
        s = {name: trace.scalars[name][k] for name in SCALARS}
        stepped = len(losses) == 3
        if stepped != np.isfinite(s["actor_loss"]):
            comparison.problem(f"update {k}: actor step in sqt {np.isfinite(s['actor_loss'])}, "
                               f"in the reference {stepped}")
        ind = trace.indices[k]
        unique = np.bincount(ind, minlength=rb.size)[ind] == 1
        ref_p = rb.priority[torch.from_numpy(ind)].numpy()
        p_err = float((np.abs(trace.priority[k] - ref_p) / ref_p)[unique].max())
        errs = {
            "encoder_loss": rel(s["encoder_loss"], losses[0]),
            "critic_loss": rel(s["critic_loss"], losses[1]),
            "actor_loss": rel(s["actor_loss"], losses[2]) if stepped else None,
            "priority": p_err,
            "max_priority": rel(s["max_priority"], rb.max_priority),
            "clip": max(abs(s["clip_lo"] - clip[0]), abs(s["clip_hi"] - clip[1]))
            / max(abs(clip[0]), abs(clip[1]), 1.0),
        }
        for name, err in errs.items():
            comparison.add(k, name, err)
        if series is not None:
            series.append([k + 1] + [errs[n] if errs[n] is not None else "" for n in errs])
        state["k"] += 1
        if state["k"] in dumped:
            kk = state["k"]
            saved[kk] = snapshot(nets)
            weights[kk] = weight_errors(saved[kk], {n: trace.weights(kk, n) for n in nets}, init)
            ours_p = trace.priorities(kk)
            theirs = rb.priority[:len(ours_p)].numpy()
            weights[kk]["priorities_max_rel"] = float(np.max(np.abs(ours_p - theirs) / theirs))

    agent.train = train

    done, _ = dones(trace, m["max_episode_steps"])
    episodes = iter(trace.episodes)
    decisions = {"compared": 0, "differ": 0}
    ref_det, policy_rows = [], []
    allow_train = False
    ep_total_reward, ep_timesteps = 0.0, 0
    max_action = m["max_action"]
    for t in range(len(trace.reward)):
        state_t = trace.obs[t].astype(np.float64)
        if allow_train:
            ref_det.append(agent.select_action(state_t, use_exploration=False) / max_action)
            policy_rows.append(t)
        action = trace.action[t].astype(np.float64) * max_action
        reward = float(trace.reward[t])
        ep_finished = bool(trace.terminated[t] or trace.truncated[t])
        ep_total_reward += reward
        ep_timesteps += 1
        rb.add(state_t, action, trace.next_obs[t].astype(np.float64), reward, done[t])
        # main.py trains here only without --use_checkpoints; TD7's default has them on.
        if ep_finished:
            if allow_train:
                before_k = state["k"]
                ckpt = agent.checkpoint_actor.l3.weight.detach().clone()
                agent.maybe_train_and_checkpoint(ep_timesteps, ep_total_reward)
                ours = next(episodes, None)
                owed = state["k"] - before_k
                accepted = not torch.equal(ckpt, agent.checkpoint_actor.l3.weight)
                if ours is None:
                    comparison.problem(f"row {t}: the reference ends an episode sqt's agent "
                                       "never saw")
                else:
                    decisions["compared"] += 1
                    same = (ours["length"] == ep_timesteps and ours["owed"] == owed
                            and ours["accepted"] == accepted and ours["updates"] == before_k)
                    if not same:
                        decisions["differ"] += 1
                        comparison.problem(
                            f"row {t}: episode end: sqt {ours}, reference length {ep_timesteps} "
                            f"return {ep_total_reward:.3f} owed {owed} accepted {accepted} "
                            f"after {before_k} updates")
            if t >= m["start_steps"]:
                allow_train = True
            ep_total_reward, ep_timesteps = 0.0, 0
    return {"decisions": decisions, "weights": weights,
            "actions": policy_rows_check(trace, ref_det, policy_rows),
            "distributions": {**distributions(trace, policy_rows), "lap_sampling": pit.report()},
            "reference_updates": state["k"], "saved": saved, "init": init}


# ---- TD3 ----

def run_td3(trace, reference, comparison, series, perturb=0.0):
    TD3 = load_module(reference, "TD3")
    utils = load_module(reference, "utils")
    m = trace.m
    torch.set_num_threads(1)
    max_action = m["max_action"]
    policy = TD3.TD3(trace.obs_dim, trace.act_dim, max_action, discount=m["discount"],
                     tau=m["tau"], policy_noise=m["policy_noise"] * max_action,
                     noise_clip=m["noise_clip"] * max_action, policy_freq=m["policy_freq"])
    layers = ("l1", "l2", "l3")
    nets = {
        "actor": lambda: mlp_params(policy.actor, layers),
        "actor_target": lambda: mlp_params(policy.actor_target, layers),
        "critic": lambda: td3_critic_as_sqt(policy.critic),
        "critic_target": lambda: td3_critic_as_sqt(policy.critic_target),
    }
    init = initial_weights(trace, nets, perturb)
    saved = {}
    for actor in (policy.actor, policy.actor_target):
        load(mlp_params(actor, layers), init["actor"])
    for critic in (policy.critic, policy.critic_target):
        td3_load_critic(critic, init["critic"])
    rb = utils.ReplayBuffer(trace.obs_dim, trace.act_dim)
    recorder = LossRecorder()
    dumped = set(m["dumped"])
    weights = {}
    k = 0
    pit = Pit()  # uniform sampling: every slot has priority 1
    done, _ = dones(trace, m["max_episode_steps"])
    ref_det, policy_rows = [], []
    for t in range(len(trace.reward)):
        state_t = trace.obs[t].astype(np.float64)
        if t >= m["start_steps"]:
            ref_det.append(policy.select_action(state_t) / max_action)
            policy_rows.append(t)
        rb.add(state_t, trace.action[t].astype(np.float64) * max_action,
               trace.next_obs[t].astype(np.float64), float(trace.reward[t]), done[t])
        if t >= m["start_steps"] and k < trace.updates:
            comparison.add(k, "stored_rows", float(abs(rb.size - int(trace.scalars["stored"][k]))))
            ind = trace.indices[k]
            pit.add(torch.ones(rb.size), ind)
            noise = torch.from_numpy(trace.noise[k].copy())
            recorder.losses.clear()
            with mock.patch.object(np.random, "randint", lambda lo, hi, size: ind), \
                    mock.patch.object(torch, "randn_like",
                                      lambda a: noise / m["policy_noise"]), \
                    mock.patch.object(torch.Tensor, "backward", recorder.backward):
                policy.train(rb, m["batch_size"])
            losses = list(recorder.losses)
            s = {name: trace.scalars[name][k] for name in SCALARS}
            stepped = len(losses) == 2
            if stepped != np.isfinite(s["actor_loss"]):
                comparison.problem(f"update {k}: actor step in sqt {np.isfinite(s['actor_loss'])},"
                                   f" in the reference {stepped}")
            errs = {"critic_loss": rel(s["critic_loss"], losses[0]),
                    "actor_loss": rel(s["actor_loss"], losses[1]) if stepped else None}
            for name, err in errs.items():
                comparison.add(k, name, err)
            if series is not None:
                series.append([k + 1] + [errs[n] if errs[n] is not None else "" for n in errs])
            k += 1
            if k in dumped:
                saved[k] = snapshot(nets)
                weights[k] = weight_errors(saved[k], {n: trace.weights(k, n) for n in nets}, init)
    return {"weights": weights, "actions": policy_rows_check(trace, ref_det, policy_rows),
            "distributions": {**distributions(trace, policy_rows), "sampling": pit.report()},
            "reference_updates": k, "saved": saved, "init": init}


def env_check(trace):
    """Each stored transition against Gymnasium's Hopper-v5 stepped from the same state."""
    import gymnasium as gym
    env = gym.make("Hopper-v5")
    env.reset(seed=0)
    u = env.unwrapped
    worst = {"next_obs": 0.0, "reward": 0.0}
    flags, skipped = 0, 0
    _, starts = dones(trace, trace.m["max_episode_steps"])
    init = np.concatenate([u.init_qpos[1:], u.init_qvel])
    reset = np.array([trace.obs[t].astype(np.float64) - init for t in starts])
    reset_dev = float(np.abs(reset).max())
    for t in range(len(trace.reward)):
        o = trace.obs[t].astype(np.float64)
        n = trace.next_obs[t].astype(np.float64)
        if np.abs(o[5:]).max() >= 10.0 or np.abs(n[5:]).max() >= 10.0:
            skipped += 1  # velocities clipped in the observation: the state is not in it
            continue
        u.set_state(np.concatenate([[0.0], o[:5]]), o[5:])
        obs, reward, terminated, _, _ = env.step(trace.action[t].astype(np.float64)
                                                 * trace.m["max_action"])
        worst["next_obs"] = max(worst["next_obs"], float(np.abs(obs - n).max()))
        worst["reward"] = max(worst["reward"], abs(reward - float(trace.reward[t])))
        flags += int(bool(terminated) != bool(trace.terminated[t]))
    return {"rows": len(trace.reward), "skipped_clipped_velocity": skipped,
            "terminated_disagree": flags, "max_abs": worst,
            "episodes": len(starts), "reset_max_deviation_from_init": reset_dev,
            # uniform on +-reset_noise_scale (5e-3): std 2.89e-3
            "reset_std": float(reset.std())}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("trace")
    p.add_argument("--reference", required=True,
                   help="a checkout of sfujim/TD7 (td7 traces) or sfujim/TD3 (td3 traces)")
    p.add_argument("--env-check", action="store_true",
                   help="also step Gymnasium's Hopper-v5 from every stored state")
    p.add_argument("--series", help="write per-update errors to this CSV file")
    p.add_argument("--control", type=float, metavar="EPS",
                   help="run the reference again from initial weights perturbed by relative "
                        "EPS (1e-7: float32 rounding) and report how far the two references "
                        "drift apart: the scale against which sqt's distance is read")
    args = p.parse_args()
    trace = LoopTrace(args.trace)
    # Losses and priorities: float drift grows slowly from ~1e-6; a semantic difference is a
    # jump of order 1 at one update.
    # stored_rows: the reference's rows stored at an update minus sqt's (0 unless the two
    # train at different steps).
    comparison = Comparison({"stored_rows": 0.0, "encoder_loss": 0.05, "critic_loss": 0.05,
                             "actor_loss": 0.05, "priority": 0.05, "max_priority": 0.05,
                             "clip": 0.05})
    series = [] if args.series else None
    run = {"td7": run_td7, "td3": run_td3}[trace.m["algo"]]
    result = run(trace, args.reference, comparison, series)
    saved, init = result.pop("saved"), result.pop("init")
    if args.control:
        control = run(trace, args.reference, Comparison({}), None, perturb=args.control)
        result["control_weights"] = {k: weight_errors(saved[k], w, init)
                                     for k, w in control["saved"].items()}
    report = {
        "algo": trace.m["algo"], "seed": trace.m["seed"], "rows": len(trace.reward),
        "sqt_updates": trace.updates, **result,
        "worst": comparison.worst, "first_over_bound": comparison.first_over,
        "problems": comparison.problems,
    }
    done, _ = dones(trace, trace.m["max_episode_steps"])
    report["done_vs_terminated_rows"] = int(np.sum(done != trace.terminated.astype(float)))
    if args.env_check:
        report["env"] = env_check(trace)
    if series is not None:
        with open(args.series, "w") as f:
            names = ["encoder_loss", "critic_loss", "actor_loss", "priority", "max_priority",
                     "clip"] if trace.m["algo"] == "td7" else ["critic_loss", "actor_loss"]
            f.write("update," + ",".join(names) + "\n")
            for line in series:
                f.write(",".join(str(v) for v in line) + "\n")
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
