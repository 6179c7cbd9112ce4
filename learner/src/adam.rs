//! Adam with PyTorch's defaults (betas 0.9 / 0.999, eps 1e-8, no weight decay, no AMSGrad) as
//! one fused pass per parameter, for the TD7 agent.
//!
//! Why not tch's `nn::Adam`: it runs libtorch's C++ `torch::optim::Adam`, which updates each
//! parameter with about seven separate tensor operations (`mul_`, `add_`, `addcmul_`, `sqrt`,
//! `div`, `add_`, `addcdiv_`), each a pass over memory. For TD7's ~1.1 M parameters that was
//! ~14% of an update on a 2-core CPU. Here each element is read and written once. The
//! arithmetic is the C++ optimizer's, in f32 (t = step count, from 1):
//!
//! ```text
//! m ← β₁·m + (1 − β₁)·g
//! v ← β₂·v + (1 − β₂)·g²
//! p ← p − (lr / (1 − β₁ᵗ)) · m / (√v / √(1 − β₂ᵗ) + ε)
//! ```
//!
//! Gradients come from [`Adam::backward_step`], which asks autograd for the gradients of the
//! listed parameters only (`torch.autograd.grad` semantics, [`Tensor::run_backward`]): nothing
//! accumulates in `.grad`, so there is nothing to zero, and no gradient is computed for
//! tensors that are not listed.

use tch::{Device, Kind, Tensor};

use crate::omp_pair::{pair_available, run_pair};

/// Adam over a fixed list of parameters.
#[derive(Debug)]
pub struct Adam {
    params: Vec<Tensor>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: u64,
}

impl Adam {
    /// Adam with learning rate `lr` and PyTorch's other defaults over `params` (which must
    /// track gradients). The moment estimates start at zero.
    ///
    /// # Panics
    /// If a parameter does not track gradients, is not f32, or is not contiguous.
    pub fn new(params: Vec<Tensor>, lr: f64) -> Self {
        for p in &params {
            assert!(p.requires_grad(), "Adam parameters must track gradients");
            assert_eq!(p.kind(), Kind::Float, "Adam parameters must be f32");
            assert!(p.is_contiguous(), "Adam parameters must be contiguous");
        }
        let zeros = |p: &Tensor| p.zeros_like().detach();
        Adam {
            exp_avg: params.iter().map(zeros).collect(),
            exp_avg_sq: params.iter().map(zeros).collect(),
            params,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
        }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// The parameters, in the order of the moment estimates.
    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    /// The first and second moment estimates (`exp_avg`, `exp_avg_sq`), one per parameter.
    pub fn moments(&self) -> (&[Tensor], &[Tensor]) {
        (&self.exp_avg, &self.exp_avg_sq)
    }

    /// Gradients of the scalar `loss` with respect to the parameters, then one step.
    pub fn backward_step(&mut self, loss: &Tensor) {
        let grads = Tensor::run_backward(&[loss], &self.params, false, false);
        self.step(&grads);
    }

    /// One step with `grads`, one per parameter in order. A parameter whose gradient is
    /// undefined (it did not influence the loss) is skipped, moments included, as PyTorch
    /// skips parameters without `.grad` (the step count is shared, not per parameter).
    ///
    /// # Panics
    /// If the number or shapes of the gradients differ from the parameters.
    pub fn step(&mut self, grads: &[Tensor]) {
        assert_eq!(grads.len(), self.params.len(), "one gradient per parameter");
        self.step += 1;
        let t = self.step as f64;
        let c = Coefficients {
            beta1: self.beta1 as f32,
            one_minus_beta1: (1.0 - self.beta1) as f32,
            beta2: self.beta2 as f32,
            one_minus_beta2: (1.0 - self.beta2) as f32,
            step_size: (self.lr / (1.0 - self.beta1.powf(t))) as f32,
            bias2_sqrt: (1.0 - self.beta2.powf(t)).sqrt() as f32,
            eps: self.eps as f32,
        };
        tch::no_grad(|| {
            let mut cpu = Vec::with_capacity(grads.len());
            for (i, g) in grads.iter().enumerate() {
                if !g.defined() {
                    continue;
                }
                let g = g.contiguous();
                let (p, m, v) = (&self.params[i], &self.exp_avg[i], &self.exp_avg_sq[i]);
                assert_eq!(g.size(), p.size(), "gradient {i} has the wrong shape");
                if p.device() == Device::Cpu && g.kind() == Kind::Float {
                    cpu.push((i, g));
                } else {
                    update_with_tensor_ops(p, &g, m, v, &c);
                }
            }
            // SAFETY: p, m, v are contiguous f32 CPU tensors with g's element count (checked
            // in `new` and above; m, v were made with `zeros_like(p)`, and g is made
            // contiguous). m, v and g are owned here; p's storage is shared with the model's
            // shallow clones, which nothing reads or writes while the agent's `&mut self`
            // method runs. The four buffers of a parameter are distinct allocations, and each
            // parameter is listed once.
            let mut slices: Vec<Slices<'_>> = cpu
                .iter()
                .map(|(i, g)| unsafe {
                    Slices::of(&self.params[*i], g, &self.exp_avg[*i], &self.exp_avg_sq[*i])
                })
                .collect();
            update_cpu(&mut slices, &c);
        });
    }
}

/// One parameter's (or a part of one parameter's) values, gradient and moments.
struct Slices<'a> {
    p: &'a mut [f32],
    g: &'a [f32],
    m: &'a mut [f32],
    v: &'a mut [f32],
}

impl<'a> Slices<'a> {
    /// # Safety
    /// `p`, `g`, `m`, `v` must be contiguous f32 CPU tensors of the same number of elements,
    /// in four distinct allocations, and no other code may access their memory while the
    /// slices live.
    unsafe fn of(p: &'a Tensor, g: &'a Tensor, m: &'a Tensor, v: &'a Tensor) -> Self {
        let n = p.numel();
        Slices {
            p: std::slice::from_raw_parts_mut(p.data_ptr() as *mut f32, n),
            g: std::slice::from_raw_parts(g.data_ptr() as *const f32, n),
            m: std::slice::from_raw_parts_mut(m.data_ptr() as *mut f32, n),
            v: std::slice::from_raw_parts_mut(v.data_ptr() as *mut f32, n),
        }
    }

    fn split_at(self, k: usize) -> (Self, Self) {
        let (p0, p1) = self.p.split_at_mut(k);
        let (g0, g1) = self.g.split_at(k);
        let (m0, m1) = self.m.split_at_mut(k);
        let (v0, v1) = self.v.split_at_mut(k);
        (
            Slices {
                p: p0,
                g: g0,
                m: m0,
                v: v0,
            },
            Slices {
                p: p1,
                g: g1,
                m: m1,
                v: v1,
            },
        )
    }
}

/// The update of every listed parameter. With two libtorch threads the elements are split in
/// two equal halves, one per OpenMP thread ([`run_pair`]); the update is element-wise, so the
/// result is the same either way.
fn update_cpu(slices: &mut Vec<Slices<'_>>, c: &Coefficients) {
    let total: usize = slices.iter().map(|s| s.p.len()).sum();
    if tch::get_num_threads() < 2 || total < 1 << 15 || !pair_available() {
        slices.drain(..).for_each(|s| fused_update(s, c));
        return;
    }
    let (mut first, mut second) = (Vec::new(), Vec::new());
    let mut left = total / 2;
    for s in slices.drain(..) {
        if left == 0 {
            second.push(s);
        } else if s.p.len() <= left {
            left -= s.p.len();
            first.push(s);
        } else {
            let (a, b) = s.split_at(left);
            left = 0;
            first.push(a);
            second.push(b);
        }
    }
    run_pair(
        || first.into_iter().for_each(|s| fused_update(s, c)),
        || second.into_iter().for_each(|s| fused_update(s, c)),
    );
}

/// The per-step constants of the update.
#[derive(Clone, Copy, Debug)]
struct Coefficients {
    beta1: f32,
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    step_size: f32,
    bias2_sqrt: f32,
    eps: f32,
}

/// The update in place, one pass, in the widest SIMD the CPU has. Every path does the same
/// IEEE operations (no fused multiply-add), so the result does not depend on the path.
fn fused_update(s: Slices<'_>, c: &Coefficients) {
    let Slices { p, g, m, v } = s;
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F.
            return unsafe { update_avx512(p, g, m, v, c) };
        }
        if is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2.
            return unsafe { update_avx2(p, g, m, v, c) };
        }
    }
    update_slices(p, g, m, v, c);
}

/// [`update_slices`] compiled for AVX-512.
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn update_avx512(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &Coefficients) {
    update_slices(p, g, m, v, c);
}

/// [`update_slices`] compiled for AVX2.
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn update_avx2(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &Coefficients) {
    update_slices(p, g, m, v, c);
}

/// The element-wise update (see the module doc).
#[inline(always)]
fn update_slices(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &Coefficients) {
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        *m = c.beta1 * *m + c.one_minus_beta1 * g;
        *v = c.beta2 * *v + c.one_minus_beta2 * (g * g);
        let denom = v.sqrt() / c.bias2_sqrt + c.eps;
        *p -= c.step_size * (*m / denom);
    }
}

/// The same update with tensor operations (devices other than the CPU).
fn update_with_tensor_ops(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor, c: &Coefficients) {
    let (mut p, mut m, mut v) = (p.shallow_clone(), m.shallow_clone(), v.shallow_clone());
    let _ = m.g_mul_scalar_(f64::from(c.beta1));
    let _ = m.g_add_(&(g * f64::from(c.one_minus_beta1)));
    let _ = v.g_mul_scalar_(f64::from(c.beta2));
    let _ = v.g_add_(&(g.square() * f64::from(c.one_minus_beta2)));
    let denom = v.sqrt() / f64::from(c.bias2_sqrt) + f64::from(c.eps);
    let _ = p.g_sub_(&(&m / denom * f64::from(c.step_size)));
}

/// Checkpoint state: the moment estimates and the step count (the parameters belong to the
/// networks and are saved with them).
impl Adam {
    pub(crate) fn save_state(&self, w: &mut crate::checkpoint::StateWriter, name: &str) {
        w.tensors(&format!("{name}.exp_avg"), &self.exp_avg);
        w.tensors(&format!("{name}.exp_avg_sq"), &self.exp_avg_sq);
        w.u64(&format!("{name}.step"), self.step);
    }

    pub(crate) fn load_state(
        &mut self,
        r: &crate::checkpoint::StateReader,
        name: &str,
    ) -> Result<(), crate::checkpoint::CheckpointLoadError> {
        r.tensors_into(&format!("{name}.exp_avg"), &self.exp_avg)?;
        r.tensors_into(&format!("{name}.exp_avg_sq"), &self.exp_avg_sq)?;
        self.step = r.u64(&format!("{name}.step"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, OptimizerConfig};

    /// With two threads a large parameter list is split between them; the update is the
    /// single-threaded one, bit for bit.
    #[test]
    fn split_update_equals_the_single_threaded_one() {
        tch::manual_seed(4);
        let opts = (Kind::Float, Device::Cpu);
        let inits = [
            Tensor::randn([300, 200], opts),
            Tensor::randn([7], opts),
            Tensor::randn([50, 90], opts),
        ];
        let grads: Vec<Vec<Tensor>> = (0..3)
            .map(|_| inits.iter().map(|t| t.randn_like()).collect())
            .collect();
        let run = |threads: i32| {
            tch::set_num_threads(threads);
            let params: Vec<Tensor> = inits
                .iter()
                .map(|t| t.copy().set_requires_grad(true))
                .collect();
            let mut adam = Adam::new(params.iter().map(Tensor::shallow_clone).collect(), 1e-2);
            for g in &grads {
                adam.step(g);
            }
            params
                .iter()
                .map(|p| Vec::<f32>::try_from(p.flatten(0, -1)).unwrap())
                .collect::<Vec<_>>()
        };
        let (one, two) = (run(1), run(2));
        tch::set_num_threads(1);
        assert!(one == two, "the split update differs");
        assert_ne!(
            one[0],
            Vec::<f32>::try_from(inits[0].flatten(0, -1)).unwrap()
        );
    }

    /// Ten steps on a small quadratic give the same parameters as tch's `nn::Adam` (libtorch's
    /// C++ optimizer) with the same learning rate.
    #[test]
    fn matches_libtorch_adam() {
        tch::manual_seed(3);
        let opts = (Kind::Float, Device::Cpu);
        let init = Tensor::randn([5, 7], opts);
        let x = Tensor::randn([16, 5], opts);
        let loss_of = |w: &Tensor| x.mm(w).tanh().square().mean(Kind::Float) + w.sum(Kind::Float);

        let vs = nn::VarStore::new(Device::Cpu);
        let w_ref = vs.root().var_copy("w", &init);
        let mut reference = nn::Adam::default().build(&vs, 1e-2).unwrap();
        let w = init.copy().set_requires_grad(true);
        let unused = Tensor::ones([3], opts).set_requires_grad(true);
        let mut ours = Adam::new(vec![w.shallow_clone(), unused.shallow_clone()], 1e-2);
        for _ in 0..10 {
            reference.backward_step(&loss_of(&w_ref));
            let grads = Tensor::run_backward(&[loss_of(&w)], &[&w], false, false);
            ours.step(&[grads[0].shallow_clone(), Tensor::new()]);
        }
        let diff = (&w - &w_ref).abs().max().double_value(&[]);
        assert!(diff < 1e-6, "max abs diff {diff}");
        assert!(
            (&w - &init).abs().max().double_value(&[]) > 1e-2,
            "did not move"
        );
        // A parameter without a gradient is skipped.
        assert_eq!(Vec::<f32>::try_from(&unused).unwrap(), vec![1.0; 3]);
        assert_eq!(ours.steps(), 10);

        // backward_step on the same loss moves the same way as step(run_backward(..)).
        let w2 = init.copy().set_requires_grad(true);
        let mut again = Adam::new(vec![w2.shallow_clone()], 1e-2);
        for _ in 0..10 {
            again.backward_step(&loss_of(&w2));
        }
        assert!((&w2 - &w_ref).abs().max().double_value(&[]) < 1e-6);
        assert!(!w2.grad().defined(), "nothing accumulates in .grad");
    }
}
