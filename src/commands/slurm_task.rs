//! `sqt slurm-task`: one array task of a submission, from its cell to its requeue.

use std::fs;
use std::os::fd::AsRawFd;
use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::cli::{SlurmTaskArgs, TrainArgs};
use crate::stop_signal::{self, StoppedBySignal};
use crate::sweep::{
    cell_config_path, cell_log, cell_state, slurm_command, task_state, Cell, CellState, SLURM_DIR,
    STARTED_DIR,
};

/// Stops in a row without progress after which a task is not requeued.
const MAX_STALLS: u32 = 3;

/// `sqt slurm-task`: one array task. Runs its cell (a resume if it has run before), with its
/// output appended to the cell's log, and requeues itself when a stop signal stopped the run
/// while Slurm still runs the task.
///
/// # Errors
/// Not inside a Slurm array task, a cells file without this task's line, the run's own
/// errors (then the task is not requeued).
pub fn slurm_task(args: &SlurmTaskArgs) -> Result<()> {
    let var = |name: &str| {
        std::env::var(name).with_context(|| {
            format!("{name} is not set: `sqt slurm-task` runs inside a task of a job array that `sqt sweep --slurm` submitted")
        })
    };
    let (job, task) = (var("SLURM_ARRAY_JOB_ID")?, var("SLURM_ARRAY_TASK_ID")?);
    let id = format!("{job}_{task}");
    let index: usize = task
        .parse()
        .with_context(|| format!("SLURM_ARRAY_TASK_ID `{task}` is not a number"))?;
    let text = fs::read_to_string(&args.cells)
        .with_context(|| format!("reading the task's cells file {}", args.cells.display()))?;
    let cell = text
        .lines()
        .nth(index)
        .with_context(|| format!("{} has no line for task {index}", args.cells.display()))?;
    let log_path = cell_log(&args.study_dir, cell);
    let log = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    // SAFETY: dup2(2) onto this process's own stdout and stderr.
    unsafe {
        libc::dup2(log.as_raw_fd(), 1);
        libc::dup2(log.as_raw_fd(), 2);
    }
    // A time limit's warning may come while the run is still starting: it then stops at its
    // first safe point.
    stop_signal::ignore_repeats();
    stop_signal::install(stop_signal::SecondSignal::Exit);
    let restarts = std::env::var("SLURM_RESTART_COUNT").unwrap_or_else(|_| "0".to_owned());
    let host = crate::host::hostname().unwrap_or_else(|| "?".to_owned());
    println!("slurm task {id} (restart {restarts}) on {host}: cell {cell}");
    let marker = args.study_dir.join(SLURM_DIR).join(STARTED_DIR).join(&id);
    let _ = fs::write(&marker, format!("{host}\n"));
    let config_path = cell_config_path(&args.study_dir, cell);
    let cell = Cell {
        id: cell.to_owned(),
        dir: args.study_dir.join(cell),
        config: sqt_common::RunConfig::from_toml_file(&config_path)?,
    };
    if cell_state(&cell)? == CellState::Finished {
        // A task requeued as its run finished, or a cell finished by another sweep.
        println!("cell {} has already finished: nothing to do", cell.id);
        return Ok(());
    }
    let summary_path = cell.dir.join(crate::run_dir::SUMMARY_FILE);
    let steps_done = || crate::summary::RunSummary::read(&summary_path).map_or(0, |s| s.env_steps);
    let started_at = steps_done();
    let train = TrainArgs {
        config: Some(config_path),
        run: Some(cell.dir.clone()),
        force: false,
        overrides: Default::default(),
    };
    match crate::commands::train::train(&train) {
        Ok(()) => Ok(()),
        Err(e) if e.downcast_ref::<StoppedBySignal>().is_some() => {
            println!("{}", sqt_common::error_message(e.as_ref()));
            // `scontrol requeue` signals the task again: that one must not cut this short.
            // SAFETY: signal(2) with SIG_IGN.
            unsafe {
                libc::signal(libc::SIGTERM, libc::SIG_IGN);
            }
            requeue(&args.study_dir, &id, started_at, steps_done())
        }
        Err(e) => Err(e),
    }
}

/// After a stop signal stopped task `id`'s run (from `started_at` to `stopped_at` env steps):
/// requeues the task while Slurm still runs it, so that it resumes, unless it stopped
/// [`MAX_STALLS`] times in a row without progress.
fn requeue(study_dir: &Path, id: &str, started_at: u64, stopped_at: u64) -> Result<()> {
    // A time limit too short for the run to get anywhere would requeue forever; one
    // warning that came while the run was starting would not.
    let stalls = study_dir
        .join(SLURM_DIR)
        .join(STARTED_DIR)
        .join(format!("{id}.stalled"));
    if stopped_at > started_at {
        let _ = fs::remove_file(&stalls);
    } else {
        let count = fs::read_to_string(&stalls)
            .ok()
            .and_then(|t| t.trim().parse::<u32>().ok())
            .unwrap_or(0)
            + 1;
        let _ = fs::write(&stalls, format!("{count}\n"));
        if count >= MAX_STALLS {
            bail!(
                "task {id} stopped {count} times in a row at {stopped_at} env steps, where it started: not requeued, as it would only stop there again. Give the tasks more time (`time`, `signal_before_end_s` in [slurm]), then `sqt sweep --slurm` submits the cell again"
            );
        }
    }
    match task_state(id) {
        Some((state, _)) if state == "RUNNING" => {
            match slurm_command("scontrol", &["requeue", id]) {
                Ok(_) => println!("requeued task {id}: it resumes from this checkpoint"),
                Err(e) => println!("could not requeue task {id}: {e:#}"),
            }
        }
        Some((state, _)) => println!(
            "task {id} is {state}: Slurm requeues it or not, as its job says; the run resumes from this checkpoint when it starts again"
        ),
        None => println!("Slurm does not know task {id}: not requeued"),
    }
    Ok(())
}
