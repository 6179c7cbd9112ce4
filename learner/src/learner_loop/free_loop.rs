//! The free-running loop: actors step on their own credits while the learner takes what is
//! queued and trains whenever the rate limiter allows.

use sqt_transport::{LearnerTransport, TransportError};

use super::ingest::Taken;
use super::{Learner, LearnerError, LearnerEvent};

impl Learner<'_> {
    pub(super) fn run_free_running<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        if !self.resumed {
            self.request_evaluation(transport)?;
        }
        while self.outcome.env_steps < self.config.steps
            && !self.outcome.stopped_early
            && self.outcome.diverged.is_none()
            && !self.stop_requested()
        {
            // Episodic agents: one episode at a time per actor, granted when it joins and
            // when its previous episode (and the burst after it) is over.
            self.end_random_phase_if_due(transport)?;
            if !self.schedule.trains_in_bursts() {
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
                && !self.schedule.trains_in_bursts()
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
        if !self.outcome.stopped_early
            && !self.outcome.stopped_by_signal
            && self.outcome.diverged.is_none()
        {
            self.await_evaluation(transport, on_event)?;
            if !self.outcome.stopped_early {
                self.request_evaluation(transport)?;
                self.await_evaluation(transport, on_event)?;
            }
        }
        Ok(())
    }

    pub(super) fn take<T: LearnerTransport>(
        &mut self,
        m: Taken,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        match m {
            Taken::Batch { before, .. } => {
                if self.eval_due(before) && self.outcome.env_steps < self.config.steps {
                    if self.eval_requests.out().is_none() {
                        self.request_evaluation(transport)?;
                    } else {
                        self.eval_requests.owe();
                    }
                }
            }
            Taken::Message(m) => self.message(m, transport, on_event)?,
        }
        Ok(())
    }
}
