//! Helpers shared by the agents' unit tests.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqt_common::RowLayout;
use tch::Tensor;

use crate::replay::ReplayBuffer;

/// A replay of `n` random rows: reward = −(a₀ − s₀)², every third row terminated, every fifth
/// truncated.
pub fn synthetic_replay(obs: usize, act: usize, n: usize, seed: u64) -> ReplayBuffer {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let layout = RowLayout {
        obs_dim: obs,
        act_dim: act,
    };
    let mut rb = ReplayBuffer::new(obs, act, n, seed);
    let mut row = Vec::new();
    for k in 0..n {
        let s: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..act).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        let r = -(a[0] - s[0]).powi(2);
        row.clear();
        layout.push(&mut row, &s, &a, r, &s2, k % 3 == 0, k % 5 == 0);
        rb.push_row(&row);
    }
    rb
}

/// Every value of `t`, flattened.
pub fn values(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.reshape([-1])).unwrap()
}

/// The values of every tensor of `params`.
pub fn snapshot(params: &[Tensor]) -> Vec<Vec<f32>> {
    params.iter().map(values).collect()
}
