//! Transport throughput and latency.
//!
//! Transitions per second to the learner in batches of Hopper-size rows (11 obs, 3 act: 28
//! floats), of 32 rows (`transitions_per_batch`'s default: what a run's actors send) and of
//! 256, over four transports: iceoryx2 from 2 actor processes through the real
//! `IpcActor`/`IpcLearner` (lossless, event wake-ups, rows lent straight from shared memory by
//! `recv_lent`), zenoh over loopback TCP from 2 remote actor processes through the real
//! `ZenohActor`/`ZenohLearner` (every frame sealed and checked with the run key, rows decoded
//! into the learner's buffer), the crossbeam in-process transport from 2 threads (`recv_lent`,
//! the batch moved, not copied), and a Unix-domain-socket baseline from 2 processes (the kernel
//! copies each batch into the learner's buffer, which `read_exact` fills in place). Groups:
//! - `transport/read_11obs_3act`: the learner reads every value of every batch, validating it
//!   with `RowCheck` (finite, actions in [−1, 1], flags 0 or 1), and keeps nothing: what the
//!   transport itself delivers.
//! - `transport/transitions_11obs_3act`: each batch validated and then stored with
//!   `ReplayBuffer::push_rows` into a replay of the learner's default capacity, as the learner
//!   loop does: the figure a run sees, where the store's memory traffic is shared by every
//!   transport.
//! - In both groups, a fourth line for reference: a bare ring of batch slots between one
//!   producer thread and the learner's thread (`bare_ring`), without iceoryx2 or syscalls.
//! - `transport/row_check_11obs_3act`: that validation alone, on a batch in the learner's cache.
//! - After criterion: policy broadcast latency of a 1 MB weight vector (262,144 f32) to 4
//!   subscriber processes, from before the learner writes the sample to after each subscriber
//!   has copied it out, p50 and p99 over 200 broadcasts, over iceoryx2 and over zenoh; then a cache line's round trip
//!   between two cores, which tells which placement a VM's vCPUs had during the run.
//!
//! The actor processes are this bench binary re-run with `SQT_TRANSPORT_BENCH_CHILD` set.

use std::cell::UnsafeCell;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use criterion::measurement::WallTime;
use criterion::{criterion_group, BenchmarkGroup, BenchmarkId, Criterion, Throughput};
use crossbeam::utils::CachePadded;
use sqt_common::{BatchHeader, RowLayout, RunConfig, TransitionBatch};
use sqt_learner::{ReplayBuffer, RowCheck};
use sqt_transport::ipc::{ActorEndpoint, IpcActor, IpcDomain, IpcLearner, LearnerEndpoint};
use sqt_transport::remote::{
    RunKey, ZenohActor, ZenohActorEndpoint, ZenohLearner, ZenohLearnerEndpoint, ZenohLink, KEY_FILE,
};
use sqt_transport::{in_process, ActorTransport, LearnerTransport, Lent, LentBatch};

use latency::{core_round_trip, policy_latency, time_broadcasts};

mod latency;

const ROWS: RowLayout = RowLayout {
    obs_dim: 11,
    act_dim: 3,
};
/// Rows per batch: `RunConfig::default().transitions_per_batch` (32), and a large batch.
fn batch_sizes() -> [usize; 2] {
    [RunConfig::default().transitions_per_batch, 256]
}
const CHILD_ENV: &str = "SQT_TRANSPORT_BENCH_CHILD";
const POLICY_FLOATS: usize = 262_144;
const BROADCASTS: u64 = 200;

fn batch(actor_id: u32, batch_rows: usize) -> TransitionBatch {
    let mut rows = Vec::with_capacity(batch_rows * ROWS.row_len());
    for i in 0..batch_rows {
        let v = i as f32 * 1e-3;
        ROWS.push(&mut rows, &[v; 11], &[0.5; 3], 1.0, &[v; 11], false, false);
    }
    TransitionBatch {
        header: BatchHeader {
            actor_id,
            policy_version: 0,
            obs_dim: 11,
            act_dim: 3,
            env_steps: 0,
        },
        rows,
    }
}

/// Reads every value.
fn consume(rows: &[f32]) -> f32 {
    std::hint::black_box(rows.iter().sum::<f32>())
}

/// What the learner does with each batch of a group.
#[derive(Clone, Copy, Debug)]
enum Sink {
    /// Validate every value (reads them all), keep nothing.
    Read,
    /// What the learner loop does: validate every value, then store every row.
    Store,
}

impl Sink {
    fn group(self) -> &'static str {
        match self {
            Sink::Read => "transport/read_11obs_3act",
            Sink::Store => "transport/transitions_11obs_3act",
        }
    }

    /// Where the group stores rows: a replay of the learner's default capacity for `Store`.
    fn replay(self) -> Option<ReplayBuffer> {
        let capacity = RunConfig::default().replay_capacity;
        matches!(self, Sink::Store)
            .then(|| ReplayBuffer::new(ROWS.obs_dim, ROWS.act_dim, capacity, 0))
    }

    fn take(check: &RowCheck, replay: &mut Option<ReplayBuffer>, rows: &[f32]) {
        assert_eq!(check.check(rows), None, "the bench's rows are valid");
        if let Some(replay) = replay {
            replay.push_rows(rows);
        }
    }
}

/// The bytes of `rows`, as the socket baseline sends and receives them (same machine, so
/// native byte order; reading into the rows in place spares the baseline a decoding copy).
fn as_bytes_mut(rows: &mut [f32]) -> &mut [u8] {
    // SAFETY: u8 has alignment 1, the length covers exactly the floats' bytes, every bit
    // pattern is a valid f32, and the borrow of `rows` is held for the slice's lifetime.
    unsafe { std::slice::from_raw_parts_mut(rows.as_mut_ptr().cast::<u8>(), size_of_val(rows)) }
}

fn domain_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sqt-bench-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn spawn_child(role: &str) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .env(CHILD_ENV, role)
        .stdout(Stdio::piped())
        .spawn()
        .expect("bench child starts")
}

fn endpoint(dir: &Path, num_actors: usize, actor_id: u32, batch_rows: usize) -> ActorEndpoint {
    ActorEndpoint {
        domain: IpcDomain::for_run_dir(dir).unwrap(),
        num_actors,
        actor_id,
        incarnation: 0,
        rows: ROWS,
        transitions_per_batch: batch_rows,
        peer_timeout: Duration::from_secs(30),
    }
}

/// A socket message: the payload's byte length in the first two floats' bits, then the rows,
/// so that one `write` sends it and one `read_exact` takes it in place.
fn socket_message(rows: &[f32]) -> Vec<f32> {
    let len = size_of_val(rows) as u64;
    let mut message = vec![
        f32::from_bits(len as u32),
        f32::from_bits((len >> 32) as u32),
    ];
    message.extend_from_slice(rows);
    message
}

/// The payload of a [`socket_message`], after checking its length.
fn socket_payload(message: &[f32]) -> &[f32] {
    let len = u64::from(message[0].to_bits()) | (u64::from(message[1].to_bits()) << 32);
    let rows = &message[2..];
    assert_eq!(
        len,
        size_of_val(rows) as u64,
        "socket message of the expected size"
    );
    rows
}

/// A child process (`KIND:ID:ROWS:PATH`): publish transitions, feed a socket, or time policy
/// broadcasts.
fn child(role: &str) {
    let mut parts = role.splitn(4, ':');
    let kind = parts.next().unwrap();
    let id: u32 = parts.next().unwrap().parse().unwrap();
    let batch_rows: usize = parts.next().unwrap().parse().unwrap();
    let path = PathBuf::from(parts.next().unwrap());
    match kind {
        "ipc" => {
            let mut actor = IpcActor::open(endpoint(&path, 2, id, batch_rows)).unwrap();
            let b = batch(id, batch_rows);
            // As the actor does: the transport copies the rows into a loaned shared-memory
            // sample. Lossless: blocks while the learner's buffer is full; killed by the
            // parent.
            while actor.send_transitions(LentBatch::from(&b)).is_ok() {}
        }
        "zenoh" => {
            let mut actor = zenoh_actor(&path, id).into_actor(ROWS);
            let b = batch(id, batch_rows);
            // Lossless like iceoryx2: a full learner buffer stops zenoh reading the link, and
            // the put blocks. Killed by the parent.
            while actor.send_transitions(LentBatch::from(&b)).is_ok() {}
        }
        "zenoh-policy" => {
            let mut actor = zenoh_actor(&path, id).into_actor(RowLayout {
                obs_dim: 1,
                act_dim: 1,
            });
            time_broadcasts(&mut actor);
        }
        "socket" => {
            let mut stream = UnixStream::connect(&path).unwrap();
            let mut message = socket_message(&batch(id, batch_rows).rows);
            while stream.write_all(as_bytes_mut(&mut message)).is_ok() {}
        }
        "policy" => {
            let mut endpoint = endpoint(&path, 4, id, 1);
            endpoint.rows = RowLayout {
                obs_dim: 1,
                act_dim: 1,
            };
            let mut actor = IpcActor::open(endpoint).unwrap();
            time_broadcasts(&mut actor);
        }
        other => panic!("unknown bench child role {other}"),
    }
}

/// A zenoh bench run in `dir`: its loopback endpoint (in `endpoint.txt`) and run key.
fn zenoh_run(dir: &Path) -> (String, RunKey) {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    std::fs::write(dir.join("endpoint.txt"), &endpoint).unwrap();
    (
        endpoint,
        RunKey::read_or_create(&dir.join(KEY_FILE)).unwrap(),
    )
}

fn zenoh_learner(dir: &Path, num_actors: usize, rows: RowLayout) -> ZenohLearner {
    let (endpoint, key) = zenoh_run(dir);
    ZenohLearner::open(ZenohLearnerEndpoint {
        link: ZenohLink {
            endpoints: vec![endpoint],
            config_file: None,
        },
        key,
        num_actors,
        rows,
        config_text: String::new(),
    })
    .unwrap()
}

/// A remote actor of the zenoh bench run in `dir`, admitted.
fn zenoh_actor(dir: &Path, id: u32) -> sqt_transport::remote::Admission {
    let endpoint = std::fs::read_to_string(dir.join("endpoint.txt")).unwrap();
    ZenohActor::join(ZenohActorEndpoint {
        link: ZenohLink {
            endpoints: vec![endpoint],
            config_file: None,
        },
        key: RunKey::read(&dir.join(KEY_FILE)).unwrap(),
        actor_id: id,
        incarnation: 0,
        peer_timeout: Duration::from_secs(30),
    })
    .unwrap()
}

fn transitions(c: &mut Criterion) {
    for sink in [Sink::Read, Sink::Store] {
        let mut group = c.benchmark_group(sink.group());
        group.measurement_time(Duration::from_secs(5));
        for batch_rows in batch_sizes() {
            group.throughput(Throughput::Elements(batch_rows as u64));
            transitions_into(&mut group, sink, batch_rows);
        }
        group.finish();
    }
}

/// The transports' benches of `batch_rows`-row batches, each taking them into `sink`.
fn transitions_into(group: &mut BenchmarkGroup<'_, WallTime>, sink: Sink, batch_rows: usize) {
    let id = |transport: &str| BenchmarkId::new(transport, batch_rows);
    let mut stored = sink.replay();
    let check = RowCheck::new(ROWS);
    // iceoryx2: 2 actor processes -> this process.
    let dir = domain_dir(&format!("ipc-{sink:?}-{batch_rows}"));
    let domain = IpcDomain::for_run_dir(&dir).unwrap();
    let learner = IpcLearner::open(LearnerEndpoint {
        domain: domain.clone(),
        num_actors: 2,
        rows: ROWS,
        policy_params: 16,
    })
    .unwrap();
    let mut take = |rows: &[f32]| Sink::take(&check, &mut stored, rows);
    from_processes(
        group,
        id("iceoryx2_2_processes"),
        learner,
        "ipc",
        batch_rows,
        &dir,
        &mut take,
    );
    domain.remove_all();
    let _ = std::fs::remove_dir_all(&dir);

    // zenoh: 2 remote actor processes -> this process over loopback TCP. Their joins are
    // answered inside `recv_lent`, during criterion's warm-up.
    let dir = domain_dir(&format!("zenoh-{sink:?}-{batch_rows}"));
    let learner = zenoh_learner(&dir, 2, ROWS);
    from_processes(
        group,
        id("zenoh_tcp_2_processes"),
        learner,
        "zenoh",
        batch_rows,
        &dir,
        &mut take,
    );
    let _ = std::fs::remove_dir_all(&dir);

    // crossbeam: 2 actor threads -> this thread, each iteration batch sent then taken.
    from_threads(group, id("crossbeam_2_threads"), batch_rows, &mut take);

    // A bare ring from 1 producer thread: the cost of moving rows between two cores alone.
    group.bench_function(id("bare_ring_1_producer_thread"), |b| {
        b.iter_custom(|iters| bare_ring(iters, batch_rows, &mut take))
    });

    // Unix-domain sockets: 2 processes -> this process, one length-prefixed message per
    // batch.
    let dir = domain_dir(&format!("socket-{sink:?}-{batch_rows}"));
    from_sockets(
        group,
        id("unix_socket_copy_2_processes"),
        batch_rows,
        &dir,
        &mut take,
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Benches the in-process transport taking the batches of 2 actor threads, each batch handed
/// to `take`: each iteration one batch sent, then taken.
fn from_threads(
    group: &mut BenchmarkGroup<'_, WallTime>,
    id: BenchmarkId,
    batch_rows: usize,
    take: &mut impl FnMut(&[f32]),
) {
    group.bench_function(id, |b| {
        b.iter_custom(|iters| {
            let (mut learner, actors) = in_process(2);
            let per_actor = iters.div_ceil(2);
            let started = Instant::now();
            std::thread::scope(|s| {
                for (actor_id, mut actor) in actors.into_iter().enumerate() {
                    s.spawn(move || {
                        let b = batch(actor_id as u32, batch_rows);
                        for _ in 0..per_actor {
                            actor.send_transitions(LentBatch::from(&b)).unwrap();
                        }
                    });
                }
                let mut got = 0;
                while got < 2 * per_actor {
                    if let Some(Lent::Transitions(t)) =
                        learner.recv_lent(Duration::from_secs(10)).unwrap()
                    {
                        take(t.rows);
                        got += 1;
                    }
                }
            });
            started.elapsed()
        })
    });
}

/// Benches reading the batches of 2 child processes from Unix-domain sockets in `dir`, one
/// length-prefixed message per batch, each batch handed to `take`.
fn from_sockets(
    group: &mut BenchmarkGroup<'_, WallTime>,
    id: BenchmarkId,
    batch_rows: usize,
    dir: &Path,
    take: &mut impl FnMut(&[f32]),
) {
    let socket = dir.join("transitions.sock");
    let listener = UnixListener::bind(&socket).unwrap();
    let mut children: Vec<Child> = (0..2)
        .map(|actor| spawn_child(&format!("socket:{actor}:{batch_rows}:{}", socket.display())))
        .collect();
    let mut streams: Vec<UnixStream> = (0..2).map(|_| listener.accept().unwrap().0).collect();
    let mut message = vec![0f32; 2 + batch_rows * ROWS.row_len()];
    let mut turn = 0;
    group.bench_function(id, |b| {
        b.iter(|| {
            let stream = &mut streams[turn % 2];
            turn += 1;
            stream.read_exact(as_bytes_mut(&mut message)).unwrap();
            take(socket_payload(&message))
        })
    });
    drop(streams);
    for mut c in children.drain(..) {
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// Benches `learner` taking the batches of 2 child processes of `role` (run in `dir`), each
/// batch handed to `take`; the children are killed afterwards, the learner dropped.
fn from_processes(
    group: &mut BenchmarkGroup<'_, WallTime>,
    id: BenchmarkId,
    mut learner: impl LearnerTransport,
    role: &str,
    batch_rows: usize,
    dir: &Path,
    take: &mut impl FnMut(&[f32]),
) {
    let mut children: Vec<Child> = (0..2)
        .map(|actor| spawn_child(&format!("{role}:{actor}:{batch_rows}:{}", dir.display())))
        .collect();
    group.bench_function(id, |b| {
        b.iter(|| loop {
            match learner.recv_lent(Duration::from_secs(30)).unwrap() {
                Some(Lent::Transitions(t)) => break take(t.rows),
                Some(_) => {}
                None => panic!("no batch from the {role} actor processes"),
            }
        })
    });
    for mut c in children.drain(..) {
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// Slots of the bare ring: as many batches as the learner's iceoryx2 buffer holds per actor.
const RING_SLOTS: usize = 1024;

/// A ring of batch slots shared by one producer thread and one consumer thread.
struct Ring {
    slots: Vec<UnsafeCell<Vec<f32>>>,
    /// Batches published (the producer's count); the slot of batch `i` is `i % RING_SLOTS`.
    published: CachePadded<AtomicU64>,
    /// Batches handed back (the consumer's count).
    released: CachePadded<AtomicU64>,
}

// SAFETY: a slot is written only by the producer while `published <= i < released +
// RING_SLOTS` says the consumer is done with it, and read only by the consumer while
// `released <= i < published` says the producer is; the Release stores and Acquire loads of
// the two counters order those accesses.
unsafe impl Sync for Ring {}

impl Ring {
    /// The slot of batch `i`.
    fn slot(&self, i: u64) -> *mut Vec<f32> {
        self.slots[(i % RING_SLOTS as u64) as usize].get()
    }
}

/// What moving rows between two cores costs, and nothing else: one producer thread copies
/// each batch into the next slot of a ring and publishes it with one atomic store; this
/// thread spins until it is there, hands the rows to `take` and gives the slot back. No
/// iceoryx2, no syscalls, no allocation, no second producer sharing a core. (Like a lossless
/// transport's buffer, a ring whose producer outruns its consumer fills up, and the consumer
/// then reads rows written a whole ring earlier, no longer in either core's cache.) Returns
/// the time for `iters` batches.
fn bare_ring(iters: u64, batch_rows: usize, mut take: impl FnMut(&[f32])) -> Duration {
    let rows = batch(0, batch_rows).rows;
    let ring = Ring {
        slots: (0..RING_SLOTS)
            .map(|_| UnsafeCell::new(rows.clone()))
            .collect(),
        published: CachePadded::new(AtomicU64::new(0)),
        released: CachePadded::new(AtomicU64::new(0)),
    };
    // Started before the producer, which would otherwise fill the ring untimed.
    let started = Instant::now();
    std::thread::scope(|s| {
        s.spawn(|| {
            for i in 0..iters {
                while i >= ring.released.load(Ordering::Acquire) + RING_SLOTS as u64 {
                    std::hint::spin_loop();
                }
                // SAFETY: the consumer has released slot `i` (see `Ring`).
                unsafe { (*ring.slot(i)).copy_from_slice(&rows) };
                ring.published.store(i + 1, Ordering::Release);
            }
        });
        for i in 0..iters {
            while ring.published.load(Ordering::Acquire) <= i {
                std::hint::spin_loop();
            }
            // SAFETY: the producer has published slot `i` (see `Ring`).
            take(unsafe { &*ring.slot(i) });
            ring.released.store(i + 1, Ordering::Release);
        }
        started.elapsed()
    })
}

/// The learner's own work on each batch, without a transport: `RowCheck::check` of a batch
/// already in its cache.
fn row_check(c: &mut Criterion) {
    let mut group = c.benchmark_group("transport/row_check_11obs_3act");
    let check = RowCheck::new(ROWS);
    for batch_rows in batch_sizes() {
        let rows = batch(0, batch_rows).rows;
        group.throughput(Throughput::Elements(batch_rows as u64));
        group.bench_function(BenchmarkId::from_parameter(batch_rows), |b| {
            b.iter(|| check.check(std::hint::black_box(&rows)))
        });
    }
    group.finish();
}

criterion_group!(benches, transitions, row_check);

fn main() {
    if let Ok(role) = std::env::var(CHILD_ENV) {
        child(&role);
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
    if !std::env::args().any(|a| a == "--list") {
        policy_latency();
        core_round_trip();
    }
}
