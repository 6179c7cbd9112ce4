//! What the learner loop reports while it runs ([`LearnerEvent`], [`Progress`], [`LagStats`])
//! and what it returns ([`LearnerOutcome`], [`LearnerError`]).

use std::time::Duration;

use sqt_common::{EpisodeSummary, EvaluationReport};
use sqt_transport::TransportError;

use super::{LearnerTime, UpdateCpu};
use crate::checkpoint::CheckpointLoadError;
use crate::core_share::ThreadCap;
use crate::UpdateMetrics;

/// Updates between [`LearnerEvent::Metrics`] reports.
pub const METRICS_EVERY: u64 = 100;

/// Why the learner stopped early.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// An actor or the channel to it failed.
    #[error("learner: {0}")]
    Transport(#[from] TransportError),
    /// An actor reported that it failed.
    #[error("actor {actor_id} failed: {message}")]
    ActorFailed {
        /// The actor.
        actor_id: u32,
        /// Its message.
        message: String,
    },
    /// The checkpoint to resume from does not fit this run.
    #[error("cannot resume: {0}")]
    Resume(#[from] CheckpointLoadError),
}

/// Things worth showing while a run goes on.
#[derive(Clone, Debug)]
pub enum LearnerEvent<'a> {
    /// An evaluation finished.
    Evaluation(&'a EvaluationReport),
    /// A training episode finished.
    Episode(&'a EpisodeSummary),
    /// A batch failed validation and was dropped.
    Rejected {
        /// Sender.
        actor_id: u32,
        /// Why.
        reason: &'a str,
    },
    /// A remote peer's join or message was refused unread (a wrong run key, a replay).
    Refused {
        /// The actor id it claims.
        actor_id: u32,
        /// Why.
        reason: &'a str,
    },
    /// An actor (re)joined the run.
    Joined {
        /// The actor.
        actor_id: u32,
    },
    /// An actor's process is gone; the run goes on without it until it joins again.
    Left {
        /// The actor.
        actor_id: u32,
    },
    /// An actor failed; the run goes on because the transport replaces failed actors.
    ActorFailed {
        /// The actor.
        actor_id: u32,
        /// Its message.
        message: &'a str,
    },
    /// Counters, every [`PROGRESS_PERIOD`].
    Progress(&'a Progress),
    /// Every [`METRICS_EVERY`] updates: the latest update's metrics.
    Metrics {
        /// Transitions stored.
        env_steps: u64,
        /// Updates done.
        updates: u64,
        /// Policy versions between the newest broadcast and the one that collected the latest
        /// stored batch.
        policy_lag: u64,
        /// Updates per env step since training began (as [`LearnerOutcome::measured_utd`]).
        utd: Option<f64>,
        /// The latest update's metrics.
        metrics: &'a UpdateMetrics,
    },
    /// Right after [`LearnerEvent::Evaluation`]: the weights evaluations use now (TD7: the
    /// checkpoint policy), for recording a rollout. In `--sync` runs they are the ones the
    /// evaluation ran.
    EvaluatedPolicy {
        /// The evaluation.
        report: &'a EvaluationReport,
        /// Flat policy weights.
        weights: &'a [f32],
    },
    /// A checkpoint is due: the learner's whole state as a payload for
    /// [`crate::write_checkpoint`]. Taken at episode ends (every `checkpoint_every` updates)
    /// and once when the run stops.
    Checkpoint {
        /// Updates done.
        updates: u64,
        /// Transitions stored.
        env_steps: u64,
        /// The state.
        payload: &'a [u8],
    },
}

/// How often [`LearnerEvent::Progress`] is emitted.
pub const PROGRESS_PERIOD: Duration = Duration::from_secs(5);

/// Running counters of a run, for progress lines.
#[derive(Clone, Debug, Default)]
pub struct Progress {
    /// Transitions stored.
    pub env_steps: u64,
    /// Training iterations done.
    pub updates: u64,
    /// Policy broadcasts.
    pub policy_version: u64,
    /// Policy lag of the batches stored since the previous progress event.
    pub recent_lag: LagStats,
    /// Where the learner loop's time went so far.
    pub time: LearnerTime,
    /// The update phase of this process so far: its wall time, and how much of it the
    /// learner's thread was on a core (far less: other processes keep it off).
    pub update_cpu: UpdateCpu,
    /// The libtorch threads in use when other processes use the cores (`None`: the config's).
    pub thread_cap: Option<ThreadCap>,
}

/// Policy lag: the learner's policy version when a batch arrives minus the version that
/// chose its actions.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LagStats {
    /// Batches measured.
    pub batches: u64,
    /// Smallest lag.
    pub min: u64,
    /// Largest lag.
    pub max: u64,
    /// Sum of the lags.
    pub sum: u64,
}

impl LagStats {
    pub(super) fn add(&mut self, lag: u64) {
        if self.batches == 0 {
            self.min = lag;
        }
        self.batches += 1;
        self.min = self.min.min(lag);
        self.max = self.max.max(lag);
        self.sum += lag;
    }

    /// Mean lag (0 without batches).
    pub fn mean(&self) -> f64 {
        self.sum as f64 / self.batches.max(1) as f64
    }
}

/// How the run went.
#[derive(Clone, Debug, Default)]
pub struct LearnerOutcome {
    /// Transitions stored.
    pub env_steps: u64,
    /// Training iterations done.
    pub updates: u64,
    /// Policy broadcasts after the initial one.
    pub policy_version: u64,
    /// Every evaluation, in order.
    pub evaluations: Vec<EvaluationReport>,
    /// Training episodes finished.
    pub episodes: u64,
    /// Batches refused by validation.
    pub rejected_batches: u64,
    /// Whether `stop_at_return` ended the run.
    pub stopped_early: bool,
    /// Metrics of the last update.
    pub last_metrics: Option<UpdateMetrics>,
    /// Final actor weights in the exported flat layout.
    pub final_policy: Vec<f32>,
    /// Policy lag of every stored batch.
    pub policy_lag: LagStats,
    /// Actor failures the run went on after.
    pub actor_failures: u64,
    /// Whether [`super::LearnerStart::stop`] ended the run before `config.steps`.
    pub stopped_by_signal: bool,
    /// Where the learner loop's wall time went.
    pub time: LearnerTime,
    /// The env step from which training is allowed (per-step agents update after its
    /// insert): `start_steps`, or for TD7 one past the first episode end beyond it; `None` if
    /// that was never reached.
    pub train_from: Option<u64>,
    /// Set when an update gave a non-finite loss or policy weights: the run stopped there,
    /// with no final checkpoint (the last periodic one holds the last good weights), no final
    /// evaluation and no `final_policy`.
    pub diverged: Option<Divergence>,
}

/// Where and how training diverged: the first non-finite quantity the learner saw.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Divergence {
    /// The update that gave it (1-based: the count of updates done).
    pub update: u64,
    /// What was not finite: "the critic loss", "the actor loss", "the encoder loss", "the
    /// mean Q value" or "the policy weights".
    pub quantity: &'static str,
    /// Its value (NaN or ±inf; for the weights, the first bad one).
    pub value: f64,
}

impl std::fmt::Display for Divergence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let value = if self.value.is_nan() {
            "NaN".to_owned()
        } else {
            self.value.to_string()
        };
        write!(
            f,
            "diverged at update {}: {} is {value}; lower the learning rates (`critic_lr`, \
             `actor_lr`, and for TD7 `encoder_lr`)",
            self.update, self.quantity
        )
    }
}

impl LearnerOutcome {
    /// The last evaluation (the final one).
    pub fn final_evaluation(&self) -> Option<&EvaluationReport> {
        self.evaluations.last()
    }

    /// Measured updates per env step since training began (the rate limiter's target is
    /// `samples_per_insert / batch_size`); `None` before any step past start-up.
    pub fn measured_utd(&self) -> Option<f64> {
        utd_since(self.train_from, self.env_steps, self.updates)
    }

    /// The best evaluation mean.
    pub fn best_eval_return(&self) -> Option<f64> {
        self.evaluations
            .iter()
            .map(EvaluationReport::mean)
            .reduce(f64::max)
    }
}

/// Updates per env step counted from env step `train_from` (1-based) on; `None` before it.
pub(super) fn utd_since(train_from: Option<u64>, env_steps: u64, updates: u64) -> Option<f64> {
    let learning_steps = env_steps.checked_sub(train_from?.saturating_sub(1))?;
    (learning_steps > 0).then(|| updates as f64 / learning_steps as f64)
}
