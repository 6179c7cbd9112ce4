//! The building blocks shared by the agents: PyTorch-default initialisation drawn from the
//! agent's own RNG, the MLP actor (TD3 / DDPG), and the Polyak target update.
//!
//! Initialisation. `sfujim/TD3` uses `nn.Linear`'s default: weights Kaiming-uniform with
//! a = √5, i.e. U(−1/√fan_in, 1/√fan_in), and biases U(−1/√fan_in, 1/√fan_in). tch's
//! `nn::linear` does *not* do that: its default `Init::Kaiming { non_linearity: ReLU, .. }` gives
//! U(±√6/√fan_in), about 2.45× wider. So the agents draw their weights themselves
//! ([`pytorch_linear_init`]), from a ChaCha8 RNG owned by the agent: a second agent in the same
//! process (tests run in parallel threads) cannot perturb the stream, and the weights depend only
//! on the seed.
//!
//! The actor keeps its weights in PyTorch's `[out, in]` layout, so exporting them in
//! [`sqt_common::PolicyLayout`]'s flat format is a plain concatenation.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use sqt_common::Precision;
use tch::{nn, Device, Kind, Tensor};

/// The tensor kind the matrix products of `precision` run in.
pub fn compute_kind(precision: Precision) -> Kind {
    match precision {
        Precision::F32 => Kind::Float,
        Precision::Bf16 => Kind::BFloat16,
    }
}

/// The bound b of `nn.Linear`'s default init U(−b, b) for weights and biases: 1/√fan_in.
pub fn pytorch_linear_bound(fan_in: usize) -> f64 {
    1.0 / (fan_in as f64).sqrt()
}

/// A CPU float tensor of `shape` filled with U(−bound, bound) draws from `rng`.
pub fn uniform_tensor(rng: &mut ChaCha8Rng, shape: &[i64], bound: f64) -> Tensor {
    let n: i64 = shape.iter().product();
    let b = bound as f32;
    let data: Vec<f32> = (0..n).map(|_| rng.random_range(-b..=b)).collect();
    Tensor::from_slice(&data).view(shape)
}

/// Weight `[out, in]` and bias `[out]` of one `nn.Linear(fan_in, fan_out)` with PyTorch's default
/// init, on the CPU.
pub fn pytorch_linear_init(
    rng: &mut ChaCha8Rng,
    fan_in: usize,
    fan_out: usize,
) -> (Tensor, Tensor) {
    let bound = pytorch_linear_bound(fan_in);
    let w = uniform_tensor(rng, &[fan_out as i64, fan_in as i64], bound);
    let b = uniform_tensor(rng, &[fan_out as i64], bound);
    (w, b)
}

/// Deterministic MLP actor: Linear → ReLU → … → Linear → tanh, actions in [-1, 1]
/// (`sfujim/TD3`'s actor with max_action = 1, as the buffer stores normalised actions).
#[derive(Debug)]
pub struct MlpActor {
    /// Layer widths, input first.
    dims: Vec<usize>,
    /// `[w0, b0, w1, b1, …]`, each weight `[out, in]`, f32.
    params: Vec<Tensor>,
    /// The number format of the products.
    compute: Kind,
}

impl MlpActor {
    /// An actor of widths `dims` (`[obs, hidden…, act]`) whose parameters are registered in
    /// `path` (named `l{i}.weight`, `l{i}.bias` below `path`, on the var store's device) and drawn with
    /// PyTorch's default init from `rng`.
    ///
    /// # Panics
    /// If `dims` has fewer than two entries.
    pub fn new(path: &nn::Path, dims: &[usize], rng: &mut ChaCha8Rng) -> Self {
        assert!(dims.len() >= 2, "an MLP needs an input and an output width");
        let mut params = Vec::with_capacity(2 * (dims.len() - 1));
        for (i, w) in dims.windows(2).enumerate() {
            let (wt, bs) = pytorch_linear_init(rng, w[0], w[1]);
            let layer = path / format!("l{i}");
            params.push(layer.var_copy("weight", &wt));
            params.push(layer.var_copy("bias", &bs));
        }
        MlpActor {
            dims: dims.to_vec(),
            params,
            compute: Kind::Float,
        }
    }

    /// Runs the products (and the activations between them) in `kind` ([`Kind::Float`], the
    /// default, or [`Kind::BFloat16`]); the actions stay f32.
    #[must_use]
    pub fn compute_in(self, kind: Kind) -> Self {
        MlpActor {
            compute: kind,
            ..self
        }
    }

    /// A copy with its own storage and no gradient tracking: a target network.
    pub fn detached_copy(&self) -> Self {
        MlpActor {
            dims: self.dims.clone(),
            params: detached_copies(&self.params),
            compute: self.compute,
        }
    }

    /// Layer widths, input first.
    pub fn dims(&self) -> &[usize] {
        &self.dims
    }

    /// The parameters `[w0, b0, w1, b1, …]` (weights `[out, in]`).
    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    /// Actions `[B, act]` f32 in [-1, 1] for observations `[B, obs]`.
    pub fn forward(&self, obs: &Tensor) -> Tensor {
        let k = self.compute;
        let last = self.params.len() / 2 - 1;
        let mut x = obs.to_kind(k);
        for (i, wb) in self.params.chunks_exact(2).enumerate() {
            x = x.linear(&wb[0].to_kind(k), Some(&wb[1].to_kind(k)));
            x = if i < last { x.relu() } else { x.tanh() };
        }
        x.to_kind(Kind::Float)
    }

    /// The weights in [`sqt_common::PolicyLayout`]'s flat order: per layer, the weight
    /// `[out, in]` row-major, then the bias.
    pub fn flat_weights(&self) -> Vec<f32> {
        let n: i64 = self.params.iter().map(Tensor::numel).sum::<usize>() as i64;
        let flat = tch::no_grad(|| {
            let parts: Vec<Tensor> = self.params.iter().map(|p| p.flatten(0, -1)).collect();
            Tensor::cat(&parts, 0).to_device(Device::Cpu)
        });
        debug_assert_eq!(flat.numel() as i64, n);
        Vec::<f32>::try_from(&flat).expect("actor weights are f32")
    }

    /// Overwrites the parameters from a flat vector in [`MlpActor::flat_weights`]' order.
    ///
    /// # Panics
    /// If the length does not match.
    pub fn load_flat_weights(&self, flat: &[f32]) {
        let total: usize = self.params.iter().map(Tensor::numel).sum();
        assert_eq!(flat.len(), total, "flat actor weights length");
        tch::no_grad(|| {
            let mut offset = 0;
            for p in &self.params {
                let n = p.numel();
                let src = Tensor::from_slice(&flat[offset..offset + n]).view(p.size().as_slice());
                p.shallow_clone().copy_(&src);
                offset += n;
            }
        });
    }
}

/// Copies of `params` with their own storage and `requires_grad = false`.
pub fn detached_copies(params: &[Tensor]) -> Vec<Tensor> {
    tch::no_grad(|| params.iter().map(|p| p.detach().copy()).collect())
}

/// Polyak averaging in place: target ← (1 − τ)·target + τ·online, for each pair.
pub fn polyak_update(target: &[Tensor], online: &[Tensor], tau: f64) {
    assert_eq!(
        target.len(),
        online.len(),
        "target and online parameter lists differ"
    );
    tch::no_grad(|| {
        for (t, o) in target.iter().zip(online) {
            let _ = t.shallow_clone().lerp_(o, tau);
        }
    });
}

/// Switches gradient tracking of `params` on or off (the tensors share their flag with every
/// shallow clone, so this also affects the var store's entries).
pub fn set_requires_grad(params: &[Tensor], on: bool) {
    for p in params {
        let _ = p.set_requires_grad(on);
    }
}
