//! One learner end for both kinds of actor: local ones over iceoryx2's shared memory, remote
//! ones over zenoh. Actor ids are the run's; each is served by the transport it joined through.

use std::time::{Duration, Instant};

use sqt_common::{Control, PolicyMessage};

use crate::ipc::IpcLearner;
use crate::remote::UplinkItem;
use crate::remote::{RemoteCensus, ZenohLearner};
use crate::{Incoming, LearnerTransport, Lent, TransportError};

/// How long a waiting learner sleeps on the local actors' wake-up event before it looks at
/// the remote ones (which cannot wake it).
const REMOTE_LOOK: Duration = Duration::from_millis(1);

/// A learner serving local and remote actors.
pub struct LocalAndRemote {
    local: IpcLearner,
    remote: ZenohLearner,
    /// Which side is asked first next: they take turns, so a busy side never starves the other.
    remote_first: bool,
}

#[derive(Clone, Copy)]
enum Side {
    Local,
    Remote,
}

/// What a side has: the local one a message to take, the remote one what it took.
enum Got {
    Local,
    Remote(UplinkItem),
}

impl LocalAndRemote {
    /// Serves both.
    pub fn new(local: IpcLearner, remote: ZenohLearner) -> Self {
        LocalAndRemote {
            local,
            remote,
            remote_first: false,
        }
    }

    /// The remote actors so far.
    pub fn census(&self) -> &RemoteCensus {
        self.remote.census()
    }

    /// Waits up to `timeout` for the remote actors to leave (see
    /// [`ZenohLearner::wait_departures`]).
    pub fn wait_remote_departures(&mut self, timeout: Duration) {
        self.remote.wait_departures(timeout);
    }

    /// The next message of whichever side has one, without waiting. The local side's
    /// readiness means a message (iceoryx2 hands over everything it takes); the remote side's
    /// may turn out to be nothing to hand over (probe rows kept, a refused frame).
    fn next(&mut self) -> Option<Got> {
        self.remote_first = !self.remote_first;
        let order = if self.remote_first {
            [Side::Remote, Side::Local]
        } else {
            [Side::Local, Side::Remote]
        };
        order.into_iter().find_map(|side| match side {
            Side::Local => self.local.ready_now().then_some(Got::Local),
            Side::Remote => {
                if self.remote.ready_now() {
                    self.remote.next(None).map(Got::Remote)
                } else {
                    None
                }
            }
        })
    }

    /// Hands over what [`LocalAndRemote::next`] found; a local join or departure tells the
    /// remote side which ids a local actor holds.
    fn take(&mut self, got: Got) -> Result<Option<Lent<'_>>, TransportError> {
        match got {
            Got::Remote(taken) => Ok(self.remote.lend(taken)),
            Got::Local => {
                let lent = self.local.try_recv_lent()?;
                match &lent {
                    Some(Lent::Message(Incoming::Joined { actor_id })) => {
                        self.remote.set_held_locally(*actor_id, true);
                    }
                    Some(Lent::Message(Incoming::Left { actor_id })) => {
                        self.remote.set_held_locally(*actor_id, false);
                    }
                    _ => {}
                }
                Ok(lent)
            }
        }
    }
}

impl LearnerTransport for LocalAndRemote {
    fn num_actors(&self) -> usize {
        self.local.num_actors()
    }

    fn actors_restart(&self) -> bool {
        true
    }

    fn recv_lent(&mut self, timeout: Duration) -> Result<Option<Lent<'_>>, TransportError> {
        let deadline = Instant::now() + timeout;
        let got = loop {
            if let Some(got) = self.next() {
                break got;
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            self.local.nap((deadline - now).min(REMOTE_LOOK));
        };
        self.take(got)
    }

    fn try_recv_lent(&mut self) -> Result<Option<Lent<'_>>, TransportError> {
        match self.next() {
            Some(got) => self.take(got),
            None => Ok(None),
        }
    }

    fn publish_policy(&mut self, policy: PolicyMessage) {
        self.remote.publish_policy(policy.clone());
        self.local.publish_policy(policy);
    }

    fn send_control(&mut self, actor_id: u32, control: Control) -> Result<(), TransportError> {
        if self.remote.has(actor_id) {
            self.remote.send_control(actor_id, control)
        } else {
            self.local.send_control(actor_id, control)
        }
    }
}
