//! What a run needs in memory, estimated from its config before anything is allocated, so
//! that a run that cannot fit is refused naming the field that makes it large instead of
//! aborting in the allocator (`--hidden-dim 1000000000` asked for 12 GB for the first layer
//! alone, `--replay-capacity 100000000000` for 4 TB of replay).
//!
//! The sums are in u128: a width of 10⁹ squared, times the copies, overflows u64 arithmetic
//! long before it overflows this.

use sqt_common::RunConfig;

/// Bytes of one stored or trained value (everything is f32).
const F32: u128 = 4;

/// Copies of each trained network's parameters the TD3 family keeps: the weights, a target,
/// the gradient and Adam's two moments.
const TD3_COPIES: u128 = 5;

/// A run's memory by what takes it, in bytes. Rough (libtorch's allocator and the recorder
/// come on top), but within a small factor, which is all a refusal needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MemoryEstimate {
    /// The replay's rows (and TD7's priority tree; with `save_replay` a second copy in each
    /// checkpoint's payload), set by `replay_capacity`.
    pub replay: u128,
    /// The learner's networks, their targets, gradients and Adam state, and a copy of the
    /// policy in each actor, set by `hidden_dim` (and `zs_dim`, `ensemble`).
    pub networks: u128,
    /// One update's layer outputs and their gradients, set by `batch_size`.
    pub activations: u128,
}

/// The share of a [`MemoryEstimate`] that is largest, and the field that sets it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LargestShare {
    /// What it is ("the replay", …).
    pub what: &'static str,
    /// Its bytes.
    pub bytes: u128,
    /// The config field that sets it.
    pub field: &'static str,
    /// That field's value.
    pub value: usize,
}

impl MemoryEstimate {
    /// The estimate for `config` on an env of `obs_dim` observations and `act_dim` actions.
    pub fn of(config: &RunConfig, obs_dim: usize, act_dim: usize) -> Self {
        let (s, a) = (obs_dim as u128, act_dim as u128);
        let h = config.hidden_dim as u128;
        let z = config.zs_dim as u128;
        let heads = config.critic_heads() as u128;
        let batch = config.batch_size as u128;
        let capacity = config.replay_capacity as u128;
        let td7 = config.algo.is_td7();

        let row = 2 * s + a + 3;
        let mut replay = capacity.saturating_mul(row).saturating_mul(F32);
        if config.save_replay {
            replay = replay.saturating_mul(2);
        }
        if td7 {
            // The LAP sum tree: two f64 nodes per leaf, leaves a power of two.
            let leaves = capacity.checked_next_power_of_two().unwrap_or(u128::MAX);
            replay = replay.saturating_add(leaves.saturating_mul(2 * 8));
        }
        let (floats, widths) = if td7 {
            td7_networks(s, a, h, z, heads)
        } else {
            td3_networks(s, a, h, heads)
        };
        // Each actor holds the policy and an evaluation copy in its own memory.
        let actors = config.actors.max(1) as u128;
        let networks = floats.saturating_mul(F32).saturating_add(
            policy_floats(td7, s, a, h, z)
                .saturating_mul(2)
                .saturating_mul(actors)
                .saturating_mul(F32),
        );
        // Each layer's output, its gradient, the target pass and a scratch copy, per row.
        let activations = batch
            .saturating_mul(widths)
            .saturating_mul(4)
            .saturating_mul(F32);
        MemoryEstimate {
            replay,
            networks,
            activations,
        }
    }

    /// All of it.
    pub fn total(&self) -> u128 {
        self.replay
            .saturating_add(self.networks)
            .saturating_add(self.activations)
    }

    /// The largest share and the field of `config` (the estimate's) to lower.
    pub fn largest(&self, config: &RunConfig) -> LargestShare {
        [
            LargestShare {
                what: "the replay",
                bytes: self.replay,
                field: "replay_capacity",
                value: config.replay_capacity,
            },
            LargestShare {
                what: "the networks with their targets, gradients and Adam state",
                bytes: self.networks,
                field: "hidden_dim",
                value: config.hidden_dim,
            },
            LargestShare {
                what: "one update's activations",
                bytes: self.activations,
                field: "batch_size",
                value: config.batch_size,
            },
        ]
        .into_iter()
        .max_by_key(|s| s.bytes)
        .expect("three shares")
    }
}

/// A layer `i → o`: its weight and bias.
fn layer(i: u128, o: u128) -> u128 {
    i.saturating_mul(o).saturating_add(o)
}

/// `parts` added up, saturating.
fn sum(parts: &[u128]) -> u128 {
    parts.iter().fold(0u128, |t, p| t.saturating_add(*p))
}

/// The floats of the policy an actor runs: the actor network (TD7: with the encoder's f).
fn policy_floats(td7: bool, s: u128, a: u128, h: u128, z: u128) -> u128 {
    if td7 {
        sum(&[
            layer(s, h),
            layer(h + z, h),
            layer(h, h),
            layer(h, a),
            layer(s, h),
            layer(h, h),
            layer(h, z),
        ])
    } else {
        sum(&[layer(s, h), layer(h, h), layer(h, a)])
    }
}

/// TD7's learner networks: the floats of every copy it keeps, and the widths of one row's
/// layer outputs in an update.
fn td7_networks(s: u128, a: u128, h: u128, z: u128, heads: u128) -> (u128, u128) {
    let actor = sum(&[layer(s, h), layer(h + z, h), layer(h, h), layer(h, a)]);
    let critic_head = sum(&[
        layer(s + a, h),
        layer(h + 2 * z, h),
        layer(h, h),
        layer(h, 1),
    ]);
    let encoder = sum(&[
        layer(s, h),
        layer(h, h),
        layer(h, z),
        layer(z + a, h),
        layer(h, h),
        layer(h, z),
    ]);
    // Trained copies get a gradient and Adam's two moments besides. The actor has a target
    // and a policy checkpoint; the encoder a fixed copy, its target and a checkpoint; the
    // critic a target.
    let floats = sum(&[
        actor.saturating_mul(3 + 3),
        critic_head.saturating_mul(heads).saturating_mul(2 + 3),
        encoder.saturating_mul(4 + 3),
    ]);
    let widths = sum(&[
        (3 * h + 2 * z).saturating_mul(2),
        (3 * h).saturating_mul(heads),
        3 * h + z,
    ]);
    (floats, widths)
}

/// The TD3 family's learner networks, as [`td7_networks`].
fn td3_networks(s: u128, a: u128, h: u128, heads: u128) -> (u128, u128) {
    let actor = sum(&[layer(s, h), layer(h, h), layer(h, a)]);
    let critic_head = sum(&[layer(s + a, h), layer(h, h), layer(h, 1)]);
    let floats = sum(&[actor, critic_head.saturating_mul(heads)]).saturating_mul(TD3_COPIES);
    let widths = sum(&[(2 * h).saturating_mul(heads), 2 * h]);
    (floats, widths)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqt_common::Algo;

    #[test]
    fn the_default_runs_need_little_and_the_oversized_ones_are_named() {
        let default = MemoryEstimate::of(&RunConfig::default(), 3, 1);
        // 10⁶ pendulum rows of 10 floats, and two 256-wide networks.
        assert_eq!(default.replay, 1_000_000 * 10 * 4);
        assert!(default.total() < 200_000_000, "{default:?}");
        let td7 = MemoryEstimate::of(
            &RunConfig {
                algo: Algo::SqtTd7,
                ..RunConfig::default()
            },
            17,
            6,
        );
        assert!(td7.total() < 1_000_000_000, "{td7:?}");

        let wide_config = RunConfig {
            hidden_dim: 1_000_000_000,
            ..RunConfig::default()
        };
        let wide = MemoryEstimate::of(&wide_config, 3, 1);
        let share = wide.largest(&wide_config);
        assert_eq!(share.field, "hidden_dim");
        // At least the weights of the 10⁹ × 10⁹ middle layer.
        assert!(share.bytes >= 4 * 10u128.pow(18), "{wide:?}");

        let long_config = RunConfig {
            replay_capacity: 100_000_000_000,
            ..RunConfig::default()
        };
        let long = MemoryEstimate::of(&long_config, 3, 1);
        assert_eq!(long.largest(&long_config).field, "replay_capacity");
        assert_eq!(long.replay, 100_000_000_000 * 10 * 4);

        // Widths no machine holds saturate instead of overflowing.
        let huge = MemoryEstimate::of(
            &RunConfig {
                algo: Algo::Td7,
                hidden_dim: usize::MAX,
                zs_dim: usize::MAX,
                replay_capacity: usize::MAX,
                ..RunConfig::default()
            },
            3,
            1,
        );
        assert!(huge.total() > 10u128.pow(30), "{huge:?}");
    }
}
