//! Multi-process runs: the real `sqt`, `sqt-learner` and `sqt-actor` binaries joined
//! by iceoryx2 shared memory. Each test has its own run directory, hence its own iceoryx2
//! prefix. Crashes are real `kill -9`s.

mod util;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use sqt_common::{BatchHeader, RowLayout};
use sqt_transport::ipc::{ActorEndpoint, IpcActor, IpcDomain};
use sqt_transport::{ActorTransport, LentBatch};
use util::seeds::enough_seeds_reach;
use util::{
    assert_episode_lengths, drain, env_steps_seen, fresh_dir, kill9, lines, spawn, sqt_ok, summary,
    wait_exit, wait_line,
};

/// Small, fast runs: a narrow network, short evaluations.
const TINY: &[&str] = &[
    "--hidden-dim",
    "32",
    "--eval-episodes",
    "2",
    "--peer-timeout-s",
    "20",
];

/// The child processes of `pid` whose command line contains `name`.
fn children_named(pid: u32, name: &str) -> Vec<u32> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(child) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else {
            continue;
        };
        // Field 4 (after the parenthesised command) is the parent pid.
        let after = stat.rsplit_once(')').map_or("", |(_, rest)| rest);
        let ppid = after
            .split_whitespace()
            .nth(1)
            .and_then(|p| p.parse::<u32>().ok());
        let cmdline = std::fs::read(entry.path().join("cmdline")).unwrap_or_default();
        // Arguments are NUL-separated.
        let cmdline = String::from_utf8_lossy(&cmdline).replace('\0', " ");
        if ppid == Some(pid) && cmdline.contains(name) {
            found.push(child);
        }
    }
    found
}

fn no_shm_left(run: &Path) {
    let domain = IpcDomain::for_run_dir(run).unwrap();
    assert_eq!(
        domain.shm_files(),
        Vec::<String>::new(),
        "shared memory left behind"
    );
}

#[test]
fn two_actor_processes_train_and_leave_no_shared_memory() {
    let dir = fresh_dir("mp-two");
    let run = dir.join("run");
    let mut args = vec![
        "train",
        "--run",
        run.to_str().unwrap(),
        "--actors",
        "2",
        "--steps",
        "1500",
        "--start-steps",
        "1000",
        "--eval-every",
        "750",
    ];
    args.extend_from_slice(TINY);
    sqt_ok(&args);
    let s = summary(&run);
    assert_eq!(s["actors"], 2);
    assert_eq!(s["env_steps"], 1500);
    // Evaluation lengths cross iceoryx2 with the returns.
    assert_episode_lengths(&s, 200);
    assert_eq!(s["actor_restarts"], serde_json::json!([0, 0]));
    // The rate limiter holds one update per step past start-up (±10%) across processes.
    let utd = s["measured_utd"].as_f64().unwrap();
    assert!((0.85..=1.1).contains(&utd), "measured UTD {utd}");
    assert!(s["policy_lag"]["batches"].as_u64().unwrap() > 0);
    assert!(s["policy_lag"]["max"].as_u64().unwrap() >= s["policy_lag"]["min"].as_u64().unwrap());
    no_shm_left(&run);
}

/// TD7 without policy checkpoints trains per step, but only from the first episode end past
/// `start_steps` (TD7.py's `allow_train`): the learner must grant the actors enough credits to
/// reach that episode end before any update pays for them.
#[test]
fn td7_per_step_training_starts_after_an_episode_end_across_processes() {
    let dir = fresh_dir("mp-td7-per-step");
    let run = dir.join("run");
    let mut args = vec![
        "train",
        "--run",
        run.to_str().unwrap(),
        "--algo",
        "td7",
        "--use-checkpoints",
        "false",
        "--actors",
        "2",
        "--steps",
        "1200",
        "--start-steps",
        "250",
        "--eval-every",
        "600",
        "--zs-dim",
        "16",
    ];
    args.extend_from_slice(TINY);
    sqt_ok(&args);
    let s = summary(&run);
    assert_eq!(s["env_steps"], 1200);
    // Pendulum episodes are 200 steps: the first one to end past step 250 ends by the time
    // both actors have had an episode beyond it (250 + 2 × 200), plus a message in flight.
    let from = s["training_from_step"].as_u64().unwrap();
    assert!(
        (252..=250 + 400 + 64 + 1).contains(&from),
        "training from {from}"
    );
    let updates = s["updates"].as_u64().unwrap();
    let due = 1200 - from + 1;
    assert!(
        (due * 85 / 100..=due * 11 / 10).contains(&updates),
        "{updates} updates for {due} steps of training"
    );
    no_shm_left(&run);
}

#[test]
fn a_killed_actor_is_restarted_and_the_run_goes_on() {
    let dir = fresh_dir("mp-kill-actor");
    let run = dir.join("run");
    let mut args = vec![
        "train",
        "--run",
        run.to_str().unwrap(),
        "--actors",
        "2",
        "--steps",
        "2500",
        "--start-steps",
        "1000",
        "--eval-every",
        "500",
    ];
    args.extend_from_slice(TINY);
    let mut train = spawn(env!("CARGO_BIN_EXE_sqt"), &args);
    let rx = lines(&mut train);
    let mut seen = Vec::new();
    // Past the random start-up, so both actors are stepping and the learner is training.
    wait_line(&rx, &mut seen, Duration::from_secs(120), |l| {
        l.contains("eval return") && !l.contains("[       0 env steps")
    });
    let actors = children_named(train.id(), "--id 1");
    assert_eq!(actors.len(), 1, "one actor 1 process: {actors:?}");
    kill9(actors[0]);
    wait_line(&rx, &mut seen, Duration::from_secs(30), |l| {
        l.contains("actor 1 exited") && l.contains("restarting it (restart 1")
    });
    let status = wait_exit(&mut train, Duration::from_secs(300), "sqt train");
    drain(&rx, &mut seen);
    assert!(status.success(), "{}", seen.join("\n"));
    let steps = env_steps_seen(&seen);
    assert!(
        steps.windows(2).all(|w| w[0] <= w[1]),
        "replay count went down: {steps:?}"
    );
    let s = summary(&run);
    assert_eq!(s["env_steps"], 2500);
    assert_eq!(s["actor_restarts"], serde_json::json!([0, 1]));
    assert!(
        seen.iter()
            .any(|l| l.contains("sqt-actor 1: pendulum (incarnation 1)")),
        "{}",
        seen.join("\n")
    );
    no_shm_left(&run);
}

#[test]
fn a_killed_learner_stops_every_actor_and_a_new_run_starts_cleanly() {
    let dir = fresh_dir("mp-kill-learner");
    let run = dir.join("run");
    let mut args = vec![
        "train",
        "--run",
        run.to_str().unwrap(),
        "--actors",
        "2",
        "--steps",
        "100000",
        "--start-steps",
        "1000",
        "--eval-every",
        "500",
    ];
    args.extend_from_slice(TINY);
    let mut train = spawn(env!("CARGO_BIN_EXE_sqt"), &args);
    let rx = lines(&mut train);
    let mut seen = Vec::new();
    wait_line(&rx, &mut seen, Duration::from_secs(120), |l| {
        l.contains("eval return") && !l.contains("[       0 env steps")
    });
    // Both actors must be running on the learner's policy: one that is still waiting for its
    // first policy cannot yet tell a dead learner from one not started (they start in any
    // order), and on a loaded machine the second actor can join after the first evaluation.
    for id in 0..2 {
        let joined = format!("actor {id} joined");
        if !seen.iter().any(|l| l.contains(&joined)) {
            wait_line(&rx, &mut seen, Duration::from_secs(60), |l| {
                l.contains(&joined)
            });
        }
    }
    let learner = children_named(train.id(), "sqt-learner");
    assert_eq!(learner.len(), 1);
    let killed = Instant::now();
    kill9(learner[0]);
    let status = wait_exit(&mut train, Duration::from_secs(20), "sqt train");
    drain(&rx, &mut seen);
    let all = seen.join("\n");
    assert!(!status.success());
    // Both actors noticed on their own (not killed by the supervisor's grace period).
    for id in 0..2 {
        assert!(
            all.contains(&format!("sqt-actor {id}: error: the learner is gone")),
            "{all}"
        );
    }
    assert!(
        killed.elapsed() < Duration::from_secs(10),
        "{:?}",
        killed.elapsed()
    );
    // A learner killed by SIGKILL printed nothing: no "see its error above".
    assert!(
        all.contains("the learner process was killed by SIGKILL")
            && !all.contains("see its error above"),
        "{all}"
    );
    no_shm_left(&run);

    let again = dir.join("again");
    let mut args = vec![
        "train",
        "--run",
        again.to_str().unwrap(),
        "--actors",
        "2",
        "--steps",
        "300",
        "--start-steps",
        "200",
        "--eval-every",
        "300",
    ];
    args.extend_from_slice(TINY);
    sqt_ok(&args);
    assert_eq!(summary(&again)["env_steps"], 300);
}

#[test]
fn a_mismatched_actor_is_refused_and_a_nan_batch_is_counted_while_the_learner_goes_on() {
    let dir = fresh_dir("mp-refuse");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    let mut args = vec![
        "--run",
        run_s,
        "--actors",
        "2",
        "--steps",
        "1500",
        "--start-steps",
        "1000",
        "--eval-every",
        "750",
    ];
    args.extend_from_slice(TINY);
    let mut learner = spawn(env!("CARGO_BIN_EXE_sqt-learner"), &args);
    let learner_lines = lines(&mut learner);

    // Both before actor 0 starts, so that a 1,500-step run cannot be over before they come.
    // Another task's actor: refused at the first policy, with a message that says why.
    let wrong = Command::new(env!("CARGO_BIN_EXE_sqt-actor"))
        .args(["--run", run_s, "--id", "1", "--env", "inverted-pendulum"])
        .output()
        .unwrap();
    assert_eq!(wrong.status.code(), Some(2));
    let err = String::from_utf8_lossy(&wrong.stderr);
    assert!(
        err.contains("does not fit env `inverted-pendulum` (4 obs, 1 act)")
            && err.contains("start the actor with the learner's env"),
        "{err}"
    );

    // A client with the right layout sends a batch with a NaN in it.
    let rows = RowLayout {
        obs_dim: 3,
        act_dim: 1,
    };
    let mut client = IpcActor::open(ActorEndpoint {
        domain: IpcDomain::for_run_dir(&run).unwrap(),
        num_actors: 2,
        actor_id: 1,
        incarnation: 7,
        rows,
        transitions_per_batch: 1,
        peer_timeout: Duration::from_secs(20),
    })
    .unwrap();
    client.wait_policy(0, Duration::from_secs(20)).unwrap();
    let mut row = Vec::new();
    rows.push(
        &mut row,
        &[f32::NAN, 0.0, 0.0],
        &[0.5],
        0.0,
        &[0.0; 3],
        false,
        false,
    );
    client
        .send_transitions(LentBatch {
            header: BatchHeader {
                actor_id: 1,
                policy_version: 0,
                obs_dim: 3,
                act_dim: 1,
                env_steps: 1,
            },
            rows: &row,
        })
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    drop(client);
    // The learner goes on with the actor that fits.
    let mut actor0 = spawn(
        env!("CARGO_BIN_EXE_sqt-actor"),
        &["--run", run_s, "--id", "0"],
    );

    let status = wait_exit(&mut learner, Duration::from_secs(300), "sqt-learner");
    let mut seen = Vec::new();
    drain(&learner_lines, &mut seen);
    let all = seen.join("\n");
    assert!(status.success(), "{all}");
    assert!(
        all.contains("rejected a batch from actor 1: value 0 of the row is NaN"),
        "{all}"
    );
    assert!(all.contains("actor 1 failed"), "{all}");
    let s = summary(&run);
    assert_eq!(s["rejected_batches"], 1);
    assert_eq!(s["env_steps"], 1500);
    assert!(wait_exit(&mut actor0, Duration::from_secs(10), "actor 0").success());
    // Processes started by hand leave iceoryx2's 16-byte per-prefix management file.
    IpcDomain::for_run_dir(&run).unwrap().remove_all();
    no_shm_left(&run);
}

#[test]
fn two_runs_at_once_do_not_see_each_other() {
    let dir = fresh_dir("mp-two-runs");
    let runs = [dir.join("a"), dir.join("b")];
    let children: Vec<Child> = runs
        .iter()
        .zip(["pendulum", "inverted-pendulum"])
        .map(|(run, env)| {
            let mut args = vec![
                "train",
                "--run",
                run.to_str().unwrap(),
                "--env",
                env,
                "--actors",
                "1",
                "--steps",
                "600",
                "--start-steps",
                "400",
                "--eval-every",
                "600",
            ];
            args.extend_from_slice(TINY);
            Command::new(env!("CARGO_BIN_EXE_sqt"))
                .args(&args)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for (child, run) in children.into_iter().zip(&runs) {
        let out = child.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let s = summary(run);
        // A batch of the other run's task would have been refused and counted.
        assert_eq!(s["rejected_batches"], 0);
        assert_eq!(s["env_steps"], 600);
        assert_eq!(s["actor_failures"], 0);
    }
}

#[test]
#[ignore = "trains for minutes; run by `make test` (CI) and `make test-learning`"]
fn ci_td3_with_two_actor_processes_swings_up_the_pendulum() {
    let dir = fresh_dir("mp-learn");
    let what = "TD3 on pendulum with two actor processes";
    enough_seeds_reach(what, &dir, &[0, 1, 2], 2, -250.0, |seed, run| {
        sqt_ok(&[
            "train",
            "--run",
            run.to_str().unwrap(),
            "--actors",
            "2",
            "--env",
            "pendulum",
            "--algo",
            "td3",
            "--seed",
            &seed.to_string(),
            "--steps",
            "20000",
            "--eval-every",
            "1000",
            "--eval-episodes",
            "10",
            "--stop-at-return",
            "-250",
        ]);
    });
}
