//! The learner loop's checkpoint state: its counters, the evaluations so far, the agent and
//! (with `save_replay`) the replay; and where a resumed run's actor picks up ([`ResumePoint`]).

use sqt_common::probe::QProbe;
use sqt_common::{config_changes, EvaluationReport, RunConfig};

use super::evaluation::EvalRequests;
use super::{LagStats, Learner, LearnerEvent, LearnerTime};
use crate::checkpoint::{CheckpointLoadError, Checkpointable, StateReader, StateWriter};

/// The checkpoint entry that holds the run's config (TOML), so a checkpoint refuses another
/// run's config and a run directory without `config.toml` can resume with it.
pub const CONFIG_ENTRY: &str = "learner.config";

/// The checkpoint entry of the agent's update count, where [`ResumePoint`] reads it without
/// the agent.
const UPDATES_ENTRY: &str = "learner.updates";

/// Where a resumed run's actor picks up: the learner's counts at the checkpoint. The actor
/// starts episode number `episodes` (a fresh one) with `env_steps` steps already taken.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ResumePoint {
    /// Transitions stored.
    pub env_steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Updates done (`None` in checkpoints written before they were recorded here).
    pub updates: Option<u64>,
}

impl ResumePoint {
    /// The resume point of a checkpoint.
    ///
    /// # Errors
    /// If the learner's entries are missing.
    pub fn of(checkpoint: &StateReader) -> Result<Self, CheckpointLoadError> {
        Ok(ResumePoint {
            env_steps: checkpoint.u64("learner.env_steps")?,
            episodes: checkpoint.u64("learner.episodes")?,
            updates: if checkpoint.has(UPDATES_ENTRY) {
                Some(checkpoint.u64(UPDATES_ENTRY)?)
            } else {
                None
            },
        })
    }
}

/// When the run's periodic checkpoints fall due: every `checkpoint_every` updates, each taken
/// at the first episode end after (with no evaluation out).
#[derive(Clone, Copy, Debug)]
pub(super) struct RunCheckpoints {
    every: u64,
    /// Updates at which the next one is due.
    next_at: u64,
}

impl RunCheckpoints {
    pub(super) fn new(every: u64) -> Self {
        RunCheckpoints {
            every,
            next_at: every,
        }
    }

    /// Whether one is due after `updates` updates.
    fn due(&self, updates: u64) -> bool {
        updates >= self.next_at
    }

    /// One was taken (or resumed from) at `updates`: the next is due at the next multiple of
    /// `every`.
    fn taken_at(&mut self, updates: u64) {
        self.next_at = (updates / self.every + 1) * self.every;
    }
}

/// Checkpoint state of the learner loop: counters, the evaluations so far, the agent, and the
/// replay with `save_replay`. The config goes in too, so a checkpoint refuses another run's.
impl Learner<'_> {
    pub(super) fn save_state(&self) -> Vec<u8> {
        let mut w = StateWriter::new();
        w.bytes(CONFIG_ENTRY, self.config.to_toml().as_bytes());
        let o = &self.outcome;
        w.u64("learner.env_steps", o.env_steps);
        w.u64("learner.policy_version", o.policy_version);
        w.u64("learner.episodes", o.episodes);
        w.u64(UPDATES_ENTRY, self.agent.updates());
        w.u64("learner.rejected_batches", o.rejected_batches);
        w.u64("learner.actor_failures", o.actor_failures);
        let lag = &o.policy_lag;
        w.u64("learner.policy_lag.batches", lag.batches);
        w.u64("learner.policy_lag.min", lag.min);
        w.u64("learner.policy_lag.max", lag.max);
        w.u64("learner.policy_lag.sum", lag.sum);
        self.eval_requests.save(&mut w);
        w.f64s("learner.time_s", &self.clock.totals.to_secs());
        if let Some(from) = self.limiter.train_from {
            w.u64("learner.train_from", from);
        }
        w.u64("learner.evaluations", o.evaluations.len() as u64);
        for (i, e) in o.evaluations.iter().enumerate() {
            w.u64(&format!("learner.evaluation.{i}.request"), e.request);
            w.u64(
                &format!("learner.evaluation.{i}.policy_version"),
                e.policy_version,
            );
            w.u64(&format!("learner.evaluation.{i}.env_steps"), e.env_steps);
            w.f64s(&format!("learner.evaluation.{i}.returns"), &e.returns);
            let lengths: Vec<u8> = e.lengths.iter().flat_map(|l| l.to_le_bytes()).collect();
            w.bytes(&format!("learner.evaluation.{i}.lengths"), &lengths);
            if let Some(p) = &e.q_probe {
                w.f64s(&format!("learner.evaluation.{i}.q_probe"), &p.to_f64s());
            }
            if let Some(t) = e.wall_s {
                w.f64(&format!("learner.evaluation.{i}.wall_s"), t);
            }
        }
        self.agent.save_state(&mut w, self.config.save_replay);
        if self.config.save_replay {
            self.replay.save_state(&mut w, true);
        }
        w.into_bytes()
    }

    pub(super) fn load_state(&mut self, r: &StateReader) -> Result<(), CheckpointLoadError> {
        let text = String::from_utf8_lossy(r.bytes(CONFIG_ENTRY)?).into_owned();
        let saved = RunConfig::from_toml_str(&text).map_err(CheckpointLoadError::Malformed)?;
        let changed: Vec<String> = config_changes(&saved, self.config)
            .into_iter()
            .filter(|c| !c.is_resumable())
            .map(|c| c.to_string())
            .collect();
        if !changed.is_empty() {
            return Err(CheckpointLoadError::ConfigMismatch(changed));
        }
        let o = &mut self.outcome;
        o.env_steps = r.u64("learner.env_steps")?;
        o.policy_version = r.u64("learner.policy_version")?;
        o.episodes = r.u64("learner.episodes")?;
        o.rejected_batches = r.u64("learner.rejected_batches")?;
        o.actor_failures = r.u64("learner.actor_failures")?;
        o.policy_lag = LagStats {
            batches: r.u64("learner.policy_lag.batches")?,
            min: r.u64("learner.policy_lag.min")?,
            max: r.u64("learner.policy_lag.max")?,
            sum: r.u64("learner.policy_lag.sum")?,
        };
        self.eval_requests = EvalRequests::load(r)?;
        if r.has("learner.time_s") {
            self.clock.totals = LearnerTime::from_secs(r.f64s("learner.time_s")?).ok_or(
                CheckpointLoadError::Malformed(
                    "learner.time_s is not 5 non-negative seconds".into(),
                ),
            )?;
        }
        if r.has("learner.train_from") {
            self.limiter.train_from = Some(r.u64("learner.train_from")?);
        } else if r.has("learner.allow_train") && r.bool("learner.allow_train")? {
            // A checkpoint from before `train_from` was saved: TD7 with policy checkpoints
            // had begun its bursts; the start it trained from is no longer known.
            self.limiter.train_from = Some(self.random_phase.start_steps());
        }
        o.evaluations.clear();
        for i in 0..r.u64("learner.evaluations")? {
            o.evaluations.push(read_evaluation(r, i)?);
        }
        // An early stop holds only while the threshold does (a resume may raise it).
        o.stopped_early = self
            .config
            .stop_at_return
            .is_some_and(|threshold| o.evaluations.last().is_some_and(|e| e.mean() >= threshold));
        self.agent.load_state(r)?;
        if r.has("replay.len") {
            self.replay.load_state(r)?;
        }
        self.run_checkpoints.taken_at(self.agent.updates());
        self.resumed = true;
        Ok(())
    }

    /// Hands the whole state to `on_event` as a checkpoint; none once the run has diverged,
    /// so the newest checkpoint holds the last good weights.
    pub(super) fn checkpoint(&mut self, on_event: &mut dyn FnMut(&LearnerEvent<'_>)) {
        if self.outcome.diverged.is_some() {
            return;
        }
        let payload = self.save_state();
        let updates = self.agent.updates();
        self.run_checkpoints.taken_at(updates);
        on_event(&LearnerEvent::Checkpoint {
            updates,
            env_steps: self.outcome.env_steps,
            payload: &payload,
        });
    }

    /// A periodic checkpoint, if one is due: called at episode ends with no evaluation
    /// outstanding.
    pub(super) fn checkpoint_if_due(&mut self, on_event: &mut dyn FnMut(&LearnerEvent<'_>)) {
        if self.run_checkpoints.due(self.agent.updates()) && self.eval_requests.out().is_none() {
            self.checkpoint(on_event);
        }
    }
}

/// Evaluation `i` of the checkpoint.
fn read_evaluation(r: &StateReader, i: u64) -> Result<EvaluationReport, CheckpointLoadError> {
    // Checkpoints from before the probe and the evaluation times have neither.
    let probe = format!("learner.evaluation.{i}.q_probe");
    let q_probe =
        if r.has(&probe) {
            Some(QProbe::from_f64s(r.f64s(&probe)?).ok_or_else(|| {
                CheckpointLoadError::Malformed(format!("{probe} is not 6 values"))
            })?)
        } else {
            None
        };
    let wall = format!("learner.evaluation.{i}.wall_s");
    let returns = r.f64s(&format!("learner.evaluation.{i}.returns"))?.to_vec();
    Ok(EvaluationReport {
        request: r.u64(&format!("learner.evaluation.{i}.request"))?,
        policy_version: r.u64(&format!("learner.evaluation.{i}.policy_version"))?,
        env_steps: r.u64(&format!("learner.evaluation.{i}.env_steps"))?,
        lengths: evaluation_lengths(r, i, returns.len())?,
        returns,
        q_probe,
        wall_s: if r.has(&wall) {
            Some(r.f64(&wall)?)
        } else {
            None
        },
        probe_states: None,
    })
}

/// Evaluation `i`'s episode lengths (u32, little-endian), one per return; none in checkpoints
/// written before lengths were recorded.
fn evaluation_lengths(
    r: &StateReader,
    i: u64,
    returns: usize,
) -> Result<Vec<u32>, CheckpointLoadError> {
    let name = format!("learner.evaluation.{i}.lengths");
    if !r.has(&name) {
        return Ok(Vec::new());
    }
    let bytes = r.bytes(&name)?;
    if bytes.len() != 4 * returns {
        return Err(CheckpointLoadError::Malformed(format!(
            "{name} holds {} bytes, not a 4-byte length for each of {returns} returns",
            bytes.len()
        )));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect())
}
