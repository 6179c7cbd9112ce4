//! The learner's loop, top to bottom, as TD7's `main.py` reads: take the env steps, act on the
//! episodes that ended, train, evaluate, checkpoint, stop. Step-locked (`--sync`) and
//! free-running runs differ in how a pass takes its steps (`pace.rs`), and in two rules that
//! follow from it: when a per-step update is due ([`Learner::update_due`]) and whether an
//! evaluation is awaited at once ([`Learner::ask_for_evaluation`]).

use sqt_transport::LearnerTransport;

use super::{Learner, LearnerError, LearnerEvent};

impl Learner<'_> {
    /// The run from its first evaluation (skipped when resuming: it is in the checkpoint) to
    /// its last.
    pub(super) fn run<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        if !self.resumed {
            self.ask_for_evaluation(transport, on_event)?;
        }
        while self.outcome.env_steps < self.config.steps && !self.outcome.stopped_early {
            self.end_random_phase_if_due(transport)?;
            // Receive the actors' transitions and insert them into the replay: the one place
            // where the two modes differ.
            let pass = if self.schedule.is_step_locked() {
                self.take_one_step(transport, on_event)?
            } else {
                self.take_what_came(transport, on_event)?
            };
            // TD7 with policy checkpoints trains here, in a burst at each episode end.
            for episode in &pass.episodes {
                self.episode_ended(episode, transport, on_event)?;
            }
            // Every other agent trains here, once per env step (as the rate limiter allows).
            if self.update_due() {
                self.train(transport, on_event);
            }
            if self.outcome.diverged.is_some() || self.outcome.stopped_early {
                break;
            }
            if self.outcome.env_steps < self.config.steps {
                for _ in 0..self.evaluations_due(pass.steps_before) {
                    self.ask_for_evaluation(transport, on_event)?;
                }
                if !pass.episodes.is_empty() {
                    self.checkpoint_if_due(on_event);
                }
                if pass.may_stop && self.stop_requested() {
                    break;
                }
            }
            self.progress(on_event);
        }
        self.last_evaluation(transport, on_event)
    }

    /// Whether a per-step agent trains now: step-locked, after every step from `train_from`
    /// on; free-running, while updates lag the rate limiter's ratio.
    pub(super) fn update_due(&self) -> bool {
        if self.schedule.trains_in_bursts() || self.replay.is_empty() {
            return false;
        }
        if self.schedule.is_step_locked() {
            self.limiter.trains_after(self.outcome.env_steps)
        } else {
            self.limiter
                .may_update(self.agent.updates(), self.outcome.env_steps)
        }
    }

    /// Asks for an evaluation at the steps reached; one that falls due while another is out is
    /// owed instead. A step-locked run waits for it: its actor evaluates before it steps on.
    fn ask_for_evaluation<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        if self.eval_requests.out().is_some() {
            self.eval_requests.owe();
            return Ok(());
        }
        self.request_evaluation(transport)?;
        if self.schedule.is_step_locked() {
            self.await_evaluation(transport, on_event)?;
        }
        Ok(())
    }

    /// At `config.steps`: the evaluation still out, then the final one (none when the run
    /// stopped early, was stopped, or diverged).
    fn last_evaluation<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        let ended_early = |l: &Self| {
            l.outcome.stopped_early || l.outcome.stopped_by_signal || l.outcome.diverged.is_some()
        };
        if ended_early(self) {
            return Ok(());
        }
        self.await_evaluation(transport, on_event)?;
        if ended_early(self) {
            return Ok(());
        }
        self.request_evaluation(transport)?;
        self.await_evaluation(transport, on_event)
    }
}
