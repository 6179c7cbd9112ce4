//! `sqt sweep STUDY.toml`: run a study's unfinished cells here, a few at a time, or submit them
//! to Slurm (`--slurm`), say where every cell is (`--status`), or cancel its Slurm jobs
//! (`--cancel`). What a study is, and how its cells run, is [`crate::sweep`]'s.

use anyhow::{bail, Context, Result};

use crate::cli::SweepArgs;
use crate::stop_signal;
use crate::sweep::{
    cancel_on_slurm, cell_state, print_status, refuse_if_queued_on_slurm, run_cells, stopped_by,
    submit_to_slurm, take_study, Cell, CellState, StudyFile, STUDY_FILE,
};

/// Runs `sqt sweep`: here, or `--slurm`, `--status` or `--cancel`.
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
    if args.status {
        return print_status(&study, &cells);
    }
    if args.cancel {
        return cancel_on_slurm(&dir);
    }
    if args.slurm_settings.any() && !args.slurm {
        bail!("the Slurm settings (--partition, --time, ...) apply to `sqt sweep --slurm`: add --slurm, or leave them out to run the study here");
    }
    if args.slurm {
        if args.dry_run {
            return submit_to_slurm(&study, &args.study, &cells, &args.slurm_settings, true);
        }
        // A local sweep of the study, or a second submission at the same moment, waits for
        // nothing: it is refused.
        let _lock = take_study(&study)?;
        return submit_to_slurm(&study, &args.study, &cells, &args.slurm_settings, false);
    }
    sweep_here(args, &study, cells)
}

/// Runs the study's unfinished cells on this machine (`sqt sweep` without `--slurm`).
fn sweep_here(args: &SweepArgs, study: &StudyFile, cells: Vec<Cell>) -> Result<()> {
    let dir = study.dir();
    if !args.dry_run {
        refuse_if_queued_on_slurm(&dir, &args.study)?;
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
    let _lock = take_study(study)?;
    let pending: Vec<Cell> = cells
        .into_iter()
        .zip(&states)
        .filter(|(_, s)| **s != CellState::Finished)
        .map(|(c, _)| c)
        .collect();
    let outcome = run_cells(&dir, pending, at_once)?;
    println!(
        "sqt sweep: {} finished now, {} failed, {} killed, {} not started; tables: `sqt table {}`",
        outcome.finished,
        outcome.failed.len(),
        outcome.killed.len(),
        outcome.not_started,
        dir.display()
    );
    if let Some(signal) = stop_signal::first_signal() {
        return Err(stopped_by(signal, &outcome, &args.study).into());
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
