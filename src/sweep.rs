//! `sqt sweep STUDY.toml`: a grid of ordinary runs, a few at a time.
//!
//! A study file holds a base config (any [`RunConfig`] fields), one or more grids (each field
//! listed there takes each of its values; a grid's cells are the product) and how many runs go
//! at once. Each cell is an ordinary run directory,
//! `<dir>/<env>/<algo>[,<field>=<value>...]/s<seed>`, so `sqt train`, `sqt eval`, `sqt plot`,
//! `sqt export` and `sqt table` work on it. Re-running the command resumes: finished cells are
//! skipped, interrupted ones resume from their checkpoints (`sqt train` does that), missing
//! ones start. The study file is kept as `<dir>/study.toml`; a later file may add grid values
//! and grids, and change what a resumed run may change ([`RESUMABLE_FIELDS`]), but nothing else.
//!
//! Each run is a child `sqt train --single-process`-or-not process, as its config says, with
//! its output in `<dir>/logs/<cell>.log`, in a process group of its own: a Ctrl-C reaches the
//! sweep, which passes exactly one SIGINT to every run (each stops at its safe point with a
//! checkpoint), and a second one kills them. A run whose parent dies gets SIGTERM (the same safe
//! stop). Only one sweep works on a study at a time (a lock file).

use std::collections::{BTreeSet, HashMap, VecDeque};
use std::fmt::Write as _;
use std::fs;
use std::io::{BufRead, BufReader, IsTerminal, Seek, SeekFrom};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sqt_common::{config_changes, RunConfig, RESUMABLE_FIELDS};

use crate::cli::SweepArgs;
use crate::progress::{parse_progress_line, ProgressLine};
use crate::run_dir::{CONFIG_FILE, SUMMARY_FILE};
use crate::stop_signal::{self, SecondSignal, StoppedBySignal, STOP_REQUESTED};

/// The study file as the sweep keeps it in the study directory.
pub const STUDY_FILE: &str = "study.toml";

/// libtorch threads per run when the study's base does not say: with several runs at once,
/// more than one thread each oversubscribes the cores and libtorch's busy-waiting OpenMP
/// threads spin against each other.
const DEFAULT_TORCH_THREADS: usize = 1;

/// How often the sweep looks at its runs.
const POLL: Duration = Duration::from_millis(500);

/// The window a run's rate is measured over.
const RATE_WINDOW: Duration = Duration::from_secs(180);

/// How often the progress block is printed when stdout is not a terminal.
const REPORT_PERIOD: Duration = Duration::from_secs(60);

/// A study file.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StudyFile {
    /// The study's name (default: the file name without `.toml`).
    pub name: Option<String>,
    /// Where its run directories go (default `studies/<name>`; relative to the current
    /// directory).
    pub dir: Option<PathBuf>,
    /// Runs at once (default: the cores available divided by the runs' `torch_threads`, at
    /// least 1).
    pub runs_at_once: Option<usize>,
    /// Config fields every cell shares; `torch_threads` defaults to 1 here.
    #[serde(default)]
    pub base: toml::Table,
    /// The grids: each a table of field = [values]; a grid's cells are every combination.
    #[serde(default)]
    pub grid: Vec<toml::Table>,
}

/// One run of a study.
#[derive(Clone, Debug)]
pub struct Cell {
    /// `<env>/<algo>[,<field>=<value>...]/s<seed>`, the run directory under the study's.
    pub id: String,
    /// The run directory.
    pub dir: PathBuf,
    /// The run's config as the study defines it (start steps not yet resolved).
    pub config: RunConfig,
}

/// Where a cell is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CellState {
    /// No run directory yet.
    New,
    /// Started and not finished (interrupted, or stopped by a signal).
    Started,
    /// Its summary says it ran its steps (or stopped early at its return threshold).
    Finished,
}

impl StudyFile {
    /// Reads and checks a study file.
    ///
    /// # Errors
    /// Unreadable, not TOML, unknown keys, a grid axis that is not a list.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = fs::read_to_string(path)
            .with_context(|| format!("reading study file {}", path.display()))?;
        let mut study: StudyFile =
            toml::from_str(&text).with_context(|| format!("study file {}", path.display()))?;
        if study.name.is_none() {
            study.name = path.file_stem().map(|s| s.to_string_lossy().into_owned());
        }
        study
            .check()
            .with_context(|| format!("study file {}", path.display()))?;
        Ok(study)
    }

    fn check(&self) -> Result<()> {
        if self.grid.is_empty() {
            bail!("it has no [[grid]]: give at least one, e.g. `[[grid]]` then `seed = [0, 1, 2]`");
        }
        for (i, g) in self.grid.iter().enumerate() {
            for (field, values) in g {
                let Some(values) = values.as_array() else {
                    bail!(
                        "grid {}: `{field}` must be a list of values, e.g. `{field} = [{values}]`",
                        i + 1
                    );
                };
                if values.is_empty() {
                    bail!("grid {}: `{field}` lists no value", i + 1);
                }
                if self.base.contains_key(field) {
                    bail!(
                        "`{field}` is both in [base] and an axis of grid {}: keep it in one",
                        i + 1
                    );
                }
            }
        }
        if self.runs_at_once == Some(0) {
            bail!("runs_at_once must be at least 1");
        }
        Ok(())
    }

    /// The study's directory.
    pub fn dir(&self) -> PathBuf {
        self.dir
            .clone()
            .unwrap_or_else(|| Path::new("studies").join(self.name.as_deref().unwrap_or("study")))
    }

    fn base_table(&self) -> toml::Table {
        let mut base = self.base.clone();
        base.entry("torch_threads")
            .or_insert_with(|| toml::Value::Integer(DEFAULT_TORCH_THREADS as i64));
        base
    }

    /// Every cell, in order: grid by grid, and in each grid seed first (so a study cut short
    /// has the same seeds of every algorithm), then env, algo and the other axes.
    ///
    /// # Errors
    /// A field that is no config field, a value of the wrong type or out of range (the cell is
    /// named), two grids that define one cell differently.
    pub fn cells(&self) -> Result<Vec<Cell>> {
        let dir = self.dir();
        let base = self.base_table();
        let mut cells: Vec<Cell> = Vec::new();
        let mut seen: HashMap<String, String> = HashMap::new();
        for (g, grid) in self.grid.iter().enumerate() {
            let mut axes: Vec<(&String, &Vec<toml::Value>)> = grid
                .iter()
                .map(|(k, v)| (k, v.as_array().expect("checked: a list")))
                .collect();
            let rank = |k: &str| match k {
                "seed" => 0,
                "env" => 1,
                "algo" => 2,
                _ => 3,
            };
            axes.sort_by_key(|(k, _)| rank(k));
            for combo in product(&axes) {
                let mut table = base.clone();
                for (field, value) in &combo {
                    table.insert((*field).clone(), (*value).clone());
                }
                let text = toml::to_string(&table).expect("a TOML table serialises");
                let config = RunConfig::from_toml_str(&text).map_err(|e| {
                    anyhow::anyhow!("grid {}, cell {}: {e}", g + 1, describe(&combo))
                })?;
                config
                    .validate()
                    .with_context(|| format!("grid {}, cell {}", g + 1, describe(&combo)))?;
                let extra: Vec<String> = combo
                    .iter()
                    .filter(|(k, _)| rank(k) == 3)
                    .map(|(k, v)| format!("{k}={}", value_text(v)))
                    .collect();
                let mut algo_dir = config.algo.name().to_owned();
                for e in &extra {
                    algo_dir.push(',');
                    algo_dir.push_str(e);
                }
                let id = format!("{}/{algo_dir}/s{}", config.env, config.seed);
                let toml_text = config.to_toml();
                match seen.get(&id) {
                    Some(other) if *other != toml_text => bail!(
                        "cell {id} is defined twice with different configs (grid {}); give the differing field as an axis in both grids",
                        g + 1
                    ),
                    Some(_) => continue,
                    None => {
                        seen.insert(id.clone(), toml_text);
                    }
                }
                cells.push(Cell {
                    dir: dir.join(&id),
                    id,
                    config,
                });
            }
        }
        Ok(cells)
    }

    /// Runs at once: the file's, else cores / threads per run.
    fn runs_at_once(&self, cells: &[Cell]) -> usize {
        self.runs_at_once.unwrap_or_else(|| {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let threads = cells.first().map_or(1, |c| c.config.torch_threads.max(1));
            (cores / threads).max(1)
        })
    }

    /// Checks that `self` (the file given now) keeps the meaning of `saved` (the file the
    /// study was started with): the same base (but for [`RESUMABLE_FIELDS`]), and every grid
    /// of `saved` with the same axes and at least its values. New grids may follow.
    ///
    /// # Errors
    /// Lists every change that is not allowed.
    pub fn check_unchanged_from(&self, saved: &StudyFile) -> Result<()> {
        let mut changes: Vec<String> = Vec::new();
        let as_config = |s: &StudyFile| -> Result<RunConfig> {
            let text = toml::to_string(&s.base_table()).expect("a TOML table serialises");
            RunConfig::from_toml_str(&text).map_err(|e| anyhow::anyhow!("[base]: {e}"))
        };
        for c in config_changes(&as_config(saved)?, &as_config(self)?) {
            if !c.is_resumable() {
                changes.push(format!("[base] {c}"));
            }
        }
        if self.dir() != saved.dir() {
            changes.push(format!(
                "dir: {} -> {}",
                saved.dir().display(),
                self.dir().display()
            ));
        }
        for (i, old) in saved.grid.iter().enumerate() {
            let Some(new) = self.grid.get(i) else {
                changes.push(format!("grid {} was removed", i + 1));
                continue;
            };
            let (old_axes, new_axes): (BTreeSet<&String>, BTreeSet<&String>) =
                (old.keys().collect(), new.keys().collect());
            if old_axes != new_axes {
                changes.push(format!(
                    "grid {}: axes {} -> {}",
                    i + 1,
                    join(&old_axes),
                    join(&new_axes)
                ));
                continue;
            }
            for (field, values) in old {
                let now = new[field].as_array().expect("checked: a list");
                for v in values.as_array().expect("checked: a list") {
                    if !now.contains(v) {
                        changes.push(format!(
                            "grid {}: `{field}` no longer lists {}",
                            i + 1,
                            value_text(v)
                        ));
                    }
                }
            }
        }
        if !changes.is_empty() {
            bail!(
                "the study in {} was started from another study file; changed: {}. A study may add grid values and grids, and change only {} in [base]; start a new study (another `dir`) for anything else",
                self.dir().display(),
                changes.join("; "),
                RESUMABLE_FIELDS.join(", ")
            );
        }
        Ok(())
    }
}

fn join(items: &BTreeSet<&String>) -> String {
    let v: Vec<&str> = items.iter().map(|s| s.as_str()).collect();
    format!("[{}]", v.join(", "))
}

/// Every combination of the axes' values, the first axis outermost.
fn product<'a>(
    axes: &[(&'a String, &'a Vec<toml::Value>)],
) -> Vec<Vec<(&'a String, &'a toml::Value)>> {
    let mut out: Vec<Vec<(&String, &toml::Value)>> = vec![vec![]];
    for (field, values) in axes {
        out = out
            .into_iter()
            .flat_map(|prefix| {
                values.iter().map(move |v| {
                    let mut p = prefix.clone();
                    p.push((*field, v));
                    p
                })
            })
            .collect();
    }
    out
}

fn describe(combo: &[(&String, &toml::Value)]) -> String {
    let parts: Vec<String> = combo
        .iter()
        .map(|(k, v)| format!("{k}={}", value_text(v)))
        .collect();
    parts.join(",")
}

/// A value as a directory name shows it: strings bare, everything else as TOML writes it.
fn value_text(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Where `cell` is on disk.
///
/// # Errors
/// A summary that cannot be read.
pub fn cell_state(cell: &Cell) -> Result<CellState> {
    if !cell.dir.join(CONFIG_FILE).exists() {
        return Ok(CellState::New);
    }
    let summary = cell.dir.join(SUMMARY_FILE);
    if !summary.exists() {
        return Ok(CellState::Started);
    }
    let s: serde_json::Value = serde_json::from_str(
        &fs::read_to_string(&summary).with_context(|| format!("reading {}", summary.display()))?,
    )
    .with_context(|| format!("{} is not JSON", summary.display()))?;
    let done = !s["stopped_by_signal"].as_bool().unwrap_or(false)
        && (s["stopped_early"].as_bool().unwrap_or(false)
            || s["env_steps"].as_u64().unwrap_or(0) >= cell.config.steps);
    Ok(if done {
        CellState::Finished
    } else {
        CellState::Started
    })
}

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

/// Runs `sqt sweep`.
pub fn sweep(args: &SweepArgs) -> Result<()> {
    let study = StudyFile::from_file(&args.study)?;
    let dir = study.dir();
    let cells = study.cells()?;
    let saved_path = dir.join(STUDY_FILE);
    if saved_path.exists() {
        let saved = StudyFile::from_file(&saved_path)
            .with_context(|| format!("the study's saved copy {}", saved_path.display()))?;
        study.check_unchanged_from(&saved)?;
    }
    let mut states = Vec::with_capacity(cells.len());
    for c in &cells {
        states.push(cell_state(c)?);
    }
    let count = |s: CellState| states.iter().filter(|&&x| x == s).count();
    let at_once = args
        .runs_at_once
        .map_or_else(|| study.runs_at_once(&cells), |n| n as usize);
    println!(
        "sqt sweep {}: {} cells in {} ({} finished, {} to resume, {} to start), {} at once, {} libtorch thread(s) each",
        study.name.as_deref().unwrap_or(""),
        cells.len(),
        dir.display(),
        count(CellState::Finished),
        count(CellState::Started),
        count(CellState::New),
        at_once,
        cells.first().map_or(1, |c| c.config.torch_threads),
    );
    if args.dry_run {
        for (c, s) in cells.iter().zip(&states) {
            println!("  {:<9} {}", format!("{s:?}").to_lowercase(), c.id);
        }
        return Ok(());
    }
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let _lock = StudyLock::take(&dir)?;
    fs::write(
        &saved_path,
        toml::to_string(&study).expect("a study serialises"),
    )
    .with_context(|| format!("writing {}", saved_path.display()))?;

    let pending: Vec<Cell> = cells
        .into_iter()
        .zip(&states)
        .filter(|(_, s)| **s != CellState::Finished)
        .map(|(c, _)| c)
        .collect();
    let outcome = run_cells(&dir, pending, at_once)?;
    println!(
        "sqt sweep: {} finished now, {} failed, {} not started; tables: `sqt table {}`",
        outcome.finished,
        outcome.failed.len(),
        outcome.not_started,
        dir.display()
    );
    if let Some(signal) = stop_signal::first_signal() {
        return Err(StoppedBySignal {
            signal,
            message: format!(
                "sweep stopped by {}: every run stopped at its safe point; run `sqt sweep {}` again to resume",
                stop_signal::signal_name(signal),
                args.study.display()
            ),
        }
        .into());
    }
    if !outcome.failed.is_empty() {
        bail!(
            "{} run(s) failed: {}",
            outcome.failed.len(),
            outcome.failed.join("; ")
        );
    }
    Ok(())
}

/// What [`run_cells`] did.
struct SweepOutcome {
    finished: usize,
    failed: Vec<String>,
    not_started: usize,
}

/// Runs `pending` with at most `at_once` children at a time until all are done or a stop
/// signal comes.
fn run_cells(dir: &Path, pending: Vec<Cell>, at_once: usize) -> Result<SweepOutcome> {
    stop_signal::install(SecondSignal::Flag);
    let exe = std::env::current_exe().context("finding the sqt binary")?;
    let total_steps: u64 = pending.iter().map(|c| c.config.steps).sum();
    let mut queue: VecDeque<Cell> = pending.into();
    let mut running: Vec<Running> = Vec::new();
    let mut outcome = SweepOutcome {
        finished: 0,
        failed: Vec::new(),
        not_started: 0,
    };
    let mut done_steps = 0u64;
    let started = Instant::now();
    let mut last_report = Instant::now();
    let terminal = std::io::stdout().is_terminal();
    let (mut forwarded, mut killed) = (false, false);
    loop {
        let stopping = STOP_REQUESTED.load(Ordering::SeqCst);
        while !stopping && running.len() < at_once {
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
        if stopping && !forwarded {
            forwarded = true;
            println!(
                "stopping: each run stops at its safe point (a checkpoint); a second Ctrl-C kills them"
            );
            for r in &running {
                signal_child(&r.child, libc::SIGINT);
            }
        }
        if stop_signal::second_signal() && !killed {
            killed = true;
            for r in &running {
                signal_child(&r.child, libc::SIGKILL);
            }
        }
        if running.is_empty() && (queue.is_empty() || stopping) {
            break;
        }
        std::thread::sleep(POLL);
        let mut i = 0;
        while i < running.len() {
            running[i].update();
            match running[i].child.try_wait() {
                Ok(None) => i += 1,
                Ok(Some(status)) => {
                    let r = running.remove(i);
                    let steps = r.latest.env_steps;
                    if status.success() {
                        outcome.finished += 1;
                        done_steps += r.cell.config.steps;
                        println!(
                            "finished {} in {:.0} s{}",
                            r.cell.id,
                            r.started.elapsed().as_secs_f64(),
                            r.latest
                                .eval_return
                                .map_or_else(String::new, |e| format!(", last eval {e:.1}"))
                        );
                    } else if stopping && status.code().is_some_and(|c| c > 128) {
                        println!("stopped {} at {steps} env steps", r.cell.id);
                    } else {
                        let how = match (status.code(), status.signal()) {
                            (Some(c), _) => format!("exit code {c}"),
                            (None, Some(s)) => format!("killed by signal {s}"),
                            _ => "ended".to_owned(),
                        };
                        eprintln!(
                            "error: {} failed ({how}); see {}",
                            r.cell.id,
                            r.log.display()
                        );
                        outcome.failed.push(format!(
                            "{} ({how}, log {})",
                            r.cell.id,
                            r.log.display()
                        ));
                    }
                }
                Err(e) => {
                    let r = running.remove(i);
                    outcome.failed.push(format!("{}: {e}", r.cell.id));
                }
            }
        }
        let period = if terminal {
            Duration::from_secs(10)
        } else {
            REPORT_PERIOD
        };
        if last_report.elapsed() >= period && !running.is_empty() {
            last_report = Instant::now();
            let running_steps: u64 = running.iter().map(|r| r.latest.env_steps).sum();
            print!(
                "{}",
                status_block(
                    &running,
                    &outcome,
                    queue.len(),
                    started,
                    total_steps,
                    done_steps,
                    running_steps
                )
            );
        }
    }
    outcome.not_started = queue.len();
    Ok(outcome)
}

/// The study's progress: each running cell, and the ETA from the rates of the running ones.
fn status_block(
    running: &[Running],
    outcome: &SweepOutcome,
    waiting: usize,
    started: Instant,
    total_steps: u64,
    done_steps: u64,
    running_steps: u64,
) -> String {
    let mut s = String::new();
    let rate: f64 = running.iter().filter_map(Running::rate).sum();
    let left = total_steps.saturating_sub(done_steps + running_steps);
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

/// Starts `sqt train` on `cell`: a new run from the cell's config, or the run's resume.
fn start(exe: &Path, dir: &Path, cell: &Cell) -> Result<Running> {
    let configs = dir.join("configs");
    let logs = dir.join("logs");
    let name = cell.id.replace('/', "__");
    fs::create_dir_all(&configs).with_context(|| format!("creating {}", configs.display()))?;
    fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let config_path = configs.join(format!("{name}.toml"));
    fs::write(&config_path, cell.config.to_toml())
        .with_context(|| format!("writing {}", config_path.display()))?;
    let log = logs.join(format!("{name}.log"));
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
    })
}

/// `<study>/.sweep.lock`, held (flock) while a sweep works on the study.
struct StudyLock {
    _file: fs::File,
}

impl StudyLock {
    fn take(dir: &Path) -> Result<Self> {
        let path = dir.join(".sweep.lock");
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        use std::os::fd::AsRawFd;
        // SAFETY: flock(2) on a file descriptor we own.
        let locked = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0;
        if !locked {
            bail!(
                "another `sqt sweep` is working on {} (it holds {}); wait for it or stop it first",
                dir.display(),
                path.display()
            );
        }
        Ok(StudyLock { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn study(text: &str) -> StudyFile {
        let mut s: StudyFile = toml::from_str(text).unwrap();
        s.name.get_or_insert_with(|| "t".to_owned());
        s.check().unwrap();
        s
    }

    const STUDY: &str = r#"
dir = "studies/t"
[base]
steps = 3000
eval_every = 1000
[[grid]]
env = ["pendulum", "inverted-pendulum"]
algo = ["td3", "sqt-td3"]
seed = [0, 1]
[[grid]]
env = ["pendulum"]
algo = ["sqt-td3"]
alpha = [0.5]
seed = [0]
"#;

    #[test]
    fn cells_are_the_grids_products_in_seed_major_order() {
        let s = study(STUDY);
        let cells = s.cells().unwrap();
        let ids: Vec<&str> = cells.iter().map(|c| c.id.as_str()).collect();
        assert_eq!(
            ids,
            [
                "pendulum/td3/s0",
                "pendulum/sqt-td3/s0",
                "inverted-pendulum/td3/s0",
                "inverted-pendulum/sqt-td3/s0",
                "pendulum/td3/s1",
                "pendulum/sqt-td3/s1",
                "inverted-pendulum/td3/s1",
                "inverted-pendulum/sqt-td3/s1",
                "pendulum/sqt-td3,alpha=0.5/s0",
            ]
        );
        let last = &cells[8].config;
        assert_eq!((last.alpha, last.steps, last.eval_every), (0.5, 3000, 1000));
        assert_eq!(last.torch_threads, DEFAULT_TORCH_THREADS);
        assert_eq!(cells[0].dir, Path::new("studies/t/pendulum/td3/s0"));
        assert_eq!(s.runs_at_once(&cells), {
            let cores = std::thread::available_parallelism().unwrap().get();
            cores.max(1)
        });
    }

    #[test]
    fn bad_fields_and_values_name_the_cell() {
        let s = study("[[grid]]\nalgo = [\"td3\", \"td9\"]\n");
        let e = format!("{:#}", s.cells().unwrap_err());
        assert!(e.contains("algo=td9") && e.contains("td9"), "{e}");
        let s = study("[[grid]]\nnot_a_field = [1]\n");
        let e = format!("{:#}", s.cells().unwrap_err());
        assert!(e.contains("not_a_field"), "{e}");
        let s: StudyFile = toml::from_str("[base]\nseed = 1\n[[grid]]\nseed = [2]\n").unwrap();
        assert!(s
            .check()
            .unwrap_err()
            .to_string()
            .contains("both in [base]"));
        let s: StudyFile = toml::from_str("[[grid]]\nseed = 2\n").unwrap();
        assert!(s.check().unwrap_err().to_string().contains("list"));
    }

    #[test]
    fn a_study_may_grow_but_not_change_its_meaning() {
        let saved = study(STUDY);
        let grown = study(&STUDY.replace("seed = [0, 1]", "seed = [0, 1, 2]"));
        grown.check_unchanged_from(&saved).unwrap();
        let longer = study(&STUDY.replace("steps = 3000", "steps = 6000"));
        longer.check_unchanged_from(&saved).unwrap();
        let mut appended = saved.clone();
        appended.grid.push(saved.grid[1].clone());
        appended.check_unchanged_from(&saved).unwrap();

        let changed = study(&STUDY.replace("eval_every = 1000", "eval_every = 500\ntau = 0.01"));
        let e = changed
            .check_unchanged_from(&saved)
            .unwrap_err()
            .to_string();
        assert!(e.contains("eval_every") && e.contains("tau"), "{e}");
        let fewer = study(&STUDY.replace("seed = [0, 1]", "seed = [1]"));
        let e = fewer.check_unchanged_from(&saved).unwrap_err().to_string();
        assert!(e.contains("no longer lists 0"), "{e}");
        let axes = study(&STUDY.replace("alpha = [0.5]", "ensemble = [3]"));
        let e = axes.check_unchanged_from(&saved).unwrap_err().to_string();
        assert!(e.contains("axes"), "{e}");
    }

    #[test]
    fn one_cell_defined_two_ways_is_refused() {
        let s = study(
            "[[grid]]\nseed = [0]\n[[grid]]\nseed = [0]\n[[grid]]\nseed = [0]\ntau = [0.01]\n",
        );
        assert_eq!(s.cells().unwrap().len(), 2);
        let s = study("[[grid]]\nseed = [0]\n[[grid]]\nseed = [0]\nenv = [\"pendulum\"]\n");
        // The same cell (pendulum is the default env) with the same config: kept once.
        assert_eq!(s.cells().unwrap().len(), 1);
    }

    #[test]
    fn cell_state_follows_the_summary() {
        let tmp = std::env::temp_dir().join(format!("sqt-sweep-state-{}", std::process::id()));
        let _ = fs::remove_dir_all(&tmp);
        let mut cell = study(STUDY).cells().unwrap().remove(0);
        cell.dir = tmp.clone();
        assert_eq!(cell_state(&cell).unwrap(), CellState::New);
        fs::create_dir_all(&tmp).unwrap();
        fs::write(tmp.join(CONFIG_FILE), cell.config.to_toml()).unwrap();
        assert_eq!(cell_state(&cell).unwrap(), CellState::Started);
        let summary = |steps: u64, signal: bool| {
            fs::write(
                tmp.join("summary.json"),
                format!(r#"{{"env_steps": {steps}, "stopped_by_signal": {signal}, "stopped_early": false}}"#),
            )
            .unwrap();
        };
        summary(3000, true);
        assert_eq!(cell_state(&cell).unwrap(), CellState::Started);
        summary(2000, false);
        assert_eq!(cell_state(&cell).unwrap(), CellState::Started);
        summary(3000, false);
        assert_eq!(cell_state(&cell).unwrap(), CellState::Finished);
        fs::remove_dir_all(&tmp).unwrap();
    }
}
