//! The learner loop: receive transitions, validate and store them, train at the rate the
//! limiter allows, broadcast weights, and run the evaluation schedule. It knows the actors only
//! through [`LearnerTransport`], so the same loop serves threads and processes.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use sqt_common::probe::QProbe;
use sqt_common::{
    config_changes, derive_seed, ActorReport, Control, EpisodeSummary, EvaluationReport,
    PolicyMessage, RowLayout, RunConfig,
};
use sqt_transport::{Incoming, LearnerTransport, Lent, LentBatch, PeerWait, TransportError};

use crate::checkpoint::{CheckpointLoadError, Checkpointable, StateReader, StateWriter};
use crate::core_share::{CoreShare, ThreadCap};
use crate::{Agent, ReplayBuffer, RowCheck, UpdateMetrics};

const REPLAY_SEED_STREAM: u64 = 0x5e91a;

/// Updates between [`LearnerEvent::Metrics`] reports.
pub const METRICS_EVERY: u64 = 100;

/// The actor that runs evaluations.
const EVAL_ACTOR: u32 = 0;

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

/// Where a resumed run's actor picks up: the learner's counts at the checkpoint. The actor
/// starts episode number `episodes` (a fresh one) with `env_steps` steps already taken.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ResumePoint {
    /// Transitions stored.
    pub env_steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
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
        })
    }
}

/// How often [`LearnerEvent::Progress`] is emitted.
pub const PROGRESS_PERIOD: Duration = Duration::from_secs(5);

/// How often the learner tells its actors it is alive while they may be waiting on it (an
/// actor holding no credits while the others hold the ratio's, or every actor during an
/// episode-end training burst), so none gives up on a busy learner.
const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);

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

/// Wall and on-core time of the learner thread's updates (this process only, not kept in
/// checkpoints).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateCpu {
    /// Wall time in the update phase.
    pub wall: Duration,
    /// The learner thread's CPU time in it.
    pub on_cpu: Duration,
}

/// The calling thread's CPU time.
fn thread_cpu_time() -> Duration {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given.
    let ok = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) } == 0;
    if ok {
        Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
    } else {
        Duration::ZERO
    }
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
    fn add(&mut self, lag: u64) {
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

/// Wall time of the learner loop by what it was doing, so a run shows whether the learner
/// is starved (`waiting`) or busy, and with what. Every moment of the loop is in exactly one
/// phase; the totals cover the loop from the first broadcast to the final checkpoint, and a
/// resumed run adds its time to the checkpoint's.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LearnerTime {
    /// Blocked in the transport, waiting for transitions or reports (rate limiter: the
    /// actors have not sent what the ratio needs yet).
    pub waiting: Duration,
    /// Taking queued messages, validating batches and storing their rows.
    pub ingest: Duration,
    /// Training iterations.
    pub update: Duration,
    /// Exporting and broadcasting policy weights.
    pub publish: Duration,
    /// Everything else: credits, evaluation requests and reports, events (recording,
    /// progress, checkpoints).
    pub other: Duration,
}

impl LearnerTime {
    /// Every phase together: the learner loop's wall-clock time.
    pub fn total(&self) -> Duration {
        self.waiting + self.ingest + self.update + self.publish + self.other
    }

    /// Seconds per phase, in field order (a checkpoint's `learner.time_s`).
    fn to_secs(self) -> [f64; 5] {
        [
            self.waiting,
            self.ingest,
            self.update,
            self.publish,
            self.other,
        ]
        .map(|d| d.as_secs_f64())
    }

    /// The inverse of [`LearnerTime::to_secs`]; `None` unless 5 finite non-negative values.
    fn from_secs(secs: &[f64]) -> Option<Self> {
        let d: Vec<Duration> = secs
            .iter()
            .map(|&s| Duration::try_from_secs_f64(s).ok())
            .collect::<Option<_>>()?;
        let [waiting, ingest, update, publish, other] = d.try_into().ok()?;
        Some(LearnerTime {
            waiting,
            ingest,
            update,
            publish,
            other,
        })
    }
}

/// A phase of [`LearnerTime`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Waiting,
    Ingest,
    Update,
    Publish,
    Other,
}

/// Charges wall time to the phase the loop is in, and the thread's CPU time to the updates.
#[derive(Debug)]
struct PhaseClock {
    phase: Phase,
    since: Instant,
    totals: LearnerTime,
    /// The thread's CPU time when the current update phase began.
    update_cpu_since: Duration,
    update_cpu: UpdateCpu,
}

impl PhaseClock {
    fn new() -> Self {
        PhaseClock {
            phase: Phase::Other,
            since: Instant::now(),
            totals: LearnerTime::default(),
            update_cpu_since: Duration::ZERO,
            update_cpu: UpdateCpu::default(),
        }
    }

    /// Charges the time since the last switch to the current phase and enters `phase`;
    /// returns the phase left, so a section can switch back to it.
    fn switch(&mut self, phase: Phase) -> Phase {
        let now = Instant::now();
        let spent = now - self.since;
        let t = &mut self.totals;
        *match self.phase {
            Phase::Waiting => &mut t.waiting,
            Phase::Ingest => &mut t.ingest,
            Phase::Update => &mut t.update,
            Phase::Publish => &mut t.publish,
            Phase::Other => &mut t.other,
        } += spent;
        self.since = now;
        if self.phase == Phase::Update {
            self.update_cpu.wall += spent;
            self.update_cpu.on_cpu += thread_cpu_time().saturating_sub(self.update_cpu_since);
        }
        if phase == Phase::Update {
            self.update_cpu_since = thread_cpu_time();
        }
        std::mem::replace(&mut self.phase, phase)
    }

    /// The totals so far, the current phase's time included.
    fn totals(&mut self) -> LearnerTime {
        let phase = self.phase;
        self.switch(phase);
        self.totals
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
    /// Whether [`LearnerStart::stop`] ended the run before `config.steps`.
    pub stopped_by_signal: bool,
    /// Where the learner loop's wall time went.
    pub time: LearnerTime,
    /// The env step from which training is allowed (per-step agents update after its
    /// insert): `start_steps`, or for TD7 one past the first episode end beyond it; `None` if
    /// that was never reached.
    pub train_from: Option<u64>,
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
fn utd_since(train_from: Option<u64>, env_steps: u64, updates: u64) -> Option<f64> {
    let learning_steps = env_steps.checked_sub(train_from?.saturating_sub(1))?;
    (learning_steps > 0).then(|| updates as f64 / learning_steps as f64)
}

/// Samples-per-insert rate limiting (Reverb's `SampleToInsertRatio`). From `train_from`
/// inserts on, updates × batch_size follows `samples_per_insert` × inserts: actors may run ahead of
/// the ratio by one message's worth of rows (`slack_inserts`), the learner by `tolerance`
/// (relative). So the measured ratio stays within [1 − slack/inserts, 1 + tolerance] of the
/// target whichever side is faster, instead of settling at the slow side's edge of a ±band.
#[derive(Clone, Copy, Debug)]
struct RateLimiter {
    /// The insert count at which updates begin: `start_steps`, or for the TD7 algorithms one
    /// past the first episode end beyond `start_steps` (TD7.py's `allow_train`). `None` while
    /// that episode end is awaited.
    train_from: Option<u64>,
    /// Inserts allowed while `train_from` is unknown: the random steps and one episode per
    /// actor, so that whichever way the credits are shared one actor can end its episode
    /// (otherwise the actors would wait for updates and the learner for an episode end).
    warmup_inserts: u64,
    updates_per_insert: f64,
    tolerance: f64,
    slack_inserts: u64,
}

impl RateLimiter {
    fn new(config: &RunConfig, train_from: Option<u64>, warmup_inserts: u64) -> Self {
        RateLimiter {
            train_from,
            warmup_inserts,
            updates_per_insert: config.samples_per_insert / config.batch_size as f64,
            tolerance: config.rate_tolerance,
            slack_inserts: config.transitions_per_batch as u64,
        }
    }

    /// Inserts the actors may have made when `updates` updates are done.
    fn allowed_inserts(&self, updates: u64) -> u64 {
        let Some(train_from) = self.train_from else {
            return self.warmup_inserts + self.slack_inserts;
        };
        let paid_for = (updates as f64 / self.updates_per_insert).ceil() as u64;
        train_from + paid_for + self.slack_inserts
    }

    /// Credits to hand out now of the `extra` the ratio allows beyond those granted: none
    /// until half a message's worth has gathered, unless the actors hold none (`outstanding`)
    /// or the run's `last` steps are due. Each grant wakes an actor process, and on a small
    /// machine a wake-up per update (the credits one update frees) costs the learner's threads
    /// far more than the step it pays for; the actors stay between half and a whole message
    /// ahead of the ratio, so the learner does not wait for them.
    fn grant_now(&self, extra: u64, outstanding: u64, last: bool) -> u64 {
        let quantum = (self.slack_inserts / 2).max(1);
        if extra >= quantum || outstanding == 0 || last {
            extra
        } else {
            0
        }
    }

    /// Whether one more update keeps the ratio once `inserts` transitions are stored.
    fn may_update(&self, updates: u64, inserts: u64) -> bool {
        self.train_from.is_some_and(|from| {
            inserts >= from
                && ((updates + 1) as f64)
                    <= (inserts - from + 1) as f64
                        * self.updates_per_insert
                        * (1.0 + self.tolerance)
        })
    }

    /// Whether the step that brought the inserts to `inserts` is followed by an update
    /// (step-locked runs).
    fn trains_after(&self, inserts: u64) -> bool {
        self.train_from.is_some_and(|from| inserts >= from)
    }
}

/// Runs the learner until `config.steps` transitions are stored and the final evaluation is in,
/// or until an evaluation reaches `config.stop_at_return`.
///
/// With `config.sync` the run is step-locked: the actor gets one credit at a time, each step is
/// followed by exactly one update (after `start_steps`) and each credit names the policy version
/// the actor must use, so the whole run is a deterministic function of the seed.
///
/// # Errors
/// [`LearnerError`] if an actor fails or disappears before the run is complete.
pub fn run_learner<T: LearnerTransport>(
    transport: &mut T,
    agent: &mut dyn Agent,
    config: &RunConfig,
    start_steps: u64,
    episode_limit: u64,
    on_event: &mut dyn FnMut(&LearnerEvent<'_>),
) -> Result<LearnerOutcome, LearnerError> {
    run_learner_from(
        transport,
        agent,
        config,
        start_steps,
        episode_limit,
        LearnerStart::default(),
        on_event,
    )
}

/// Where [`run_learner_from`] starts and what may end it early.
#[derive(Clone, Copy, Debug, Default)]
pub struct LearnerStart<'a> {
    /// The checkpoint to resume from.
    pub checkpoint: Option<&'a StateReader>,
    /// Set (by a signal handler) to stop at the next safe point: between updates, before the
    /// next credit (step-locked runs: at the next episode end). The run then ends with its final checkpoint and no final evaluation, and
    /// [`LearnerOutcome::stopped_by_signal`] is set.
    pub stop: Option<&'a AtomicBool>,
}

/// [`run_learner`], resuming from `start.checkpoint` if one is given: agent, counters, evaluations so
/// far and (if it holds one) the replay come back as they were; the step-0 evaluation is not
/// repeated. The actors must start at [`ResumePoint::of`] the same checkpoint. A `--sync` run
/// resumed from a checkpoint with its replay continues exactly as if it had not stopped
/// (with `policy_every` = 1, the default: the resumed actor gets the agent's current weights).
///
/// # Errors
/// [`LearnerError::Resume`] if the checkpoint does not fit `config` or `agent`; otherwise as
/// [`run_learner`].
pub fn run_learner_from<T: LearnerTransport>(
    transport: &mut T,
    agent: &mut dyn Agent,
    config: &RunConfig,
    start_steps: u64,
    episode_limit: u64,
    start: LearnerStart<'_>,
    on_event: &mut dyn FnMut(&LearnerEvent<'_>),
) -> Result<LearnerOutcome, LearnerError> {
    let layout = agent.policy_layout();
    let rows = RowLayout {
        obs_dim: layout.obs_dim(),
        act_dim: layout.act_dim(),
    };
    let mut learner = Learner {
        replay: ReplayBuffer::new(
            rows.obs_dim,
            rows.act_dim,
            config.replay_capacity,
            derive_seed(config.seed, &[REPLAY_SEED_STREAM]),
        ),
        layout_hash: layout.layout_hash(),
        rows,
        row_check: RowCheck::new(rows),
        limiter: RateLimiter::new(
            config,
            (!config.algo.is_td7()).then_some(start_steps),
            start_steps + transport.num_actors() as u64 * episode_limit,
        ),
        start_steps,
        outcome: LearnerOutcome::default(),
        next_request: 0,
        pending_eval: None,
        episodic: agent.trains_at_episode_ends(),
        episode_limit,
        next_checkpoint_at: config.checkpoint_every,
        resumed: false,
        policy_lag: 0,
        actors: vec![ActorCredits::default(); transport.num_actors()],
        recent_lag: LagStats::default(),
        last_progress: Instant::now(),
        last_heartbeat: Instant::now(),
        random_phase_ended: false,
        clock: PhaseClock::new(),
        core_share: (!config.sync)
            .then(|| CoreShare::new(i32::try_from(config.torch_threads).unwrap_or(i32::MAX))),
        stop: start.stop,
        config,
        agent,
    };
    if let Some(c) = start.checkpoint {
        learner.load_state(c)?;
    }
    learner.publish(transport);
    let result = if config.sync {
        learner.run_sync(transport, on_event)
    } else {
        learner.run_async(transport, on_event)
    };
    for id in 0..transport.num_actors() as u32 {
        let _ = transport.send_control(id, Control::Stop);
    }
    result?;
    learner.checkpoint(on_event);
    learner.outcome.updates = learner.agent.updates();
    learner.outcome.final_policy = learner.agent.policy_weights();
    learner.outcome.time = learner.clock.totals();
    learner.outcome.train_from = learner.limiter.train_from;
    Ok(learner.outcome)
}

struct Learner<'a> {
    /// Caps libtorch's threads while other processes use the cores (free-running only).
    core_share: Option<CoreShare>,
    agent: &'a mut dyn Agent,
    config: &'a RunConfig,
    replay: ReplayBuffer,
    rows: RowLayout,
    row_check: RowCheck,
    layout_hash: u64,
    limiter: RateLimiter,
    outcome: LearnerOutcome,
    next_request: u64,
    /// The evaluation asked for and not yet reported.
    pending_eval: Option<Control>,
    /// The agent trains in bursts at episode ends (TD7 checkpoints), not per step.
    episodic: bool,
    /// Uniform-random env steps before training.
    start_steps: u64,
    /// Longest episode of the task: the credits of one episode in episodic mode.
    episode_limit: u64,
    /// Updates at which the next periodic checkpoint is due (taken at the next episode end).
    next_checkpoint_at: u64,
    /// Started from a checkpoint: the step-0 evaluation is already in `outcome`.
    resumed: bool,
    /// Policy lag of the latest stored batch.
    policy_lag: u64,
    /// Credit book-keeping per actor.
    actors: Vec<ActorCredits>,
    /// Lag since the last progress event.
    recent_lag: LagStats,
    last_progress: Instant,
    last_heartbeat: Instant,
    /// [`Control::EndRandomPhase`] has gone out (and goes to every actor that joins).
    random_phase_ended: bool,
    /// Where the loop's time goes.
    clock: PhaseClock,
    /// Set when the run must stop at the next safe point.
    stop: Option<&'a AtomicBool>,
}

/// What [`Learner::receive`] took.
enum Taken {
    /// A batch, already validated and stored (or refused).
    Batch {
        /// Rows stored (0: refused).
        stored: u64,
        /// Whether its last row ended an episode.
        ended: bool,
        /// Transitions stored before it.
        before: u64,
    },
    /// Any other message.
    Message(Incoming),
}

/// What the learner knows about one actor's credits.
#[derive(Clone, Copy, Debug, Default)]
struct ActorCredits {
    /// The actor said it listens (commands sent before are lost).
    joined: bool,
    /// Credits granted and not yet used by a batch that arrived.
    outstanding: u64,
}

/// Checkpoint state of the learner loop: counters, the evaluations so far, the agent, and the
/// replay with `save_replay`. The config goes in too, so a checkpoint refuses another run's.
impl Learner<'_> {
    fn save_state(&self) -> Vec<u8> {
        let mut w = StateWriter::new();
        w.bytes("learner.config", self.config.to_toml().as_bytes());
        let o = &self.outcome;
        w.u64("learner.env_steps", o.env_steps);
        w.u64("learner.policy_version", o.policy_version);
        w.u64("learner.episodes", o.episodes);
        w.u64("learner.rejected_batches", o.rejected_batches);
        w.u64("learner.actor_failures", o.actor_failures);
        let lag = &o.policy_lag;
        w.u64("learner.policy_lag.batches", lag.batches);
        w.u64("learner.policy_lag.min", lag.min);
        w.u64("learner.policy_lag.max", lag.max);
        w.u64("learner.policy_lag.sum", lag.sum);
        w.u64("learner.next_request", self.next_request);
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

    fn load_state(&mut self, r: &StateReader) -> Result<(), CheckpointLoadError> {
        let text = String::from_utf8_lossy(r.bytes("learner.config")?).into_owned();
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
        self.next_request = r.u64("learner.next_request")?;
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
            self.limiter.train_from = Some(self.start_steps);
        }
        o.evaluations.clear();
        for i in 0..r.u64("learner.evaluations")? {
            // Checkpoints from before the probe and the evaluation times have neither.
            let probe = format!("learner.evaluation.{i}.q_probe");
            let q_probe = if r.has(&probe) {
                Some(QProbe::from_f64s(r.f64s(&probe)?).ok_or_else(|| {
                    CheckpointLoadError::Malformed(format!("{probe} is not 6 values"))
                })?)
            } else {
                None
            };
            let wall = format!("learner.evaluation.{i}.wall_s");
            o.evaluations.push(EvaluationReport {
                request: r.u64(&format!("learner.evaluation.{i}.request"))?,
                policy_version: r.u64(&format!("learner.evaluation.{i}.policy_version"))?,
                env_steps: r.u64(&format!("learner.evaluation.{i}.env_steps"))?,
                returns: r.f64s(&format!("learner.evaluation.{i}.returns"))?.to_vec(),
                q_probe,
                wall_s: if r.has(&wall) {
                    Some(r.f64(&wall)?)
                } else {
                    None
                },
                probe_states: None,
            });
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
        let every = self.config.checkpoint_every;
        self.next_checkpoint_at = (self.agent.updates() / every + 1) * every;
        self.resumed = true;
        Ok(())
    }

    /// Hands the whole state to `on_event` as a checkpoint.
    fn checkpoint(&mut self, on_event: &mut dyn FnMut(&LearnerEvent<'_>)) {
        let payload = self.save_state();
        let updates = self.agent.updates();
        let every = self.config.checkpoint_every;
        self.next_checkpoint_at = (updates / every + 1) * every;
        on_event(&LearnerEvent::Checkpoint {
            updates,
            env_steps: self.outcome.env_steps,
            payload: &payload,
        });
    }

    /// A periodic checkpoint, if one is due: called at episode ends with no evaluation
    /// outstanding.
    fn checkpoint_if_due(&mut self, on_event: &mut dyn FnMut(&LearnerEvent<'_>)) {
        if self.agent.updates() >= self.next_checkpoint_at && self.pending_eval.is_none() {
            self.checkpoint(on_event);
        }
    }
}

impl Learner<'_> {
    /// Whether the stop flag is set; records it in the outcome.
    fn stop_requested(&mut self) -> bool {
        if self.stop.is_some_and(|s| s.load(Ordering::SeqCst)) {
            self.outcome.stopped_by_signal = true;
        }
        self.outcome.stopped_by_signal
    }

    fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.config.peer_timeout_s)
    }

    fn publish<T: LearnerTransport>(&mut self, transport: &mut T) {
        let was = self.clock.switch(Phase::Publish);
        let weights = self.agent.policy_weights();
        transport.publish_policy(PolicyMessage {
            version: self.outcome.policy_version,
            learner_step: self.agent.updates(),
            layout_hash: self.layout_hash,
            weights: weights.into(),
            eval_weights: self.agent.eval_policy_weights().map(Into::into),
        });
        self.clock.switch(was);
    }

    /// Ends the run's uniform-random phase once it is over, for every actor: TD3 and DDPG act
    /// with the policy from step index `start_steps` of the run (`sfujim/TD3`'s
    /// `t < start_timesteps`), the TD7 algorithms from the end of the first episode past it
    /// (TD7.py's `allow_train`). The run's steps count, not each actor's: N actors take
    /// `start_steps` random steps between them, as the reference's one loop does.
    fn end_random_phase_if_due<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
    ) -> Result<(), LearnerError> {
        let over = if self.config.algo.is_td7() {
            self.limiter.train_from.is_some()
        } else {
            self.outcome.env_steps >= self.start_steps
        };
        if over && !self.random_phase_ended {
            self.random_phase_ended = true;
            // To every actor, joined or not yet seen to join (a resumed run's, whose join is
            // still queued, must have it before its first credit); one that joins later gets
            // it again then.
            for id in 0..transport.num_actors() as u32 {
                transport.send_control(id, Control::EndRandomPhase)?;
            }
        }
        Ok(())
    }

    /// A heartbeat to every actor if [`HEARTBEAT_PERIOD`] has passed since the last one.
    fn heartbeat_if_due<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
    ) -> Result<(), LearnerError> {
        if self.last_heartbeat.elapsed() >= HEARTBEAT_PERIOD {
            for id in 0..transport.num_actors() as u32 {
                transport.send_control(id, Control::Heartbeat)?;
            }
            self.last_heartbeat = Instant::now();
        }
        Ok(())
    }

    /// `n` training iterations in a row (an episode-end burst), then one broadcast. A burst
    /// can outlast the actors' patience (20 episodes of 1,000 steps at 40 updates/s is 500 s),
    /// so they hear a heartbeat every second.
    fn train_burst<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        n: u64,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        if n == 0 {
            return Ok(());
        }
        for _ in 0..n {
            self.update();
            self.report_metrics(on_event);
            self.heartbeat_if_due(transport)?;
        }
        self.outcome.policy_version += 1;
        self.publish(transport);
        Ok(())
    }

    /// Credits for one actor. Episodic agents get one episode's worth at a time, dropped at the
    /// episode's end, and the version of the policy trained after the previous one.
    fn credits(&self, steps: u64) -> Control {
        Control::Credits {
            steps,
            min_policy_version: if self.config.sync || self.episodic {
                self.outcome.policy_version
            } else {
                0
            },
            episode_bound: self.episodic,
        }
    }

    /// One training iteration, and a broadcast every `policy_every` of them.
    fn report_metrics(&self, on_event: &mut dyn FnMut(&LearnerEvent<'_>)) {
        let updates = self.agent.updates();
        if let (Some(metrics), true) = (
            &self.outcome.last_metrics,
            updates.is_multiple_of(METRICS_EVERY),
        ) {
            on_event(&LearnerEvent::Metrics {
                env_steps: self.outcome.env_steps,
                updates,
                policy_lag: self.policy_lag,
                utd: utd_since(self.limiter.train_from, self.outcome.env_steps, updates),
                metrics,
            });
        }
    }

    /// One training iteration.
    fn update(&mut self) {
        let was = self.clock.switch(Phase::Update);
        self.outcome.last_metrics = Some(self.agent.train(&mut self.replay));
        self.clock.switch(was);
    }

    fn train<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) {
        if self.replay.is_empty() {
            // Resumed without its replay: nothing to learn from until new rows arrive.
            return;
        }
        self.update();
        self.report_metrics(on_event);
        if self
            .agent
            .updates()
            .is_multiple_of(self.config.policy_every)
        {
            self.outcome.policy_version += 1;
            self.publish(transport);
        }
    }

    fn request_evaluation<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
    ) -> Result<(), LearnerError> {
        let request = self.next_request;
        self.next_request += 1;
        self.pending_eval = Some(Control::Evaluate {
            request,
            min_policy_version: self.outcome.policy_version,
            env_steps: self.outcome.env_steps,
        });
        self.send_pending_evaluation(transport)
    }

    /// Sends the outstanding evaluation request to the evaluating actor if it listens (it is
    /// sent again when that actor (re)joins).
    fn send_pending_evaluation<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
    ) -> Result<(), LearnerError> {
        match self.pending_eval {
            Some(request) if self.actors[EVAL_ACTOR as usize].joined => {
                transport.send_control(EVAL_ACTOR, request)?;
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// Transport-level messages: joins and unreadable batches. Returns the message back if it
    /// is a batch or a report.
    fn transport_message<T: LearnerTransport>(
        &mut self,
        m: Incoming,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<Option<Incoming>, LearnerError> {
        match m {
            Incoming::Joined { actor_id } => {
                if let Some(a) = self.actors.get_mut(actor_id as usize) {
                    *a = ActorCredits {
                        joined: true,
                        outstanding: 0,
                    };
                    on_event(&LearnerEvent::Joined { actor_id });
                    if self.random_phase_ended {
                        transport.send_control(actor_id, Control::EndRandomPhase)?;
                    }
                    if actor_id == EVAL_ACTOR {
                        self.send_pending_evaluation(transport)?;
                    }
                    if self.episodic && !self.config.sync {
                        self.grant_episode(transport, actor_id)?;
                    }
                }
                Ok(None)
            }
            Incoming::Left { actor_id } => {
                if let Some(a) = self.actors.get_mut(actor_id as usize) {
                    *a = ActorCredits::default();
                    on_event(&LearnerEvent::Left { actor_id });
                }
                Ok(None)
            }
            Incoming::Malformed {
                actor_id,
                rows,
                reason,
            } => {
                self.use_credits(actor_id, rows);
                self.outcome.rejected_batches += 1;
                on_event(&LearnerEvent::Rejected {
                    actor_id,
                    reason: &reason,
                });
                Ok(None)
            }
            other => Ok(Some(other)),
        }
    }

    fn use_credits(&mut self, actor_id: u32, rows: u64) {
        if let Some(a) = self.actors.get_mut(actor_id as usize) {
            a.outstanding = a.outstanding.saturating_sub(rows);
        }
    }

    /// One episode's credits for `actor_id` (episodic agents in async runs).
    fn grant_episode<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        actor_id: u32,
    ) -> Result<(), LearnerError> {
        let left = self.config.steps.saturating_sub(self.outcome.env_steps);
        let steps = self.episode_limit.min(left);
        if let Some(a) = self.actors.get_mut(actor_id as usize).filter(|_| steps > 0) {
            a.outstanding += steps;
            transport.send_control(actor_id, self.credits(steps))?;
        }
        Ok(())
    }

    /// Emits a progress event if one is due.
    fn progress(&mut self, on_event: &mut dyn FnMut(&LearnerEvent<'_>)) {
        if self.last_progress.elapsed() < PROGRESS_PERIOD {
            return;
        }
        self.last_progress = Instant::now();
        if let Some(c) = self.core_share.as_mut() {
            c.sample();
        }
        let progress = Progress {
            env_steps: self.outcome.env_steps,
            updates: self.agent.updates(),
            policy_version: self.outcome.policy_version,
            recent_lag: std::mem::take(&mut self.recent_lag),
            time: self.clock.totals(),
            update_cpu: self.clock.update_cpu,
            thread_cap: self.core_share.as_ref().and_then(|c| c.state),
        };
        on_event(&LearnerEvent::Progress(&progress));
    }

    /// Stores the batch's rows if every row passes validation, otherwise drops it whole;
    /// returns the rows stored and whether the last one ended an episode.
    fn insert(
        &mut self,
        batch: LentBatch<'_>,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> (u64, bool) {
        let h = &batch.header;
        let row_len = self.rows.row_len();
        self.use_credits(h.actor_id, (batch.rows.len() / row_len) as u64);
        let reason =
            if h.obs_dim as usize != self.rows.obs_dim || h.act_dim as usize != self.rows.act_dim {
                Some(format!(
                    "dimension mismatch: batch has {} obs / {} act, the learner's env has {} / {}",
                    h.obs_dim, h.act_dim, self.rows.obs_dim, self.rows.act_dim
                ))
            } else if !batch.rows.len().is_multiple_of(row_len) {
                Some(format!(
                    "{} floats is not a whole number of {row_len}-float rows",
                    batch.rows.len()
                ))
            } else {
                self.row_check.check(batch.rows)
            };
        if let Some(reason) = reason {
            self.outcome.rejected_batches += 1;
            on_event(&LearnerEvent::Rejected {
                actor_id: h.actor_id,
                reason: &reason,
            });
            return (0, false);
        }
        self.replay.push_rows(batch.rows);
        let lag = self.outcome.policy_version.saturating_sub(h.policy_version);
        self.policy_lag = lag;
        self.outcome.policy_lag.add(lag);
        self.recent_lag.add(lag);
        let n = (batch.rows.len() / row_len) as u64;
        self.outcome.env_steps += n;
        let ended = batch.rows.chunks_exact(row_len).last().is_some_and(|row| {
            row[self.rows.terminated()] == 1.0 || row[self.rows.truncated()] == 1.0
        });
        (n, ended)
    }

    /// Handles an actor report; returns true when it is the evaluation being waited for. An
    /// episode end runs an episodic agent's training burst.
    fn report<T: LearnerTransport>(
        &mut self,
        report: ActorReport,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<bool, LearnerError> {
        match report {
            ActorReport::Episode(e) => {
                self.outcome.episodes += 1;
                on_event(&LearnerEvent::Episode(&e));
                if self.episodic && self.limiter.train_from.is_some() {
                    let owed = self
                        .agent
                        .end_episode(u64::from(e.length), e.episode_return);
                    self.train_burst(transport, owed, on_event)?;
                }
                // TD7.py: training is allowed from the episode after the one that takes step
                // index `start_steps` (`t >= timesteps_before_training` at its end, t 0-based),
                // the same episode end at which the actors leave the random phase. Without
                // policy checkpoints it trains once per step from the next step on.
                if self.limiter.train_from.is_none() && self.outcome.env_steps > self.start_steps {
                    self.limiter.train_from = Some(self.outcome.env_steps + 1);
                    // Before the credits of the next episode below: it is the policy's.
                    self.end_random_phase_if_due(transport)?;
                }
                if self.episodic {
                    if let Some(a) = self.actors.get_mut(e.actor_id as usize) {
                        // Its episode is over: the credits it had left are void.
                        a.outstanding = 0;
                    }
                    if !self.config.sync && self.outcome.env_steps < self.config.steps {
                        self.grant_episode(transport, e.actor_id)?;
                    }
                }
                Ok(false)
            }
            ActorReport::Evaluation(mut e) => {
                // The critic's estimate on the states the evaluation visited; the states
                // themselves are not kept.
                if let Some(states) = e.probe_states.take() {
                    let q = self.agent.critic_values(&states.obs, &states.actions);
                    e.q_probe = QProbe::from_critic(&states, &q);
                }
                e.wall_s = Some(self.clock.totals().total().as_secs_f64());
                let answered = matches!(
                    self.pending_eval,
                    Some(Control::Evaluate { request, .. }) if request == e.request
                );
                if answered {
                    self.pending_eval = None;
                }
                on_event(&LearnerEvent::Evaluation(&e));
                let weights = self
                    .agent
                    .eval_policy_weights()
                    .unwrap_or_else(|| self.agent.policy_weights());
                on_event(&LearnerEvent::EvaluatedPolicy {
                    report: &e,
                    weights: &weights,
                });
                if self.config.stop_at_return.is_some_and(|r| e.mean() >= r) {
                    self.outcome.stopped_early = true;
                }
                self.outcome.evaluations.push(e);
                Ok(answered)
            }
            ActorReport::Failed { actor_id, message } if transport.actors_restart() => {
                self.outcome.actor_failures += 1;
                on_event(&LearnerEvent::ActorFailed {
                    actor_id,
                    message: &message,
                });
                if let Some(a) = self.actors.get_mut(actor_id as usize) {
                    *a = ActorCredits::default();
                }
                Ok(false)
            }
            ActorReport::Failed { actor_id, message } => {
                Err(LearnerError::ActorFailed { actor_id, message })
            }
        }
    }

    /// Waits for the outstanding evaluation, storing whatever else arrives meanwhile.
    fn await_evaluation<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        while self.pending_eval.is_some() {
            let Some(m) = self.receive_patiently(transport, on_event)? else {
                return Err(TransportError::Timeout {
                    what: "an evaluation report",
                    peer: format!("actor {EVAL_ACTOR}"),
                    waited: self.timeout(),
                }
                .into());
            };
            if let Taken::Message(m) = m {
                if let Some(Incoming::Report(r)) = self.transport_message(m, transport, on_event)? {
                    self.report(r, transport, on_event)?;
                }
            }
            self.progress(on_event);
        }
        Ok(())
    }

    fn eval_due(&self, before: u64) -> bool {
        let every = self.config.eval_every;
        self.outcome.env_steps / every > before / every
            || self.outcome.env_steps >= self.config.steps
    }

    fn run_sync<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        if !self.resumed {
            self.request_evaluation(transport)?;
            self.await_evaluation(transport, on_event)?;
        }
        while self.outcome.env_steps < self.config.steps && !self.outcome.stopped_early {
            self.end_random_phase_if_due(transport)?;
            transport.send_control(0, self.credits(1))?;
            let before = self.outcome.env_steps;
            let episodes_before = self.outcome.episodes;
            let mut episode_ended = false;
            // The actor flushes its row before asking for more, and reports an episode end
            // right after its last row: take messages until this step's row (and, if it ended
            // an episode, its report) is in, so nothing races the next credit.
            while self.outcome.env_steps == before
                || (episode_ended && self.outcome.episodes == episodes_before)
            {
                let Some(m) = self.receive_patiently(transport, on_event)? else {
                    return Err(TransportError::Timeout {
                        what: "a transition",
                        peer: "actor 0".into(),
                        waited: self.timeout(),
                    }
                    .into());
                };
                match m {
                    Taken::Batch { stored, ended, .. } => {
                        episode_ended |= ended;
                        if stored == 0 {
                            // A refused row still used the credit.
                            transport.send_control(0, self.credits(1))?;
                        }
                    }
                    Taken::Message(m) => {
                        let unreadable = matches!(m, Incoming::Malformed { .. });
                        match self.transport_message(m, transport, on_event)? {
                            Some(Incoming::Report(r)) => {
                                self.report(r, transport, on_event)?;
                            }
                            _ if unreadable => transport.send_control(0, self.credits(1))?,
                            _ => {}
                        }
                    }
                }
            }
            if !self.episodic && self.limiter.trains_after(self.outcome.env_steps) {
                self.train(transport, on_event);
            }
            if self.eval_due(before) {
                self.request_evaluation(transport)?;
                self.await_evaluation(transport, on_event)?;
            }
            if episode_ended && self.outcome.env_steps < self.config.steps {
                self.checkpoint_if_due(on_event);
                // Step-locked runs stop at an episode end, where a periodic checkpoint would be
                // taken, so the resumed run continues exactly as an uninterrupted one.
                if self.stop_requested() {
                    break;
                }
            }
            self.progress(on_event);
        }
        Ok(())
    }

    fn run_async<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        if !self.resumed {
            self.request_evaluation(transport)?;
        }
        while self.outcome.env_steps < self.config.steps
            && !self.outcome.stopped_early
            && !self.stop_requested()
        {
            // Episodic agents: one episode at a time per actor, granted when it joins and
            // when its previous episode (and the burst after it) is over.
            self.end_random_phase_if_due(transport)?;
            if !self.episodic {
                self.grant_ratio_credits(transport)?;
            }
            self.heartbeat_if_due(transport)?;
            // Take everything queued, then train if the ratio allows, else wait for data.
            let mut progressed = false;
            let episodes_before = self.outcome.episodes;
            while let Some(m) = self.receive(transport, None, on_event)? {
                progressed = true;
                self.take(m, transport, on_event)?;
            }
            if self.outcome.episodes > episodes_before {
                self.checkpoint_if_due(on_event);
            }
            self.progress(on_event);
            if !self.replay.is_empty()
                && !self.episodic
                && self
                    .limiter
                    .may_update(self.agent.updates(), self.outcome.env_steps)
            {
                self.train(transport, on_event);
            } else if !progressed {
                let Some(m) = self.receive_patiently(transport, on_event)? else {
                    return Err(TransportError::Timeout {
                        what: "transitions",
                        peer: "actors".into(),
                        waited: self.timeout(),
                    }
                    .into());
                };
                self.take(m, transport, on_event)?;
            }
        }
        if !self.outcome.stopped_early && !self.outcome.stopped_by_signal {
            self.await_evaluation(transport, on_event)?;
            if !self.outcome.stopped_early {
                self.request_evaluation(transport)?;
                self.await_evaluation(transport, on_event)?;
            }
        }
        Ok(())
    }

    /// Credits up to what the limiter allows for the updates done, shared out evenly among the
    /// actors that listen; credits of an actor that failed or restarted are re-issued.
    fn grant_ratio_credits<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
    ) -> Result<(), LearnerError> {
        let mut allowed = self.limiter.allowed_inserts(self.agent.updates());
        if self.replay.is_empty() {
            // Resumed without the replay: the updates so far may have paid for every insert,
            // and the learner cannot train on nothing, so let one message's worth of rows in.
            allowed = allowed.max(self.outcome.env_steps + self.limiter.slack_inserts);
        }
        let allowed = allowed.min(self.config.steps);
        let outstanding: u64 = self.actors.iter().map(|a| a.outstanding).sum();
        let extra = allowed.saturating_sub(self.outcome.env_steps + outstanding);
        let listening: Vec<u32> = (0..self.actors.len() as u32)
            .filter(|&id| self.actors[id as usize].joined)
            .collect();
        let extra = self
            .limiter
            .grant_now(extra, outstanding, allowed >= self.config.steps);
        if extra == 0 || listening.is_empty() {
            return Ok(());
        }
        let held: Vec<u64> = listening
            .iter()
            .map(|&id| self.actors[id as usize].outstanding)
            .collect();
        for (id, share) in listening.into_iter().zip(fill_up(&held, extra)) {
            if share > 0 {
                self.actors[id as usize].outstanding += share;
                transport.send_control(id, self.credits(share))?;
            }
        }
        Ok(())
    }

    /// The next message, waiting up to `wait` (`None`: only what is queued). A batch is
    /// validated and stored while the transport lends its rows (iceoryx2: straight from shared
    /// memory), so it comes back as what was stored.
    fn receive<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        wait: Option<Duration>,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<Option<Taken>, LearnerError> {
        let was = self.clock.switch(match wait {
            Some(_) => Phase::Waiting,
            None => Phase::Ingest,
        });
        let lent = match wait {
            Some(timeout) => transport.recv_lent(timeout),
            None => transport.try_recv_lent(),
        };
        self.clock.switch(Phase::Ingest);
        let lent = match lent {
            Ok(lent) => lent,
            Err(e) => {
                self.clock.switch(was);
                return Err(e.into());
            }
        };
        let before = self.outcome.env_steps;
        let mut store = |learner: &mut Self, batch: LentBatch<'_>| {
            let (stored, ended) = learner.insert(batch, on_event);
            Taken::Batch {
                stored,
                ended,
                before,
            }
        };
        let taken = lent.map(|m| match m {
            Lent::Transitions(batch) => store(self, batch),
            // Not lent, but a batch all the same.
            Lent::Message(Incoming::Transitions(b)) => store(
                self,
                LentBatch {
                    header: b.header,
                    rows: &b.rows,
                },
            ),
            Lent::Message(m) => Taken::Message(m),
        });
        self.clock.switch(was);
        Ok(taken)
    }

    /// The next message, waiting up to `peer_timeout_s` of this process's running time (time
    /// it spent stopped does not count: [`PeerWait`]); `None` if nothing came.
    fn receive_patiently<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<Option<Taken>, LearnerError> {
        let mut wait = PeerWait::new(self.timeout());
        while let Some(slice) = wait.slice() {
            let started = Instant::now();
            if let Some(m) = self.receive(transport, Some(slice), on_event)? {
                return Ok(Some(m));
            }
            wait.charge(slice, started.elapsed());
        }
        Ok(None)
    }

    fn take<T: LearnerTransport>(
        &mut self,
        m: Taken,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        match m {
            Taken::Batch { before, .. } => {
                if self.eval_due(before)
                    && self.outcome.env_steps < self.config.steps
                    && self.pending_eval.is_none()
                {
                    self.request_evaluation(transport)?;
                }
            }
            Taken::Message(m) => {
                if let Some(Incoming::Report(r)) = self.transport_message(m, transport, on_event)? {
                    self.report(r, transport, on_event)?;
                }
            }
        }
        Ok(())
    }
}

/// Shares `extra` credits out so the actors holding the fewest end up level (water filling):
/// an actor that joined late or restarted gets credits first instead of never.
fn fill_up(held: &[u64], extra: u64) -> Vec<u64> {
    let mut order: Vec<usize> = (0..held.len()).collect();
    order.sort_by_key(|&i| held[i]);
    let mut shares = vec![0u64; held.len()];
    let mut left = extra;
    // Raise the lowest k actors to the level of the (k+1)-th while credits last.
    let mut k = 0;
    while left > 0 && k < order.len() {
        k += 1;
        let next_level = order.get(k).map_or(u64::MAX, |&i| held[i]);
        let level = held[order[k - 1]] + shares[order[k - 1]];
        let room = (next_level.saturating_sub(level)).saturating_mul(k as u64);
        if room >= left {
            let each = left / k as u64;
            let rest = left % k as u64;
            for (j, &i) in order[..k].iter().enumerate() {
                shares[i] += each + u64::from((j as u64) < rest);
            }
            left = 0;
        } else {
            let raise = next_level - level;
            for &i in &order[..k] {
                shares[i] += raise;
            }
            left -= room;
        }
    }
    shares
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqt_common::{Algo, BatchHeader};
    use sqt_transport::{in_process, ActorTransport};

    /// Runs a learner of `algo` for `steps` env steps against scripted actors that answer
    /// every credit with one-row batches of 200-step episodes (and every evaluation with a
    /// zero return); returns, per actor, the run's env steps when its first `EndRandomPhase`
    /// came (`None`: never).
    fn random_phase_ends(
        algo: Algo,
        sync: bool,
        actors: usize,
        start_steps: u64,
    ) -> Vec<Option<u64>> {
        let config = RunConfig {
            algo,
            sync,
            single_process: true,
            actors,
            steps: 800,
            start_steps: Some(start_steps),
            eval_every: 400,
            batch_size: 8,
            hidden_dim: 8,
            zs_dim: 8,
            torch_threads: 1,
            ..RunConfig::default()
        };
        let rows = RowLayout {
            obs_dim: 3,
            act_dim: 1,
        };
        let mut agent = crate::build_agent(&config, rows.obs_dim, rows.act_dim).unwrap();
        let (mut learner, actor_ends) = in_process(actors);
        // The run's env steps so far, as every scripted actor counts them.
        let run_steps = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let scripted: Vec<_> = actor_ends
            .into_iter()
            .enumerate()
            .map(|(id, mut actor)| {
                let run_steps = run_steps.clone();
                std::thread::spawn(move || {
                    let (mut own, mut ended_at) = (0u64, None);
                    let mut row = Vec::new();
                    rows.push(&mut row, &[0.1; 3], &[0.0], 0.0, &[0.1; 3], false, false);
                    loop {
                        match actor.recv_control(Duration::from_secs(60)) {
                            Ok(Control::Credits { steps, .. }) => {
                                for _ in 0..steps {
                                    own += 1;
                                    row[rows.truncated()] = f32::from(u8::from(own % 200 == 0));
                                    let header = BatchHeader {
                                        actor_id: id as u32,
                                        sequence: own,
                                        policy_version: 0,
                                        obs_dim: 3,
                                        act_dim: 1,
                                        env_steps: own,
                                    };
                                    let sent =
                                        actor.send_transitions(LentBatch { header, rows: &row });
                                    if sent.is_err() {
                                        return ended_at;
                                    }
                                    run_steps.fetch_add(1, Ordering::SeqCst);
                                    if own % 200 == 0 {
                                        let _ = actor.send_report(ActorReport::Episode(
                                            EpisodeSummary {
                                                actor_id: id as u32,
                                                episode_return: 0.0,
                                                length: 200,
                                                policy_version: 0,
                                                env_steps: own,
                                            },
                                        ));
                                    }
                                }
                            }
                            Ok(Control::Evaluate {
                                request, env_steps, ..
                            }) => {
                                let _ =
                                    actor.send_report(ActorReport::Evaluation(EvaluationReport {
                                        request,
                                        policy_version: 0,
                                        env_steps,
                                        returns: vec![0.0],
                                        ..EvaluationReport::default()
                                    }));
                            }
                            Ok(Control::EndRandomPhase) => {
                                ended_at = ended_at.or(Some(run_steps.load(Ordering::SeqCst)));
                            }
                            Ok(Control::Heartbeat) => {}
                            Ok(Control::Stop) | Err(_) => return ended_at,
                        }
                    }
                })
            })
            .collect();
        run_learner(
            &mut learner,
            agent.as_mut(),
            &config,
            start_steps,
            200,
            &mut |_| {},
        )
        .unwrap();
        drop(learner);
        scripted.into_iter().map(|t| t.join().unwrap()).collect()
    }

    #[test]
    fn the_learner_ends_the_random_phase_of_the_whole_run() {
        // Step-locked, exactly: TD3 acts with the policy from step index start_steps (after 250
        // rows), TD7 from the end of the first episode past it (after 400 rows).
        assert_eq!(random_phase_ends(Algo::Td3, true, 1, 250), [Some(250)]);
        assert_eq!(random_phase_ends(Algo::Td7, true, 1, 250), [Some(400)]);
        assert_eq!(random_phase_ends(Algo::Td7, true, 1, 200), [Some(400)]);
        // Free-running with 2 actors: both hear it, and it is sent once the run (not each
        // actor) is past start_steps, give or take the rows in flight. The first actor to hear
        // it bounds when it was sent: the run's steps advance only while an actor steps, and a
        // stepping actor reads its commands between grants. A second actor whose thread is
        // not scheduled for a while (a loaded machine) can hear it later, after the first has
        // taken the rest of the run's steps, so only its hearing it is checked.
        for algo in [Algo::Td3, Algo::Td7] {
            let ends = random_phase_ends(algo, false, 2, 250);
            assert_eq!(ends.len(), 2);
            let ends: Vec<u64> = ends
                .into_iter()
                .map(|e| e.expect("every actor hears the end of the random phase"))
                .collect();
            let first = *ends.iter().min().unwrap();
            assert!(
                (250..=250 + 2 * 200 + 64).contains(&first),
                "{algo}: {ends:?}"
            );
            assert!(ends.iter().all(|&e| e >= 250), "{algo}: {ends:?}");
        }
    }

    #[test]
    fn credits_go_to_the_actors_holding_fewest() {
        // A late joiner (0 held) is raised to the others' level first.
        assert_eq!(fill_up(&[1000, 0], 600), vec![0, 600]);
        assert_eq!(fill_up(&[1000, 0], 1200), vec![100, 1100]);
        assert_eq!(fill_up(&[5, 5, 5], 4), vec![2, 1, 1]);
        assert_eq!(fill_up(&[3, 0, 7], 1), vec![0, 1, 0]);
        assert_eq!(fill_up(&[3, 0, 7], 0), vec![0, 0, 0]);
        let shares = fill_up(&[10, 2, 4], 20);
        assert_eq!(shares.iter().sum::<u64>(), 20);
        assert_eq!(shares, vec![2, 10, 8]);
    }

    #[test]
    fn rate_limiter_keeps_one_update_per_insert() {
        let config = RunConfig {
            transitions_per_batch: 4,
            ..RunConfig::default()
        };
        let l = RateLimiter::new(&config, Some(100), 100);
        // Before start-up only the random steps (and the batch slack) are granted.
        assert_eq!(l.allowed_inserts(0), 104);
        assert!(!l.may_update(0, 99));
        assert!(l.may_update(0, 100));
        // 1000 updates pay for 1000 inserts past start-up, plus one message of slack.
        assert_eq!(l.allowed_inserts(1000), 100 + 1000 + 4);
        // 1000 inserts past start-up allow at most 1100 updates.
        assert!(l.may_update(1099, 1100));
        assert!(!l.may_update(1101, 1100));
    }

    #[test]
    fn learner_time_round_trips_through_seconds_and_refuses_bad_ones() {
        let t = LearnerTime {
            waiting: Duration::from_millis(1),
            ingest: Duration::from_millis(20),
            update: Duration::from_secs(300),
            publish: Duration::from_millis(4_500),
            other: Duration::ZERO,
        };
        assert_eq!(LearnerTime::from_secs(&t.to_secs()), Some(t));
        assert_eq!(LearnerTime::from_secs(&[1.0; 4]), None);
        assert_eq!(LearnerTime::from_secs(&[1.0, -1.0, 1.0, 1.0, 1.0]), None);
        assert_eq!(
            LearnerTime::from_secs(&[1.0, f64::NAN, 1.0, 1.0, 1.0]),
            None
        );
    }

    #[test]
    fn td7_rate_limiter_waits_for_the_episode_end_past_start_steps() {
        let config = RunConfig {
            transitions_per_batch: 4,
            ..RunConfig::default()
        };
        // 100 random steps, 2 actors with 200-step episodes.
        let mut l = RateLimiter::new(&config, None, 100 + 2 * 200);
        // Until an episode ends past start-up: no update, and credits for every actor to
        // finish the episode it is in.
        assert_eq!(l.allowed_inserts(0), 504);
        assert!(!l.may_update(0, 400));
        assert!(!l.trains_after(400));
        // The episode end at 400 inserts: updates are paid for from the next step on.
        l.train_from = Some(401);
        assert!(!l.may_update(0, 400));
        assert!(!l.trains_after(400));
        assert!(l.may_update(0, 401));
        assert!(l.trains_after(401));
        assert_eq!(l.allowed_inserts(100), 401 + 100 + 4);
    }

    #[test]
    fn credits_go_out_in_grants_of_half_a_message() {
        let config = RunConfig {
            transitions_per_batch: 32,
            ..RunConfig::default()
        };
        let l = RateLimiter::new(&config, Some(100), 100);
        // The credits single updates free are held back while the actors still hold some...
        assert_eq!(l.grant_now(1, 31, false), 0);
        assert_eq!(l.grant_now(15, 17, false), 0);
        // ...and go out together once half a message has gathered.
        assert_eq!(l.grant_now(16, 16, false), 16);
        // Actors holding nothing, or the run's last steps, get whatever there is.
        assert_eq!(l.grant_now(3, 0, false), 3);
        assert_eq!(l.grant_now(2, 9, true), 2);
        // One-row messages: every credit goes out at once, as before.
        let one = RateLimiter::new(
            &RunConfig {
                transitions_per_batch: 1,
                ..RunConfig::default()
            },
            Some(0),
            0,
        );
        assert_eq!(one.grant_now(1, 5, false), 1);
    }
}
