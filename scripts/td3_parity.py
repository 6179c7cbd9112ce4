#!/usr/bin/env python3
"""Repeats a trace of sqt's TD3 updates with sfujim's TD3 in PyTorch and compares.

    .venv/bin/python scripts/td3_parity.py TRACE_DIR

TRACE_DIR is written by `learner/tests/td3_pytorch_parity.rs`: `manifest.json` (settings, sqt's
losses per iteration, tensor shapes) and one raw little-endian f32 file per tensor. The initial
parameters are loaded into `td3_reference.TD3` (sfujim's `TD3.py`), which then trains on the
trace's batches with the trace's target noise in place of `torch.randn_like`. Prints one JSON
line with the worst relative errors of the losses and of the parameter updates (final minus
initial, per tensor, as a norm ratio), and exits 1 if one is over its bound.
"""

import json
import os
import sys
from unittest import mock

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import td3_reference  # noqa: E402

# Float rounding differs between the two (sqt evaluates both critic heads as one batched
# product); a wrong formula, order or hyperparameter shows as errors of order 1.
LOSS_BOUND = 1e-3
UPDATE_BOUND = 1e-2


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

    def tensors(self, prefix, n):
        return [self.tensor(f"{prefix}.{i}") for i in range(n)]


def actor_params(actor):
    return [p for layer in (actor.l1, actor.l2, actor.l3) for p in (layer.weight, layer.bias)]


def critic_heads(critic):
    return [(critic.l1, critic.l2, critic.l3), (critic.l4, critic.l5, critic.l6)]


def load_critic(critic, params):
    """sqt's ensemble layers hold weight [N, in, out] and bias [N, 1, out]; nn.Linear holds
    weight [out, in] and bias [out]."""
    for head, layers in enumerate(critic_heads(critic)):
        for i, layer in enumerate(layers):
            layer.weight.data.copy_(params[2 * i][head].t())
            layer.bias.data.copy_(params[2 * i + 1][head, 0])


def critic_as_sqt(critic):
    """The critic's parameters in sqt's ensemble layout, to compare with the trace."""
    heads = critic_heads(critic)
    out = []
    for i in range(3):
        out.append(torch.stack([h[i].weight.detach().t() for h in heads]))
        out.append(torch.stack([h[i].bias.detach().unsqueeze(0) for h in heads]))
    return out


class TraceBatches:
    """A replay buffer whose `sample` returns the trace's batches in order."""

    def __init__(self, trace):
        self.trace = trace
        self.k = 0

    def sample(self, batch_size):
        names = ("state", "action", "next_state", "reward", "not_done")
        batch = [self.trace.tensor(f"it{self.k}.{n}") for n in names]
        assert batch[0].shape[0] == batch_size
        return batch


def rel_err(got, want):
    return abs(got - want) / max(abs(want), 1e-12)


def main():
    trace = Trace(sys.argv[1])
    m = trace.manifest
    torch.set_num_threads(1)
    agent = td3_reference.TD3(m["obs_dim"], m["act_dim"], 1.0, discount=m["discount"],
                              tau=m["tau"], policy_noise=m["policy_noise"],
                              noise_clip=m["noise_clip"], policy_freq=m["policy_freq"])
    for opt, lr in ((agent.actor_optimizer, m["actor_lr"]),
                    (agent.critic_optimizer, m["critic_lr"])):
        for group in opt.param_groups:
            group["lr"] = lr
    init_actor = trace.tensors("init.actor", 6)
    init_critic = trace.tensors("init.critic", 6)
    with torch.no_grad():
        for p, v in zip(actor_params(agent.actor), init_actor):
            p.copy_(v)
        for p, v in zip(actor_params(agent.actor_target), init_actor):
            p.copy_(v)
    load_critic(agent.critic, init_critic)
    load_critic(agent.critic_target, init_critic)

    # sfujim's train() keeps its losses to itself: record each loss as it is backpropagated
    # (the critic's first, then the actor's on a policy iteration).
    backward = torch.Tensor.backward
    recorded = []

    def recording_backward(loss, *args, **kwargs):
        recorded.append(float(loss.detach()))
        return backward(loss, *args, **kwargs)

    buffer = TraceBatches(trace)
    critic_err, actor_err = 0.0, 0.0
    for k in range(m["iterations"]):
        buffer.k = k
        # sfujim: noise = randn_like(action) * policy_noise; the trace holds the product.
        noise = trace.tensor(f"it{k}.noise") / m["policy_noise"]
        recorded.clear()
        with mock.patch.object(torch, "randn_like", lambda a, _n=noise: _n), \
                mock.patch.object(torch.Tensor, "backward", recording_backward):
            agent.train(buffer, m["batch_size"])
        want_actor = m["actor_losses"][k]
        if len(recorded) != (1 if want_actor is None else 2):
            print(json.dumps({"error": f"iteration {k}: sqt and sfujim disagree on whether "
                              "the actor is updated"}))
            sys.exit(1)
        critic_err = max(critic_err, rel_err(recorded[0], m["critic_losses"][k]))
        if want_actor is not None:
            actor_err = max(actor_err, rel_err(recorded[1], want_actor))

    update_err = 0.0
    worst = ""
    pairs = [
        ("final.actor", init_actor, actor_params(agent.actor)),
        ("final.actor_target", init_actor, actor_params(agent.actor_target)),
        ("final.critic", init_critic, critic_as_sqt(agent.critic)),
        ("final.critic_target", init_critic, critic_as_sqt(agent.critic_target)),
    ]
    for prefix, init, torch_final in pairs:
        for i, (p0, pt) in enumerate(zip(init, torch_final)):
            ps = trace.tensor(f"{prefix}.{i}")
            dt = pt.detach() - p0
            err = float((ps - p0 - dt).norm() / dt.norm().clamp_min(1e-12))
            if err > update_err:
                update_err, worst = err, f"{prefix}.{i}"
    report = {
        "iterations": m["iterations"],
        "critic_loss_rel_err": critic_err,
        "actor_loss_rel_err": actor_err,
        "param_update_rel_err": update_err,
        "worst_tensor": worst,
    }
    print(json.dumps(report))
    ok = critic_err < LOSS_BOUND and actor_err < LOSS_BOUND and update_err < UPDATE_BOUND
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
