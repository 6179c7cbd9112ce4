//! How one pass of the loop takes its env steps: the one place where a step-locked (`--sync`)
//! run and a free-running one differ.

use sqt_common::EpisodeSummary;
use sqt_transport::{Incoming, LearnerTransport};

use super::ingest::Taken;
use super::{Learner, LearnerError, LearnerEvent};

/// What one pass of the loop took.
pub(super) struct Pass {
    /// Transitions stored before it.
    pub(super) steps_before: u64,
    /// The episodes that ended in it, in the order their reports came.
    pub(super) episodes: Vec<EpisodeSummary>,
    /// Whether the run may stop after it. A step-locked run stops only at an episode end,
    /// where a periodic checkpoint would be taken, so the resumed run continues exactly as an
    /// uninterrupted one; a free-running run after any pass.
    pub(super) may_stop: bool,
}

impl Learner<'_> {
    /// Step-locked: one credit, then the row it pays for and, if that row ended an episode,
    /// the episode's report. The actor flushes its row before asking for more and reports an
    /// episode's end right after its last row, so nothing races the next credit.
    pub(super) fn take_one_step<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<Pass, LearnerError> {
        transport.send_control(0, self.credits(1))?;
        let steps_before = self.outcome.env_steps;
        let mut episodes = Vec::new();
        let mut episode_ended = false;
        while self.outcome.env_steps == steps_before || (episode_ended && episodes.is_empty()) {
            match self.receive_patiently(transport, ("a transition", "actor 0"), on_event)? {
                Taken::Batch { stored, ended } => {
                    episode_ended |= ended;
                    if stored == 0 {
                        // A refused row still used the credit.
                        transport.send_control(0, self.credits(1))?;
                    }
                }
                Taken::Message(m) => {
                    let unreadable = matches!(m, Incoming::Malformed { .. });
                    episodes.extend(self.dispatch(m, transport, on_event)?);
                    if unreadable {
                        // An unreadable batch used the credit too.
                        transport.send_control(0, self.credits(1))?;
                    }
                }
            }
        }
        let may_stop = !episodes.is_empty();
        Ok(Pass {
            steps_before,
            episodes,
            may_stop,
        })
    }

    /// Free-running: the rate limiter's credits out (an episodic agent's actors get one
    /// episode at a time instead, when they join and after each episode's burst), then
    /// everything queued, up to the batch with which an evaluation falls due; if nothing was
    /// queued and no update is due, the next message.
    pub(super) fn take_what_came<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<Pass, LearnerError> {
        if !self.schedule.trains_in_bursts() {
            self.grant_ratio_credits(transport)?;
        }
        self.heartbeat_if_due(transport)?;
        let steps_before = self.outcome.env_steps;
        let mut episodes = Vec::new();
        let mut came = false;
        while let Some(m) = self.receive(transport, None, on_event)? {
            came = true;
            if let Taken::Message(m) = m {
                episodes.extend(self.dispatch(m, transport, on_event)?);
            }
            // An evaluation falls due with the batch that crosses a multiple of `eval_every`:
            // the pass ends there, so that the loop asks for it at the steps where it fell due
            // rather than after whatever else was queued.
            if self.evaluations_due(steps_before) > 0 {
                break;
            }
        }
        if !came && !self.update_due() {
            let waited_for = ("transitions", "actors");
            if let Taken::Message(m) = self.receive_patiently(transport, waited_for, on_event)? {
                episodes.extend(self.dispatch(m, transport, on_event)?);
            }
        }
        Ok(Pass {
            steps_before,
            episodes,
            may_stop: true,
        })
    }
}
