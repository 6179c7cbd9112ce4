//! Shared harness of the integration tests: each test gets its own directory and runs the real
//! `sqt` binary, as ripgrep's `tests/util.rs` does.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub mod seeds;
pub mod source;

/// Training flags of the small runs most tests make: narrow networks, small batches, one
/// libtorch thread (tests run side by side on 2 cores).
pub const SMALL_NETS: &[&str] = &[
    "--hidden-dim",
    "32",
    "--batch-size",
    "32",
    "--torch-threads",
    "1",
];

/// The cells of the small studies (`tests/sweep.rs`, `tests/slurm.rs`: env pendulum and
/// inverted-pendulum × algo td3 and ddpg × seeds 0 and 1) in the order a sweep runs them, seed
/// by seed.
pub const SMALL_STUDY_CELLS: [&str; 8] = [
    "pendulum/td3/s0",
    "pendulum/ddpg/s0",
    "inverted-pendulum/td3/s0",
    "inverted-pendulum/ddpg/s0",
    "pendulum/td3/s1",
    "pendulum/ddpg/s1",
    "inverted-pendulum/td3/s1",
    "inverted-pendulum/ddpg/s1",
];

/// Asserts that `sqt table` of a finished small study (`SMALL_STUDY_CELLS`) shows its 4 cells
/// (env × algo), each with n = 2 seeds.
pub fn assert_small_study_table(study_dir: &Path) {
    let table = sqt_ok(&["table", study_dir.to_str().unwrap()]);
    for env in ["pendulum", "inverted-pendulum"] {
        for algo in ["td3", "ddpg"] {
            let row = table
                .lines()
                .find(|l| l.contains(&format!("| {env} ")) && l.contains(&format!("| {algo} ")))
                .unwrap_or_else(|| panic!("no row for {env} {algo}:\n{table}"));
            assert!(row.contains("| 2 |"), "n is not 2: {row}");
        }
    }
}

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A new empty directory for one test, under cargo's per-target scratch space.
pub fn fresh_dir(name: &str) -> PathBuf {
    let n = COUNTER.fetch_add(1, Ordering::SeqCst);
    let dir =
        Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("{name}-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `args` followed by [`SMALL_NETS`].
pub fn with_small_nets<'a>(args: &[&'a str]) -> Vec<&'a str> {
    [args, SMALL_NETS].concat()
}

/// The program `name` of the venv that `make test` creates (`.venv/bin/NAME`, or `$VIRTUAL_ENV`'s),
/// for the tests that check sqt's files with Python's own readers; panics saying how to get it.
pub fn venv_bin(name: &str) -> PathBuf {
    let venv = std::env::var_os("VIRTUAL_ENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv"));
    let program = venv.join("bin").join(name);
    assert!(
        program.exists(),
        "{} is missing: this test runs a program of the venv that `make test` creates with the \
         test-only Python packages (the Makefile's TEST_PY_PACKAGES); run `make test`, or set \
         VIRTUAL_ENV to a venv that has them",
        program.display()
    );
    program
}

/// Runs `sqt` with `args` and returns its output.
pub fn sqt(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sqt"))
        .args(args)
        .output()
        .expect("sqt runs")
}

/// Runs `sqt`, asserting success; returns stdout.
pub fn sqt_ok(args: &[&str]) -> String {
    let out = sqt(args);
    assert!(
        out.status.success(),
        "sqt {args:?} failed ({}):\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Runs `sqt`, asserting it fails with exit code 2; returns stderr.
pub fn sqt_err(args: &[&str]) -> String {
    let out = sqt(args);
    assert_eq!(
        out.status.code(),
        Some(2),
        "sqt {args:?} should fail with exit code 2:\nstdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stderr).unwrap()
}

/// The run's summary.json.
pub fn summary(run: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run.join("summary.json")).expect("summary.json exists");
    serde_json::from_str(&text).expect("summary.json is JSON")
}

/// Asserts that every evaluation in `summary` recorded each of its episodes' length as
/// `length`, with their mean (pendulum's episodes all run to its 200-step limit).
pub fn assert_episode_lengths(summary: &serde_json::Value, length: u64) {
    let evals = summary["evaluations"].as_array().expect("evaluations");
    assert!(!evals.is_empty(), "no evaluation in {summary:#}");
    for e in evals {
        let episodes = e["returns"].as_array().expect("returns").len();
        assert_eq!(
            e["lengths"],
            serde_json::json!(vec![length; episodes]),
            "{e:#}"
        );
        assert_eq!(e["mean_length"].as_f64(), Some(length as f64), "{e:#}");
    }
}

/// `summary["evaluations"]` without each evaluation's wall-clock `wall_s`: what two runs with
/// the same seed agree on.
pub fn evaluations_without_wall_clock(summary: &serde_json::Value) -> serde_json::Value {
    let mut evals = summary["evaluations"].clone();
    for e in evals.as_array_mut().expect("evaluations") {
        e.as_object_mut().expect("an evaluation").remove("wall_s");
    }
    evals
}

/// Waits for a child with a deadline; kills it and panics naming `what` if it is still running.
pub fn wait_exit(child: &mut Child, timeout: Duration, what: &str) -> ExitStatus {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("{what} still running after {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

pub fn spawn(exe: &str, args: &[&str]) -> Child {
    Command::new(exe)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("binary starts")
}

/// Collects a child's stdout and stderr lines (both) on a channel.
pub fn lines(child: &mut Child) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    let out = child.stdout.take().unwrap();
    let err = child.stderr.take().unwrap();
    let tx2 = tx.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    std::thread::spawn(move || {
        for line in BufReader::new(err).lines().map_while(Result::ok) {
            let _ = tx2.send(line);
        }
    });
    rx
}

/// Reads lines until one satisfies `pred` (returned) or `timeout` passes (panics with all seen).
pub fn wait_line(
    rx: &mpsc::Receiver<String>,
    seen: &mut Vec<String>,
    timeout: Duration,
    pred: impl Fn(&str) -> bool,
) -> String {
    let deadline = Instant::now() + timeout;
    while let Some(left) = deadline.checked_duration_since(Instant::now()) {
        match rx.recv_timeout(left) {
            Ok(line) => {
                seen.push(line.clone());
                if pred(&line) {
                    return line;
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => break,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    panic!(
        "no matching line within {timeout:?}; output so far:\n{}",
        seen.join("\n")
    );
}

pub fn drain(rx: &mpsc::Receiver<String>, seen: &mut Vec<String>) {
    while let Ok(line) = rx.recv_timeout(Duration::from_millis(200)) {
        seen.push(line);
    }
}

/// Starts `sqt` with its output going to `log`.
pub fn spawn_logged(args: &[&str], log: &Path) -> Child {
    let out = std::fs::File::create(log).unwrap();
    let err = out.try_clone().unwrap();
    Command::new(env!("CARGO_BIN_EXE_sqt"))
        .args(args)
        .stdout(Stdio::from(out))
        .stderr(Stdio::from(err))
        .spawn()
        .expect("sqt starts")
}

/// Sends `signal` to `child`.
pub fn send(child: &Child, signal: libc::c_int) {
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, signal) }, 0);
}

pub fn kill9(pid: u32) {
    let status = Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    assert!(status.success());
}

/// Env steps of the progress and evaluation lines, in order.
pub fn env_steps_seen(lines: &[String]) -> Vec<u64> {
    lines
        .iter()
        .filter_map(|l| {
            let rest = l.strip_prefix('[')?;
            let (n, tail) = rest.split_once(" env steps")?;
            tail.starts_with(" |").then_some(())?;
            n.trim().parse().ok()
        })
        .collect()
}

/// A process as `/proc` shows it.
pub struct Process {
    pub pid: u32,
    /// Its scheduler state: `R`, `S`, `T` (stopped), `Z` (a zombie), ...
    pub state: char,
    /// Its arguments, joined by spaces.
    pub cmdline: String,
}

/// The processes whose command line contains `needle` (a run directory names its processes).
pub fn processes_naming(needle: &str) -> Vec<Process> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let cmdline = std::fs::read(entry.path().join("cmdline")).unwrap_or_default();
        let cmdline = String::from_utf8_lossy(&cmdline).replace('\0', " ");
        if !cmdline.contains(needle) {
            continue;
        }
        let stat = std::fs::read_to_string(entry.path().join("stat")).unwrap_or_default();
        if let Some(state) = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.trim_start().chars().next())
        {
            found.push(Process {
                pid,
                state,
                cmdline,
            });
        }
    }
    found
}
