#!/usr/bin/env python3
"""Repeats a trace of sqt's DDPG, TD3 or TD7 updates with the reference agent in PyTorch and
compares.

    .venv/bin/python scripts/pytorch_parity.py TRACE_DIR

TRACE_DIR is written by `learner/tests/pytorch_parity.rs`: `manifest.json` (the algorithm, its
settings, sqt's losses per update, tensor shapes) and one raw little-endian f32 file per
tensor. The initial parameters are loaded into the reference agent (`td3_reference.TD3` and
`td3_reference.OurDDPG`, sfujim's `TD3.py` and `OurDDPG.py`; `td7_pytorch_reference.TD7`,
sfujim's `TD7.py`), which then trains on the trace's batches with the trace's target noise in
place of `torch.randn_like`. Prints one JSON
line with the worst relative errors of the losses, of TD7's new priorities and of the
parameter updates (final minus initial, per tensor, as a norm ratio), and exits 1 if one is
over its bound. The bound of a parameter update allows for the spread that float rounding
alone gives the reference: a second reference run starts from initial weights perturbed by
about one f32 rounding.
"""

import json
import os
import sys
from unittest import mock

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import td3_reference  # noqa: E402
import td7_pytorch_reference  # noqa: E402

# Float rounding differs between the two (sqt evaluates the critic heads as one batched
# product); a wrong formula, order or setting shows as errors of order 1.
LOSS_BOUND = 1e-3
UPDATE_BOUND = 1e-2
FLOOR_FACTOR = 3.0


class Trace:
    def __init__(self, path):
        self.path = path
        with open(os.path.join(path, "manifest.json")) as f:
            self.manifest = json.load(f)

    def tensor(self, name):
        shape = self.manifest["tensors"][name]
        with open(os.path.join(self.path, name + ".f32"), "rb") as f:
            data = bytearray(f.read())
        return torch.frombuffer(data, dtype=torch.float32).clone().view(shape)

    def tensors(self, prefix):
        n = sum(1 for k in self.manifest["tensors"] if k.startswith(prefix + "."))
        return [self.tensor(f"{prefix}.{i}") for i in range(n)]

    def batch(self, k):
        names = ("state", "action", "next_state", "reward", "not_done")
        return [self.tensor(f"it{k}.{n}") for n in names]


def rel_err(got, want):
    return abs(got - want) / max(abs(want), 1e-12)


def load(params, values):
    with torch.no_grad():
        for p, v in zip(params, values, strict=True):
            p.copy_(v)


def perturbed(tensors, scale, seed):
    """`tensors` times (1 + scale·N(0, 1)) elementwise: scale 1e-7 is about one f32 rounding."""
    if scale == 0.0:
        return tensors
    g = torch.Generator().manual_seed(seed)
    return [t * (1 + scale * torch.randn(t.shape, generator=g)) for t in tensors]


def update_errs(pairs, final_of):
    """Per tensor, ‖Δ − Δ_torch‖ / ‖Δ_torch‖ with Δ = final − initial, Δ_torch the reference
    run's and Δ that of `final_of(name, i)`."""
    errs = {}
    for prefix, init, torch_final in pairs:
        for i, (p0, pt) in enumerate(zip(init, torch_final, strict=True)):
            dt = pt.detach() - p0
            diff = float((final_of(prefix, i) - p0 - dt).norm())
            errs[f"{prefix}.{i}"] = 0.0 if diff == 0.0 else diff / max(float(dt.norm()), 1e-12)
    return errs


class LossRecorder:
    """The reference's train() keeps its losses to itself: record each loss as it is
    backpropagated, in the order of the update."""

    def __init__(self):
        self.losses = []
        backward = torch.Tensor.backward

        # A plain function, so that it binds to the tensor as a method does.
        def recording_backward(loss, *args, **kwargs):
            self.losses.append(float(loss.detach()))
            return backward(loss, *args, **kwargs)

        self.backward = recording_backward


def one_update(agent_train, recorder, noise, policy_noise):
    """Runs one reference update with `noise` (sqt's ε, before the clip) as its draw: the
    reference computes randn_like(action) · policy_noise. Without noise (OurDDPG) a draw is an
    error."""

    def draw(a):
        if noise is None:
            raise AssertionError("the reference drew target noise where sqt draws none")
        return noise / policy_noise

    recorder.losses.clear()
    with mock.patch.object(torch, "randn_like", draw), \
            mock.patch.object(torch.Tensor, "backward", recorder.backward):
        agent_train()
    return list(recorder.losses)


def fail(message):
    print(json.dumps({"error": message}))
    sys.exit(1)


def expect_actor(k, sqt_actor_loss, reference_stepped):
    if (sqt_actor_loss is not None) != reference_stepped:
        fail(f"update {k}: sqt and the reference disagree on whether the actor is updated")


def sqt_series(trace, names):
    """sqt's side of the series the reference run records."""
    m = trace.manifest
    # The manifest holds each loss series under its plural ("critic_losses").
    out = {n: m[n + "es"] for n in names if n.endswith("_loss")}
    if "priority" in names:
        out["priority"] = [trace.tensor(f"it{k}.priority") for k in range(m["updates"])]
    return out


def series_err(name, got, want, trace):
    """The worst relative error of a series over the updates. Priorities: per sampled row,
    leaving out slots drawn twice in a batch (which of the two values a slot keeps differs)."""
    worst = 0.0
    for k, (g, w) in enumerate(zip(got, want, strict=True)):
        if w is None:
            continue
        if name == "priority":
            indices = trace.tensor(f"it{k}.indices").long()
            unique = (indices.unsqueeze(0) == indices.unsqueeze(1)).sum(1) == 1
            worst = max(worst, float(((g - w).abs() / w.abs())[unique].max()))
        else:
            worst = max(worst, rel_err(g, w))
    return worst


def require_reference_settings(m, fixed):
    """The reference TD7 hard-codes its settings; the trace must use the same."""
    for key, value in fixed.items():
        if abs(m[key] - value) > 1e-12:
            fail(f"the trace has {key} = {m[key]}, the reference code {value}")


# ---- TD3 ----

def mlp_params(module, names):
    return [p for n in names for p in (getattr(module, n).weight, getattr(module, n).bias)]


def td3_critic_heads(critic):
    return [(critic.l1, critic.l2, critic.l3), (critic.l4, critic.l5, critic.l6)]


def td3_load_critic(critic, params):
    """sqt's ensemble layers hold weight [N, in, out] and bias [N, 1, out]; nn.Linear holds
    weight [out, in] and bias [out]."""
    with torch.no_grad():
        for head, layers in enumerate(td3_critic_heads(critic)):
            for i, layer in enumerate(layers):
                layer.weight.copy_(params[2 * i][head].t())
                layer.bias.copy_(params[2 * i + 1][head, 0])


def td3_critic_as_sqt(critic):
    heads = td3_critic_heads(critic)
    out = []
    for i in range(3):
        out.append(torch.stack([h[i].weight.detach().t() for h in heads]))
        out.append(torch.stack([h[i].bias.detach().unsqueeze(0) for h in heads]))
    return out


class TraceBatches:
    """A replay buffer whose `sample` returns the trace's batches in order; with `perturb`,
    their states and rewards are perturbed like `perturbed` (a rounding's worth at every
    update)."""

    def __init__(self, trace, perturb):
        self.trace = trace
        self.perturb = perturb
        self.k = 0
        self.priorities = None

    def sample(self, batch_size=None):
        state, action, next_state, reward, not_done = self.trace.batch(self.k)
        state, next_state, reward = perturbed([state, next_state, reward], self.perturb,
                                              1000 + self.k)
        return state, action, next_state, reward, not_done

    def update_priority(self, priority):
        self.priorities = priority.reshape(-1).detach().clone()

    def reset_max_priority(self):
        # Only new rows get the max priority, and the trace adds none.
        pass


def check_td3(trace, perturb):
    """TD3 (`TD3.py`) or, for algo `ddpg`, OurDDPG (`OurDDPG.py`)."""
    m = trace.manifest
    torch.set_num_threads(1)
    ddpg = m["algo"] == "ddpg"
    if ddpg:
        agent = td3_reference.OurDDPG(m["obs_dim"], m["act_dim"], 1.0, discount=m["discount"],
                                      tau=m["tau"])
    else:
        agent = td3_reference.TD3(m["obs_dim"], m["act_dim"], 1.0, discount=m["discount"],
                                  tau=m["tau"], policy_noise=m["policy_noise"],
                                  noise_clip=m["noise_clip"], policy_freq=m["policy_freq"])
    for opt, lr in ((agent.actor_optimizer, m["actor_lr"]),
                    (agent.critic_optimizer, m["critic_lr"])):
        for group in opt.param_groups:
            group["lr"] = lr
    layers = ("l1", "l2", "l3")
    init_actor, init_critic = trace.tensors("init.actor"), trace.tensors("init.critic")
    start_actor = perturbed(init_actor, perturb, 1)
    start_critic = perturbed(init_critic, perturb, 2)
    load(mlp_params(agent.actor, layers), start_actor)
    load(mlp_params(agent.actor_target, layers), start_actor)
    critic_of = ddpg_critic_as_sqt if ddpg else td3_critic_as_sqt
    load_critic = ddpg_load_critic if ddpg else td3_load_critic
    load_critic(agent.critic, start_critic)
    load_critic(agent.critic_target, start_critic)

    buffer, recorder = TraceBatches(trace, perturb), LossRecorder()
    series = {"critic_loss": [], "actor_loss": []}
    for k in range(m["updates"]):
        buffer.k = k
        noise = trace.tensor(f"it{k}.noise") if not ddpg else None
        losses = one_update(lambda: agent.train(buffer, m["batch_size"]), recorder, noise,
                            m["policy_noise"])
        expect_actor(k, m["actor_losses"][k], len(losses) == 2)
        series["critic_loss"].append(losses[0])
        series["actor_loss"].append(losses[1] if len(losses) == 2 else None)
    return series, [
        ("final.actor", init_actor, mlp_params(agent.actor, layers)),
        ("final.actor_target", init_actor, mlp_params(agent.actor_target, layers)),
        ("final.critic", init_critic, critic_of(agent.critic)),
        ("final.critic_target", init_critic, critic_of(agent.critic_target)),
    ]


def ddpg_load_critic(critic, params):
    """OurDDPG's one head is sqt's ensemble of one."""
    with torch.no_grad():
        for i, layer in enumerate((critic.l1, critic.l2, critic.l3)):
            layer.weight.copy_(params[2 * i][0].t())
            layer.bias.copy_(params[2 * i + 1][0, 0])


def ddpg_critic_as_sqt(critic):
    out = []
    for layer in (critic.l1, critic.l2, critic.l3):
        out.append(layer.weight.detach().t().unsqueeze(0))
        out.append(layer.bias.detach().view(1, 1, -1))
    return out


# ---- TD7 ----

ENCODER_LAYERS = ("zs1", "zs2", "zs3", "zsa1", "zsa2", "zsa3")
TD7_ACTOR_LAYERS = ("l0", "l1", "l2", "l3")
TD7_CRITIC_HEADS = (("q01", "q1", "q2", "q3"), ("q02", "q4", "q5", "q6"))


def td7_load_critic(critic, params, h, zs):
    """sqt's TD7 critic: `sa`, `l1` (the AvgL1Norm(sa) block of the second layer), `l2`, `out`
    as ensemble layers (weight [N, in, out], bias [N, 1, out]), and the second layer's z_sa and
    z_s blocks `[zs, N·h]` shared by the heads. The reference's second layer is one nn.Linear
    on [AvgL1Norm(sa), z_sa, z_s]."""
    sa_w, sa_b, l1_w, l1_b, l1_zsa, l1_zs, l2_w, l2_b, out_w, out_b = params
    with torch.no_grad():
        for i, names in enumerate(TD7_CRITIC_HEADS):
            sa, l1, l2, out = (getattr(critic, n) for n in names)
            cols = slice(i * h, (i + 1) * h)
            sa.weight.copy_(sa_w[i].t())
            sa.bias.copy_(sa_b[i, 0])
            l1.weight.copy_(torch.cat([l1_w[i].t(), l1_zsa[:, cols].t(), l1_zs[:, cols].t()], 1))
            l1.bias.copy_(l1_b[i, 0])
            l2.weight.copy_(l2_w[i].t())
            l2.bias.copy_(l2_b[i, 0])
            out.weight.copy_(out_w[i].t())
            out.bias.copy_(out_b[i, 0])


def td7_critic_as_sqt(critic, h, zs):
    heads = [[getattr(critic, n) for n in names] for names in TD7_CRITIC_HEADS]

    def stack(j, part=slice(None)):
        w = torch.stack([hd[j].weight.detach()[:, part].t() for hd in heads])
        b = torch.stack([hd[j].bias.detach().unsqueeze(0) for hd in heads])
        return w, b

    sa_w, sa_b = stack(0)
    l1_w, l1_b = stack(1, slice(0, h))
    l1_zsa = torch.cat([hd[1].weight.detach()[:, h:h + zs].t() for hd in heads], 1)
    l1_zs = torch.cat([hd[1].weight.detach()[:, h + zs:].t() for hd in heads], 1)
    l2_w, l2_b = stack(2)
    out_w, out_b = stack(3)
    return [sa_w, sa_b, l1_w, l1_b, l1_zsa, l1_zs, l2_w, l2_b, out_w, out_b]


def check_td7(trace, perturb):
    m = trace.manifest
    torch.set_num_threads(1)
    require_reference_settings(m, {
        "discount": 0.99, "policy_noise": 0.2, "noise_clip": 0.5, "policy_freq": 2,
        "target_interval": 250, "lap_alpha": 0.4, "lap_min_priority": 1.0, "hidden_dim": 256,
        "zs_dim": 256, "actor_lr": 3e-4, "critic_lr": 3e-4, "encoder_lr": 3e-4,
    })
    h, zs = m["hidden_dim"], m["zs_dim"]
    buffer = TraceBatches(trace, perturb)
    agent = td7_pytorch_reference.TD7(m["obs_dim"], m["act_dim"], buffer)
    init_encoder = trace.tensors("init.encoder")
    init_actor = trace.tensors("init.actor")
    init_critic = trace.tensors("init.critic")
    for enc in (agent.encoder, agent.fixed_encoder, agent.fixed_encoder_target):
        load(mlp_params(enc, ENCODER_LAYERS), perturbed(init_encoder, perturb, 1))
    for actor in (agent.actor, agent.actor_target):
        load(mlp_params(actor, TD7_ACTOR_LAYERS), perturbed(init_actor, perturb, 2))
    for critic in (agent.critic, agent.critic_target):
        td7_load_critic(critic, perturbed(init_critic, perturb, 3), h, zs)

    recorder = LossRecorder()
    series = {"encoder_loss": [], "critic_loss": [], "actor_loss": [], "priority": []}
    for k in range(m["updates"]):
        buffer.k = k
        losses = one_update(agent.train, recorder, trace.tensor(f"it{k}.noise"),
                            m["policy_noise"])
        expect_actor(k, m["actor_losses"][k], len(losses) == 3)
        series["encoder_loss"].append(losses[0])
        series["critic_loss"].append(losses[1])
        series["actor_loss"].append(losses[2] if len(losses) == 3 else None)
        series["priority"].append(buffer.priorities)
    enc, act = ENCODER_LAYERS, TD7_ACTOR_LAYERS
    return series, [
        ("final.encoder", init_encoder, mlp_params(agent.encoder, enc)),
        ("final.fixed_encoder", init_encoder, mlp_params(agent.fixed_encoder, enc)),
        ("final.fixed_encoder_target", init_encoder,
         mlp_params(agent.fixed_encoder_target, enc)),
        ("final.actor", init_actor, mlp_params(agent.actor, act)),
        ("final.actor_target", init_actor, mlp_params(agent.actor_target, act)),
        ("final.critic", init_critic, td7_critic_as_sqt(agent.critic, h, zs)),
        ("final.critic_target", init_critic, td7_critic_as_sqt(agent.critic_target, h, zs)),
    ]


def main():
    trace = Trace(sys.argv[1])
    algo = trace.manifest["algo"]
    checks = {"ddpg": check_td3, "td3": check_td3, "td7": check_td7}
    if algo not in checks:
        fail(f"no reference for algo {algo!r}: this script checks ddpg, td3 and td7")
    series, pairs = checks[algo](trace, 0.0)
    # The reference against itself from initial weights one rounding apart: how far float
    # rounding alone carries two runs apart over these updates (Adam's normalised steps
    # amplify it where gradients are small, as they are for TD7's actor at first).
    floor_series, floor_pairs = checks[algo](trace, 1e-7)
    ours = sqt_series(trace, list(series))
    floor_finals = {f"{p}.{i}": t.detach() for p, _, ts in floor_pairs for i, t in enumerate(ts)}
    param_ours = update_errs(pairs, lambda p, i: trace.tensor(f"{p}.{i}"))
    param_floor = update_errs(pairs, lambda p, i: floor_finals[f"{p}.{i}"])

    # Each figure passes while sqt is within its bound of the reference, or within
    # FLOOR_FACTOR times the reference's own rounding spread.
    report = {"algo": algo, "updates": trace.manifest["updates"]}
    excess = 0.0
    for name in series:
        err = series_err(name, ours[name], series[name], trace)
        spread = series_err(name, floor_series[name], series[name], trace)
        report[f"{name}_rel_err"] = err
        report[f"{name}_rounding_spread"] = spread
        excess = max(excess, err / max(LOSS_BOUND, FLOOR_FACTOR * spread))
    ratio = {k: param_ours[k] / max(UPDATE_BOUND, FLOOR_FACTOR * param_floor[k])
             for k in param_ours}
    worst = max(ratio, key=ratio.get)
    report.update({
        "param_update_rel_err": param_ours[worst],
        "param_rounding_spread": param_floor[worst],
        "worst_tensor": worst,
        "excess": max(excess, ratio[worst]),
    })
    print(json.dumps(report))
    sys.exit(0 if report["excess"] < 1.0 else 1)


if __name__ == "__main__":
    main()
