//! `sqt sweep --slurm`: the study's unfinished cells that Slurm does not hold, as one job array.

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use sqt_common::DeviceChoice;

use super::script::{batch_script, study_binary};
use super::{
    queued_cells, slurm_command, submissions, write_new, write_replacing, QueuedTask, Submission,
    SLURM_DIR, STARTED_DIR, SUBMISSIONS_FILE,
};
use crate::cli::SlurmSettings;
use crate::sweep::runner::write_cell_config;
use crate::sweep::study::{cell_state, Cell, CellState, StudyFile};
use crate::unix_time::unix_time;

/// Submits the study's unfinished cells that are not queued as one job array (`dry_run`:
/// prints the script instead and changes nothing).
///
/// # Errors
/// Settings Slurm would refuse, `sbatch` missing or refusing the job (its message), files
/// that cannot be written.
pub fn submit(
    study: &StudyFile,
    study_file: &Path,
    cells: &[Cell],
    flags: &SlurmSettings,
    dry_run: bool,
) -> Result<()> {
    let settings = study.slurm.clone().unwrap_or_default().overridden_by(flags);
    settings.check().context("the [slurm] settings")?;
    let dir = std::path::absolute(study.dir())
        .with_context(|| format!("finding {}", study.dir().display()))?;
    let slurm_dir = dir.join(SLURM_DIR);
    let mut past = submissions(&dir)?;
    let pending = to_submit(study, cells, &dir, &queued_cells(&past)?)?;
    if pending.is_empty() {
        println!("nothing to submit");
        return Ok(());
    }
    let number = past.len();
    let binary = study_binary_for(&settings, &past, &slurm_dir, dry_run)?;
    let cells_file = slurm_dir.join(format!("array-{number}.cells"));
    let script = batch_script(
        study,
        &settings,
        &dir,
        &binary,
        &cells_file,
        pending.len(),
        &pending[0].config,
    );
    if dry_run {
        println!(
            "the batch script (array task i runs line i + 1 of {}):",
            cells_file.display()
        );
        print!("{script}");
        println!("its cells:");
        pending.iter().for_each(|c| println!("  {}", c.id));
        return Ok(());
    }
    fs::create_dir_all(slurm_dir.join(STARTED_DIR))
        .with_context(|| format!("creating {}", slurm_dir.display()))?;
    for c in &pending {
        let mut config = c.config.clone();
        if settings.asks_for_gpu() && config.device == DeviceChoice::Cpu {
            config.device = DeviceChoice::Cuda;
        }
        write_cell_config(&dir, &c.id, &config)?;
    }
    let ids: Vec<String> = pending.iter().map(|c| c.id.clone()).collect();
    write_new(&cells_file, &(ids.join("\n") + "\n"))?;
    let script_file = slurm_dir.join(format!("array-{number}.sbatch"));
    write_new(&script_file, &script)?;
    let job_id = sbatch(&cells_file, &script_file)?;
    past.push(Submission {
        job_id: job_id.clone(),
        cells: ids,
        submitted_unix_s: unix_time(),
        binary,
    });
    let record = slurm_dir.join(SUBMISSIONS_FILE);
    write_replacing(
        &record,
        &serde_json::to_string_pretty(&past).expect("submissions serialise"),
    )?;
    println!(
        "submitted {} cells as job array {job_id}{} (script {}); `sqt sweep {} --status` shows them; tasks log to {}",
        pending.len(),
        settings
            .max_running
            .map_or_else(String::new, |n| format!(", at most {n} at once")),
        script_file.display(),
        study_file.display(),
        dir.join("logs").display()
    );
    Ok(())
}

/// Submits `script_file` (its array's cells in `cells_file`) and returns the job id; if Slurm
/// refuses it, removes both files, so that the next submission takes their number again.
fn sbatch(cells_file: &Path, script_file: &Path) -> Result<String> {
    let sbatch = script_file
        .to_str()
        .context("a study path that is not UTF-8")
        .and_then(|script| slurm_command("sbatch", &["--parsable", script]));
    let out = match sbatch {
        Ok(out) => out,
        Err(e) => {
            let _ = fs::remove_file(cells_file);
            let _ = fs::remove_file(script_file);
            return Err(e.context("Slurm refused the job array; nothing was submitted"));
        }
    };
    let job_id = out
        .trim()
        .split(';')
        .next()
        .filter(|id| !id.is_empty() && id.bytes().all(|b| b.is_ascii_digit()))
        .with_context(|| format!("sbatch printed `{}`, not a job id", out.trim()))?;
    Ok(job_id.to_owned())
}

/// What a submission now runs: the cells neither finished nor in Slurm's queue (`queued`);
/// says how many of each there are.
fn to_submit<'a>(
    study: &StudyFile,
    cells: &'a [Cell],
    dir: &Path,
    queued: &HashMap<String, QueuedTask>,
) -> Result<Vec<&'a Cell>> {
    let states = cells.iter().map(cell_state).collect::<Result<Vec<_>>>()?;
    let finished = states.iter().filter(|s| **s == CellState::Finished).count();
    let pending: Vec<&Cell> = cells
        .iter()
        .zip(&states)
        .filter(|(c, s)| **s != CellState::Finished && !queued.contains_key(&c.id))
        .map(|(c, _)| c)
        .collect();
    println!(
        "sqt sweep {} --slurm: {} cells in {} ({finished} finished, {} in Slurm's queue, {} to submit)",
        study.name.as_deref().unwrap_or(""),
        cells.len(),
        dir.display(),
        queued.len(),
        pending.len(),
    );
    Ok(pending)
}

/// The sqt binary the array's tasks run: `sqt_binary`, else the study's copy of this one; a
/// note if earlier submissions ran another.
fn study_binary_for(
    settings: &SlurmSettings,
    past: &[Submission],
    slurm_dir: &Path,
    dry_run: bool,
) -> Result<PathBuf> {
    let binary = match &settings.sqt_binary {
        Some(b) => std::path::absolute(b).with_context(|| format!("finding {}", b.display()))?,
        None => study_binary(slurm_dir, dry_run)?,
    };
    if let Some(other) = past.last().map(|s| &s.binary).filter(|b| **b != binary) {
        println!(
            "note: earlier tasks of this study ran {}, these run {}: the study's runs then come from two builds",
            other.display(),
            binary.display()
        );
    }
    Ok(binary)
}
