//! Run directories: where a run's config, checkpoints and results live, and how re-running
//! `sqt train --run DIR` resumes it. Shared by every training mode.
//!
//! A directory is new (or empty), or holds a run: its `config.toml`. Re-running with the same
//! directory resumes from its newest whole checkpoint. The config is the saved one with the
//! command line's flags on top; a changed field outside [`RESUMABLE_FIELDS`] is listed and
//! refused unless `--force`, which starts the run over in the same directory.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use sqt_common::{config_changes, RunConfig, RunConfigOverrides, RESUMABLE_FIELDS};
use sqt_learner::{
    latest_checkpoint, write_checkpoint, CheckpointLoadError, StateReader, CHECKPOINT_FILE,
    PREVIOUS_CHECKPOINT_FILE,
};

/// The resolved config of a run.
pub const CONFIG_FILE: &str = "config.toml";
/// Files a run writes that `--force` removes before starting over.
const RUN_OUTPUTS: &[&str] = &[
    CHECKPOINT_FILE,
    PREVIOUS_CHECKPOINT_FILE,
    "checkpoint.bin.tmp",
    "summary.json",
    "final_policy.bin",
];

/// A run directory opened for training.
#[derive(Debug)]
pub struct RunDir {
    /// The directory.
    pub path: PathBuf,
    /// The checkpoint to resume from, if the run has one.
    pub resume: Option<StateReader>,
}

/// What `sqt train` was asked for.
#[derive(Debug)]
pub struct TrainRequest<'a> {
    /// `--run`.
    pub run: Option<&'a Path>,
    /// `--config`.
    pub config: Option<&'a Path>,
    /// The config flags.
    pub overrides: &'a RunConfigOverrides,
    /// `--force`.
    pub force: bool,
}

impl RunDir {
    /// Resolves the config and opens (or creates) the run directory: a fresh run writes its
    /// config there; an existing run is resumed from its checkpoint. `resolve` fills in what
    /// depends on the env (start steps) and validates.
    ///
    /// # Errors
    /// A directory that holds something other than a run; changed fields without `--force`;
    /// an unreadable config or checkpoint.
    pub fn open_for_training(
        request: &TrainRequest<'_>,
        resolve: impl Fn(&mut RunConfig) -> Result<()>,
    ) -> Result<(RunConfig, RunDir)> {
        let explicit = request.run.map(Path::to_path_buf);
        let saved = match &explicit {
            Some(dir) if dir.join(CONFIG_FILE).exists() => Some(
                RunConfig::from_toml_file(&dir.join(CONFIG_FILE))
                    .with_context(|| format!("{} holds a run whose config", dir.display()))?,
            ),
            _ => None,
        };
        let mut config = match (request.config, &saved) {
            (Some(path), _) => RunConfig::from_toml_file(path)?,
            (None, Some(saved)) => saved.clone(),
            (None, None) => RunConfig::default(),
        };
        request.overrides.apply(&mut config);
        resolve(&mut config)?;

        let Some(saved) = saved else {
            let path = match explicit {
                Some(dir) => dir,
                None => fresh_run_path(&config),
            };
            create_empty(&path)?;
            write_config(&path, &config)?;
            return Ok((config, RunDir { path, resume: None }));
        };
        let path = explicit.expect("a saved config comes from --run");
        let changes = config_changes(&saved, &config);
        let blocking: Vec<String> = changes
            .iter()
            .filter(|c| !c.is_resumable())
            .map(ToString::to_string)
            .collect();
        if !blocking.is_empty() && !request.force {
            bail!(
                "run {} was started with another config; changed: {}. Resuming may change only {}; pass --force to start the run over with the new config (its checkpoints are deleted), or use a new --run directory",
                path.display(),
                blocking.join("; "),
                RESUMABLE_FIELDS.join(", ")
            );
        }
        if !blocking.is_empty() {
            println!(
                "--force: starting {} over with the new config ({})",
                path.display(),
                blocking.join("; ")
            );
            for name in RUN_OUTPUTS {
                let file = path.join(name);
                if file.exists() {
                    fs::remove_file(&file)
                        .with_context(|| format!("removing {}", file.display()))?;
                }
            }
            write_config(&path, &config)?;
            return Ok((config, RunDir { path, resume: None }));
        }
        for c in &changes {
            println!("resuming with {c}");
        }
        let resume = match latest_checkpoint(&path) {
            Ok((file, reader, passed_over)) => {
                if let Some(e) = passed_over {
                    eprintln!("warning: {e}; resuming from {}", file.display());
                }
                Some(reader)
            }
            Err(CheckpointLoadError::NoCheckpoint(_)) => {
                println!(
                    "{} has no checkpoint yet (the run stopped before its first); starting it from the beginning",
                    path.display()
                );
                None
            }
            Err(e) => {
                return Err(e).with_context(|| {
                    format!(
                        "no checkpoint of {} can be read; pass --force to start the run over",
                        path.display()
                    )
                })
            }
        };
        write_config(&path, &config)?;
        Ok((config, RunDir { path, resume }))
    }

    /// Writes a checkpoint payload atomically into the directory.
    ///
    /// # Errors
    /// If the file cannot be written.
    pub fn save_checkpoint(&self, payload: &[u8]) -> Result<PathBuf> {
        Ok(write_checkpoint(&self.path, payload)?)
    }
}

fn write_config(dir: &Path, config: &RunConfig) -> Result<()> {
    fs::write(dir.join(CONFIG_FILE), config.to_toml())
        .with_context(|| format!("writing {}", dir.join(CONFIG_FILE).display()))
}

/// `runs/<env>-<algo>-s<seed>-<unix time>`, with a suffix if that exists.
fn fresh_run_path(config: &RunConfig) -> PathBuf {
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let base = format!("{}-{}-s{}-{stamp}", config.env, config.algo, config.seed);
    let mut candidate = Path::new("runs").join(&base);
    let mut n = 1;
    while candidate.exists() {
        candidate = Path::new("runs").join(format!("{base}-{n}"));
        n += 1;
    }
    candidate
}

/// Creates `dir`, refusing one that holds anything (it is not a run: it has no config.toml).
fn create_empty(dir: &Path) -> Result<()> {
    if dir.exists()
        && fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .next()
            .is_some()
    {
        bail!(
            "run directory {} is not empty and holds no sqt run (no {CONFIG_FILE}); pass a new or empty --run directory",
            dir.display()
        );
    }
    fs::create_dir_all(dir).with_context(|| format!("creating run directory {}", dir.display()))
}
