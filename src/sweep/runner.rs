//! Running a study's cells: a few child `sqt train` processes at once, their progress, the
//! signals passed on to them, and the lock that keeps a second sweep off the study.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::fs;
use std::io::{BufRead, BufReader, IsTerminal, Seek, SeekFrom};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use sqt_common::RunConfig;

use super::slurm;
use super::study::{Cell, StudyFile, STUDY_FILE};

use crate::dir_lock::DirLock;
use crate::progress::{parse_progress_line, ProgressLine};
use crate::run_dir::SUMMARY_FILE;
use crate::stop_signal::{self, SecondSignal, StoppedBySignal, STOP_REQUESTED};
use crate::summary::RunSummary;

/// The study's lock file, held while a sweep works on the study ([`DirLock`]).
const STUDY_LOCK_FILE: &str = ".sweep.lock";

/// How often the sweep looks at its runs.
const POLL: Duration = Duration::from_millis(500);

/// The window a run's rate is measured over.
const RATE_WINDOW: Duration = Duration::from_secs(180);

/// How often the progress block is printed when stdout is not a terminal.
const REPORT_PERIOD: Duration = Duration::from_secs(60);

/// A run the sweep started.
struct Running {
    cell: Cell,
    child: Child,
    log: PathBuf,
    /// Bytes of the log read so far.
    read: u64,
    started: Instant,
    latest: ProgressLine,
    /// (when, env steps) of the progress lines of the last [`RATE_WINDOW`].
    recent: VecDeque<(Instant, u64)>,
    /// The log's latest `error: ...` line, without its `error: `.
    last_error: Option<String>,
}

impl Running {
    /// Reads the log's new lines into `latest`.
    fn update(&mut self) {
        let Ok(mut file) = fs::File::open(&self.log) else {
            return;
        };
        if file.seek(SeekFrom::Start(self.read)).is_err() {
            return;
        }
        let mut reader = BufReader::new(file);
        let mut line = String::new();
        while let Ok(n) = reader.read_line(&mut line) {
            if n == 0 || !line.ends_with('\n') {
                break;
            }
            self.read += n as u64;
            if let Some(at) = line.find("error: ") {
                self.last_error = Some(line[at + "error: ".len()..].trim().to_owned());
            }
            if let Some(p) = parse_progress_line(&line) {
                self.latest.merge(p);
                let now = Instant::now();
                self.recent.push_back((now, self.latest.env_steps));
                while self
                    .recent
                    .front()
                    .is_some_and(|(t, _)| now.duration_since(*t) > RATE_WINDOW)
                {
                    self.recent.pop_front();
                }
            }
            line.clear();
        }
    }

    /// Env steps per second over the last [`RATE_WINDOW`] (the random phase's fast steps
    /// soon drop out of it).
    fn rate(&self) -> Option<f64> {
        let (&(t0, s0), &(t1, s1)) = (self.recent.front()?, self.recent.back()?);
        let dt = t1.duration_since(t0).as_secs_f64();
        (dt >= 20.0).then(|| s1.saturating_sub(s0) as f64 / dt)
    }
}

/// Refuses to run the study here while cells of it are in Slurm's queue.
pub(crate) fn refuse_if_queued_on_slurm(dir: &Path, study: &Path) -> Result<()> {
    let submissions = slurm::submissions(dir)?;
    if submissions.is_empty() {
        return Ok(());
    }
    let queued = slurm::queued_cells(&submissions)?;
    if !queued.is_empty() {
        bail!(
            "{} cell(s) of this study are in Slurm's queue (job(s) of `sqt sweep --slurm`): running the study here too would run them twice. Wait for them (`sqt sweep {} --status`), or cancel them first (`sqt sweep {} --cancel`)",
            queued.len(),
            study.display(),
            study.display()
        );
    }
    Ok(())
}

/// The error of a sweep stopped by `signal`: which runs stopped at their safe point, which
/// were killed, and how to resume.
pub(crate) fn stopped_by(signal: i32, outcome: &SweepOutcome, study: &Path) -> StoppedBySignal {
    let name = stop_signal::signal_name(signal);
    let how = if outcome.killed.is_empty() {
        "every run stopped at its safe point".to_owned()
    } else {
        format!(
            "a second {name} killed {} at once (each resumes from its latest periodic checkpoint, or starts over without one); the others stopped at their safe point",
            outcome.killed.join(", ")
        )
    };
    StoppedBySignal {
        signal,
        message: format!(
            "sweep stopped by {name}: {how}; run `sqt sweep {}` again to resume",
            study.display()
        ),
    }
}

/// Takes the study directory for this sweep (creating it), and keeps the study file in it
/// ([`STUDY_FILE`]): a second sweep of the study is refused while the lock is held.
pub(crate) fn take_study(study: &StudyFile) -> Result<DirLock> {
    let dir = study.dir();
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut lock = DirLock::take(&dir, STUDY_LOCK_FILE)?;
    lock.begin_writing();
    let saved_path = dir.join(STUDY_FILE);
    fs::write(
        &saved_path,
        toml::to_string(study).expect("a study serialises"),
    )
    .with_context(|| format!("writing {}", saved_path.display()))?;
    Ok(lock)
}

/// What [`run_cells`] did.
pub(crate) struct SweepOutcome {
    pub(crate) finished: usize,
    /// The steps of the finished cells.
    finished_steps: u64,
    pub(crate) failed: Vec<String>,
    /// Cells the second Ctrl-C killed.
    pub(crate) killed: Vec<String>,
    pub(crate) not_started: usize,
}

/// How far a stop has come: the first signal passed on to the runs, the second's kill sent.
#[derive(Clone, Copy, Default)]
struct Stopping {
    requested: bool,
    forwarded: bool,
    killed: bool,
}

impl Stopping {
    /// Notes a stop signal, and passes it on to the runs once: SIGINT on the first (each run
    /// stops at its safe point), SIGKILL on the second.
    fn pass_on(&mut self, running: &[Running]) {
        self.requested = STOP_REQUESTED.load(Ordering::SeqCst);
        if self.requested && !self.forwarded {
            self.forwarded = true;
            println!(
                "stopping: each run stops at its safe point (a checkpoint); a second Ctrl-C kills them"
            );
            for r in running {
                signal_child(&r.child, libc::SIGINT);
            }
        }
        if stop_signal::second_signal() && !self.killed {
            self.killed = true;
            for r in running {
                signal_child(&r.child, libc::SIGKILL);
            }
        }
    }
}

/// Runs `pending` with at most `at_once` children at a time until all are done or a stop
/// signal comes.
pub(crate) fn run_cells(dir: &Path, pending: Vec<Cell>, at_once: usize) -> Result<SweepOutcome> {
    stop_signal::install(SecondSignal::Flag);
    let exe = std::env::current_exe().context("finding the sqt binary")?;
    let total_steps: u64 = pending.iter().map(|c| c.config.steps).sum();
    let mut queue: VecDeque<Cell> = pending.into();
    let mut running: Vec<Running> = Vec::new();
    let mut outcome = SweepOutcome {
        finished: 0,
        finished_steps: 0,
        failed: Vec::new(),
        killed: Vec::new(),
        not_started: 0,
    };
    let started = Instant::now();
    let mut last_report = Instant::now();
    let report_period = if std::io::stdout().is_terminal() {
        Duration::from_secs(10)
    } else {
        REPORT_PERIOD
    };
    let mut stopping = Stopping::default();
    loop {
        stopping.pass_on(&running);
        while !stopping.requested && running.len() < at_once {
            let Some(cell) = queue.pop_front() else { break };
            match start(&exe, dir, &cell) {
                Ok(r) => {
                    println!("started {} (log {})", cell.id, r.log.display());
                    running.push(r);
                }
                Err(e) => {
                    eprintln!("error: {} could not start: {e:#}", cell.id);
                    outcome.failed.push(format!("{}: {e:#}", cell.id));
                }
            }
        }
        // A stop signal that came while the runs started reaches them too.
        stopping.pass_on(&running);
        if running.is_empty() && (queue.is_empty() || stopping.requested) {
            break;
        }
        std::thread::sleep(POLL);
        let mut i = 0;
        while i < running.len() {
            running[i].update();
            match running[i].child.try_wait() {
                Ok(None) => i += 1,
                Ok(Some(status)) => ended(running.remove(i), status, stopping, &mut outcome),
                Err(e) => {
                    let r = running.remove(i);
                    outcome.failed.push(format!("{}: {e}", r.cell.id));
                }
            }
        }
        if last_report.elapsed() >= report_period && !running.is_empty() {
            last_report = Instant::now();
            print!(
                "{}",
                status_block(&running, &outcome, queue.len(), started, total_steps)
            );
        }
    }
    outcome.not_started = queue.len();
    Ok(outcome)
}

/// Says how run `r` ended with `status`, and counts it in `outcome`.
fn ended(mut r: Running, status: ExitStatus, stopping: Stopping, outcome: &mut SweepOutcome) {
    let steps = r.latest.env_steps;
    if status.success() {
        outcome.finished += 1;
        outcome.finished_steps += r.cell.config.steps;
        println!(
            "finished {} in {:.0} s{}",
            r.cell.id,
            r.started.elapsed().as_secs_f64(),
            r.latest
                .eval_return
                .map_or_else(String::new, |e| format!(", last eval {e:.1}"))
        );
    } else if stopping.requested && status.code().is_some_and(|c| c > 128) {
        // Where it stopped is in its summary: the log's last line is older.
        let at = RunSummary::read(&r.cell.dir.join(SUMMARY_FILE)).map_or(steps, |s| s.env_steps);
        println!("stopped {} at {at} env steps", r.cell.id);
    } else if (stopping.killed && status.signal() == Some(libc::SIGKILL))
        || (stopping.requested && matches!(status.signal(), Some(libc::SIGINT | libc::SIGTERM)))
    {
        // Killed by the second Ctrl-C, or by the first before the run had set up its stop (it
        // was starting): either way it resumes from its latest checkpoint.
        println!("killed {} at about {steps} env steps", r.cell.id);
        outcome.killed.push(r.cell.id.clone());
    } else {
        let how = match (status.code(), status.signal()) {
            (Some(c), _) => format!("exit code {c}"),
            (None, Some(s)) => format!("killed by signal {s}"),
            _ => "ended".to_owned(),
        };
        // What the run said it failed of (another process holds the cell, an env that cannot
        // start, ...), so a failure needs no log to read.
        r.update();
        let why = r
            .last_error
            .as_ref()
            .map_or_else(String::new, |line| format!(": {line}"));
        eprintln!(
            "error: {} failed ({how}){why}; see {}",
            r.cell.id,
            r.log.display()
        );
        outcome
            .failed
            .push(format!("{} ({how}, log {})", r.cell.id, r.log.display()));
    }
}

/// The study's progress: each running cell, and the ETA from the rates of the running ones.
fn status_block(
    running: &[Running],
    outcome: &SweepOutcome,
    waiting: usize,
    started: Instant,
    total_steps: u64,
) -> String {
    let mut s = String::new();
    let rate: f64 = running.iter().filter_map(Running::rate).sum();
    let running_steps: u64 = running.iter().map(|r| r.latest.env_steps).sum();
    let left = total_steps.saturating_sub(outcome.finished_steps + running_steps);
    let eta = if rate > 0.0 {
        format_duration(left as f64 / rate)
    } else {
        "-".to_owned()
    };
    let _ = writeln!(
        s,
        "[sweep {}] {} finished, {} running, {} waiting, {} failed; ETA {eta} at the running runs' rate",
        format_duration(started.elapsed().as_secs_f64()),
        outcome.finished,
        running.len(),
        waiting,
        outcome.failed.len()
    );
    for r in running {
        let _ = writeln!(
            s,
            "  {}: {}/{} env steps, eval {}, {}",
            r.cell.id,
            r.latest.env_steps,
            r.cell.config.steps,
            r.latest
                .eval_return
                .map_or_else(|| "-".to_owned(), |e| format!("{e:.1}")),
            r.rate()
                .map_or_else(|| "rate -".to_owned(), |v| format!("{v:.0} env steps/s")),
        );
    }
    s
}

fn format_duration(secs: f64) -> String {
    let s = secs.max(0.0) as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

fn signal_child(child: &Child, signal: i32) {
    // SAFETY: kill(2) on a child's pid (still ours: not yet waited for).
    unsafe {
        libc::kill(child.id() as libc::pid_t, signal);
    }
}

/// The file name a cell's files take in the study's flat folders (`configs/`, `logs/`).
fn cell_file_stem(cell_id: &str) -> String {
    cell_id.replace('/', "__")
}

/// The config file `sqt train` runs a cell from: `<dir>/configs/<cell>.toml`.
pub(crate) fn cell_config_path(dir: &Path, cell_id: &str) -> PathBuf {
    dir.join("configs")
        .join(format!("{}.toml", cell_file_stem(cell_id)))
}

/// A cell's log: `<dir>/logs/<cell>.log`, appended to by every segment of its run.
pub(crate) fn cell_log(dir: &Path, cell_id: &str) -> PathBuf {
    dir.join("logs")
        .join(format!("{}.log", cell_file_stem(cell_id)))
}

/// Writes the config file a cell runs from ([`cell_config_path`]) and makes the study's
/// `logs/`; returns the config file.
pub(super) fn write_cell_config(dir: &Path, cell_id: &str, config: &RunConfig) -> Result<PathBuf> {
    let config_path = cell_config_path(dir, cell_id);
    for folder in [config_path.parent(), cell_log(dir, cell_id).parent()]
        .into_iter()
        .flatten()
    {
        fs::create_dir_all(folder).with_context(|| format!("creating {}", folder.display()))?;
    }
    fs::write(&config_path, config.to_toml())
        .with_context(|| format!("writing {}", config_path.display()))?;
    Ok(config_path)
}

/// Starts `sqt train` on `cell`: a new run from the cell's config, or the run's resume.
fn start(exe: &Path, dir: &Path, cell: &Cell) -> Result<Running> {
    let config_path = write_cell_config(dir, &cell.id, &cell.config)?;
    let log = cell_log(dir, &cell.id);
    let out = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .with_context(|| format!("opening {}", log.display()))?;
    let read = out.metadata().map_or(0, |m| m.len());
    let err = out.try_clone()?;
    let mut command = Command::new(exe);
    command
        .arg("train")
        .arg("--run")
        .arg(&cell.dir)
        .arg("--config")
        .arg(&config_path)
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .process_group(0);
    // SAFETY: prctl(2) is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        command.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let child = command
        .spawn()
        .with_context(|| format!("starting {}", exe.display()))?;
    Ok(Running {
        cell: cell.clone(),
        child,
        log,
        read,
        started: Instant::now(),
        latest: ProgressLine::default(),
        recent: VecDeque::new(),
        last_error: None,
    })
}
