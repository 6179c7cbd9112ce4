//! The two ends of the transport the acting and learning loops are written against, and what
//! travels through them.

use std::time::Duration;

use sqt_common::{ActorReport, BatchHeader, Control, PolicyMessage, TransitionBatch};

use crate::TransportError;

/// Something an actor sent to the learner.
#[derive(Clone, Debug, PartialEq)]
pub enum Incoming {
    /// Transition rows.
    Transitions(TransitionBatch),
    /// Episode, evaluation or failure report.
    Report(ActorReport),
    /// An actor (re)started and listens for commands: credits it held before are void.
    Joined {
        /// The actor.
        actor_id: u32,
    },
    /// An actor's process is gone (crashed or killed): credits it held are void.
    Left {
        /// The actor.
        actor_id: u32,
    },
    /// A remote peer's join or message was refused before anything in it was read: its code
    /// does not check under the run key, or it was replayed. Nothing of it is stored; the
    /// learner logs and counts it.
    Refused {
        /// The actor id it claims (`u32::MAX` if it names none).
        actor_id: u32,
        /// Why it was refused.
        reason: String,
    },
    /// A message that could not be read as a batch (wrong length, another row format); it is
    /// dropped and counted like a batch that fails validation.
    Malformed {
        /// The sender.
        actor_id: u32,
        /// Rows it announced (the credits it used).
        rows: u64,
        /// What is wrong with it.
        reason: String,
    },
}

/// Borrowed transition rows: lent to the learner by the transport until its next receive (the
/// iceoryx2 transport lends them straight from the shared-memory sample, so the learner
/// validates and stores them in its replay with no copy in between), or by an actor to
/// [`ActorTransport::send_transitions`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LentBatch<'a> {
    /// Who sent the rows and how.
    pub header: BatchHeader,
    /// The rows, back to back.
    pub rows: &'a [f32],
}

/// A message from [`LearnerTransport::recv_lent`]: transition rows lent, anything else owned.
#[derive(Debug, PartialEq)]
pub enum Lent<'a> {
    /// Transition rows, borrowed from the transport.
    Transitions(LentBatch<'a>),
    /// Any other message (never [`Incoming::Transitions`]).
    Message(Incoming),
}

impl<'a> From<&'a TransitionBatch> for LentBatch<'a> {
    /// The batch's rows, borrowed.
    fn from(batch: &'a TransitionBatch) -> Self {
        LentBatch {
            header: batch.header,
            rows: &batch.rows,
        }
    }
}

impl Lent<'_> {
    /// The message as an owned [`Incoming`] (copies lent rows).
    pub fn into_owned(self) -> Incoming {
        match self {
            Lent::Transitions(b) => Incoming::Transitions(TransitionBatch {
                header: b.header,
                rows: b.rows.to_vec(),
            }),
            Lent::Message(m) => m,
        }
    }
}

/// The actor's end.
pub trait ActorTransport {
    /// Sends a batch of transitions. The rows are borrowed, so an actor fills the same buffer
    /// batch after batch (iceoryx2 copies them into a shared-memory sample, with no
    /// allocation).
    ///
    /// # Errors
    /// [`TransportError::PeerGone`] if the learner is gone.
    fn send_transitions(&mut self, batch: LentBatch<'_>) -> Result<(), TransportError>;

    /// Sends an episode or evaluation report.
    ///
    /// # Errors
    /// [`TransportError::PeerGone`] if the learner is gone.
    fn send_report(&mut self, report: ActorReport) -> Result<(), TransportError>;

    /// The latest policy if its version is above `newer_than` (`None`: any), without waiting.
    ///
    /// # Errors
    /// [`TransportError::PeerGone`] if the learner is gone and left no policy.
    fn latest_policy(
        &mut self,
        newer_than: Option<u64>,
    ) -> Result<Option<PolicyMessage>, TransportError>;

    /// Waits until a policy of version ≥ `min_version` is published and returns the latest.
    ///
    /// # Errors
    /// [`TransportError::Timeout`] after `timeout`, [`TransportError::PeerGone`] if the learner
    /// went away.
    fn wait_policy(
        &mut self,
        min_version: u64,
        timeout: Duration,
    ) -> Result<PolicyMessage, TransportError>;

    /// Waits for the next command.
    ///
    /// # Errors
    /// [`TransportError::Timeout`] after `timeout`, [`TransportError::PeerGone`] if the learner
    /// went away.
    fn recv_control(&mut self, timeout: Duration) -> Result<Control, TransportError>;

    /// The next command if one is queued.
    ///
    /// # Errors
    /// [`TransportError::PeerGone`] if the learner went away.
    fn try_recv_control(&mut self) -> Result<Option<Control>, TransportError>;
}

/// The learner's end.
pub trait LearnerTransport {
    /// Number of actors attached.
    fn num_actors(&self) -> usize;

    /// Whether a failed actor is replaced (a supervisor restarts it, or it is started again by
    /// hand), so the learner goes on without it instead of stopping.
    fn actors_restart(&self) -> bool {
        false
    }

    /// Waits up to `timeout` for the next message from any actor; `Ok(None)` on timeout.
    /// Transition rows are lent until the next receive (the learner's path: no copy).
    ///
    /// # Errors
    /// [`TransportError::PeerGone`] once every actor is gone and nothing is queued.
    fn recv_lent(&mut self, timeout: Duration) -> Result<Option<Lent<'_>>, TransportError>;

    /// The next queued message, without waiting; transition rows lent as by
    /// [`LearnerTransport::recv_lent`].
    ///
    /// # Errors
    /// [`TransportError::PeerGone`] once every actor is gone and nothing is queued.
    fn try_recv_lent(&mut self) -> Result<Option<Lent<'_>>, TransportError>;

    /// [`LearnerTransport::recv_lent`] with the rows copied out.
    ///
    /// # Errors
    /// As [`LearnerTransport::recv_lent`].
    fn recv(&mut self, timeout: Duration) -> Result<Option<Incoming>, TransportError> {
        Ok(self.recv_lent(timeout)?.map(Lent::into_owned))
    }

    /// [`LearnerTransport::try_recv_lent`] with the rows copied out.
    ///
    /// # Errors
    /// As [`LearnerTransport::try_recv_lent`].
    fn try_recv(&mut self) -> Result<Option<Incoming>, TransportError> {
        Ok(self.try_recv_lent()?.map(Lent::into_owned))
    }

    /// Publishes new weights; they replace the previous ones (history 1). Never blocks.
    fn publish_policy(&mut self, policy: PolicyMessage);

    /// Sends a command to one actor.
    ///
    /// # Errors
    /// [`TransportError::PeerGone`] if that actor is gone.
    fn send_control(&mut self, actor_id: u32, control: Control) -> Result<(), TransportError>;
}
