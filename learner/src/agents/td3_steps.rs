//! The steps TD7 takes over from TD3 unchanged (`sfujim/TD3/TD3.py`, `sfujim/TD7/TD7.py`):
//! target-policy smoothing ([`target_noise`], [`smoothed_target_action`]) and the actor step
//! ([`actor_step`]). One function each, used by both agents.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::nets::set_requires_grad;

/// ε ~ N(0, policy_noise²) of `shape` (`[B, A]`) on `device`: `buf` (B·A floats, reused across
/// updates) is filled from `rng` in row-major order, then copied over.
pub(crate) fn target_noise(
    rng: &mut ChaCha8Rng,
    buf: &mut [f32],
    policy_noise: f64,
    shape: [i64; 2],
    device: Device,
) -> Tensor {
    let sigma = policy_noise as f32;
    for v in buf.iter_mut() {
        *v = rng.sample::<f32, _>(StandardNormal) * sigma;
    }
    Tensor::from_slice(buf).view(shape).to_device(device)
}

/// a' = clip(next_action + clip(noise, −noise_clip, noise_clip), −1, 1); without noise, a' =
/// next_action (already in [-1, 1] from the tanh). `noise` is ε ~ N(0, policy_noise²), shaped
/// like `next_action`.
pub fn smoothed_target_action(
    next_action: &Tensor,
    noise: Option<&Tensor>,
    noise_clip: f64,
) -> Tensor {
    match noise {
        Some(eps) => (next_action + eps.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0),
        None => next_action.shallow_clone(),
    }
}

/// The actor step: loss −mean `q()` (`q` gives the critic's values of the actor's actions,
/// over the heads the algorithm averages), one step of `actor_opt`; returns the detached loss.
/// The critic's parameters have gradient tracking off meanwhile, so the backward pass computes
/// only what the actor needs and the critic's stored gradients are left alone.
pub(crate) fn actor_step(
    critic_params: &[Tensor],
    actor_opt: &mut Adam,
    q: impl FnOnce() -> Tensor,
) -> Tensor {
    set_requires_grad(critic_params, false);
    let q = q();
    let loss = -q.mean(Kind::Float);
    actor_opt.backward_step(&loss);
    set_requires_grad(critic_params, true);
    loss.detach()
}
