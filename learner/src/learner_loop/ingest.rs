//! What comes in from the actors: batches (validated and stored while the transport lends
//! their rows), joins and departures, and reports (episode ends, evaluations, failures).

use std::time::{Duration, Instant};

use sqt_common::{ActorReport, Control, EpisodeSummary};
use sqt_transport::{Incoming, LearnerTransport, Lent, LentBatch, PeerWait, TransportError};

use super::credits::ActorCredits;
use super::timing::Phase;
use super::{Learner, LearnerError, LearnerEvent, EVAL_ACTOR};

/// What [`Learner::receive`] took.
pub(super) enum Taken {
    /// A batch, already validated and stored (or refused).
    Batch {
        /// Rows stored (0: refused).
        stored: u64,
        /// Whether its last row ended an episode.
        ended: bool,
    },
    /// Any other message.
    Message(Incoming),
}

impl Learner<'_> {
    /// Takes a message that is not a batch: a transport-level one (a join, a departure, a
    /// refused or unreadable batch), or an actor's report. An episode's end comes back, for
    /// the loop to act on ([`Learner::episode_ended`]).
    pub(super) fn dispatch<T: LearnerTransport>(
        &mut self,
        m: Incoming,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<Option<EpisodeSummary>, LearnerError> {
        match self.transport_message(m, transport, on_event)? {
            Some(Incoming::Report(r)) => self.report(r, transport, on_event),
            _ => Ok(None),
        }
    }

    /// Transport-level messages: joins, departures, refused and unreadable batches. Returns
    /// the message back if it is anything else.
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
                    if self.random_phase.has_ended() {
                        transport.send_control(actor_id, Control::EndRandomPhase)?;
                    }
                    if actor_id == EVAL_ACTOR {
                        self.send_pending_evaluation(transport)?;
                    }
                    if self.schedule.grants_episodes() {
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
            // Nothing of it was read, so no credits were used: the transport counts it.
            Incoming::Refused { actor_id, reason } => {
                on_event(&LearnerEvent::Refused {
                    actor_id,
                    reason: &reason,
                });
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

    /// Stores the batch's rows if every row passes validation, otherwise drops it whole;
    /// returns the rows stored and whether the last one ended an episode.
    pub(super) fn insert(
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

    /// Handles an actor report; an episode's end comes back. The evaluation being waited for
    /// ends the wait.
    fn report<T: LearnerTransport>(
        &mut self,
        report: ActorReport,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<Option<EpisodeSummary>, LearnerError> {
        match report {
            ActorReport::Episode(e) => Ok(Some(e)),
            ActorReport::Evaluation(e) => {
                self.evaluated(e, transport, on_event)?;
                Ok(None)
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
                Ok(None)
            }
            ActorReport::Failed { actor_id, message } => {
                Err(LearnerError::ActorFailed { actor_id, message })
            }
        }
    }

    /// An episode's end: an episodic agent's training burst, the end of the random phase once
    /// training may start, and the actor's next episode of credits.
    pub(super) fn episode_ended<T: LearnerTransport>(
        &mut self,
        e: &EpisodeSummary,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        self.outcome.episodes += 1;
        on_event(&LearnerEvent::Episode(e));
        if self.schedule.trains_in_bursts() && self.limiter.train_from.is_some() {
            let owed = self
                .agent
                .end_episode(u64::from(e.length), e.episode_return);
            self.train_burst(transport, owed, on_event)?;
        }
        // TD7's start of training: the same episode end at which the actors leave the random
        // phase.
        let steps = self.outcome.env_steps;
        if let Some(from) = self
            .random_phase
            .train_from_at_episode_end(steps, self.limiter.train_from)
        {
            self.limiter.train_from = Some(from);
            // Before the credits of the next episode below: it is the policy's.
            self.end_random_phase_if_due(transport)?;
        }
        if self.schedule.trains_in_bursts() {
            if let Some(a) = self.actors.get_mut(e.actor_id as usize) {
                // Its episode is over: the credits it had left are void.
                a.outstanding = 0;
            }
            if self.schedule.grants_episodes() && self.outcome.env_steps < self.config.steps {
                self.grant_episode(transport, e.actor_id)?;
            }
        }
        Ok(())
    }

    /// The next message, waiting up to `wait` (`None`: only what is queued). A batch is
    /// validated and stored while the transport lends its rows (iceoryx2: straight from shared
    /// memory), so it comes back as what was stored.
    pub(super) fn receive<T: LearnerTransport>(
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
        let mut store = |learner: &mut Self, batch: LentBatch<'_>| {
            let (stored, ended) = learner.insert(batch, on_event);
            Taken::Batch { stored, ended }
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
    /// it spent stopped does not count: [`PeerWait`]). If nothing came, a timeout that names
    /// `what` was awaited from `peer`.
    pub(super) fn receive_patiently<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        (what, peer): (&'static str, &str),
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<Taken, LearnerError> {
        let mut wait = PeerWait::new(self.timeout());
        while let Some(slice) = wait.slice() {
            let started = Instant::now();
            if let Some(m) = self.receive(transport, Some(slice), on_event)? {
                return Ok(m);
            }
            wait.charge(slice, started.elapsed());
        }
        Err(TransportError::Timeout {
            what,
            peer: peer.into(),
            waited: self.timeout(),
        }
        .into())
    }
}
