//! [`RandomPhase`]: the run's uniform-random steps and the rule for when training starts,
//! TD3's `t < start_timesteps` or TD7's `allow_train`.

use crate::TrainStart;

/// The run's uniform-random phase. TD3 and DDPG act with the policy from step index
/// `start_steps` of the run (`sfujim/TD3`'s `t < start_timesteps`) and train from the step
/// after; the TD7 algorithms train, and act with the policy, from the end of the first episode
/// past it (TD7.py's `allow_train`). The run's steps count, not each actor's: N actors take
/// `start_steps` random steps between them, as the reference's one loop does.
#[derive(Clone, Copy, Debug)]
pub(super) struct RandomPhase {
    /// When the agent may start training ([`crate::Agent::train_start`]).
    rule: TrainStart,
    /// Uniform-random env steps before training.
    start_steps: u64,
    /// The phase has been ended ([`sqt_common::Control::EndRandomPhase`] has gone out, and
    /// goes to every actor that joins).
    ended: bool,
}

impl RandomPhase {
    pub(super) fn new(rule: TrainStart, start_steps: u64) -> Self {
        RandomPhase {
            rule,
            start_steps,
            ended: false,
        }
    }

    /// Uniform-random env steps before training.
    pub(super) fn start_steps(&self) -> u64 {
        self.start_steps
    }

    /// The insert count updates begin at, where the rule fixes it from the start: the first
    /// update follows the first policy step, as in TD3's main.py (`if t >= start_timesteps:
    /// train` after storing step t), so `start_steps` random rows and one of the policy's are
    /// in the buffer. TD7's waits for an episode end ([`Self::train_from_at_episode_end`]).
    pub(super) fn train_from_at_start(&self) -> Option<u64> {
        (self.rule == TrainStart::AtStartSteps).then_some(self.start_steps + 1)
    }

    /// TD7.py's `allow_train` at an episode end with `env_steps` stored: training is allowed
    /// from the episode after the one that takes step index `start_steps`
    /// (`t >= timesteps_before_training` at its end, t 0-based), and, without policy
    /// checkpoints, once per step from the next step on. `None` if training is already set to
    /// start (`train_from`) or the phase goes on.
    pub(super) fn train_from_at_episode_end(
        &self,
        env_steps: u64,
        train_from: Option<u64>,
    ) -> Option<u64> {
        (train_from.is_none() && env_steps > self.start_steps).then_some(env_steps + 1)
    }

    /// Whether the phase is over with `env_steps` stored and training set to start at
    /// `train_from`, and had not been ended: it is ended now, and the caller tells the actors.
    pub(super) fn end_if_over(&mut self, env_steps: u64, train_from: Option<u64>) -> bool {
        let over = match self.rule {
            TrainStart::AtStartSteps => env_steps >= self.start_steps,
            TrainStart::AfterEpisodeEnd => train_from.is_some(),
        };
        let ends_now = over && !self.ended;
        self.ended |= over;
        ends_now
    }

    /// Whether the phase has been ended.
    pub(super) fn has_ended(&self) -> bool {
        self.ended
    }
}
