//! Issue 18: a run directory is never overwritten without `--force`, whatever files are
//! missing; `--force` always starts it clean; a refused resume changes no file of the run and
//! fails at once; every wait says its true length; an unusable task is refused before a run
//! directory exists.
//!
//! The causes: a run whose checkpoints were deleted was taken for one stopped before its
//! first checkpoint and started over (summary and policy overwritten); the config check of a
//! resume ran in the learner, after `sqt train` had rewritten `config.toml`, opened a new
//! recording segment and started the actors (which then waited out `peer_timeout_s`), and it
//! compared with `config.toml`, which a hand edit changes, instead of the checkpoint's own
//! config; `--force` kept the old recordings, so export and plot mixed two runs; `sqt-actor`
//! waited a second `peer_timeout_s` to report a failure to a learner that was never there.
//!
//! Issue 30: one writer per run directory. Two `sqt train --run D` started seconds apart both
//! ran to the end: the second moved the first's open `run.mcap` aside, both wrote their
//! checkpoints and summaries, and the first reported a result the directory did not hold. Now
//! every process that writes into a run directory holds its lock (`D/.run.lock`) while it
//! lives, and a second writer is refused at once, naming the first, before it changes a file.
//!
//! Issue 30, wrong or misleading messages: inputs that were taken and then misled (a resume
//! with fewer steps than done, a NaN flag, a JPEG name for a PNG, a misspelt env in a sweep's
//! later cell) are refused at once and change nothing; an export of a cut recording says what
//! was cut.

mod util;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use util::{
    drain, fresh_dir, kill9, lines, processes_naming, spawn, sqt, sqt_err, sqt_ok, summary,
    wait_exit, with_small_nets,
};

/// A small run: 200-step pendulum episodes, training from step 200, an evaluation of one
/// episode every 300 steps.
fn small_run<'a>(run: &'a str, steps: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = with_small_nets(&[
        "train",
        "--run",
        run,
        "--steps",
        steps,
        "--start-steps",
        "200",
        "--eval-every",
        "300",
        "--eval-episodes",
        "1",
    ]);
    args.extend_from_slice(extra);
    args
}

/// The run's lock file: a refused process puts back what it said (it names the last process
/// that wrote into the run).
const RUN_LOCK_FILE: &str = ".run.lock";

/// Every file under `dir` (recursively) with its bytes, the run's lock file included.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(&path, out);
            } else {
                out.insert(path.clone(), std::fs::read(&path).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, &mut out);
    out
}

/// Asserts that `dir` holds exactly the files of `before`, byte for byte.
fn assert_unchanged(dir: &Path, before: &BTreeMap<PathBuf, Vec<u8>>, what: &str) {
    let after = snapshot(dir);
    let names = |s: &BTreeMap<PathBuf, Vec<u8>>| s.keys().cloned().collect::<Vec<_>>();
    assert_eq!(
        names(&after),
        names(before),
        "{what}: files added or removed"
    );
    for (path, bytes) in before {
        assert!(after[path] == *bytes, "{what}: {} changed", path.display());
    }
}

/// `sqt export DIR --csv` as (env_steps, updates) rows.
fn exported(run: &Path) -> Vec<(u64, u64)> {
    let csv = sqt_ok(&["export", run.to_str().unwrap(), "--csv"]);
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name| header.iter().position(|h| *h == name).unwrap();
    let (steps, updates) = (col("env_steps"), col("updates"));
    lines
        .map(|line| {
            let cells: Vec<&str> = line.split(',').collect();
            (
                cells[steps].parse().unwrap(),
                cells[updates].parse().unwrap(),
            )
        })
        .collect()
}

/// The folders `--force` moved old runs into.
fn discarded(run: &Path) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(run)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .unwrap()
                    .to_string_lossy()
                    .starts_with("discarded-")
        })
        .collect();
    dirs.sort();
    dirs
}

/// The forced run's recording is its own: one segment, updates counting up from the start,
/// no step beyond its length.
fn assert_only_new_metrics(run: &Path, steps: u64) {
    assert!(run.join("run.mcap").exists());
    assert!(!run.join("run.2.mcap").exists(), "a second segment");
    let rows = exported(run);
    assert!(!rows.is_empty());
    assert!(
        rows.windows(2).all(|w| w[0].1 < w[1].1),
        "updates go back: two runs' metrics mixed: {rows:?}"
    );
    assert!(rows.iter().all(|(s, _)| *s <= steps), "{rows:?}");
}

#[test]
fn a_finished_run_without_checkpoints_is_refused_and_force_starts_it_clean() {
    let dir = fresh_dir("no-checkpoints");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    sqt_ok(&small_run(run_s, "900", &["--single-process"]));
    let old_metrics = exported(&run);
    std::fs::remove_file(run.join("checkpoint.bin")).unwrap();
    let _ = std::fs::remove_file(run.join("checkpoint.prev.bin"));
    let before = snapshot(&run);

    let err = sqt_err(&small_run(run_s, "1200", &["--single-process"]));
    assert!(
        err.contains("cannot be resumed")
            && err.contains("summary.json: 900 env steps")
            && err.contains("final_policy.bin")
            && err.contains("run.mcap")
            && err.contains("--force"),
        "{err}"
    );
    assert_unchanged(&run, &before, "a refused resume");
    // `sqt eval --record` takes the run's lock too, then finds no checkpoint to record.
    let err = sqt_err(&["eval", "--run", run_s, "--record"]);
    assert!(err.contains("checkpoint"), "{err}");
    assert_unchanged(&run, &before, "a refused sqt eval --record");

    // --force starts over: the old run moves aside whole, the new one is alone in the folder.
    let out = sqt_ok(&small_run(run_s, "600", &["--single-process", "--force"]));
    assert!(out.contains("--force: starting"), "{out}");
    assert_eq!(summary(&run)["env_steps"], 600);
    assert_eq!(summary(&run)["evaluations"][0]["env_steps"], 0);
    assert_only_new_metrics(&run, 600);
    let old = discarded(&run);
    assert_eq!(old.len(), 1, "{old:?}");
    assert_eq!(summary(&old[0])["env_steps"], 900);
    assert_eq!(exported(&old[0]), old_metrics);
}

#[test]
fn a_hand_edited_config_is_refused_at_once_untouched_and_force_recovers() {
    let dir = fresh_dir("edited");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    // Multi-process: the refusal must come before the learner and actors start.
    sqt_ok(&small_run(run_s, "600", &[]));
    let config = run.join("config.toml");
    let text = std::fs::read_to_string(&config).unwrap();
    assert!(text.contains("tau = 0.005"), "{text}");
    std::fs::write(&config, text.replace("tau = 0.005", "tau = 0.01")).unwrap();
    let before = snapshot(&run);

    for extra in [&[][..], &["--peer-timeout-s", "30"][..]] {
        let mut args = vec!["train", "--run", run_s, "--steps", "800"];
        args.extend_from_slice(extra);
        let started = Instant::now();
        let out = sqt(&args);
        // The learner's config check came after the actors' peer timeout (60 s).
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "took {:?}",
            started.elapsed()
        );
        let (stdout, err) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        assert_eq!(out.status.code(), Some(2), "{stdout}\n{err}");
        assert_eq!(err.matches("tau: 0.005 -> 0.01").count(), 1, "{err}");
        assert!(
            err.contains("edited in") && err.contains("--tau 0.005") && err.contains("--force"),
            "{err}"
        );
        // Nothing of a resume is said before the refusal.
        assert!(!stdout.contains("resuming"), "{stdout}");
        assert_unchanged(&run, &before, "a refused resume");
    }

    // The run's own value back: it resumes.
    let out = sqt_ok(&["train", "--run", run_s, "--steps", "800", "--tau", "0.005"]);
    assert!(
        out.contains("resuming from the checkpoint at 600 env steps"),
        "{out}"
    );
    assert_eq!(summary(&run)["env_steps"], 800);

    // --force starts over with the edited value.
    std::fs::write(
        &config,
        std::fs::read_to_string(&config)
            .unwrap()
            .replace("tau = 0.005", "tau = 0.01"),
    )
    .unwrap();
    let out = sqt_ok(&["train", "--run", run_s, "--steps", "400", "--force"]);
    assert!(out.contains("--force: starting"), "{out}");
    assert!(std::fs::read_to_string(&config)
        .unwrap()
        .contains("tau = 0.01"));
    assert_eq!(summary(&run)["env_steps"], 400);
    assert_only_new_metrics(&run, 400);
}

/// A run killed before its first checkpoint (here: its checkpoint and results deleted, which
/// leaves what such a kill leaves) starts from the beginning; its recording moves aside.
#[test]
fn a_run_with_no_checkpoint_and_no_results_starts_over_without_its_old_recording() {
    let dir = fresh_dir("killed-early");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    sqt_ok(&small_run(run_s, "600", &["--single-process"]));
    for name in ["checkpoint.bin", "summary.json", "final_policy.bin"] {
        std::fs::remove_file(run.join(name)).unwrap();
    }
    let out = sqt_ok(&small_run(run_s, "400", &["--single-process"]));
    assert!(
        out.contains("starting it from the beginning") && out.contains("run.mcap"),
        "{out}"
    );
    assert_eq!(summary(&run)["env_steps"], 400);
    assert_only_new_metrics(&run, 400);
    assert_eq!(discarded(&run).len(), 1);
    // Its TensorBoard event files moved aside with it: the new run's are its own.
    assert!(discarded(&run)[0].join("tensorboard").is_dir());
    assert_eq!(
        std::fs::read_dir(run.join("tensorboard")).unwrap().count(),
        1
    );
}

#[test]
fn an_actor_without_a_learner_waits_its_peer_timeout_once_and_says_so() {
    let dir = fresh_dir("actor-wait");
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("config.toml"), "peer_timeout_s = 3.0\n").unwrap();
    let started = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_sqt-actor"))
        .args(["--run", run.to_str().unwrap(), "--id", "0"])
        .output()
        .unwrap();
    let elapsed = started.elapsed();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("waiting up to 3 s"), "{stderr}");
    assert_eq!(stderr.matches("waited 3 s").count(), 1, "{stderr}");
    // One wait of 3 s (plus start-up and the 0.3 s linger), not two.
    assert!(
        elapsed >= Duration::from_secs(3) && elapsed < Duration::from_millis(5500),
        "exited after {elapsed:?}"
    );
}

#[test]
fn an_unusable_task_is_refused_by_env_check_and_before_a_run_directory_exists() {
    let dir = fresh_dir("tasks");
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("envs/models");
    std::fs::copy(models.join("swimmer.xml"), dir.join("swimmer.xml")).unwrap();

    // The model itself given to mjcf:.
    let xml = dir.join("swimmer.xml");
    let err = sqt_err(&["env-check", "--env", &format!("mjcf:{}", xml.display())]);
    assert!(
        err.contains("is an MJCF model, not a task file")
            && err.contains("model = \"swimmer.xml\""),
        "{err}"
    );
    assert!(!err.contains("TOML parse error"), "{err}");

    // A model without actuators.
    let model = std::fs::read_to_string(&xml).unwrap();
    let (head, rest) = model.split_once("<actuator>").expect("an actuator section");
    let (_, tail) = rest.split_once("</actuator>").unwrap();
    std::fs::write(dir.join("still.xml"), format!("{head}{tail}")).unwrap();
    let task = std::fs::read_to_string(models.join("swimmer.toml"))
        .unwrap()
        .replace("swimmer.xml", "still.xml");
    std::fs::write(dir.join("still.toml"), task).unwrap();
    let env = format!("mjcf:{}", dir.join("still.toml").display());
    let err = sqt_err(&["env-check", "--env", &env, "--episodes", "1"]);
    assert!(err.contains("no actuators"), "{err}");
    let run = dir.join("run");
    let err = sqt_err(&small_run(run.to_str().unwrap(), "400", &["--env", &env]));
    assert!(err.contains("no actuators"), "{err}");
    assert!(!run.exists(), "the run directory was created");
}

/// Waits until `run` holds a checkpoint of the running `child`; panics with its output if it
/// exits first or takes over two minutes.
fn wait_for_checkpoint(run: &Path, child: &mut Child, output: &mpsc::Receiver<String>) {
    let deadline = Instant::now() + Duration::from_secs(120);
    while !run.join("checkpoint.bin").exists() {
        let mut seen = vec![];
        if let Some(status) = child.try_wait().unwrap() {
            drain(output, &mut seen);
            panic!(
                "sqt exited with {status} before a checkpoint:\n{}",
                seen.join("\n")
            );
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            drain(output, &mut seen);
            panic!("no checkpoint within 120 s:\n{}", seen.join("\n"));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The scheduler state (`T`: stopped) of process `pid`, whose command line names `run`.
fn state_of(pid: u32, run: &str) -> Option<char> {
    processes_naming(run)
        .into_iter()
        .find(|p| p.pid == pid)
        .map(|p| p.state)
}

/// Runs `exe` with `args` on the locked run and asserts that it is refused at once, with exit
/// code 2, naming the holder's `pid`.
fn assert_refused_at_once(exe: &str, args: &[&str], pid: u32) {
    let started = Instant::now();
    let out = Command::new(exe).args(args).output().unwrap();
    let elapsed = started.elapsed();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
    assert!(
        err.contains("is in use") && err.contains(&format!("pid {pid}")),
        "{args:?}: {err}"
    );
    assert!(
        elapsed < Duration::from_secs(2),
        "{args:?}: refused after {elapsed:?}"
    );
}

#[test]
fn a_second_writer_is_refused_at_once_and_changes_nothing() {
    let dir = fresh_dir("second-writer");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    let first_args = small_run(
        run_s,
        "1000000",
        &["--single-process", "--checkpoint-every", "50"],
    );
    let mut first = spawn(env!("CARGO_BIN_EXE_sqt"), &first_args);
    let output = lines(&mut first);
    wait_for_checkpoint(&run, &mut first, &output);
    // Stopped, so that its own writes leave the files as the snapshot has them; it still
    // holds the lock, as a running one does.
    let pid = first.id();
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, libc::SIGSTOP) }, 0);
    let deadline = Instant::now() + Duration::from_secs(10);
    while state_of(pid, run_s) != Some('T') {
        assert!(Instant::now() < deadline, "sqt did not stop");
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = snapshot(&run);
    assert!(
        before.contains_key(&run.join("run.mcap")),
        "{:?}",
        before.keys()
    );
    assert!(before.contains_key(&run.join(RUN_LOCK_FILE)));
    // A refused writer leaves every file as it was, the lock file included.
    let assert_untouched = |what: &str| assert_unchanged(&run, &before, what);

    let (sqt_exe, learner_exe) = (env!("CARGO_BIN_EXE_sqt"), env!("CARGO_BIN_EXE_sqt-learner"));
    let mut again = small_run(run_s, "2000", &["--single-process"]);
    assert_refused_at_once(sqt_exe, &again, pid);
    assert_untouched("a second sqt train");
    again.push("--force");
    assert_refused_at_once(sqt_exe, &again, pid);
    assert_untouched("a second sqt train --force");
    assert_refused_at_once(learner_exe, &["--run", run_s], pid);
    assert_untouched("an sqt-learner");
    assert_refused_at_once(sqt_exe, &["eval", "--run", run_s, "--record"], pid);
    assert_untouched("sqt eval --record");

    // Reading the run works meanwhile.
    let eval = sqt_ok(&["eval", "--run", run_s, "--episodes", "1"]);
    let eval: serde_json::Value = serde_json::from_str(&eval).unwrap();
    let checkpoint_steps = eval["env_steps"].as_u64().unwrap();
    assert!(checkpoint_steps > 0, "{eval}");
    sqt_ok(&["export", run_s, "--csv"]);
    assert_untouched("sqt eval and sqt export");

    // Killed, the first leaves its lock file but no lock: the run resumes.
    kill9(pid);
    wait_exit(&mut first, Duration::from_secs(10), "the killed sqt train");
    let steps = (checkpoint_steps + 300).to_string();
    let out = sqt_ok(&small_run(run_s, &steps, &["--single-process"]));
    assert!(
        out.contains(&format!(
            "resuming from the checkpoint at {checkpoint_steps} env steps"
        )),
        "{out}"
    );
    assert_eq!(summary(&run)["env_steps"], checkpoint_steps + 300);
}

/// A multi-process run's learner shares the lock of the `sqt train` that started it: killed,
/// the supervisor leaves the run locked while its learner still writes into it, and the lock
/// goes with the learner.
#[test]
fn a_learner_keeps_its_run_locked_after_its_supervisor_is_killed() {
    let dir = fresh_dir("orphan-learner");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    let mut train = spawn(
        env!("CARGO_BIN_EXE_sqt"),
        &small_run(run_s, "1000000", &["--checkpoint-every", "50"]),
    );
    let output = lines(&mut train);
    wait_for_checkpoint(&run, &mut train, &output);
    let supervisor = train.id();
    kill9(supervisor);
    wait_exit(&mut train, Duration::from_secs(10), "the killed sqt train");

    let err = sqt_err(&small_run(run_s, "2000", &[]));
    assert!(
        err.contains(&format!("pid {supervisor}"))
            && err.contains("has ended, but a process it started still holds the lock"),
        "{err}"
    );
    let learner = processes_naming(run_s)
        .into_iter()
        .find(|p| p.cmdline.contains("sqt-learner") && p.state != 'Z')
        .expect("the learner runs on");
    // SAFETY: kill(2) on the learner of this test's run (a live process, not a zombie).
    assert_eq!(
        unsafe { libc::kill(learner.pid as libc::pid_t, libc::SIGTERM) },
        0
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    while processes_naming(run_s).iter().any(|p| p.state != 'Z') {
        assert!(
            Instant::now() < deadline,
            "the learner and actors did not stop"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let stopped_at = summary(&run)["env_steps"].as_u64().unwrap();
    let steps = (stopped_at + 300).to_string();
    let out = sqt_ok(&small_run(run_s, &steps, &[]));
    assert!(
        out.contains(&format!(
            "resuming from the checkpoint at {stopped_at} env steps"
        )),
        "{out}"
    );
}

/// Runs `sqt args`, asserting it is refused (exit 2) within 2 s with every one of `needles`
/// in its error.
fn refused_at_once(args: &[&str], needles: &[&str]) {
    let started = Instant::now();
    let err = sqt_err(args);
    let took = started.elapsed();
    assert!(took < Duration::from_secs(2), "{args:?} took {took:?}");
    for needle in needles {
        assert!(err.contains(needle), "{args:?}: no `{needle}` in:\n{err}");
    }
}

/// Issue 30: `--samples-per-insert 4` at batch 256 is 64 inserts an update, but the rate
/// limiter let the actors run only one 32-row message ahead of the ratio: they used their
/// credits, the learner waited for the rows that would pay for its first update, and after
/// 60 s of silence the run failed blaming the actors. The slack is now at least one update's
/// worth of inserts.
#[test]
fn a_ratio_of_fewer_updates_than_messages_trains_to_the_end() {
    let dir = fresh_dir("ratio");
    let run = dir.join("run");
    let started = Instant::now();
    sqt_ok(&[
        "train",
        "--single-process",
        "--run",
        run.to_str().unwrap(),
        "--steps",
        "1500",
        "--samples-per-insert",
        "4",
        "--eval-episodes",
        "1",
        "--hidden-dim",
        "32",
        "--torch-threads",
        "1",
        "--peer-timeout-s",
        "20",
    ]);
    assert!(
        started.elapsed() < Duration::from_secs(20),
        "took {:?}",
        started.elapsed()
    );
    let s = summary(&run);
    assert_eq!(s["env_steps"], 1500);
    // 499 rows past the first update's at 64 rows an update: 8 updates (7 to 9 with the
    // tolerance and the rows in flight).
    let updates = s["updates"].as_u64().unwrap();
    assert!((7..=9).contains(&updates), "{updates} updates");
    assert!(run.join("checkpoint.bin").exists());
}

/// Issue 30: configs that panicked or aborted once the run had begun (a division by zero, a
/// config TOML cannot hold, an allocation of terabytes) or would have waited forever are
/// refused at once with the field and what to do, by the flag and the config file alike, and
/// change nothing: neither an existing run nor a new directory.
#[test]
fn configs_that_cannot_run_are_refused_at_once_and_change_nothing() {
    let dir = fresh_dir("cannot-run");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    sqt_ok(&small_run(run_s, "300", &["--single-process"]));
    let before = snapshot(&run);
    let config_file = |name: &str, text: &str| {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path.to_str().unwrap().to_owned()
    };
    let zero_checkpoints = config_file("zero-checkpoints.toml", "checkpoint_every = 0\n");
    // Its flag refused 0, its file did not (found by checking every flag's check on files).
    let zero_episodes = config_file("zero-episodes.toml", "checkpoint_max_episodes = 0\n");
    let (zero_checkpoints, zero_episodes) = (zero_checkpoints.as_str(), zero_episodes.as_str());
    let cases: &[(&[&str], &[&str])] = &[
        (
            &["--steps", "1500", "--batch-size", "200000"],
            &[
                "`batch_size` = 200000",
                "`steps` = 1500",
                "--batch-size 1500 or less",
            ],
        ),
        (
            &["--config", zero_checkpoints],
            &["`checkpoint_every` = 0 is invalid: must be at least 1"],
        ),
        (
            &["--config", zero_episodes],
            &["`checkpoint_max_episodes` = 0 is invalid: must be at least 1"],
        ),
        (
            &["--checkpoint-max-episodes", "0"],
            &["--checkpoint-max-episodes", "must be a positive integer"],
        ),
        (
            &["--steps", "18446744073709551615"],
            &["--steps", "at most 9223372036854775807"],
        ),
        (
            &["--seed", "18446744073709551615"],
            &[
                "`seed` = 18446744073709551615",
                "at most 9223372036854775807",
            ],
        ),
        (
            &["--hidden-dim", "1000000000"],
            &["`hidden_dim` = 1000000000", "bytes", "lower --hidden-dim"],
        ),
        (
            &["--replay-capacity", "100000000000"],
            &[
                "`replay_capacity` = 100000000000",
                "the replay",
                "lower --replay-capacity",
            ],
        ),
    ];
    for (flags, needles) in cases {
        let fresh = dir.join("fresh");
        for target in [run_s, fresh.to_str().unwrap()] {
            let mut args = vec!["train", "--single-process", "--run", target];
            args.extend_from_slice(flags);
            refused_at_once(&args, needles);
        }
        assert_unchanged(&run, &before, &format!("{flags:?}"));
        assert!(!fresh.exists(), "{flags:?} created {}", fresh.display());
    }

    // A sweep refuses a bad `[base]` before any cell runs.
    let study = dir.join("study.toml");
    std::fs::write(
        &study,
        "dir = \"study\"\n\n[base]\ncheckpoint_every = 0\nsingle_process = true\n\n[[grid]]\nseed = [0, 1]\n",
    )
    .unwrap();
    refused_at_once(
        &["sweep", study.to_str().unwrap()],
        &["cell seed=0", "`checkpoint_every` = 0"],
    );
    assert!(!dir.join("study").exists());

    // A plot too large to draw in memory (plotters indexed out of bounds).
    let png = dir.join("huge.png");
    refused_at_once(
        &[
            "plot",
            run_s,
            "-o",
            png.to_str().unwrap(),
            "--width",
            "100000",
            "--height",
            "100000",
        ],
        &["at most 10000 x 10000 pixels"],
    );
    assert!(!png.exists());
    assert_unchanged(&run, &before, "a refused plot");
}

/// Issue 30: a diverged run broadcast NaN weights until its actor failed on a NaN action, and
/// left no summary. The learner now sees the non-finite loss itself, stops there, writes the
/// summary with the evaluations so far and the divergence, and no final policy or checkpoint
/// of the diverged weights.
#[test]
fn a_diverged_run_stops_at_its_update_and_keeps_its_evaluations() {
    let dir = fresh_dir("diverged");
    // One process, and a learner process beside its actor's (the learner's error comes
    // first, then the supervisor's).
    for (name, mode) in [
        ("threads", &["--single-process"][..]),
        ("processes", &[][..]),
    ] {
        let run = dir.join(name);
        let mut extra = vec!["--critic-lr", "1e30", "--actor-lr", "1e30"];
        extra.extend_from_slice(mode);
        let args = small_run(run.to_str().unwrap(), "1500", &extra);
        let started = Instant::now();
        let err = sqt_err(&args);
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "{name}: took {:?}",
            started.elapsed()
        );
        assert!(
            err.contains("diverged at update ")
                && err.contains("loss is ")
                && err.contains("lower the learning rates")
                && !err.contains("action component"),
            "{name}: {err}"
        );
        let s = summary(&run);
        let diverged = s["diverged"]
            .as_str()
            .expect("summary.json says it diverged");
        assert!(err.contains(diverged), "{name}: {diverged}\n{err}");
        assert!(!s["evaluations"].as_array().unwrap().is_empty());
        assert_eq!(s["evaluations"][0]["env_steps"], 0);
        assert!(!run.join("final_policy.bin").exists(), "{name}");
        assert!(!run.join("checkpoint.bin").exists(), "{name}");
    }
}

/// Issue 30, wrong or misleading messages: a resume asked for fewer steps than it has done (or
/// a finished run's own number again) stopped at once yet appended a second final evaluation,
/// rotated the checkpoints, wrote another recording segment and left `config.toml` saying
/// fewer steps than were run;
/// `sqt table --target-return nan` was taken (no run reaches NaN); `sqt plot -o out.jpg` wrote
/// PNG bytes under a JPEG name. Each is refused within 2 s and changes no file of the run.
#[test]
fn no_steps_left_a_nan_flag_and_a_jpg_plot_are_refused_at_once() {
    let dir = fresh_dir("misleading");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    sqt_ok(&small_run(run_s, "900", &["--single-process"]));
    let before = snapshot(&run);

    // One process and several: both resume through the same check, before anything starts.
    for mode in [&["--single-process"][..], &[][..]] {
        refused_at_once(
            &small_run(run_s, "600", mode),
            &[
                "has already done 900 env steps",
                "more than the 600 asked for",
                "pass --steps above 900",
                "--force",
            ],
        );
        assert_unchanged(&run, &before, "a resume with fewer steps than done");
        // The same command again: the run finished, so nothing is left to do.
        refused_at_once(
            &small_run(run_s, "900", mode),
            &[
                "has already run its 900 env steps to the end",
                "nothing left to do",
                "pass --steps above 900",
            ],
        );
        assert_unchanged(&run, &before, "a resume of a finished run");
    }

    for value in ["nan", "inf", "-inf", "NaN"] {
        refused_at_once(
            &["table", run_s, &format!("--target-return={value}")],
            &["--target-return", "must be a finite number"],
        );
    }
    // The other float flags of train: a NaN or infinity is refused by the config check.
    let fresh = dir.join("fresh");
    for (flag, field) in [
        ("--tau", "`tau`"),
        ("--discount", "`discount`"),
        ("--exploration-noise", "`exploration_noise`"),
        ("--stop-at-return", "`stop_at_return`"),
        ("--samples-per-insert", "`samples_per_insert`"),
        ("--peer-timeout-s", "`peer_timeout_s`"),
    ] {
        for value in ["nan", "inf"] {
            for target in [run_s, fresh.to_str().unwrap()] {
                let mut args = vec!["train", "--single-process", "--run", target];
                args.extend_from_slice(&[flag, value]);
                refused_at_once(&args, &[field]);
            }
        }
    }
    assert!(
        !fresh.exists(),
        "a refused config created {}",
        fresh.display()
    );
    // sqt-actor's wait: Duration::from_secs_f64 panicked on a NaN one.
    for value in ["nan", "-1", "1e300"] {
        let started = Instant::now();
        let out = Command::new(env!("CARGO_BIN_EXE_sqt-actor"))
            .args(["--run", run_s, "--id", "0"])
            .arg(format!("--config-timeout-s={value}"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{value}: {err}");
        assert!(
            err.contains("--config-timeout-s") && !err.contains("panicked"),
            "{value}: {err}"
        );
        assert!(started.elapsed() < Duration::from_secs(2), "{value}");
    }

    for name in ["out.jpg", "out.svg", "out"] {
        let image = dir.join(name);
        refused_at_once(
            &["plot", run_s, "-o", image.to_str().unwrap()],
            &["writes only PNG images", "ending in .png"],
        );
        assert!(!image.exists(), "{name} was written");
    }
    assert_unchanged(&run, &before, "refused table, train, actor and plot");
}

/// Issue 30: a sweep checked every config value up front but the env, so a cell with env
/// `hoper` (or a task its physics engine lacks) failed after the good cells had run. Every
/// cell's task is built before any cell runs, and the refusal names the cell and the known
/// envs.
#[test]
fn a_sweep_with_an_unknown_env_is_refused_before_any_cell_runs() {
    let dir = fresh_dir("sweep-env");
    let study = dir.join("study.toml");
    let cases: &[(&str, &[&str])] = &[
        (
            "[[grid]]\nenv = [\"pendulum\", \"hoper\"]\nseed = [0]\n",
            &[
                "grid 1, cell seed=0,env=hoper",
                "unknown env `hoper`",
                "known envs: pendulum, inverted-pendulum, hopper",
            ],
        ),
        (
            "[[grid]]\nseed = [0]\n\n[[grid]]\nenv = [\"pendulum\"]\nphysics = [\"mujoco\"]\nseed = [1]\n",
            &["grid 2, cell", "physics=", "`pendulum` has no MuJoCo model"],
        ),
    ];
    for (grids, needles) in cases {
        std::fs::write(
            &study,
            format!("dir = \"study\"\n\n[base]\nsingle_process = true\nsteps = 300\n\n{grids}"),
        )
        .unwrap();
        refused_at_once(&["sweep", study.to_str().unwrap()], needles);
        // `--dry-run` lists the cells only after the same check.
        refused_at_once(&["sweep", study.to_str().unwrap(), "--dry-run"], needles);
        assert!(!dir.join("study").exists(), "a cell ran: {grids}");
    }
}

/// Issue 30: a sweep's errors quoted "line 2" of a TOML made for each cell, a line the user
/// never wrote. They name the grid, the cell, the field and its value, and the line of the
/// study file that gives it: the `[base]` field's, or the line of the grid value the cell takes
/// (here the second value of a list over several lines).
#[test]
fn a_sweep_error_names_the_field_its_value_and_its_line_in_the_study_file() {
    let dir = fresh_dir("sweep-lines");
    let study = dir.join("study.toml");
    let study_s = study.to_str().unwrap();
    let study_dir = dir.join("study");
    let cases: &[(&str, String)] = &[
        (
            "[base]\nsingle_process = true\ntau = \"fast\"\n\n[[grid]]\nseed = [0]\n",
            format!("grid 1, cell seed=0 ({study_s} line 5): `tau`: invalid type: string \"fast\", expected f64"),
        ),
        (
            "[base]\nsingle_process = true\n\n[[grid]]\nseed = [0]\nhidden_dim = [\n  64,\n  0,\n]\n",
            format!("grid 1, cell seed=0,hidden_dim=0 ({study_s} line 10): config field `hidden_dim` = 0 is invalid: must be at least 1"),
        ),
        (
            "[base]\ncheckpoint_max_episodes = 0\n\n[[grid]]\nseed = [0]\n",
            format!("grid 1, cell seed=0 ({study_s} line 4): config field `checkpoint_max_episodes` = 0 is invalid: must be at least 1"),
        ),
        (
            "[[grid]]\nseed = [0]\n\n[[grid]]\nseed = [1]\nnot_a_field = [1]\n",
            format!("grid 2, cell seed=1,not_a_field=1 ({study_s} line 8): `not_a_field`: unknown field `not_a_field`"),
        ),
    ];
    for (body, needle) in cases {
        std::fs::write(&study, format!("dir = {study_dir:?}\n\n{body}")).unwrap();
        for extra in [&[][..], &["--dry-run"][..]] {
            let mut args = vec!["sweep", study_s];
            args.extend_from_slice(extra);
            refused_at_once(&args, &[needle]);
        }
        assert!(!study_dir.exists(), "a cell ran: {body}");
    }
}

/// Issue 30: errors said their cause twice (a JSON or rapier XML error, the missing run key),
/// and zenoh's named source files of the machine that built sqt (` at
/// /root/.cargo/registry/…/orchestrator.rs:388`). Each says its cause once, with no path of
/// the build machine.
#[test]
fn an_error_says_its_cause_once_and_no_build_machine_path() {
    let dir = fresh_dir("said-once");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    sqt_ok(&small_run(run_s, "300", &["--single-process"]));
    let summary_file = run.join("summary.json");
    let whole = std::fs::read(&summary_file).unwrap();
    let png = dir.join("plot.png");
    let png_s = png.to_str().unwrap();
    // Asserts `cause` is in `err` once.
    let once = |err: &str, cause: &str| {
        assert_eq!(
            err.matches(cause).count(),
            1,
            "`{cause}` not said once:\n{err}"
        );
    };

    // summary.json, cut short and with a key of the wrong type, read by table and plot.
    for (text, cause) in [
        (whole[..100].to_vec(), "EOF while parsing a value"),
        (
            String::from_utf8(whole.clone())
                .unwrap()
                .replacen("\"env_steps\": 300", "\"env_steps\": \"many\"", 1)
                .into_bytes(),
            "invalid type: string \"many\", expected u64",
        ),
    ] {
        assert_ne!(text, whole);
        std::fs::write(&summary_file, &text).unwrap();
        let before = snapshot(&run);
        for args in [&["table", run_s][..], &["plot", run_s, "-o", png_s][..]] {
            let started = Instant::now();
            let err = sqt_err(args);
            assert!(started.elapsed() < Duration::from_secs(2), "{args:?}");
            assert!(err.contains(&summary_file.display().to_string()), "{err}");
            once(&err, cause);
        }
        assert_unchanged(&run, &before, "a refused table or plot");
        assert!(!png.exists());
    }

    // An MJCF model cut short, through rapier's loader.
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("envs/models");
    let model = std::fs::read(models.join("swimmer.xml")).unwrap();
    std::fs::write(dir.join("cut.xml"), &model[..model.len() / 2]).unwrap();
    let task = std::fs::read_to_string(models.join("swimmer.toml"))
        .unwrap()
        .replace("swimmer.xml", "cut.xml");
    std::fs::write(dir.join("cut.toml"), task).unwrap();
    let env = format!("mjcf:{}", dir.join("cut.toml").display());
    let started = Instant::now();
    let err = sqt_err(&["env-check", "--env", &env]);
    assert!(started.elapsed() < Duration::from_secs(2));
    assert!(err.contains("cannot load the MJCF model"), "{err}");
    once(&err, "unexpected end of stream");

    // A run key that is not there.
    let actor = |args: &[&str]| {
        let started = Instant::now();
        let out = Command::new(env!("CARGO_BIN_EXE_sqt-actor"))
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(2), "{err}");
        (err, started.elapsed())
    };
    let no_key = dir.join("no-run.key");
    let no_key_s = no_key.to_str().unwrap();
    let (err, took) = actor(&[
        "--connect",
        "tcp/127.0.0.1:1",
        "--key-file",
        no_key_s,
        "--id",
        "0",
    ]);
    assert!(took < Duration::from_secs(2), "{took:?}");
    assert!(
        err.contains(no_key_s) && err.contains("--key-file"),
        "{err}"
    );
    once(&err, "No such file or directory");

    // zenoh's errors: an actor that finds no learner within its 1 s, and a learner whose
    // address does not resolve.
    let key = dir.join("run.key");
    std::fs::write(&key, format!("{}\n", "ab".repeat(32))).unwrap();
    std::fs::set_permissions(&key, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    let (err, took) = actor(&[
        "--connect",
        "tcp/127.0.0.1:1",
        "--key-file",
        key.to_str().unwrap(),
        "--id",
        "0",
        "--config-timeout-s",
        "1",
    ]);
    assert!(took < Duration::from_secs(3), "{took:?}");
    once(
        &err,
        "Unable to connect to any of [Single(tcp/127.0.0.1:1)]",
    );
    let fresh = dir.join("fresh");
    let started = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_sqt-learner"))
        .args([
            "--run",
            fresh.to_str().unwrap(),
            "--listen",
            "tcp/256.0.0.1:7447",
        ])
        .output()
        .unwrap();
    let learner_err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(2), "{learner_err}");
    // Not a refusal of sqt's own (whose bound is 2 s): the name goes to the resolver, which on
    // a loaded or offline machine can take seconds to say it does not know it.
    let took = started.elapsed();
    assert!(took < Duration::from_secs(15), "{took:?}");
    assert!(learner_err.contains("tcp/256.0.0.1:7447"), "{learner_err}");
    assert!(
        learner_err.contains("the host in --listen does not resolve")
            && !learner_err.contains("another learner"),
        "{learner_err}"
    );
    assert!(!fresh.exists());
    for err in [&err, &learner_err] {
        assert!(
            !err.contains(".rs:") && !err.contains("/.cargo/") && !err.contains(" at /"),
            "a source path of the build machine:\n{err}"
        );
    }
}

/// Issue 30: a task file's missing keys were reported one at a time, and `[physics]`, which
/// docs/tasks.md calls optional, was required. Every missing key is named in one error, and a
/// task without `[physics]` runs.
#[test]
fn a_task_file_names_every_missing_key_at_once() {
    let dir = fresh_dir("task-keys");
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("envs/models");
    std::fs::copy(models.join("swimmer.xml"), dir.join("swimmer.xml")).unwrap();
    let whole = std::fs::read_to_string(models.join("swimmer.toml")).unwrap();
    let (without_physics, _) = whole.split_once("[physics]").expect("a [physics] table");
    let task = dir.join("task.toml");
    let env = format!("mjcf:{}", task.display());

    let missing = ["torso", "reset_qpos_noise", "reset_qvel_noise"];
    let text: String = without_physics
        .lines()
        .filter(|l| !missing.iter().any(|k| l.starts_with(&format!("{k} ="))))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&task, text).unwrap();
    let run = dir.join("run");
    for args in [
        vec!["env-check", "--env", &env],
        small_run(run.to_str().unwrap(), "400", &["--env", &env]),
    ] {
        let started = Instant::now();
        let err = sqt_err(&args);
        assert!(started.elapsed() < Duration::from_secs(2), "{args:?}");
        assert_eq!(
            err.matches("missing keys: torso, reset_qpos_noise, reset_qvel_noise ")
                .count(),
            1,
            "{err}"
        );
    }
    assert!(!run.exists(), "the run directory was created");

    std::fs::write(&task, without_physics).unwrap();
    let out = sqt_ok(&["env-check", "--env", &env, "--episodes", "1"]);
    assert!(out.contains("\"env\":\"swimmer\""), "{out}");
}

/// The one process of `dir`'s run (whose command line names `dir` and `needle`), once there is
/// one; panics after 60 s.
fn process_of(dir: &str, needle: &str) -> u32 {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let found: Vec<u32> = processes_naming(dir)
            .into_iter()
            .filter(|p| p.cmdline.contains(needle) && p.state != 'Z')
            .map(|p| p.pid)
            .collect();
        if let [pid] = found[..] {
            return pid;
        }
        assert!(
            Instant::now() < deadline,
            "no single `{needle}` process of {dir}: {found:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Stops process `pid` (SIGSTOP) and waits until it is stopped: it keeps its lock, and the
/// files it writes stay as they are.
fn stop(pid: u32, dir: &str) {
    // SAFETY: kill(2) on a process this test started (or its sweep did, for this test).
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, libc::SIGSTOP) }, 0);
    let deadline = Instant::now() + Duration::from_secs(10);
    while state_of(pid, dir) != Some('T') {
        assert!(Instant::now() < deadline, "{pid} did not stop");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Issue 30: a sweep's cell is a run directory like any other: while the sweep runs it, a
/// `sqt train` or `sqt-learner` on it is refused at once, naming the cell's process; and a
/// sweep that finds the cell held by a `sqt train` fails that cell, whose log names the
/// holder. Neither changes a file of the cell.
#[test]
fn a_sweep_cell_has_one_writer() {
    let dir = fresh_dir("sweep-cell");
    let study = dir.join("study.toml");
    let study_s = study.to_str().unwrap();
    let study_dir = dir.join("study");
    std::fs::write(
        &study,
        format!(
            "dir = {study_dir:?}\n\n[base]\nenv = \"pendulum\"\nalgo = \"td3\"\nsingle_process = true\nsteps = 1000000\nstart_steps = 200\ncheckpoint_every = 50\neval_every = 300\neval_episodes = 1\nhidden_dim = 32\nbatch_size = 32\n\n[[grid]]\nseed = [0]\n"
        ),
    )
    .unwrap();
    let cell = study_dir.join("pendulum/td3/s0");
    let cell_s = cell.to_str().unwrap();
    let (sqt_exe, learner_exe) = (env!("CARGO_BIN_EXE_sqt"), env!("CARGO_BIN_EXE_sqt-learner"));

    // The sweep runs the cell: a second writer on it is refused.
    let mut sweep = spawn(sqt_exe, &["sweep", study_s]);
    let output = lines(&mut sweep);
    wait_for_checkpoint(&cell, &mut sweep, &output);
    let cell_pid = process_of(cell_s, "train");
    stop(cell_pid, cell_s);
    let before = snapshot(&cell);
    assert!(before.contains_key(&cell.join(RUN_LOCK_FILE)));
    assert_refused_at_once(
        sqt_exe,
        &small_run(cell_s, "2000", &["--single-process"]),
        cell_pid,
    );
    assert_refused_at_once(learner_exe, &["--run", cell_s], cell_pid);
    assert_unchanged(&cell, &before, "a second writer on a sweep's cell");
    kill9(cell_pid);
    let status = wait_exit(&mut sweep, Duration::from_secs(30), "the sweep");
    assert_eq!(status.code(), Some(2));

    // A `sqt train` resumes the cell: the sweep's run of it is refused.
    let mut train = spawn(sqt_exe, &["train", "--run", cell_s]);
    let train_output = lines(&mut train);
    let mut seen = Vec::new();
    util::wait_line(&train_output, &mut seen, Duration::from_secs(60), |l| {
        l.contains("env steps |")
    });
    stop(train.id(), cell_s);
    let before = snapshot(&cell);
    let out = sqt(&["sweep", study_s]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("pendulum/td3/s0 failed (exit code 2)") && err.contains("1 run(s) failed"),
        "{err}"
    );
    // The sweep's own error names the holder, as the cell's log does.
    assert!(
        err.contains("is in use") && err.contains(&format!("pid {}", train.id())),
        "{err}"
    );
    let log = std::fs::read_to_string(study_dir.join("logs/pendulum__td3__s0.log"))
        .expect("the cell's log");
    assert!(
        log.contains("is in use") && log.contains(&format!("pid {}", train.id())),
        "{log}"
    );
    assert_unchanged(
        &cell,
        &before,
        "a sweep's run of a cell another process writes",
    );
    kill9(train.id());
    wait_exit(&mut train, Duration::from_secs(10), "the stopped sqt train");
}

/// Issue 30: `sqt export --csv` on a run killed with SIGKILL or on a truncated `run.mcap`
/// printed the rows it could read, or only the header, with exit 0 and no word of the cut. It
/// now exports what reads, says on stderr where the file is cut and how many bytes cannot be
/// read, and fails (exit 2) when nothing could be read.
#[test]
fn export_of_a_cut_recording_says_what_was_cut() {
    let dir = fresh_dir("export-cut");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    sqt_ok(&small_run(run_s, "900", &["--single-process"]));
    let whole = exported(&run);
    let out = sqt(&["export", run_s, "--csv"]);
    assert!(
        out.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let recording = std::fs::read(run.join("run.mcap")).unwrap();

    let cut = dir.join("cut");
    std::fs::create_dir_all(&cut).unwrap();
    std::fs::copy(run.join("config.toml"), cut.join("config.toml")).unwrap();
    let cut_s = cut.to_str().unwrap();
    let mcap = cut.join("run.mcap");
    // Cut in the middle: the rows of the whole chunks before it, and the bytes after.
    std::fs::write(&mcap, &recording[..recording.len() * 2 / 3]).unwrap();
    let before = snapshot(&cut);
    let out = sqt(&["export", cut_s, "--csv"]);
    let (stdout, err) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert_eq!(out.status.code(), Some(0), "{err}");
    let rows = stdout.lines().count() - 1;
    assert!(
        rows > 0 && rows < whole.len(),
        "{rows} of {} rows",
        whole.len()
    );
    assert!(
        err.contains("run.mcap is cut short")
            && err.contains(&format!("{rows} /metrics rows read before the cut"))
            && err.contains("bytes are an unfinished record and cannot be read"),
        "{err}"
    );
    assert_unchanged(&cut, &before, "export of a cut recording");

    // Cut before its first metrics: nothing to export is an error, not a bare header.
    std::fs::write(&mcap, &recording[..2000]).unwrap();
    let before = snapshot(&cut);
    refused_at_once(
        &["export", cut_s, "--csv"],
        &["no /metrics message", "could be read", "cut short"],
    );
    assert_unchanged(&cut, &before, "a refused export");

    // A run killed with SIGKILL once it has recorded metrics.
    let killed = dir.join("killed");
    let killed_s = killed.to_str().unwrap();
    let mut train = spawn(
        env!("CARGO_BIN_EXE_sqt"),
        &small_run(killed_s, "1000000", &["--single-process"]),
    );
    let deadline = Instant::now() + Duration::from_secs(120);
    let recorded = loop {
        let out = sqt(&["export", killed_s, "--csv"]);
        let rows = String::from_utf8_lossy(&out.stdout).lines().count();
        if out.status.success() && rows > 1 {
            break rows - 1;
        }
        assert!(Instant::now() < deadline, "no metrics within 120 s");
        assert!(train.try_wait().unwrap().is_none(), "sqt train exited");
        std::thread::sleep(Duration::from_millis(100));
    };
    kill9(train.id());
    wait_exit(&mut train, Duration::from_secs(10), "the killed sqt train");
    let before = snapshot(&killed);
    let out = sqt(&["export", killed_s, "--csv"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    let rows = String::from_utf8_lossy(&out.stdout).lines().count() - 1;
    assert!(
        rows >= recorded,
        "{rows} rows after the kill, {recorded} before"
    );
    assert!(
        err.contains("run.mcap is cut short") && err.contains("no end record"),
        "{err}"
    );
    assert_unchanged(&killed, &before, "export of a killed run");
}

/// Issue 30: `sqt-learner --run D` on an existing run refused every flag without naming it,
/// `--steps` and `--listen` included, and its SIGTERM message sent a `listen` run to
/// `sqt train`, which refuses one. It now opens the run as `sqt train` does.
#[test]
fn sqt_learner_resumes_as_train_does_and_says_how_to_resume() {
    let dir = fresh_dir("learner-resume");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    sqt_ok(&small_run(run_s, "600", &[]));
    let before = snapshot(&run);
    let learner_exe = env!("CARGO_BIN_EXE_sqt-learner");

    // A changed field is named, with the flag that puts it back, within 2 s, changing nothing.
    let started = Instant::now();
    let out = Command::new(learner_exe)
        .args(["--run", run_s, "--tau", "0.01", "--steps", "900"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "{:?}",
        started.elapsed()
    );
    assert_eq!(err.matches("tau: 0.005 -> 0.01").count(), 1, "{err}");
    assert!(
        err.contains("--tau 0.005") && err.contains("--force"),
        "{err}"
    );
    assert_unchanged(&run, &before, "a refused sqt-learner");

    // The port is taken: refused within 2 s, naming the port and saying to choose another,
    // before the run changes (no new `steps` or `listen` in config.toml, no run.key), or
    // before a new run's directory exists; another port then works in the same directory
    // (`listen` and `steps` are a resume's to change).
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let taken_at = format!("tcp/127.0.0.1:{}", taken.local_addr().unwrap().port());
    let fresh = dir.join("fresh");
    for target in [run_s, fresh.to_str().unwrap()] {
        let started = Instant::now();
        let out = Command::new(learner_exe)
            .args(["--run", target, "--steps", "900", "--listen", &taken_at])
            .output()
            .unwrap();
        let took = started.elapsed();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{target}: {err}");
        assert!(
            err.contains(&format!("cannot open a zenoh session on {taken_at}"))
                && err.contains("choose another with --listen")
                && err.contains("Address already in use")
                && !err.contains(".rs:"),
            "{target}: {err}"
        );
        assert!(
            took < Duration::from_secs(2),
            "{target}: refused after {took:?}"
        );
        assert_unchanged(&run, &before, "an sqt-learner whose port is taken");
        assert!(
            !fresh.exists(),
            "a refused learner created {}",
            fresh.display()
        );
    }
    drop(taken);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let mut learner = spawn(
        learner_exe,
        &["--run", run_s, "--steps", "1000000", "--listen", &listen],
    );
    let output = lines(&mut learner);
    let mut actor = spawn(
        env!("CARGO_BIN_EXE_sqt-actor"),
        &["--run", run_s, "--id", "0"],
    );
    let mut seen = Vec::new();
    util::wait_line(&output, &mut seen, Duration::from_secs(60), |l| {
        l.contains("resuming from its latest checkpoint, at 600 env steps")
    });
    util::wait_line(&output, &mut seen, Duration::from_secs(60), |l| {
        l.contains("env steps |")
    });
    // SAFETY: kill(2) on the learner this test started.
    assert_eq!(
        unsafe { libc::kill(learner.id() as libc::pid_t, libc::SIGTERM) },
        0
    );
    let status = wait_exit(&mut learner, Duration::from_secs(60), "sqt-learner");
    drain(&output, &mut seen);
    assert_eq!(
        status.code(),
        Some(128 + libc::SIGTERM),
        "{}",
        seen.join("\n")
    );
    let said = seen.join("\n");
    assert!(
        said.contains(&format!(
            "run `sqt-learner --run {run_s} --listen {listen}` and its actors again to resume"
        )),
        "{said}"
    );
    wait_exit(&mut actor, Duration::from_secs(60), "its actor");
    assert!(summary(&run)["env_steps"].as_u64().unwrap() > 600);
    assert!(std::fs::read_to_string(run.join("config.toml"))
        .unwrap()
        .contains(&listen));
}
