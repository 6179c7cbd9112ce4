//! The latencies the transport bench prints after criterion: a 1 MB policy broadcast to 4
//! subscriber processes over iceoryx2 and over zenoh, and a cache line's round trip between
//! two cores.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::Child;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crossbeam::utils::CachePadded;
use sqt_common::{PolicyMessage, RowLayout};
use sqt_transport::ipc::{IpcDomain, IpcLearner, LearnerEndpoint};
use sqt_transport::{ActorTransport, LearnerTransport};

use crate::{consume, domain_dir, spawn_child, zenoh_learner, BROADCASTS, POLICY_FLOATS};

/// Prints, for every broadcast `actor` takes, the nanoseconds since the learner stamped it.
pub(crate) fn time_broadcasts(actor: &mut impl ActorTransport) {
    let mut out = std::io::stdout().lock();
    let mut next = 1;
    while next <= BROADCASTS {
        let Ok(p) = actor.wait_policy(next, Duration::from_secs(30)) else {
            break;
        };
        let copied = consume(&p.weights);
        let now = unix_nanos();
        writeln!(out, "{} {copied}", now.saturating_sub(p.learner_step)).unwrap();
        next = p.version + 1;
    }
}

/// Round trips of one cache line between two spinning threads: what a transfer between the
/// two cores costs right now (on a VM it moves with where the vCPUs are placed).
pub(crate) fn core_round_trip() {
    const TRIPS: u64 = 200_000;
    let line = CachePadded::new(AtomicU64::new(0));
    let started = std::thread::scope(|s| {
        s.spawn(|| {
            for i in 0..TRIPS {
                while line.load(Ordering::Acquire) != 2 * i + 1 {
                    std::hint::spin_loop();
                }
                line.store(2 * i + 2, Ordering::Release);
            }
        });
        let started = Instant::now();
        for i in 0..TRIPS {
            line.store(2 * i + 1, Ordering::Release);
            while line.load(Ordering::Acquire) != 2 * i + 2 {
                std::hint::spin_loop();
            }
        }
        started
    });
    println!(
        "transport/core_to_core_round_trip: {:.0} ns",
        started.elapsed().as_nanos() as f64 / TRIPS as f64
    );
}

/// 1 MB policy broadcasts to 4 subscriber processes over iceoryx2 and over zenoh; prints p50
/// and p99 of each.
pub(crate) fn policy_latency() {
    let dir = domain_dir("policy");
    let domain = IpcDomain::for_run_dir(&dir).unwrap();
    let learner = IpcLearner::open(LearnerEndpoint {
        domain: domain.clone(),
        num_actors: 4,
        rows: RowLayout {
            obs_dim: 1,
            act_dim: 1,
        },
        policy_params: POLICY_FLOATS,
    })
    .unwrap();
    broadcasts("iceoryx2", learner, "policy", &dir);
    domain.remove_all();
    let _ = std::fs::remove_dir_all(&dir);

    let dir = domain_dir("zenoh-policy");
    let rows = RowLayout {
        obs_dim: 1,
        act_dim: 1,
    };
    let learner = zenoh_learner(&dir, 4, rows);
    broadcasts("zenoh_tcp", learner, "zenoh-policy", &dir);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Times [`BROADCASTS`] policies from `learner` to 4 children of `role` in `dir`.
fn broadcasts(transport: &str, mut learner: impl LearnerTransport, role: &str, dir: &Path) {
    let weights = std::sync::Arc::new(vec![0.25f32; POLICY_FLOATS]);
    let publish = |learner: &mut dyn LearnerTransport, version: u64| {
        learner.publish_policy(PolicyMessage {
            version,
            learner_step: unix_nanos(),
            layout_hash: 0,
            weights: weights.clone(),
            eval_weights: None,
        })
    };
    publish(&mut learner, 0);
    let mut children: Vec<Child> = (0..4)
        .map(|id| spawn_child(&format!("{role}:{id}:1:{}", dir.display())))
        .collect();
    // Let every subscriber connect (and join) and take version 0.
    let settle = Instant::now() + Duration::from_secs(3);
    while Instant::now() < settle {
        let _ = learner.try_recv();
        std::thread::sleep(Duration::from_millis(10));
    }
    for version in 1..=BROADCASTS {
        publish(&mut learner, version);
        let next = Instant::now() + Duration::from_millis(20);
        while Instant::now() < next {
            let _ = learner.try_recv();
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    let mut latencies: Vec<u64> = Vec::new();
    for c in &mut children {
        let out = c.stdout.take().unwrap();
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if let Some(ns) = line.split_whitespace().next().and_then(|v| v.parse().ok()) {
                latencies.push(ns);
            }
        }
        let _ = c.wait();
    }
    drop(learner);
    latencies.sort_unstable();
    let pct = |p: f64| latencies[((latencies.len() - 1) as f64 * p).round() as usize] as f64 / 1e3;
    println!(
        "transport/policy_broadcast_1MB_4_subscribers/{transport}: {} deliveries, p50 {:.1} µs, p99 {:.1} µs",
        latencies.len(),
        pct(0.5),
        pct(0.99)
    );
}

fn unix_nanos() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}
