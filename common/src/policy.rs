//! The flat policy-weight layout the learner exports and the actors read, and the nalgebra
//! forward pass over it (actors never link libtorch).
//!
//! Layout of an [`PolicyLayout::Mlp`]: for each linear layer in order, the weight matrix in
//! PyTorch's `[out, in]` row-major order, then its bias `[out]`. Hidden layers use
//! [`Activation`]; the output goes through tanh, so actions come out normalised to [-1, 1].

use nalgebra::{DMatrixView, DVector, DVectorView, DVectorViewMut};
use serde::{Deserialize, Serialize};

/// Activation of the hidden layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    /// max(x, 0): the TD3 and DDPG actor.
    Relu,
}

impl Activation {
    fn apply(self, x: &mut DVector<f32>) {
        match self {
            Activation::Relu => x.iter_mut().for_each(|v| *v = v.max(0.0)),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Activation::Relu => "relu",
        }
    }
}

/// The shape of an exported actor network.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum PolicyLayout {
    /// obs → Linear → act → … → Linear → tanh. `dims` = [obs_dim, hidden…, act_dim].
    Mlp {
        /// Layer widths from input to output, at least two entries.
        dims: Vec<usize>,
        /// Activation after every hidden layer.
        hidden: Activation,
    },
}

/// A weight vector that does not fit the layout it claims.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PolicyLoadError {
    /// The layout describes a different number of floats than were given.
    #[error("policy weights have {got} floats but layout {layout} needs {expected}")]
    WrongLength {
        /// Floats the layout needs.
        expected: usize,
        /// Floats given.
        got: usize,
        /// The layout, as text.
        layout: String,
    },
    /// The layout itself is unusable.
    #[error("policy layout {0} needs at least an input and an output width, all non-zero")]
    BadLayout(String),
}

impl PolicyLayout {
    /// The layout of the TD3/DDPG actor: `obs_dim → hidden… → act_dim`, ReLU, tanh output.
    pub fn mlp(obs_dim: usize, hidden: &[usize], act_dim: usize) -> Self {
        let mut dims = vec![obs_dim];
        dims.extend_from_slice(hidden);
        dims.push(act_dim);
        PolicyLayout::Mlp {
            dims,
            hidden: Activation::Relu,
        }
    }

    /// Number of f32 values in a weight vector of this layout.
    pub fn num_params(&self) -> usize {
        match self {
            PolicyLayout::Mlp { dims, .. } => dims.windows(2).map(|w| w[0] * w[1] + w[1]).sum(),
        }
    }

    /// Observation width the policy reads.
    pub fn obs_dim(&self) -> usize {
        match self {
            PolicyLayout::Mlp { dims, .. } => dims[0],
        }
    }

    /// Action width the policy writes.
    pub fn act_dim(&self) -> usize {
        match self {
            PolicyLayout::Mlp { dims, .. } => *dims.last().expect("layout has dims"),
        }
    }

    /// A canonical text form, e.g. `mlp:3-256-256-1:relu:tanh`.
    pub fn describe(&self) -> String {
        match self {
            PolicyLayout::Mlp { dims, hidden } => {
                let widths: Vec<String> = dims.iter().map(|d| d.to_string()).collect();
                format!("mlp:{}:{}:tanh", widths.join("-"), hidden.name())
            }
        }
    }

    /// A stable 64-bit hash of [`PolicyLayout::describe`] (FNV-1a). Sent with every weight
    /// broadcast so an actor refuses weights it would misread.
    pub fn layout_hash(&self) -> u64 {
        fnv1a(self.describe().as_bytes())
    }
}

/// FNV-1a, 64 bit: stable across builds and platforms, unlike `std`'s `DefaultHasher`.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// An actor network ready to run on the CPU with nalgebra: a layout, its weights and scratch
/// buffers, so [`PolicyNet::act`] allocates nothing.
#[derive(Clone, Debug)]
pub struct PolicyNet {
    layout: PolicyLayout,
    weights: Vec<f32>,
    scratch: Vec<DVector<f32>>,
}

impl PolicyNet {
    /// Wraps `weights` laid out as `layout`.
    ///
    /// # Errors
    /// [`PolicyLoadError`] if the layout is degenerate or the length does not match.
    pub fn new(layout: PolicyLayout, weights: Vec<f32>) -> Result<Self, PolicyLoadError> {
        let PolicyLayout::Mlp { dims, .. } = &layout;
        if dims.len() < 2 || dims.contains(&0) {
            return Err(PolicyLoadError::BadLayout(layout.describe()));
        }
        let expected = layout.num_params();
        if weights.len() != expected {
            return Err(PolicyLoadError::WrongLength {
                expected,
                got: weights.len(),
                layout: layout.describe(),
            });
        }
        let scratch = dims.iter().map(|&d| DVector::zeros(d)).collect();
        Ok(PolicyNet {
            layout,
            weights,
            scratch,
        })
    }

    /// The layout these weights follow.
    pub fn layout(&self) -> &PolicyLayout {
        &self.layout
    }

    /// The flat weights.
    pub fn weights(&self) -> &[f32] {
        &self.weights
    }

    /// Replaces the weights in place (same layout, same length), reusing the buffers.
    ///
    /// # Errors
    /// [`PolicyLoadError::WrongLength`] if the length differs; the old weights are kept.
    pub fn set_weights(&mut self, weights: &[f32]) -> Result<(), PolicyLoadError> {
        if weights.len() != self.weights.len() {
            return Err(PolicyLoadError::WrongLength {
                expected: self.weights.len(),
                got: weights.len(),
                layout: self.layout.describe(),
            });
        }
        self.weights.copy_from_slice(weights);
        Ok(())
    }

    /// The deterministic action in [-1, 1]^act_dim for `obs`, written into `action`.
    ///
    /// # Panics
    /// If `obs` or `action` do not have the layout's widths (a programming error: callers
    /// check dimensions once, when they pair a policy with an env).
    pub fn act(&mut self, obs: &[f32], action: &mut [f32]) {
        let PolicyLayout::Mlp { dims, hidden } = &self.layout;
        assert_eq!(obs.len(), dims[0], "observation width");
        assert_eq!(action.len(), *dims.last().unwrap(), "action width");
        self.scratch[0].as_mut_slice().copy_from_slice(obs);
        let mut offset = 0;
        let last = dims.len() - 2;
        for (layer, w) in dims.windows(2).enumerate() {
            let (inputs, outputs) = (w[0], w[1]);
            // A row-major [out, in] block read column-major is its transpose, [in, out].
            let wt = DMatrixView::from_slice(
                &self.weights[offset..offset + inputs * outputs],
                inputs,
                outputs,
            );
            offset += inputs * outputs;
            let bias = DVectorView::from_slice(&self.weights[offset..offset + outputs], outputs);
            offset += outputs;
            let (before, after) = self.scratch.split_at_mut(layer + 1);
            let (x, y) = (&before[layer], &mut after[0]);
            y.copy_from(&bias);
            y.gemv_tr(1.0, &wt, x, 1.0);
            if layer < last {
                hidden.apply(y);
            }
        }
        let out = &self.scratch[dims.len() - 1];
        let mut action = DVectorViewMut::from_slice(action, out.len());
        for (a, y) in action.iter_mut().zip(out.iter()) {
            *a = y.tanh();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn param_count_and_hash_follow_the_layout() {
        let l = PolicyLayout::mlp(3, &[256, 256], 1);
        assert_eq!(l.num_params(), 3 * 256 + 256 + 256 * 256 + 256 + 256 + 1);
        assert_eq!(l.describe(), "mlp:3-256-256-1:relu:tanh");
        assert_ne!(
            l.layout_hash(),
            PolicyLayout::mlp(3, &[256, 256], 2).layout_hash()
        );
        assert_eq!(
            l.layout_hash(),
            PolicyLayout::mlp(3, &[256, 256], 1).layout_hash()
        );
    }

    #[test]
    fn forward_pass_matches_a_hand_computed_net() {
        // 2 → 2 (relu) → 1 (tanh)
        let l = PolicyLayout::mlp(2, &[2], 1);
        #[rustfmt::skip]
        let w = vec![
            1.0, -1.0,   // W1 row 0
            0.5, 2.0,    // W1 row 1
            0.1, -0.2,   // b1
            1.0, -3.0,   // W2
            0.05,        // b2
        ];
        let mut net = PolicyNet::new(l, w).unwrap();
        let mut a = [0.0];
        net.act(&[1.0, 2.0], &mut a);
        // h = relu([1 - 2 + 0.1, 0.5 + 4 - 0.2]) = [0, 4.3]; y = tanh(-12.9 + 0.05)
        assert!((a[0] - (-12.85f32).tanh()).abs() < 1e-6);
        net.act(&[3.0, 0.0], &mut a);
        // h = relu([3.1, 1.3]); y = tanh(3.1 - 3.9 + 0.05)
        assert!((a[0] - (-0.75f32).tanh()).abs() < 1e-6);
    }

    #[test]
    fn wrong_lengths_are_refused() {
        let l = PolicyLayout::mlp(2, &[2], 1);
        let err = PolicyNet::new(l.clone(), vec![0.0; 5]).unwrap_err();
        assert!(matches!(
            err,
            PolicyLoadError::WrongLength {
                expected: 9,
                got: 5,
                ..
            }
        ));
        let mut net = PolicyNet::new(l, vec![0.0; 9]).unwrap();
        assert!(net.set_weights(&[1.0; 3]).is_err());
        assert_eq!(net.weights(), &[0.0; 9]);
    }
}
