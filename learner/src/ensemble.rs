//! The critic ensemble as one batched network: N heads with stacked weights, evaluated with
//! batched matrix products, not N modules in a loop.
//!
//! [`EnsembleLinear`] holds weight `[N, in, out]` and bias `[N, 1, out]`; a layer maps
//! `[N, B, in]` to `[N, B, out]` with one `baddbmm`. A `[B, in]` input (the first layer, whose
//! input every head shares) is broadcast to all heads as a stride-0 view. Each head is
//! initialised exactly like its own PyTorch `nn.Linear(in, out)`: weights and biases
//! U(−1/√in, 1/√in). Note the weight is stored transposed relative to `nn.Linear` (`[in, out]`
//! per head, so the product needs no transpose).
//!
//! [`EnsembleCritic`] is the TD3 critic family: `concat(s, a) → Linear → ReLU → … → Linear(·, 1)`
//! per head, returning `[B, N]`. TD3 uses N = 2, OurDDPG N = 1; TD7/SQT reuse the layer with
//! their own head shapes.

use rand_chacha::ChaCha8Rng;
use tch::{nn, Tensor};

use crate::nets::{detached_copies, pytorch_linear_bound, uniform_tensor};

/// N independent linear layers with stacked parameters.
#[derive(Debug)]
pub struct EnsembleLinear {
    /// `[N, in, out]`.
    pub weight: Tensor,
    /// `[N, 1, out]`.
    pub bias: Tensor,
}

impl EnsembleLinear {
    /// `heads` layers `in_dim → out_dim` registered in `path` as `weight` and `bias`, each head
    /// drawn like PyTorch's `nn.Linear` default from `rng`.
    pub fn new(
        path: &nn::Path,
        heads: usize,
        in_dim: usize,
        out_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let bound = pytorch_linear_bound(in_dim);
        let (n, i, o) = (heads as i64, in_dim as i64, out_dim as i64);
        let w = uniform_tensor(rng, &[n, i, o], bound);
        let b = uniform_tensor(rng, &[n, 1, o], bound);
        EnsembleLinear {
            weight: path.var_copy("weight", &w),
            bias: path.var_copy("bias", &b),
        }
    }

    /// Number of heads.
    pub fn heads(&self) -> i64 {
        self.weight.size()[0]
    }

    /// `[N, B, out]` for `x` of `[N, B, in]` (one input per head) or `[B, in]` (shared).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let x = if x.dim() == 2 {
            let s = x.size();
            x.unsqueeze(0).expand([self.heads(), s[0], s[1]], false)
        } else {
            x.shallow_clone()
        };
        self.bias.baddbmm(&x, &self.weight, 1.0, 1.0)
    }

    /// Head `head` alone: `[B, out]` for `x` of `[B, in]`.
    pub fn forward_head(&self, head: i64, x: &Tensor) -> Tensor {
        self.bias
            .select(0, head)
            .addmm(x, &self.weight.select(0, head))
    }
}

/// Critic ensemble: each head `concat(s, a) → hidden… → 1`, ReLU between layers.
#[derive(Debug)]
pub struct EnsembleCritic {
    layers: Vec<EnsembleLinear>,
}

impl EnsembleCritic {
    /// `heads` critics of input width `in_dim` (= obs + act) and the given hidden widths,
    /// registered in `path` as `l{i}.weight`, `l{i}.bias`.
    pub fn new(
        path: &nn::Path,
        heads: usize,
        in_dim: usize,
        hidden: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let mut dims = vec![in_dim];
        dims.extend_from_slice(hidden);
        dims.push(1);
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| EnsembleLinear::new(&(path / format!("l{i}")), heads, w[0], w[1], rng))
            .collect();
        EnsembleCritic { layers }
    }

    /// A copy with its own storage and no gradient tracking: a target network.
    pub fn detached_copy(&self) -> Self {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                let mut p = detached_copies(&[l.weight.shallow_clone(), l.bias.shallow_clone()]);
                let bias = p.pop().expect("bias");
                let weight = p.pop().expect("weight");
                EnsembleLinear { weight, bias }
            })
            .collect();
        EnsembleCritic { layers }
    }

    /// Number of heads.
    pub fn heads(&self) -> i64 {
        self.layers[0].heads()
    }

    /// The layers, input first.
    pub fn layers(&self) -> &[EnsembleLinear] {
        &self.layers
    }

    /// Every parameter, `[w0, b0, w1, b1, …]`, in a fixed order (for Polyak updates and
    /// gradient switches).
    pub fn params(&self) -> Vec<Tensor> {
        self.layers
            .iter()
            .flat_map(|l| [l.weight.shallow_clone(), l.bias.shallow_clone()])
            .collect()
    }

    /// Q values `[B, N]` of every head for states `[B, S]` and actions `[B, A]`.
    pub fn forward(&self, state: &Tensor, action: &Tensor) -> Tensor {
        let mut x = Tensor::cat(&[state, action], 1);
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x);
            if i < last {
                x = x.relu();
            }
        }
        // [N, B, 1] → [B, N]
        x.squeeze_dim(-1).transpose(0, 1)
    }

    /// Q values `[B, 1]` of head `head` alone (TD3's `Q1`), computing nothing for the others.
    pub fn forward_head(&self, head: i64, state: &Tensor, action: &Tensor) -> Tensor {
        let mut x = Tensor::cat(&[state, action], 1);
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward_head(head, &x);
            if i < last {
                x = x.relu();
            }
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use tch::{nn::VarStore, Device, Kind};

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn each_head_equals_a_plain_linear_chain_with_its_weights() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let vs = VarStore::new(Device::Cpu);
        let (s_dim, a_dim, heads) = (5, 2, 3);
        let critic = EnsembleCritic::new(&vs.root(), heads, s_dim + a_dim, &[16, 8], &mut rng);
        tch::manual_seed(5);
        let s = Tensor::randn([9, s_dim as i64], (Kind::Float, Device::Cpu));
        let a = Tensor::randn([9, a_dim as i64], (Kind::Float, Device::Cpu)).tanh();
        let q = tch::no_grad(|| critic.forward(&s, &a));
        assert_eq!(q.size(), vec![9, heads as i64]);
        let x0 = Tensor::cat(&[&s, &a], 1);
        for h in 0..heads as i64 {
            // Head h as nn.Linear layers: weight [out, in] = stacked[h]ᵀ, bias [out].
            let mut x = x0.shallow_clone();
            for (i, l) in critic.layers().iter().enumerate() {
                let w = l.weight.select(0, h).transpose(0, 1).contiguous();
                let b = l.bias.select(0, h).squeeze_dim(0);
                x = tch::no_grad(|| x.linear(&w, Some(&b)));
                if i < critic.layers().len() - 1 {
                    x = x.relu();
                }
            }
            let batched = q.select(1, h).unsqueeze(1);
            assert!(
                max_abs_diff(&batched, &x) < 1e-5,
                "head {h} differs from its linear chain"
            );
            let single = tch::no_grad(|| critic.forward_head(h, &s, &a));
            assert!(
                max_abs_diff(&single, &x) < 1e-5,
                "forward_head({h}) differs"
            );
        }
        // Heads are independent draws, not copies.
        assert!(max_abs_diff(&q.select(1, 0), &q.select(1, 1)) > 1e-3);
    }

    #[test]
    fn heads_are_initialised_like_nn_linear() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let vs = VarStore::new(Device::Cpu);
        let l = EnsembleLinear::new(&vs.root(), 2, 400, 300, &mut rng);
        let bound = 1.0 / 20.0;
        for t in [&l.weight, &l.bias] {
            let max = t.abs().max().double_value(&[]);
            assert!(
                max <= bound && max > 0.99 * bound,
                "max |w| {max} vs bound {bound}"
            );
            // U(-b, b) has variance b²/3.
            let var = t.square().mean(Kind::Float).double_value(&[]);
            assert!(
                (var / (bound * bound / 3.0) - 1.0).abs() < 0.1,
                "variance {var}"
            );
        }
        assert_eq!(l.weight.size(), vec![2, 400, 300]);
        assert_eq!(l.bias.size(), vec![2, 1, 300]);
    }

    #[test]
    fn gradients_reach_every_head() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let vs = VarStore::new(Device::Cpu);
        let critic = EnsembleCritic::new(&vs.root(), 2, 3, &[4], &mut rng);
        let s = Tensor::ones([6, 2], (Kind::Float, Device::Cpu));
        let a = Tensor::ones([6, 1], (Kind::Float, Device::Cpu));
        critic.forward(&s, &a).sum(Kind::Float).backward();
        for p in critic.params() {
            let g = p.grad();
            assert!(g.defined());
            assert_eq!(g.size(), p.size());
        }
        // The output layer's bias gradient is the batch size for every head.
        let gb = critic.layers()[1].bias.grad();
        assert_eq!(
            Vec::<f32>::try_from(gb.flatten(0, -1)).unwrap(),
            vec![6.0, 6.0]
        );
    }
}
