//! The learner loop: receive transitions, validate and store them, train at the rate the
//! limiter allows, broadcast weights, and run the evaluation schedule. It knows the actors only
//! through [`LearnerTransport`], so the same loop serves threads and processes.
//!
//! This file holds the entry points and the [`Learner`] state; each concern has its own file:
//! - `main_loop.rs`: the loop itself, top to bottom;
//! - `pace.rs`: how a pass takes its env steps, step-locked or free-running;
//! - `schedule.rs`: [`Schedule`], which of the two, and per step or in bursts;
//! - `random_phase.rs`: the uniform-random steps, and when training starts;
//! - `events.rs`: what a run reports ([`LearnerEvent`], [`Progress`]) and returns
//!   ([`LearnerOutcome`]);
//! - `timing.rs`: where the loop's wall time goes ([`LearnerTime`], [`UpdateCpu`]);
//! - `credits.rs`: the samples-per-insert rate limiter and each actor's credits;
//! - `state.rs`: the loop's checkpoint state and [`ResumePoint`];
//! - `ingest.rs`: taking batches and reports off the transport;
//! - `training.rs`: updates, training bursts and weight broadcasts;
//! - `evaluation.rs`: asking for evaluations and waiting for them.

mod credits;
mod evaluation;
mod events;
mod ingest;
mod main_loop;
mod pace;
mod random_phase;
mod schedule;
mod state;
#[cfg(test)]
mod tests;
mod timing;
mod training;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use sqt_common::{derive_seed, Control, RowLayout, RunConfig};
use sqt_transport::LearnerTransport;

use crate::checkpoint::StateReader;
use crate::core_share::CoreShare;
use crate::{Agent, ReplayBuffer, RowCheck};

use credits::{ActorCredits, RateLimiter};
use evaluation::EvalRequests;
pub use events::{
    Divergence, LagStats, LearnerError, LearnerEvent, LearnerOutcome, Progress, METRICS_EVERY,
    PROGRESS_PERIOD,
};
use random_phase::RandomPhase;
use schedule::Schedule;
use state::RunCheckpoints;
pub use state::{ResumePoint, CONFIG_ENTRY};
use timing::PhaseClock;
pub use timing::{LearnerTime, UpdateCpu};

const REPLAY_SEED_STREAM: u64 = 0x5e91a;

/// The actor that runs evaluations.
const EVAL_ACTOR: u32 = 0;

/// How often the learner tells its actors it is alive while they may be waiting on it (an
/// actor holding no credits while the others hold the ratio's, or every actor during an
/// episode-end training burst), so none gives up on a busy learner.
const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);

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
    /// next credit (step-locked runs: at the next episode end). The run then ends with its
    /// final checkpoint and no final evaluation, and [`LearnerOutcome::stopped_by_signal`] is
    /// set; an evaluation still out is in the checkpoint, and asked for again on resuming.
    pub stop: Option<&'a AtomicBool>,
}

/// [`run_learner`], resuming from `start.checkpoint` if one is given: agent, counters, evaluations so
/// far and (if it holds one) the replay come back as they were; the step-0 evaluation is not
/// repeated. The actors must start at [`ResumePoint::of`] the same checkpoint. A `--sync` run
/// resumed from a checkpoint with its replay continues exactly as if it had not stopped
/// (with `publish_every` = 1, the default: the resumed actor gets the agent's current weights).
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
    let schedule = Schedule::new(config.sync, agent.trains_at_episode_ends());
    let random_phase = RandomPhase::new(agent.train_start(), start_steps);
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
            random_phase.train_from_at_start(),
            start_steps + transport.num_actors() as u64 * episode_limit,
        ),
        outcome: LearnerOutcome::default(),
        eval_requests: EvalRequests::default(),
        schedule,
        random_phase,
        episode_limit,
        run_checkpoints: RunCheckpoints::new(config.checkpoint_every),
        resumed: false,
        policy_lag: 0,
        actors: vec![ActorCredits::default(); transport.num_actors()],
        recent_lag: LagStats::default(),
        last_progress: Instant::now(),
        last_heartbeat: Instant::now(),
        clock: PhaseClock::new(),
        core_share: (!schedule.is_step_locked())
            .then(|| CoreShare::new(i32::try_from(config.torch_threads).unwrap_or(i32::MAX))),
        stop: start.stop,
        config,
        agent,
    };
    if let Some(c) = start.checkpoint {
        learner.load_state(c)?;
    }
    learner.publish(transport);
    let result = learner.run(transport, on_event);
    for id in 0..transport.num_actors() as u32 {
        let _ = transport.send_control(id, Control::Stop);
    }
    result?;
    learner.outcome.updates = learner.agent.updates();
    // A diverged agent's weights are not worth keeping: the last periodic checkpoint stays
    // the newest, and no final policy is written.
    if learner.outcome.diverged.is_none() {
        learner.checkpoint(on_event);
        learner.outcome.final_policy = learner.agent.policy_weights();
    }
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
    /// The evaluations asked for.
    eval_requests: EvalRequests,
    /// Step-locked or free-running, training per step or in bursts at episode ends.
    schedule: Schedule,
    /// The uniform-random steps, and when training starts.
    random_phase: RandomPhase,
    /// Longest episode of the task: the credits of one episode when training in bursts.
    episode_limit: u64,
    /// When the next periodic checkpoint of the run is due.
    run_checkpoints: RunCheckpoints,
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
    /// Where the loop's time goes.
    clock: PhaseClock,
    /// Set when the run must stop at the next safe point.
    stop: Option<&'a AtomicBool>,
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

    /// Ends the run's uniform-random phase once it is over ([`RandomPhase`]), for every actor.
    fn end_random_phase_if_due<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
    ) -> Result<(), LearnerError> {
        let (steps, train_from) = (self.outcome.env_steps, self.limiter.train_from);
        if self.random_phase.end_if_over(steps, train_from) {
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
}
