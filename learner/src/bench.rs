//! What `sqt bench learner` and `benches/learner.rs` share: a replay of random rows, the FLOPs
//! of one update counted from the layer shapes, and a plain-matmul reference rate measured in
//! the same process.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqt_common::{Algo, RowLayout, RunConfig};
use tch::{Device, Kind, Tensor};

use crate::{Agent, ReplayBuffer};

/// A replay of `n` random rows: observations and rewards U(−1, 1), actions U(−1, 1), 1% of the
/// rows terminated.
pub fn random_replay(obs_dim: usize, act_dim: usize, n: usize, seed: u64) -> ReplayBuffer {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let layout = RowLayout { obs_dim, act_dim };
    let mut replay = ReplayBuffer::new(obs_dim, act_dim, n, seed);
    let mut row = Vec::with_capacity(layout.row_len());
    for _ in 0..n {
        row.clear();
        row.extend((0..layout.row_len()).map(|_| rng.random_range(-1.0f32..1.0)));
        row[layout.terminated()] = f32::from(u8::from(rng.random_bool(0.01)));
        row[layout.truncated()] = 0.0;
        replay.push_row(&row);
    }
    replay
}

/// Multiply-add FLOPs (2 per multiply-add) of one `Linear(inputs, outputs)` on `batch` rows.
fn linear(batch: u64, inputs: u64, outputs: u64) -> u64 {
    2 * batch * inputs * outputs
}

/// FLOPs of the matmuls of one training iteration, counted from the layer shapes: a forward
/// pass counts each Linear once; a backward pass counts it twice (input and weight gradients),
/// or once where only the input gradient is needed (a frozen network the gradient flows
/// through). Element-wise work, Adam and the first layer's unneeded input gradient are not
/// counted, so this is a slight over-estimate of matmul work and a lower bound of all work. The
/// actor step runs every `policy_freq` iterations and is averaged in.
pub fn flop_per_update(config: &RunConfig, obs_dim: usize, act_dim: usize) -> u64 {
    let (b, s, a, h) = (
        config.batch_size as u64,
        obs_dim as u64,
        act_dim as u64,
        config.hidden_dim as u64,
    );
    let d = config.policy_freq.max(1);
    let mlp = |dims: &[u64]| -> u64 { dims.windows(2).map(|w| linear(b, w[0], w[1])).sum() };
    match config.algo {
        Algo::Ddpg | Algo::Td3 | Algo::SqtTd3 => {
            let heads = config.critic_heads() as u64;
            // TD3 trains the actor on Q1 only; SQT on the mean of all heads.
            let actor_heads = if config.algo == Algo::SqtTd3 {
                heads
            } else {
                1
            };
            let (actor, head) = (mlp(&[s, h, h, a]), mlp(&[s + a, h, h, 1]));
            let target = actor + heads * head;
            let critic = 3 * heads * head;
            let actor_step = 3 * actor + 2 * actor_heads * head;
            // DDPG updates the actor every iteration.
            let every = if config.algo == Algo::Ddpg { 1 } else { d };
            target + critic + actor_step / every
        }
        Algo::Td7 | Algo::SqtTd7 => {
            let heads = config.critic_heads() as u64;
            let z = config.zs_dim as u64;
            let f = mlp(&[s, h, h, z]);
            let g = mlp(&[z + a, h, h, z]);
            let head = linear(b, s + a, h) + mlp(&[h + 2 * z, h, h, 1]);
            let actor = linear(b, s, h) + mlp(&[h + z, h, h, a]);
            // SALE: f(s) and g trained, f(s') as the target.
            let encoder = 3 * f + 3 * g + f;
            // Target: fixed_encoder_target f(s') and g(z_s', a'), actor_target, N target heads.
            let target = f + g + actor + heads * head;
            // Critic: fixed_encoder f(s), g(z_s, a) without gradients, N heads trained.
            let critic = f + g + 3 * heads * head;
            // Actor: trained actor, gradient through g and all heads (both frozen), z_s reused.
            let actor_step = 3 * actor + 2 * g + 2 * heads * head;
            encoder + target + critic + actor_step / d
        }
    }
}

/// Runs `n` training iterations and returns their rate per second.
pub fn updates_per_second(agent: &mut dyn Agent, replay: &mut ReplayBuffer, n: u64) -> f64 {
    let start = Instant::now();
    for _ in 0..n {
        std::hint::black_box(agent.train(replay));
    }
    n as f64 / start.elapsed().as_secs_f64()
}

/// GFLOP/s of a plain `[m, k] × [k, n]` matmul of `kind` on the CPU with the current libtorch
/// threads: the reference rate the learner's matmuls are compared with.
pub fn matmul_gflops(kind: Kind, m: i64, k: i64, n: i64, iterations: u32) -> f64 {
    let _guard = tch::no_grad_guard();
    let x = Tensor::randn([m, k], (Kind::Float, Device::Cpu)).to_kind(kind);
    let w = Tensor::randn([k, n], (Kind::Float, Device::Cpu)).to_kind(kind);
    let mut out = x.matmul(&w);
    let start = Instant::now();
    for _ in 0..iterations {
        out = x.matmul(&w);
    }
    std::hint::black_box(&out);
    let seconds = start.elapsed().as_secs_f64();
    (2 * m * k * n) as f64 * f64::from(iterations) / seconds / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn td3_flops_follow_the_layer_shapes() {
        let config = RunConfig {
            batch_size: 1,
            hidden_dim: 2,
            policy_freq: 2,
            ..RunConfig::default()
        };
        // S = 1, A = 1: actor 1·2 + 2·2 + 2·1 = 8 MACs; a head 2·2 + 2·2 + 2·1 = 10 MACs.
        let (actor, head) = (2 * 8, 2 * 10);
        let expected = (actor + 2 * head) + 3 * 2 * head + (3 * actor + 2 * head) / 2;
        assert_eq!(flop_per_update(&config, 1, 1), expected);
    }

    #[test]
    fn random_replay_rows_are_valid() {
        let replay = random_replay(3, 2, 50, 0);
        assert_eq!(replay.len(), 50);
    }
}
