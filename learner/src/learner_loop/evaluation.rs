//! The evaluation schedule: requests to the evaluating actor, the wait for its report, and
//! the report.

use sqt_common::probe::QProbe;
use sqt_common::{Control, EvaluationReport};
use sqt_transport::{LearnerTransport, TransportError};

use super::ingest::Taken;
use super::{Learner, LearnerError, LearnerEvent, EVAL_ACTOR};

impl Learner<'_> {
    pub(super) fn request_evaluation<T: LearnerTransport>(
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
    pub(super) fn send_pending_evaluation<T: LearnerTransport>(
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

    /// Waits for the outstanding evaluation, storing whatever else arrives meanwhile.
    pub(super) fn await_evaluation<T: LearnerTransport>(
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
                self.message(m, transport, on_event)?;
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
        if answered
            && std::mem::take(&mut self.evaluation_owed)
            && !self.outcome.stopped_early
            && self.outcome.env_steps < self.config.steps
        {
            self.request_evaluation(transport)?;
        }
        Ok(())
    }

    pub(super) fn eval_due(&self, before: u64) -> bool {
        let every = self.config.eval_every;
        self.outcome.env_steps / every > before / every
            || self.outcome.env_steps >= self.config.steps
    }
}
