//! `sqt sweep STUDY.toml --status`: where every cell of a study is, for local and Slurm
//! sweeps alike. It reads only files and Slurm's queue, and changes nothing.
//!
//! A cell is `finished` (its summary says it ran its steps), `running` (a process holds its
//! run directory's lock, or Slurm runs its task: with its env steps and latest evaluation from
//! its log), `queued` (a Slurm task waits for it), `failed` (its log ends in an error, or
//! Slurm says its task failed), `stopped` (a stop signal ended it with a checkpoint; the next
//! sweep resumes it), `interrupted` (started, then killed without a final summary; it resumes
//! from its latest periodic checkpoint) or `new`.

use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use anyhow::Result;

use super::runner::cell_log;
use super::slurm::{self, QueuedTask};
use super::study::{cell_state, Cell, CellState, StudyFile};
use crate::dir_lock;
use crate::progress::{parse_progress_line, ProgressLine};
use crate::run_dir::{RUN_LOCK_FILE, SUMMARY_FILE};
use crate::summary::RunSummary;

/// How long a Slurm task may run without its start marker before the status warns that its
/// node does not see the study directory.
const MARKER_GRACE_S: u64 = 60;

/// The `JobState`s of a task that ended in a failure (not a cancel, a preemption or a
/// completion).
const SLURM_FAILURES: &[&str] = &[
    "FAILED",
    "TIMEOUT",
    "NODE_FAIL",
    "OUT_OF_MEMORY",
    "BOOT_FAIL",
    "DEADLINE",
];

/// One cell's line.
#[derive(Clone, Debug, PartialEq)]
struct CellStatus {
    /// `finished`, `running`, `queued`, `failed`, `stopped`, `interrupted`, `new`.
    state: &'static str,
    detail: String,
}

impl CellStatus {
    fn new(state: &'static str, detail: String) -> CellStatus {
        CellStatus { state, detail }
    }
}

/// Prints every cell's state.
///
/// # Errors
/// A summary that cannot be read; `squeue` failing for a study with Slurm submissions.
pub fn print_status(study: &StudyFile, cells: &[Cell]) -> Result<()> {
    print!("{}", status_text(study, cells)?);
    Ok(())
}

fn status_text(study: &StudyFile, cells: &[Cell]) -> Result<String> {
    let dir = study.dir();
    let submissions = slurm::submissions(&dir)?;
    let queued = slurm::queued_cells(&submissions)?;
    let mut lines = Vec::with_capacity(cells.len());
    for c in cells {
        let latest = slurm::latest_task(&submissions, &c.id);
        lines.push((
            c,
            cell_status(&dir, c, queued.get(&c.id), latest.as_deref())?,
        ));
    }
    let mut out = String::new();
    let count = |s: &str| lines.iter().filter(|(_, l)| l.state == s).count();
    let _ = writeln!(
        out,
        "sqt sweep {} --status: {} cells in {}: {} finished, {} running, {} queued, {} failed, {} stopped, {} interrupted, {} new",
        study.name.as_deref().unwrap_or(""),
        cells.len(),
        dir.display(),
        count("finished"),
        count("running"),
        count("queued"),
        count("failed"),
        count("stopped"),
        count("interrupted"),
        count("new"),
    );
    for (c, l) in &lines {
        let _ = writeln!(out, "  {:<11} {}{}", l.state, c.id, l.detail);
    }
    let unseen: Vec<&str> = queued
        .values()
        .filter(|t| t.state == "RUNNING" && !slurm::started_marker(&dir, &t.id))
        .map(|t| t.id.as_str())
        .collect();
    if !unseen.is_empty() && submissions_older_than(&submissions, MARKER_GRACE_S) {
        let _ = writeln!(
            out,
            "warning: Slurm runs task(s) {} but none wrote its start marker into {}: the nodes may not see the study directory; give `dir` a path on a file system every node mounts",
            unseen.join(", "),
            dir.join(slurm::SLURM_DIR).display()
        );
    }
    Ok(out)
}

fn submissions_older_than(submissions: &[slurm::Submission], seconds: u64) -> bool {
    let now = crate::unix_time::unix_time();
    submissions
        .last()
        .is_some_and(|s| now.saturating_sub(s.submitted_unix_s) > seconds)
}

fn cell_status(
    dir: &Path,
    cell: &Cell,
    queued: Option<&QueuedTask>,
    latest_task: Option<&str>,
) -> Result<CellStatus> {
    let state = cell_state(cell)?;
    let summary_path = cell.dir.join(SUMMARY_FILE);
    let summary = if summary_path.exists() {
        Some(RunSummary::read(&summary_path)?)
    } else {
        None
    };
    let log_path = cell_log(dir, &cell.id);
    let log = LogTail::read(&log_path);
    let progress = |p: &ProgressLine| {
        format!(
            ": {}/{} env steps, eval {}",
            p.env_steps,
            cell.config.steps,
            p.eval_return
                .map_or_else(|| "-".to_owned(), |e| format!("{e:.1}"))
        )
    };
    if let Some(summary) = summary.as_ref().filter(|_| state == CellState::Finished) {
        return Ok(CellStatus::new(
            "finished",
            format!(
                ": {} env steps, final eval {}",
                summary.env_steps,
                summary
                    .final_eval_return
                    .map_or_else(|| "-".to_owned(), |e| format!("{e:.1}"))
            ),
        ));
    }
    if let Some(task) = queued {
        if task.state == "RUNNING" {
            return Ok(CellStatus::new(
                "running",
                format!("{} (Slurm task {})", progress(&log.progress), task.id),
            ));
        }
        return Ok(CellStatus::new(
            "queued",
            format!(" (Slurm task {}, {}, {})", task.id, task.state, task.reason),
        ));
    }
    if let Some(holder) = dir_lock::holder_now(&cell.dir, RUN_LOCK_FILE) {
        return Ok(CellStatus::new(
            "running",
            format!("{} (pid {})", progress(&log.progress), holder.pid),
        ));
    }
    if state == CellState::New {
        return Ok(CellStatus::new("new", String::new()));
    }
    if let Some(detail) = failure(latest_task, &log, &log_path) {
        return Ok(CellStatus::new("failed", detail));
    }
    let stopped_at = summary
        .as_ref()
        .and_then(|s| s.stopped_by_signal.then_some(s.env_steps));
    // A later segment that got further than the stop's summary was killed.
    if let Some(at) = stopped_at.filter(|&at| log.progress.env_steps <= at) {
        return Ok(CellStatus::new(
            "stopped",
            format!(": at {at} env steps, resumes from its checkpoint"),
        ));
    }
    Ok(CellStatus::new(
        "interrupted",
        format!(
            ": at about {} env steps, resumes from its latest checkpoint",
            log.progress.env_steps
        ),
    ))
}

/// Why a cell failed, if it did: its latest Slurm task's failure, its log's error.
fn failure(latest_task: Option<&str>, log: &LogTail, log_path: &Path) -> Option<String> {
    // A cancel or a preemption is not a failure: the cell resumes when submitted again.
    let slurm_failed = latest_task
        .and_then(|t| Some((t, slurm::task_state(t)?)))
        .filter(|(_, (state, _))| SLURM_FAILURES.contains(&state.as_str()));
    if log.error.is_some() || slurm_failed.is_some() {
        let mut detail = String::from(":");
        if let Some((task, (state, exit))) = &slurm_failed {
            let _ = write!(detail, " Slurm task {task} {state} (exit {exit});");
        }
        if let Some(e) = &log.error {
            let _ = write!(detail, " {e};");
        }
        let _ = write!(detail, " log {}", log_path.display());
        return Some(detail);
    }
    None
}

/// What a cell's log says of its latest segment.
#[derive(Debug, Default)]
struct LogTail {
    /// Its progress so far.
    progress: ProgressLine,
    /// Its last line if that is an `error:` line (the segment failed).
    error: Option<String>,
}

impl LogTail {
    fn read(path: &Path) -> LogTail {
        let Ok(text) = fs::read(path) else {
            return LogTail::default();
        };
        let text = String::from_utf8_lossy(&text);
        let mut tail = LogTail::default();
        for line in text.lines() {
            if let Some(p) = parse_progress_line(line) {
                tail.progress.merge(p);
            }
        }
        // A run a signal stopped ends its log with `error: stopped by SIGINT at ...` too:
        // that is a stop, not a failure.
        tail.error = text
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .filter(|l| l.starts_with("error: ") && !l.starts_with("error: stopped by SIG"))
            .map(str::to_owned);
        tail
    }
}
