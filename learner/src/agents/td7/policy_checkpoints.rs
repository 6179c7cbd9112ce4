//! TD7's policy checkpoints: the assessment state that picks the policy evaluations use.

use sqt_common::RunConfig;

/// TD7's policy checkpoints (docs/algorithms.md#policy-checkpoints). The current policy collects data
/// and is frozen while it is assessed; a candidate that survives its assessment episodes with
/// a minimum return at least the best one so far becomes the checkpoint, which is the policy
/// evaluated. Training runs in bursts of one update per collected step when an assessment ends.
#[derive(Debug)]
pub(super) struct PolicyCheckpoints {
    /// Assessment episodes after the switch (TD7 `max_eps_when_checkpointing`).
    pub(super) max_episodes_after_switch: u64,
    /// Training steps at which the switch happens (TD7 `steps_before_checkpointing`).
    pub(super) switch_at: u64,
    /// Factor on the best minimum at the switch (TD7 `reset_weight`).
    pub(super) reset_weight: f64,
    pub(super) eps_since_update: u64,
    pub(super) timesteps_since_update: u64,
    pub(super) max_eps_before_update: u64,
    pub(super) min_return: f64,
    pub(super) best_min_return: f64,
    /// The checkpoint policy (`checkpoint_encoder.f` + `checkpoint_actor`) in the flat layout:
    /// it is only ever run by the actors, so no tch copy is kept.
    pub(super) weights: Vec<f32>,
}

impl PolicyCheckpoints {
    /// TD7.py's start: short assessments, no best minimum yet, and a checkpoint copy of the
    /// initial policy (`weights`).
    pub(super) fn new(config: &RunConfig, weights: Vec<f32>) -> PolicyCheckpoints {
        PolicyCheckpoints {
            max_episodes_after_switch: config.checkpoint_max_episodes,
            switch_at: config.checkpoint_switch_updates,
            reset_weight: config.checkpoint_reset_weight,
            eps_since_update: 0,
            timesteps_since_update: 0,
            max_eps_before_update: 1,
            min_return: 1e8,
            best_min_return: -1e8,
            weights,
        }
    }

    /// The one-time switch to long assessments (inside TD7's `train_and_reset` loop), at
    /// training step `switch_at`.
    pub(super) fn switch_if_due(&mut self, training_steps: u64) {
        if training_steps == self.switch_at {
            self.best_min_return *= self.reset_weight;
            self.max_eps_before_update = self.max_episodes_after_switch;
        }
    }

    /// TD7 `train_and_reset` without the training: the updates owed, and a fresh assessment.
    pub(super) fn reset_assessment(&mut self) -> u64 {
        let owed = self.timesteps_since_update;
        self.eps_since_update = 0;
        self.timesteps_since_update = 0;
        self.min_return = 1e8;
        owed
    }
}
