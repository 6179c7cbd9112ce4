//! An actor's end of the zenoh transport: it joins the run by a query the learner answers only
//! under the run key (getting the run's config back), then sends its batches and reports on
//! its own stream and takes policies and commands, every message sealed with the run key.

use std::time::{Duration, Instant};

use rand::RngCore;
use sqt_common::{ActorReport, Control, PolicyMessage, RowLayout};
use zenoh::handlers::{FifoChannel, FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Session, Wait};

use super::frame::{
    batch_frame_len, get_control, get_policy, put_batch, put_report, FrameHead, FrameKind,
    FrameReader, FrameWriter, LEARNER,
};
use super::key::RunKey;
use super::learner::SQT_VERSION;
use super::link::{declare_error, open_session, RemoteOpenError, RunKeys, Side, ZenohLink, JOIN};
use crate::codec::{
    decode_control, decode_policy, encode_batch, encode_report, row_layout_hash, WireReportHeader,
};
use crate::policy_wait::{self, PolledPolicy};
use crate::{ActorTransport, LentBatch, TransportError};

/// How long a waiting actor naps between looks at the newest policy (the ring channel that
/// holds it has no wait of its own that also watches the learner).
const POLICY_NAP: Duration = Duration::from_millis(5);

/// The longest a waiting actor goes without looking whether the learner is still there.
const LEARNER_LOOK: Duration = Duration::from_millis(100);

/// What an actor needs to join a run on another machine.
#[derive(Clone, Debug)]
pub struct ZenohActorEndpoint {
    /// Where the learner listens.
    pub link: ZenohLink,
    /// The run key (`--key-file`).
    pub key: RunKey,
    /// This actor.
    pub actor_id: u32,
    /// The restart count it asks for: a rejoin after a lost link asks for the next one. The
    /// learner may give a higher one ([`Admission::incarnation`]).
    pub incarnation: u64,
    /// Longest wait for the learner: to connect and be admitted, and for a full link.
    pub peer_timeout: Duration,
}

/// An actor admitted to a run, before it knows its rows (they follow from the config the
/// learner sent).
pub struct Admission {
    actor: ZenohActor,
    /// The run's config, as the learner's `config.toml` holds it.
    pub config_text: String,
    /// Actors the run is configured for.
    pub num_actors: usize,
    /// The restart count the learner gave it (above any this id had in the run, so its seeds
    /// are new): what its seeds derive from.
    pub incarnation: u64,
}

impl Admission {
    /// The actor, sending rows of `rows`.
    pub fn into_actor(mut self, rows: RowLayout) -> ZenohActor {
        self.actor.rows = rows;
        self.actor.layout_hash = row_layout_hash(rows);
        self.actor
    }
}

/// An actor's end of the zenoh transport.
pub struct ZenohActor {
    _session: Session,
    key: RunKey,
    endpoint: ZenohActorEndpoint,
    rows: RowLayout,
    layout_hash: u64,
    up: Publisher<'static>,
    down: Subscriber<FifoChannelHandler<Sample>>,
    policy: Subscriber<RingChannelHandler<Sample>>,
    learner_events: Subscriber<FifoChannelHandler<Sample>>,
    _alive: LivelinessToken,
    /// The admitting learner's session number: frames of another are refused.
    learner_session: u64,
    last_control: u64,
    last_policy: u64,
    latest: Option<PolicyMessage>,
    learner_gone: bool,
    counter: u64,
    sent_batches: u64,
}

/// A join: the nonce and this build's sqt version, sealed under the run key.
fn join_frame(endpoint: &ZenohActorEndpoint, nonce: &[u8; 16]) -> Vec<u8> {
    let head = FrameHead {
        kind: FrameKind::Join,
        sender: endpoint.actor_id,
        incarnation: endpoint.incarnation,
        counter: 0,
    };
    let mut w = FrameWriter::new(head, 16 + SQT_VERSION.len());
    w.bytes(nonce).bytes(SQT_VERSION.as_bytes());
    w.seal(&endpoint.key)
}

/// What the learner's welcome says.
struct Welcome {
    head: FrameHead,
    /// The incarnation the learner gave this actor.
    incarnation: u64,
    num_actors: usize,
    /// The run's `config.toml`.
    config_text: String,
}

/// The learner's answer to the join with `nonce` of actor `id`, checked: its code, its sender
/// and the nonce it echoes.
fn read_welcome(
    key: &RunKey,
    welcome: &[u8],
    nonce: &[u8; 16],
    id: u32,
) -> Result<Welcome, RemoteOpenError> {
    let refused = |reason: String| RemoteOpenError::Refused {
        actor_id: id,
        reason,
    };
    let (head, mut body) = FrameReader::open(key, welcome)
        .map_err(|e| refused(format!("its welcome does not check: {e}")))?;
    let echoed: [u8; 16] = body.array().map_err(|e| refused(e.to_string()))?;
    if head.kind != FrameKind::Welcome || head.sender != LEARNER || echoed != *nonce {
        return Err(refused("its welcome answers another join".into()));
    }
    let incarnation = body.u64().map_err(|e| refused(e.to_string()))?;
    let num_actors = body.u32().map_err(|e| refused(e.to_string()))? as usize;
    Ok(Welcome {
        head,
        incarnation,
        num_actors,
        config_text: String::from_utf8_lossy(body.rest()).into_owned(),
    })
}

impl ZenohActor {
    /// Connects to the learner and joins its run as actor `endpoint.actor_id`, retrying until
    /// the learner answers or `peer_timeout` has passed.
    ///
    /// # Errors
    /// [`RemoteOpenError::NoLearner`] if no learner of this key answered in time,
    /// [`RemoteOpenError::Refused`] with the learner's reason (a wrong key among them), or a
    /// session or declaration that fails.
    pub fn join(endpoint: ZenohActorEndpoint) -> Result<Admission, RemoteOpenError> {
        let deadline = Instant::now() + endpoint.peer_timeout;
        let session = open_session(&endpoint.link, Side::Actor(endpoint.peer_timeout))?;
        let keys = RunKeys::new(&endpoint.key);
        let id = endpoint.actor_id;
        let up = session
            .declare_publisher(keys.up(id))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| declare_error("uplink publisher", e))?;
        let down = session
            .declare_subscriber(keys.down(id))
            .with(FifoChannel::new(1024))
            .wait()
            .map_err(|e| declare_error("command subscriber", e))?;
        let policy = session
            .declare_subscriber(keys.policy())
            .with(RingChannel::new(1))
            .wait()
            .map_err(|e| declare_error("policy subscriber", e))?;
        let learner_events = session
            .liveliness()
            .declare_subscriber(keys.learner_alive())
            .history(true)
            .with(FifoChannel::new(64))
            .wait()
            .map_err(|e| declare_error("learner liveliness subscriber", e))?;
        let mut nonce = [0u8; 16];
        rand::rng().fill_bytes(&mut nonce);
        let alive = session
            .liveliness()
            .declare_token(keys.actor_alive(id, &nonce))
            .wait()
            .map_err(|e| declare_error("actor liveliness token", e))?;
        let join = join_frame(&endpoint, &nonce);
        let welcome = loop {
            if let Some(answer) = ask(&session, &join, deadline, id)? {
                break answer;
            }
            if Instant::now() >= deadline {
                return Err(RemoteOpenError::NoLearner {
                    endpoints: endpoint.link.endpoints.join(", "),
                    waited: endpoint.peer_timeout,
                });
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        let welcome = read_welcome(&endpoint.key, &welcome, &nonce, id)?;
        let endpoint = ZenohActorEndpoint {
            incarnation: welcome.incarnation,
            ..endpoint
        };
        Ok(Admission {
            actor: ZenohActor {
                _session: session,
                key: endpoint.key.clone(),
                learner_session: welcome.head.incarnation,
                last_control: welcome.head.counter,
                last_policy: 0,
                endpoint,
                rows: RowLayout {
                    obs_dim: 0,
                    act_dim: 0,
                },
                layout_hash: 0,
                up,
                down,
                policy,
                learner_events,
                _alive: alive,
                latest: None,
                learner_gone: false,
                counter: 0,
                sent_batches: 0,
            },
            config_text: welcome.config_text,
            num_actors: welcome.num_actors,
            incarnation: welcome.incarnation,
        })
    }

    /// Whether the learner's liveliness token has gone (its process ended, or the link to it
    /// broke): zenoh says so as soon as the link closes, and within its lease if it goes
    /// silent.
    fn check_learner(&mut self) -> Result<(), TransportError> {
        while let Ok(Some(event)) = self.learner_events.try_recv() {
            if event.kind() == SampleKind::Delete {
                self.learner_gone = true;
            }
        }
        if self.learner_gone {
            return Err(TransportError::learner_gone());
        }
        Ok(())
    }

    fn head(&mut self, kind: FrameKind) -> FrameHead {
        self.counter += 1;
        FrameHead {
            kind,
            sender: self.endpoint.actor_id,
            incarnation: self.endpoint.incarnation,
            counter: self.counter,
        }
    }

    /// A learner frame's body, if its code checks, it comes from the admitting learner and it
    /// is newer than `last`.
    fn open_learner_frame<'a>(
        &self,
        bytes: &'a [u8],
        kind: FrameKind,
        last: u64,
    ) -> Option<(u64, FrameReader<'a>)> {
        let (head, body) = FrameReader::open(&self.key, bytes).ok()?;
        (head.kind == kind
            && head.sender == LEARNER
            && head.incarnation == self.learner_session
            && head.counter > last)
            .then_some((head.counter, body))
    }

    /// Takes the newest policy, if one arrived.
    fn poll_policy(&mut self) {
        let Ok(Some(sample)) = self.policy.try_recv() else {
            return;
        };
        let bytes = sample.payload().to_bytes();
        let Some((counter, mut body)) =
            self.open_learner_frame(&bytes, FrameKind::Policy, self.last_policy)
        else {
            return;
        };
        let Ok(h) = get_policy(&mut body) else {
            return;
        };
        let mut floats = Vec::new();
        if body.f32s_into(&mut floats).is_ok() {
            self.last_policy = counter;
            self.latest = Some(decode_policy(h, &floats));
        }
    }

    /// The next command, if one is queued. One of a kind this version does not know comes
    /// from a learner of another sqt version: an error, never taken for another command.
    fn take_control(&mut self, sample: &Sample) -> Result<Option<Control>, TransportError> {
        let bytes = sample.payload().to_bytes();
        let Some((counter, mut body)) =
            self.open_learner_frame(&bytes, FrameKind::Control, self.last_control)
        else {
            return Ok(None);
        };
        self.last_control = counter;
        let Ok(wire) = get_control(&mut body) else {
            return Ok(None);
        };
        decode_control(wire)
            .map(Some)
            .map_err(|kind| TransportError::Unreadable {
                peer: "learner".into(),
                what: format!("a command of unknown kind {kind}"),
            })
    }

    fn put(&mut self, frame: Vec<u8>) -> Result<(), TransportError> {
        self.check_learner()?;
        self.up
            .put(frame)
            .wait()
            .map_err(|_| TransportError::learner_gone())
    }

    fn report_header(&self) -> WireReportHeader {
        WireReportHeader {
            actor_id: self.endpoint.actor_id,
            incarnation: self.endpoint.incarnation,
            after_batches: self.sent_batches,
            ..WireReportHeader::default()
        }
    }
}

/// Asks `join`'s query once: `Some(welcome)`, `None` if no learner answered, an error if one
/// refused.
fn ask(
    session: &Session,
    join: &[u8],
    deadline: Instant,
    actor_id: u32,
) -> Result<Option<Vec<u8>>, RemoteOpenError> {
    let wait = deadline
        .saturating_duration_since(Instant::now())
        .clamp(Duration::from_millis(100), Duration::from_secs(2));
    let replies = session
        .get(JOIN)
        .payload(join.to_vec())
        .timeout(wait)
        .wait()
        .map_err(|e| declare_error("join query", e))?;
    let mut refusal = None;
    while let Ok(reply) = replies.recv() {
        match reply.into_result() {
            Ok(sample) => return Ok(Some(sample.payload().to_bytes().into_owned())),
            // Another run's learner on the same network refuses too; only the last word
            // counts if no learner admits.
            Err(e) => refusal = Some(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
        }
    }
    match refusal {
        Some(reason) => Err(RemoteOpenError::Refused { actor_id, reason }),
        None => Ok(None),
    }
}

impl PolledPolicy for ZenohActor {
    fn poll_policy(&mut self) -> Result<(), TransportError> {
        ZenohActor::poll_policy(self);
        Ok(())
    }

    fn latest(&self) -> Option<&PolicyMessage> {
        self.latest.as_ref()
    }

    fn check_learner(&mut self) -> Result<(), TransportError> {
        ZenohActor::check_learner(self)
    }

    fn nap(&self, limit: Duration) {
        std::thread::sleep(limit.min(POLICY_NAP));
    }
}

impl ActorTransport for ZenohActor {
    fn send_transitions(&mut self, batch: LentBatch<'_>) -> Result<(), TransportError> {
        let row_len = self.rows.row_len().max(1);
        let rows = batch.rows.len() / row_len;
        let wire = encode_batch(
            batch.header,
            rows as u32,
            self.endpoint.incarnation,
            self.layout_hash,
        );
        let head = self.head(FrameKind::Batch);
        let mut w = FrameWriter::new(head, batch_frame_len(self.rows, rows));
        put_batch(&mut w, &wire);
        w.f32s(batch.rows);
        self.put(w.seal(&self.key))?;
        self.sent_batches += 1;
        Ok(())
    }

    fn send_report(&mut self, report: ActorReport) -> Result<(), TransportError> {
        for (header, bytes) in encode_report(report, self.report_header(), self.rows) {
            let head = self.head(FrameKind::Report);
            let mut w = FrameWriter::new(head, 64 + bytes.len());
            put_report(&mut w, &header);
            w.bytes(&bytes);
            self.put(w.seal(&self.key))?;
        }
        Ok(())
    }

    fn latest_policy(
        &mut self,
        newer_than: Option<u64>,
    ) -> Result<Option<PolicyMessage>, TransportError> {
        self.poll_policy();
        if self.latest.is_none() {
            self.check_learner()?;
        }
        Ok(self
            .latest
            .as_ref()
            .filter(|p| newer_than.is_none_or(|v| p.version > v))
            .cloned())
    }

    fn wait_policy(
        &mut self,
        min_version: u64,
        timeout: Duration,
    ) -> Result<PolicyMessage, TransportError> {
        policy_wait::wait_policy(self, min_version, timeout)
    }

    fn recv_control(&mut self, timeout: Duration) -> Result<Control, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(c) = self.try_recv_control()? {
                return Ok(c);
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(TransportError::Timeout {
                    what: "a command",
                    peer: "learner".into(),
                    waited: timeout,
                });
            }
            if let Ok(Some(sample)) = self.down.recv_timeout((deadline - now).min(LEARNER_LOOK)) {
                if let Some(c) = self.take_control(&sample)? {
                    return Ok(c);
                }
            }
        }
    }

    fn try_recv_control(&mut self) -> Result<Option<Control>, TransportError> {
        while let Ok(Some(sample)) = self.down.try_recv() {
            if let Some(c) = self.take_control(&sample)? {
                return Ok(Some(c));
            }
        }
        self.poll_policy();
        self.check_learner()?;
        Ok(None)
    }
}
