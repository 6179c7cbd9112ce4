//! The learner's end of the zenoh transport: it admits actors whose join checks under the run
//! key, takes their batches and reports from one stream per actor, and broadcasts policies and
//! sends commands back, every message sealed with the run key.

use std::collections::{BTreeSet, HashSet, VecDeque};
use std::time::{Duration, Instant};

use rand::RngCore;
use sqt_common::{Control, PolicyMessage, RowLayout};
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::{Query, Queryable};
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Session, Wait};

use super::broadcast::PolicyBroadcaster;
use super::frame::{put_control, FrameHead, FrameKind, FrameReader, FrameWriter, LEARNER};
use super::key::RunKey;
use super::link::{declare_error, open_session, RemoteOpenError, RunKeys, Side, ZenohLink, JOIN};
use super::refused_links;
use super::uplink::{decode_uplink, UplinkItem};
use crate::codec::{encode_control, row_layout_hash, BatchCheck, HeldProbeRows};
use crate::{Incoming, LearnerTransport, Lent, LentBatch, TransportError};
use admission::Member;
pub(crate) use admission::SQT_VERSION;

mod admission;

/// Batches (and reports) the learner's uplink buffer holds before zenoh stops reading the
/// actors' links, which makes them wait: lossless, like the iceoryx2 transport's buffer.
const UPLINK_BUFFER: usize = 1024;

/// The longest a waiting learner goes without looking at joins and departures.
const WAIT_SLICE: Duration = Duration::from_millis(20);

/// What the learner needs to serve remote actors.
#[derive(Clone, Debug)]
pub struct ZenohLearnerEndpoint {
    /// Where to listen.
    pub link: ZenohLink,
    /// The run key.
    pub key: RunKey,
    /// Actors the run is configured for.
    pub num_actors: usize,
    /// The learner's rows: batches of another layout are refused on arrival.
    pub rows: RowLayout,
    /// The run's config (`config.toml`'s text): an admitted actor gets it with its welcome.
    pub config_text: String,
}

/// The remote actors of a run so far.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RemoteCensus {
    /// Ids that joined through zenoh at least once.
    pub joined: BTreeSet<u32>,
    /// Joins refused (wrong key, another sqt version, an id out of range or taken).
    pub refused_joins: u64,
    /// Messages dropped unread: their code did not check, or their sender had not joined.
    pub refused_messages: u64,
    /// Connections to the learner's port that zenoh closed before they became a session (not
    /// a zenoh peer: random bytes, another protocol), seen since this learner opened.
    pub refused_connections: u64,
}

/// The learner's end of the zenoh transport.
pub struct ZenohLearner {
    key: RunKey,
    keys: RunKeys,
    config_text: String,
    check: BatchCheck,
    joins: Queryable<FifoChannelHandler<Query>>,
    uplink: Subscriber<FifoChannelHandler<Sample>>,
    departures: Subscriber<FifoChannelHandler<Sample>>,
    _alive: LivelinessToken,
    policy: PolicyBroadcaster,
    down: Vec<Publisher<'static>>,
    members: Vec<Option<Member>>,
    /// Per actor id, the highest incarnation admitted so far: the next process of that id
    /// gets a higher one, hence seeds of its own.
    admitted: Vec<Option<u64>>,
    /// Nonces of the joins admitted: a join replayed by someone who saw it is refused.
    used_nonces: HashSet<[u8; 16]>,
    /// Ids a local actor holds: a remote join for one is refused.
    held_locally: BTreeSet<u32>,
    probe_rows: HeldProbeRows,
    ready: VecDeque<Incoming>,
    /// Actors whose departure was seen, reported once their last messages are taken.
    leaving: Vec<u32>,
    /// The rows lent last.
    rows_buf: Vec<f32>,
    latest: Option<PolicyMessage>,
    /// This learner process's number: frames of an earlier learner are told apart.
    session_id: u64,
    /// Frames sent, for the actors' replay check.
    counter: u64,
    /// The process's count of refused links when the learner last looked.
    links_refused_before: u64,
    census: RemoteCensus,
    /// Keeps the declarations above alive; dropped last, after the broadcast thread ended.
    _session: Session,
}

impl ZenohLearner {
    /// Listens for the run's remote actors.
    ///
    /// # Errors
    /// [`RemoteOpenError`] if zenoh refuses the settings, the port is taken or a declaration
    /// fails.
    pub fn open(endpoint: ZenohLearnerEndpoint) -> Result<Self, RemoteOpenError> {
        refused_links::count_refused_links();
        let links_refused_before = refused_links::refused_link_count();
        let session = open_session(&endpoint.link, Side::Learner)?;
        let keys = RunKeys::new(&endpoint.key);
        let joins = session
            .declare_queryable(JOIN)
            .with(FifoChannel::new(64))
            .wait()
            .map_err(|e| declare_error("join queryable", e))?;
        let uplink = session
            .declare_subscriber(keys.every_up())
            .with(FifoChannel::new(UPLINK_BUFFER))
            .wait()
            .map_err(|e| declare_error("uplink subscriber", e))?;
        let departures = session
            .liveliness()
            .declare_subscriber(keys.every_actor_alive())
            .with(FifoChannel::new(256))
            .wait()
            .map_err(|e| declare_error("actor liveliness subscriber", e))?;
        let alive = session
            .liveliness()
            .declare_token(keys.learner_alive())
            .wait()
            .map_err(|e| declare_error("learner liveliness token", e))?;
        // Block, not drop: a policy an actor waits for must not vanish on a busy link (zenoh
        // closes a link that stays blocked, which makes its actor rejoin).
        let policy = session
            .declare_publisher(keys.policy())
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| declare_error("policy publisher", e))?;
        let down = (0..endpoint.num_actors as u32)
            .map(|id| {
                session
                    .declare_publisher(keys.down(id))
                    .congestion_control(CongestionControl::Block)
                    .wait()
                    .map_err(|e| declare_error(format!("command publisher of actor {id}"), e))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let policy = PolicyBroadcaster::start(policy, endpoint.key.clone());
        Ok(ZenohLearner {
            check: BatchCheck {
                num_actors: endpoint.num_actors,
                own: endpoint.rows,
                own_hash: row_layout_hash(endpoint.rows),
            },
            _session: session,
            key: endpoint.key,
            keys,
            config_text: endpoint.config_text,
            joins,
            uplink,
            departures,
            _alive: alive,
            policy,
            down,
            members: vec![None; endpoint.num_actors],
            admitted: vec![None; endpoint.num_actors],
            used_nonces: HashSet::new(),
            held_locally: BTreeSet::new(),
            probe_rows: HeldProbeRows::default(),
            ready: VecDeque::new(),
            leaving: Vec::new(),
            rows_buf: Vec::new(),
            latest: None,
            session_id: rand::rng().next_u64(),
            counter: 0,
            links_refused_before,
            census: RemoteCensus::default(),
        })
    }

    /// The remote actors so far.
    pub fn census(&self) -> &RemoteCensus {
        &self.census
    }

    /// Whether actor `id` is in the run through zenoh now.
    pub fn has(&self, id: u32) -> bool {
        self.members.get(id as usize).is_some_and(Option::is_some)
    }

    /// Says whether a local actor holds `id` (a remote join for it is refused meanwhile).
    pub fn set_held_locally(&mut self, id: u32, held: bool) {
        if held {
            self.held_locally.insert(id);
        } else {
            self.held_locally.remove(&id);
        }
    }

    /// The head of the learner's next frame.
    fn head(&mut self, kind: FrameKind) -> FrameHead {
        self.counter += 1;
        FrameHead {
            kind,
            sender: LEARNER,
            incarnation: self.session_id,
            counter: self.counter,
        }
    }

    fn refuse(&mut self, actor_id: u32, reason: String) {
        self.census.refused_messages += 1;
        self.ready.push_back(Incoming::Refused { actor_id, reason });
    }

    /// Sends the latest policy again (a newly joined actor has none: zenoh keeps no history).
    fn send_latest_policy(&mut self) {
        if let Some(policy) = self.latest.clone() {
            self.put_policy(policy);
        }
    }

    /// Hands `policy` to the broadcast thread under the learner's next frame head.
    fn put_policy(&mut self, policy: PolicyMessage) {
        let head = self.head(FrameKind::Policy);
        self.policy.send(head, policy);
    }

    /// Takes one uplink sample: checks its code, its sender and its order, then decodes it.
    fn take(&mut self, sample: &Sample) -> UplinkItem {
        let from = self.keys.parse_up(sample.key_expr().as_str());
        let bytes = sample.payload().to_bytes();
        let (head, body) = match FrameReader::open(&self.key, &bytes) {
            Ok(opened) => opened,
            Err(e) => {
                let reason = format!("message dropped: {e}");
                self.refuse(from.unwrap_or(u32::MAX), reason);
                return UplinkItem::Nothing;
            }
        };
        let id = head.sender;
        let member = (Some(id) == from)
            .then(|| self.members.get_mut(id as usize).and_then(Option::as_mut))
            .flatten();
        let Some(member) = member.filter(|m| m.incarnation == head.incarnation) else {
            // A message of an incarnation that left, or of one that never joined.
            self.census.refused_messages += 1;
            return UplinkItem::Nothing;
        };
        if head.counter <= member.last_counter {
            self.refuse(
                id,
                format!("message {} of actor {id} replayed", head.counter),
            );
            return UplinkItem::Nothing;
        }
        member.last_counter = head.counter;
        decode_uplink(
            id,
            head.kind,
            body,
            &self.check,
            &mut self.rows_buf,
            &mut self.probe_rows,
        )
    }

    /// Answers waiting joins and notes departures. A departure becomes `Left` only once no
    /// message is waiting, so it never overtakes the last batches its actor sent.
    fn look_around(&mut self) {
        while let Ok(Some(query)) = self.joins.try_recv() {
            self.answer(&query);
        }
        self.note_departures();
        self.note_refused_links();
    }

    /// Counts and hands over the connections zenoh closed before they became a session.
    fn note_refused_links(&mut self) {
        let refused = refused_links::refused_link_count();
        if refused == self.links_refused_before {
            return;
        }
        let latest = refused_links::latest_refusal();
        for _ in self.links_refused_before..refused {
            self.census.refused_connections += 1;
            self.ready.push_back(Incoming::Refused {
                actor_id: u32::MAX,
                reason: format!("a connection to the learner's port sent no zenoh handshake and was closed (zenoh: {latest})"),
            });
        }
        self.links_refused_before = refused;
    }

    /// Notes the actors whose liveliness token was withdrawn.
    fn note_departures(&mut self) {
        while let Ok(Some(sample)) = self.departures.try_recv() {
            if sample.kind() != SampleKind::Delete {
                continue;
            }
            let Some((id, nonce)) = self.keys.parse_actor_alive(sample.key_expr().as_str()) else {
                continue;
            };
            let current = self.members.get(id as usize).copied().flatten();
            if current.is_some_and(|m| m.nonce == nonce) {
                self.leaving.push(id);
            }
        }
    }

    /// Waits up to `timeout` until every remote actor has left, joins unanswered: a learner
    /// that has told its actors to stop keeps its session that long, so that its last commands
    /// are not lost with it.
    pub fn wait_departures(&mut self, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        loop {
            self.note_departures();
            for id in std::mem::take(&mut self.leaving) {
                self.members[id as usize] = None;
            }
            if self.members.iter().all(Option::is_none) || Instant::now() >= deadline {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The next message without waiting (a batch's rows left in `rows_buf`): what is ready,
    /// else the next uplink sample that is one (`sample` first, if given), else a departure or a
    /// join.
    pub(crate) fn next(&mut self, mut sample: Option<Sample>) -> Option<UplinkItem> {
        let mut looked = false;
        loop {
            if let Some(m) = self.ready.pop_front() {
                return Some(UplinkItem::Message(m));
            }
            let next = match sample.take() {
                Some(s) => Some(s),
                None => self.uplink.try_recv().ok().flatten(),
            };
            if let Some(s) = next {
                match self.take(&s) {
                    UplinkItem::Nothing => continue,
                    taken => return Some(taken),
                }
            }
            // Nothing is waiting from the actors: departures seen before now are final.
            for id in std::mem::take(&mut self.leaving) {
                if self.members[id as usize].take().is_some() {
                    self.ready.push_back(Incoming::Left { actor_id: id });
                }
            }
            if looked && self.ready.is_empty() {
                return None;
            }
            self.look_around();
            looked = true;
        }
    }

    /// What [`ZenohLearner::next`] took, as the transport hands it over.
    pub(crate) fn lend(&self, taken: UplinkItem) -> Option<Lent<'_>> {
        match taken {
            UplinkItem::Batch(header) => Some(Lent::Transitions(LentBatch {
                header,
                rows: &self.rows_buf,
            })),
            UplinkItem::Message(m) => Some(Lent::Message(m)),
            UplinkItem::Nothing => None,
        }
    }
}

impl LearnerTransport for ZenohLearner {
    fn num_actors(&self) -> usize {
        self.members.len()
    }

    fn actors_restart(&self) -> bool {
        true
    }

    fn recv_lent(&mut self, timeout: Duration) -> Result<Option<Lent<'_>>, TransportError> {
        let deadline = Instant::now() + timeout;
        let mut sample = None;
        loop {
            // A sample may turn out to be nothing to hand over (probe rows kept for their
            // evaluation, a refused frame): wait on until the deadline then.
            if sample.is_some() || self.ready_now() {
                if let Some(taken) = self.next(sample.take()) {
                    return Ok(self.lend(taken));
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            sample = self
                .uplink
                .recv_timeout((deadline - now).min(WAIT_SLICE))
                .ok()
                .flatten();
        }
    }

    fn try_recv_lent(&mut self) -> Result<Option<Lent<'_>>, TransportError> {
        Ok(self.next(None).and_then(|taken| self.lend(taken)))
    }

    fn publish_policy(&mut self, policy: PolicyMessage) {
        // With no remote actor there is nobody to send it to (a joining actor gets the
        // latest at its welcome).
        if self.members.iter().any(Option::is_some) {
            self.put_policy(policy.clone());
        }
        self.latest = Some(policy);
    }

    fn send_control(&mut self, actor_id: u32, control: Control) -> Result<(), TransportError> {
        if actor_id as usize >= self.members.len() {
            return Err(TransportError::PeerGone {
                peer: format!("actor {actor_id}"),
            });
        }
        // An actor that is not in the run misses the command and gets fresh credits when it
        // joins, as with the iceoryx2 transport.
        if self.has(actor_id) {
            let head = self.head(FrameKind::Control);
            let mut w = FrameWriter::new(head, 32);
            put_control(&mut w, &encode_control(control));
            let _ = self.down[actor_id as usize].put(w.seal(&self.key)).wait();
        }
        Ok(())
    }
}

impl ZenohLearner {
    /// Whether a message can be taken now (answering joins and noting departures on the way).
    pub(crate) fn ready_now(&mut self) -> bool {
        if !self.ready.is_empty() || !self.uplink.is_empty() {
            return true;
        }
        self.look_around();
        if !self.leaving.is_empty() {
            return true;
        }
        !self.ready.is_empty() || !self.uplink.is_empty()
    }
}
