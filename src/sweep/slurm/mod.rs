//! `sqt sweep STUDY.toml --slurm`: a study's unfinished cells as one Slurm job array.
//!
//! Each submission writes, into `<dir>/slurm/`, the list of its cells (`array-<n>.cells`, one
//! cell per array task) and its batch script (`array-<n>.sbatch`), then hands the script to
//! `sbatch` and keeps the job id in `submissions.json`. Every array task `exec`s
//! `sqt slurm-task`, so the batch shell *is* sqt and the `--signal=B:TERM@…` warning before
//! the time limit reaches the run itself (a known trap: with a shell in between, the signal
//! reaches only the shell). The task runs its cell as `sqt train` does, in its run directory,
//! so a task that starts again resumes from the cell's checkpoint. On a stop signal the run
//! stops at its safe point with a checkpoint, and the task requeues itself while Slurm still
//! says it is running (a time limit's warning, a `scancel --signal=TERM`); a cancelled or
//! preempted job is left to Slurm. A run that fails is not requeued, so no task loops.
//!
//! The queue is read with `squeue` (and a finished task's end with `scontrol show job`), never
//! `sacct`, which needs an accounting database small clusters lack.
//!
//! One concern per file: `settings` (the `[slurm]` table and time limits), `script` (the batch
//! script, the binary and libraries it runs), `submit`, `task` (one array task); this file the
//! study's Slurm files, Slurm's queue and `--cancel`.

mod script;
mod settings;
mod submit;

use std::collections::HashMap;
use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

pub use settings::parse_time_limit;
pub use submit::submit;

/// The folder of a study's Slurm files.
pub const SLURM_DIR: &str = "slurm";

/// The study's submissions, in `<dir>/slurm/`.
const SUBMISSIONS_FILE: &str = "submissions.json";

/// Where the array tasks write that they started (`<job>_<task>`), so that the submitter can
/// tell that the compute nodes see the study directory.
pub(crate) const STARTED_DIR: &str = "started";

/// One `sbatch` of a study.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct Submission {
    /// Slurm's job id of the array.
    pub job_id: String,
    /// The array's cells: task `i` runs `cells[i]`.
    pub cells: Vec<String>,
    /// When it was submitted, in seconds since the Unix epoch.
    pub submitted_unix_s: u64,
    /// The sqt binary its tasks run.
    pub binary: PathBuf,
}

/// The study's submissions so far (none before the first).
///
/// # Errors
/// A submissions file that cannot be read or is not what sqt writes.
pub fn submissions(study_dir: &Path) -> Result<Vec<Submission>> {
    let path = study_dir.join(SLURM_DIR).join(SUBMISSIONS_FILE);
    match fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .with_context(|| format!("{} is not a submissions list sqt wrote", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// A task of a study's job array that Slurm's queue holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct QueuedTask {
    /// `<job>_<task>`.
    pub id: String,
    /// Slurm's state (`PENDING`, `RUNNING`, `REQUEUED`, …).
    pub state: String,
    /// Why it waits (`BeginTime`, `JobArrayTaskLimit`, `None`, …).
    pub reason: String,
}

/// The study's tasks in Slurm's queue, by cell id; empty when the study has no submission.
///
/// # Errors
/// `squeue` missing or failing.
pub fn queued_cells(submissions: &[Submission]) -> Result<HashMap<String, QueuedTask>> {
    let mut queued = HashMap::new();
    if submissions.is_empty() {
        return Ok(queued);
    }
    // Every job of this user, filtered here: `squeue --jobs` fails as a whole when one of
    // the ids has left the queue.
    let out = slurm_command(
        "squeue",
        &["--noheader", "--array", "--me", "--format=%i|%T|%r"],
    )?;
    let by_job: HashMap<&str, &Submission> =
        submissions.iter().map(|s| (s.job_id.as_str(), s)).collect();
    for line in out.lines() {
        let mut fields = line.trim().split('|');
        let (Some(id), Some(state), reason) = (fields.next(), fields.next(), fields.next()) else {
            continue;
        };
        let Some((job, task)) = id.split_once('_') else {
            continue;
        };
        let (Some(submission), Ok(task)) = (by_job.get(job), task.parse::<usize>()) else {
            continue;
        };
        if let Some(cell) = submission.cells.get(task) {
            queued.insert(
                cell.clone(),
                QueuedTask {
                    id: id.to_owned(),
                    state: state.to_owned(),
                    reason: reason.unwrap_or_default().to_owned(),
                },
            );
        }
    }
    Ok(queued)
}

/// The latest task that ran `cell`, as `<job>_<task>`.
pub fn latest_task(submissions: &[Submission], cell: &str) -> Option<String> {
    submissions.iter().rev().find_map(|s| {
        let i = s.cells.iter().position(|c| c == cell)?;
        Some(format!("{}_{i}", s.job_id))
    })
}

/// What `scontrol show job` says of a task: its `JobState` and `ExitCode`, while Slurm
/// remembers it (a task that has left the queue for `MinJobAge`, 5 minutes by default).
pub fn task_state(task: &str) -> Option<(String, String)> {
    let out = slurm_command("scontrol", &["show", "job", "--oneliner", task]).ok()?;
    let field = |name: &str| {
        out.split_whitespace()
            .find_map(|kv| kv.strip_prefix(name)?.strip_prefix('='))
            .map(str::to_owned)
    };
    Some((field("JobState")?, field("ExitCode")?))
}

/// Runs a Slurm client command and returns its stdout.
///
/// # Errors
/// The command missing (Slurm not installed here), or failing: Slurm's own message.
pub(crate) fn slurm_command(program: &str, args: &[&str]) -> Result<String> {
    let out = Command::new(program).args(args).output().map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            anyhow::anyhow!(
                "`{program}` is not on PATH: --slurm needs Slurm's client commands (sbatch, squeue, scontrol, scancel) on this machine, e.g. a cluster's login node"
            )
        } else {
            anyhow::anyhow!("running {program}: {e}")
        }
    })?;
    if !out.status.success() {
        bail!(
            "`{program} {}` failed ({}): {}",
            args.join(" "),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Writes a file that must not exist yet (a submission's own files).
fn write_new(path: &Path, text: &str) -> Result<()> {
    let mut f = fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .with_context(|| format!("creating {}", path.display()))?;
    f.write_all(text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Writes `path` whole: beside it, then renamed over it.
fn write_replacing(path: &Path, text: &str) -> Result<()> {
    crate::write_whole::write_whole(&path.with_extension("json.tmp"), path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Cancels every task of the study that Slurm's queue holds.
///
/// # Errors
/// `squeue` or `scancel` missing or failing.
pub fn cancel(study_dir: &Path) -> Result<()> {
    let past = submissions(study_dir)?;
    let queued = queued_cells(&past)?;
    if queued.is_empty() {
        println!("no task of {} is in Slurm's queue", study_dir.display());
        return Ok(());
    }
    let mut jobs: Vec<&str> = queued
        .values()
        .filter_map(|t| t.id.split_once('_').map(|(job, _)| job))
        .collect();
    jobs.sort_unstable();
    jobs.dedup();
    slurm_command("scancel", &jobs)?;
    println!(
        "cancelled job(s) {} ({} task(s)); each run keeps its latest checkpoint, and `sqt sweep --slurm` submits them again",
        jobs.join(", "),
        queued.len()
    );
    Ok(())
}

/// Whether task `<job>_<task>` wrote its start marker: one that Slurm has run for a while
/// without it ran on a node that does not see the study directory.
pub fn started_marker(study_dir: &Path, task: &str) -> bool {
    study_dir
        .join(SLURM_DIR)
        .join(STARTED_DIR)
        .join(task)
        .exists()
}
