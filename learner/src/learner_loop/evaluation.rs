//! The evaluation schedule: requests to the evaluating actor, the wait for its report, and
//! the report.

use sqt_common::probe::QProbe;
use sqt_common::{Control, EvaluationReport};
use sqt_transport::LearnerTransport;

use super::ingest::Taken;
use super::{Learner, LearnerError, LearnerEvent, EVAL_ACTOR};
use crate::checkpoint::{CheckpointLoadError, StateReader, StateWriter};

/// The checkpoint entry of the next request's number.
const NEXT_REQUEST: &str = "learner.next_request";
/// The checkpoint entries of the evaluation asked for and not yet reported when the run
/// stopped (absent when none was out).
const OUT_REQUEST: &str = "learner.pending_evaluation.request";
const OUT_POLICY: &str = "learner.pending_evaluation.min_policy_version";
const OUT_STEPS: &str = "learner.pending_evaluation.env_steps";
/// The checkpoint entry of [`EvalRequests`]'s `owed` (absent when false).
const OWED: &str = "learner.evaluation_owed";

/// The run's evaluation requests to the evaluating actor: the next one's number, the one out,
/// and whether another fell due while that one was out.
#[derive(Debug, Default)]
pub(super) struct EvalRequests {
    next: u64,
    /// The request sent and not yet answered.
    out: Option<Control>,
    /// An evaluation fell due while `out` was out (free-running actors can step past the next
    /// `eval_every` before the evaluating actor reports): it is asked for as soon as that one
    /// is answered, at the steps reached then.
    owed: bool,
}

impl EvalRequests {
    /// A new request, of a policy of at least `policy_version` at `env_steps`: out until
    /// answered.
    fn ask(&mut self, policy_version: u64, env_steps: u64) {
        self.out = Some(Control::Evaluate {
            request: self.next,
            min_policy_version: policy_version,
            env_steps,
        });
        self.next += 1;
    }

    /// The request sent and not yet answered.
    pub(super) fn out(&self) -> Option<Control> {
        self.out
    }

    /// Whether `request` answers the request out; if it does, none is out any more.
    fn answer(&mut self, request: u64) -> bool {
        let answered =
            matches!(self.out, Some(Control::Evaluate { request: r, .. }) if r == request);
        if answered {
            self.out = None;
        }
        answered
    }

    /// An evaluation fell due while one is out.
    pub(super) fn owe(&mut self) {
        self.owed = true;
    }

    /// Whether one was owed; it no longer is.
    fn take_owed(&mut self) -> bool {
        std::mem::take(&mut self.owed)
    }

    /// Into a checkpoint: a run stopped while an evaluation was out asks for it again when it
    /// resumes.
    pub(super) fn save(&self, w: &mut StateWriter) {
        w.u64(NEXT_REQUEST, self.next);
        if let Some(Control::Evaluate {
            request,
            min_policy_version,
            env_steps,
        }) = self.out
        {
            w.u64(OUT_REQUEST, request);
            w.u64(OUT_POLICY, min_policy_version);
            w.u64(OUT_STEPS, env_steps);
        }
        if self.owed {
            w.bool(OWED, true);
        }
    }

    /// From a checkpoint (those written before a request out was kept have none).
    pub(super) fn load(r: &StateReader) -> Result<EvalRequests, CheckpointLoadError> {
        let out = if r.has(OUT_REQUEST) {
            Some(Control::Evaluate {
                request: r.u64(OUT_REQUEST)?,
                min_policy_version: r.u64(OUT_POLICY)?,
                env_steps: r.u64(OUT_STEPS)?,
            })
        } else {
            None
        };
        Ok(EvalRequests {
            next: r.u64(NEXT_REQUEST)?,
            out,
            owed: r.has(OWED) && r.bool(OWED)?,
        })
    }
}

impl Learner<'_> {
    /// Asks for an evaluation of the current policy at the steps reached.
    pub(super) fn request_evaluation<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
    ) -> Result<(), LearnerError> {
        self.eval_requests
            .ask(self.outcome.policy_version, self.outcome.env_steps);
        self.send_pending_evaluation(transport)
    }

    /// Sends the outstanding evaluation request to the evaluating actor if it listens (it is
    /// sent again when that actor (re)joins).
    pub(super) fn send_pending_evaluation<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
    ) -> Result<(), LearnerError> {
        match self.eval_requests.out() {
            Some(request) if self.actors[EVAL_ACTOR as usize].joined => {
                transport.send_control(EVAL_ACTOR, request)?;
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// Waits for the outstanding evaluation, storing whatever else arrives meanwhile.
    pub(super) fn await_evaluation<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        let peer = format!("actor {EVAL_ACTOR}");
        let waited_for = ("an evaluation report", peer.as_str());
        while self.eval_requests.out().is_some() {
            if let Taken::Message(m) = self.receive_patiently(transport, waited_for, on_event)? {
                if let Some(e) = self.dispatch(m, transport, on_event)? {
                    self.episode_ended(&e, transport, on_event)?;
                }
            }
            self.progress(on_event);
        }
        Ok(())
    }

    /// An evaluation report: the critic's estimate on the states it visited, the event, the
    /// return threshold; the evaluation waited for (and one owed) is answered.
    pub(super) fn evaluated<T: LearnerTransport>(
        &mut self,
        mut e: EvaluationReport,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        // The critic's estimate on the states the evaluation visited; the states
        // themselves are not kept.
        if let Some(states) = e.probe_states.take() {
            let q = self.agent.critic_values(&states.obs, &states.actions);
            e.q_probe = QProbe::from_critic(&states, &q);
        }
        e.wall_s = Some(self.clock.totals().total().as_secs_f64());
        let answered = self.eval_requests.answer(e.request);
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
        if answered
            && self.eval_requests.take_owed()
            && !self.outcome.stopped_early
            && self.outcome.env_steps < self.config.steps
        {
            self.request_evaluation(transport)?;
        }
        Ok(())
    }

    /// How many multiples of `eval_every` the steps passed since `before` (a free-running pass
    /// can take more than one).
    pub(super) fn evaluations_due(&self, before: u64) -> u64 {
        let every = self.config.eval_every;
        self.outcome.env_steps / every - before / every
    }
}
