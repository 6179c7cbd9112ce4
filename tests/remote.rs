//! Remote actors: the real `sqt-learner --listen` serving local iceoryx2 actors and
//! remote zenoh actors (`sqt-actor --connect`) over loopback TCP, the link of one cut and
//! restored through a proxy the test controls, and a learner killed with `kill -9`.

mod util;

use std::io;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::path::Path;
use std::process::Child;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use sqt_mutate::Mutator;
use sqt_transport::remote::RunKey;
use util::seeds::enough_seeds_reach;
use util::{
    assert_episode_lengths, drain, env_steps_seen, fresh_dir, kill9, lines, spawn, summary,
    wait_exit, wait_line,
};
use zenoh::Wait;

const LEARNER: &str = env!("CARGO_BIN_EXE_sqt-learner");
const ACTOR: &str = env!("CARGO_BIN_EXE_sqt-actor");

/// A free loopback port.
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `sqt-learner` on `run` listening on `port`, with `extra` flags.
fn learner(run: &Path, port: u16, extra: &[&str]) -> Child {
    let listen = format!("tcp/127.0.0.1:{port}");
    let mut args = vec![
        "--run",
        run.to_str().unwrap(),
        "--listen",
        &listen,
        "--torch-threads",
        "1",
    ];
    args.extend_from_slice(extra);
    spawn(LEARNER, &args)
}

/// A local actor of `run`.
fn local_actor(run: &Path, id: u32) -> Child {
    spawn(
        ACTOR,
        &["--run", run.to_str().unwrap(), "--id", &id.to_string()],
    )
}

/// A remote actor joining the learner at `port` with the key in `key_file`.
fn remote_actor(port: u16, key_file: &Path, id: u32) -> Child {
    spawn(
        ACTOR,
        &[
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--key-file",
            key_file.to_str().unwrap(),
            "--id",
            &id.to_string(),
        ],
    )
}

/// The run key the learner writes, once it is there.
fn key_of(run: &Path) -> std::path::PathBuf {
    let key = run.join("run.key");
    let deadline = Instant::now() + Duration::from_secs(60);
    while !key.exists() {
        assert!(Instant::now() < deadline, "the learner wrote no run.key");
        thread::sleep(Duration::from_millis(50));
    }
    key
}

/// Waits until the learner has said `joins` times that an actor joined, in whatever order.
fn wait_joins(rx: &std::sync::mpsc::Receiver<String>, seen: &mut Vec<String>, joins: usize) {
    for _ in 0..joins {
        wait_line(rx, seen, Duration::from_secs(60), |l| l.contains(" joined"));
    }
}

/// Small fast runs.
const TINY: &[&str] = &[
    "--hidden-dim",
    "32",
    "--eval-episodes",
    "2",
    "--peer-timeout-s",
    "20",
];

/// A learner in `dir/run` for 2 actors and 4,000 steps (long enough, a few seconds, for both
/// to join before it ends) on a free port, its output, and the run key it wrote.
struct TwoActorRun {
    run: std::path::PathBuf,
    port: u16,
    learner: Child,
    lines: std::sync::mpsc::Receiver<String>,
    key: std::path::PathBuf,
}

fn two_actor_run(dir: &Path) -> TwoActorRun {
    let run = dir.join("run");
    let port = free_port();
    let mut args = vec!["--actors", "2", "--steps", "4000", "--eval-every", "1000"];
    args.extend_from_slice(TINY);
    let mut learner = learner(&run, port, &args);
    let lines = lines(&mut learner);
    let key = key_of(&run);
    TwoActorRun {
        run,
        port,
        learner,
        lines,
        key,
    }
}

#[test]
fn a_remote_actor_with_a_wrong_key_is_refused_and_the_run_goes_on() {
    let dir = fresh_dir("remote-key");
    let TwoActorRun {
        run,
        port,
        mut learner,
        lines: learner_lines,
        key,
    } = two_actor_run(&dir);
    let wrong = dir.join("wrong.key");
    std::fs::write(&wrong, format!("{}\n", "5a".repeat(32))).unwrap();
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&wrong, std::fs::Permissions::from_mode(0o600)).unwrap();
    }
    let mut intruder = remote_actor(port, &wrong, 1);
    let intruder_lines = lines(&mut intruder);
    let status = wait_exit(
        &mut intruder,
        Duration::from_secs(60),
        "the wrong-key actor",
    );
    let mut said = Vec::new();
    drain(&intruder_lines, &mut said);
    assert!(!status.success());
    let said = said.join("\n");
    assert!(said.contains("the learner refused actor 1"), "{said}");
    assert!(said.contains("--key-file"), "{said}");

    let mut local = local_actor(&run, 0);
    let mut remote = remote_actor(port, &key, 1);
    let mut seen = Vec::new();
    wait_joins(&learner_lines, &mut seen, 2);
    let status = wait_exit(&mut learner, Duration::from_secs(300), "sqt-learner");
    drain(&learner_lines, &mut seen);
    assert!(status.success(), "{}", seen.join("\n"));
    assert!(
        seen.iter()
            .any(|l| l.contains("refused a remote peer claiming to be actor 1")),
        "{}",
        seen.join("\n")
    );
    for (child, what) in [(&mut local, "local actor"), (&mut remote, "remote actor")] {
        assert!(wait_exit(child, Duration::from_secs(30), what).success());
    }
    let s = summary(&run);
    assert_eq!(s["env_steps"], 4000);
    assert_eq!(s["rejected_batches"], 0);
    // Evaluation lengths cross zenoh with the returns.
    assert_episode_lengths(&s, 200);
    assert_eq!(
        s["remote"],
        serde_json::json!({"actors": [1], "refused_joins": 1, "refused_messages": 0, "refused_connections": 0})
    );
}

/// A TCP proxy the test can cut (every connection closed, new ones refused) and restore.
struct Proxy {
    port: u16,
    open: Arc<AtomicBool>,
    links: Arc<Mutex<Vec<TcpStream>>>,
}

impl Proxy {
    fn start(target: SocketAddr) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let open = Arc::new(AtomicBool::new(true));
        let links = Arc::new(Mutex::new(Vec::new()));
        let (open2, links2) = (open.clone(), links.clone());
        thread::spawn(move || {
            for client in listener.incoming().flatten() {
                if !open2.load(Ordering::SeqCst) {
                    continue; // dropped: the connection closes at once
                }
                let Ok(server) = TcpStream::connect(target) else {
                    continue;
                };
                let mut held = links2.lock().unwrap();
                held.push(client.try_clone().unwrap());
                held.push(server.try_clone().unwrap());
                for (mut from, mut to) in [
                    (client.try_clone().unwrap(), server.try_clone().unwrap()),
                    (server, client),
                ] {
                    thread::spawn(move || {
                        let _ = io::copy(&mut from, &mut to);
                        let _ = to.shutdown(Shutdown::Both);
                        let _ = from.shutdown(Shutdown::Both);
                    });
                }
            }
        });
        Proxy { port, open, links }
    }

    fn cut(&self) {
        self.open.store(false, Ordering::SeqCst);
        for link in self.links.lock().unwrap().drain(..) {
            let _ = link.shutdown(Shutdown::Both);
        }
    }

    fn restore(&self) {
        self.open.store(true, Ordering::SeqCst);
    }
}

#[test]
fn a_remote_actor_whose_link_is_cut_rejoins_and_the_run_never_stops() {
    let dir = fresh_dir("remote-cut");
    let run = dir.join("run");
    let port = free_port();
    let proxy = Proxy::start(SocketAddr::from(([127, 0, 0, 1], port)));
    let mut args = vec![
        "--actors",
        "2",
        "--steps",
        "40000",
        "--start-steps",
        "1000",
        "--eval-every",
        "1000",
    ];
    args.extend_from_slice(TINY);
    let mut learner = learner(&run, port, &args);
    let rx = lines(&mut learner);
    let key = key_of(&run);
    let mut local = local_actor(&run, 0);
    let mut remote = remote_actor(proxy.port, &key, 1);
    let remote_rx = lines(&mut remote);
    let mut seen = Vec::new();
    wait_line(&rx, &mut seen, Duration::from_secs(60), |l| {
        l.contains("actor 1 joined")
    });
    thread::sleep(Duration::from_secs(2));
    proxy.cut();
    wait_line(&rx, &mut seen, Duration::from_secs(30), |l| {
        l.contains("actor 1's process is gone")
    });
    thread::sleep(Duration::from_secs(2));
    proxy.restore();
    wait_line(&rx, &mut seen, Duration::from_secs(60), |l| {
        l.contains("actor 1 joined")
    });
    let status = wait_exit(&mut learner, Duration::from_secs(300), "sqt-learner");
    drain(&rx, &mut seen);
    assert!(status.success(), "{}", seen.join("\n"));
    for (child, what) in [(&mut local, "local actor"), (&mut remote, "remote actor")] {
        assert!(wait_exit(child, Duration::from_secs(30), what).success());
    }
    let mut remote_said = Vec::new();
    drain(&remote_rx, &mut remote_said);
    assert!(
        remote_said
            .iter()
            .any(|l| l.contains("joining again as incarnation 1")),
        "{}",
        remote_said.join("\n")
    );
    let steps = env_steps_seen(&seen);
    assert!(
        steps.windows(2).all(|w| w[0] <= w[1]),
        "replay count went down: {steps:?}"
    );
    let s = summary(&run);
    assert_eq!(s["env_steps"], 40000);
    assert_eq!(s["remote"]["actors"], serde_json::json!([1]));
}

#[test]
fn remote_actors_of_a_killed_learner_exit_within_the_peer_timeout() {
    let dir = fresh_dir("remote-kill");
    let run = dir.join("run");
    let port = free_port();
    let mut learner = learner(
        &run,
        port,
        &[
            "--actors",
            "2",
            "--steps",
            "100000",
            "--hidden-dim",
            "32",
            "--peer-timeout-s",
            "4",
        ],
    );
    let rx = lines(&mut learner);
    let key = key_of(&run);
    let mut actors = [remote_actor(port, &key, 0), remote_actor(port, &key, 1)];
    let mut seen = Vec::new();
    wait_joins(&rx, &mut seen, 2);
    thread::sleep(Duration::from_secs(1));
    kill9(learner.id());
    let killed = Instant::now();
    let _ = learner.wait();
    for (id, actor) in actors.iter_mut().enumerate() {
        let actor_lines = lines(actor);
        let status = wait_exit(actor, Duration::from_secs(4 + 10), "a remote actor");
        let mut said = Vec::new();
        drain(&actor_lines, &mut said);
        assert!(!status.success(), "actor {id}: {}", said.join("\n"));
        let said = said.join("\n");
        assert!(
            said.contains("did not take the actor back within 4 s"),
            "{said}"
        );
    }
    assert!(killed.elapsed() < Duration::from_secs(4 + 10));
}

#[test]
#[ignore = "trains for minutes; run by `make test` (CI) and `make test-learning`"]
fn ci_td3_with_a_local_and_two_remote_actors_swings_up_the_pendulum() {
    let dir = fresh_dir("remote-learn");
    let what = "TD3 on pendulum with one local and two remote actors";
    enough_seeds_reach(what, &dir, &[0, 1, 2], 2, -250.0, |seed, run| {
        let port = free_port();
        let seed_text = seed.to_string();
        let mut learner = learner(
            run,
            port,
            &[
                "--actors",
                "3",
                "--env",
                "pendulum",
                "--algo",
                "td3",
                "--seed",
                &seed_text,
                "--steps",
                "20000",
                "--eval-every",
                "1000",
                "--eval-episodes",
                "10",
                "--stop-at-return",
                "-250",
            ],
        );
        let rx = lines(&mut learner);
        let key = key_of(run);
        let mut actors = [
            local_actor(run, 0),
            remote_actor(port, &key, 1),
            remote_actor(port, &key, 2),
        ];
        let status = wait_exit(&mut learner, Duration::from_secs(1200), "sqt-learner");
        let mut seen = Vec::new();
        drain(&rx, &mut seen);
        assert!(status.success(), "{}", seen.join("\n"));
        for actor in &mut actors {
            assert!(wait_exit(actor, Duration::from_secs(30), "an actor").success());
        }
        assert_eq!(summary(run)["remote"]["actors"], serde_json::json!([1, 2]));
    });
}

/// A frame as the zenoh transport lays one out (`SQZ1`, kind, sender, incarnation, counter,
/// body), sealed with `key`'s code: what a peer holding the run key could send.
fn sealed_frame(
    key: &RunKey,
    kind: u8,
    sender: u32,
    incarnation: u64,
    counter: u64,
    body: &[u8],
) -> Vec<u8> {
    let mut frame = b"SQZ1".to_vec();
    frame.extend_from_slice(&[kind, 0, 0, 0]);
    frame.extend_from_slice(&sender.to_le_bytes());
    frame.extend_from_slice(&incarnation.to_le_bytes());
    frame.extend_from_slice(&counter.to_le_bytes());
    frame.extend_from_slice(body);
    let code = key.mac(&frame);
    frame.extend_from_slice(&code);
    frame
}

#[test]
fn garbage_at_the_learners_port_is_refused_counted_and_the_run_trains_on() {
    let dir = fresh_dir("remote-garbage");
    let TwoActorRun {
        run,
        port,
        mut learner,
        lines: learner_lines,
        key: key_file,
    } = two_actor_run(&dir);
    let mut local = local_actor(&run, 0);
    let mut remote = remote_actor(port, &key_file, 1);
    let mut seen = Vec::new();
    wait_joins(&learner_lines, &mut seen, 2);

    // 1 MB of random bytes straight at the TCP port: zenoh closes the link in its handshake,
    // and the learner counts the connection.
    let mut m = Mutator::new(38);
    let mut raw = TcpStream::connect(("127.0.0.1", port)).unwrap();
    let _ = io::Write::write_all(&mut raw, &m.random_bytes(1 << 20));
    drop(raw);
    util::wait_line(&learner_lines, &mut seen, Duration::from_secs(30), |l| {
        l.contains("refused a remote peer that names no actor: a connection to the learner's port sent no zenoh handshake and was closed (zenoh: ")
    });

    // Then, over a zenoh session of its own, frames on actor 1's uplink: valid frames of an
    // incarnation that never joined, and the same frames truncated and mutated.
    let key = RunKey::read(&key_file).unwrap();
    let mut config = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"client\"".to_owned()),
        ("connect/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
        ("scouting/multicast/enabled", "false".to_owned()),
    ] {
        config.insert_json5(k, &v).unwrap();
    }
    let session = zenoh::open(config).wait().unwrap();
    let up = format!("sqt/{}/up/1", key.tag());
    let publisher = session
        .declare_publisher(up)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
    let valid: Vec<Vec<u8>> = (0..8)
        .map(|i| {
            sealed_frame(
                &key,
                1 + (i % 2) as u8,
                1,
                u64::MAX,
                i,
                &m.random_bytes(256),
            )
        })
        .collect();
    let valid_refs: Vec<&[u8]> = valid.iter().map(Vec::as_slice).collect();
    let sent = 2000u64;
    for i in 0..sent {
        let frame = if i < 8 {
            valid[i as usize].clone()
        } else {
            m.case(&valid_refs)
        };
        publisher.put(frame).wait().unwrap();
    }
    drop(publisher);
    let status = wait_exit(&mut learner, Duration::from_secs(300), "sqt-learner");
    drain(&learner_lines, &mut seen);
    assert!(status.success(), "{}", seen.join("\n"));
    for (child, what) in [(&mut local, "local actor"), (&mut remote, "remote actor")] {
        assert!(wait_exit(child, Duration::from_secs(30), what).success());
    }
    let s = summary(&run);
    assert_eq!(s["env_steps"], 4000, "the run trained on to its end");
    assert_eq!(s["rejected_batches"], 0, "no garbage reached the replay");
    assert_eq!(s["remote"]["actors"], serde_json::json!([1]));
    assert_eq!(
        s["remote"]["refused_messages"], sent,
        "every frame sent was refused and counted"
    );
    assert_eq!(
        s["remote"]["refused_connections"], 1,
        "the connection of random bytes was refused and counted"
    );
    // Said one by one at first, then only by count.
    let said = seen.join("\n");
    assert!(said.contains("message dropped"), "{said}");
    assert!(
        said.contains("refused 1000 remote connections, joins or messages so far"),
        "{said}"
    );
    assert!(
        seen.iter().filter(|l| l.contains("refused")).count() < 20,
        "{said}"
    );
}
