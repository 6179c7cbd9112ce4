//! Run directories: where a run's config, checkpoints and results live, and how re-running
//! `sqt train --run DIR` resumes it. Shared by every training mode.
//!
//! A directory is new (or empty), or holds a run: its `config.toml`, its checkpoints, its
//! results (`summary.json`, `final_policy.bin`) and its recordings (`run.mcap`, `run.N.mcap`,
//! the TensorBoard event files in `tensorboard/`).
//! Everything is decided from what the directory holds before anything in it changes, so a
//! refused resume leaves every file of the run as it was, and it is refused before any process
//! starts.
//!
//! - A checkpoint reads: the run resumes from it. The config is the saved one with the command
//!   line's flags on top, checked against the config the checkpoint was written with (the
//!   run's own, whatever `config.toml` says now): a changed field outside
//!   [`RESUMABLE_FIELDS`] is listed and refused.
//! - No checkpoint, but `summary.json` or `final_policy.bin`: the run ran to its end (or was
//!   stopped) and its checkpoints are gone: refused, it cannot be resumed.
//! - No checkpoint and no results: the run was killed before its first checkpoint (or never
//!   started: a cell `sqt sweep` set up). It starts from the beginning; a recording it left
//!   is moved aside ([`DISCARDED_PREFIX`]), never continued.
//! - No checkpoint can be read (both corrupted): refused, with both reasons.
//!
//! `--force` always starts the run over: the old run's config, results and recordings move to
//! `DIR/discarded-<unix time>/` (a run folder of its own for `sqt export`, never mixed into
//! the new run's) and its checkpoints are deleted.
//!
//! One process writes into a run directory at a time: it holds the directory's lock
//! ([`RUN_LOCK_FILE`], [`lock`]) from before it reads what the directory holds until it ends,
//! so a second `sqt train`, `sqt-learner` or `sqt eval --record` on it is refused before it
//! changes a file. The lock file names the last process that wrote into the directory: one
//! refused after taking the lock (its config, a taken port) puts back what the file said.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use sqt_common::{config_changes, ConfigChange, RunConfig, RunConfigOverrides};
use sqt_learner::{write_checkpoint, ResumePoint, StateReader};

mod survey;

use crate::unix_time::unix_time;
use survey::{ReadableCheckpoint, Survey};

use crate::dir_lock::DirLock;

/// The resolved config of a run.
pub const CONFIG_FILE: &str = "config.toml";
/// `config.toml` being written, before it is renamed into place.
const CONFIG_TEMP_FILE: &str = "config.toml.tmp";
pub use crate::summary::SUMMARY_FILE;
pub const FINAL_POLICY_FILE: &str = "final_policy.bin";
/// `sqt eval --record`'s recording of the run's policy.
const EVAL_RECORDING: &str = "eval.mcap";
/// Folders `DIR/discarded-<unix time>/` hold the files of a run started over in `DIR`.
pub const DISCARDED_PREFIX: &str = "discarded-";
/// The run directory's lock file, held by the process writing into it (see [`lock`]).
pub const RUN_LOCK_FILE: &str = ".run.lock";

/// Takes the exclusive lock of the run directory `dir` (which must exist), or adopts the one
/// this process inherited from the `sqt train` that started it; every process that writes into
/// a run directory holds it for its whole life.
///
/// # Errors
/// If another process holds it (naming that process), if `dir` holds files but no run's (a
/// lock file is not put there either), or if the lock file cannot be written.
pub fn lock(dir: &Path) -> Result<DirLock> {
    if !dir.join(RUN_LOCK_FILE).exists() && survey::holds_other_files_only(dir)? {
        bail!("{}", not_a_run(dir));
    }
    Ok(DirLock::take(dir, RUN_LOCK_FILE)?)
}

/// The refusal of a directory that holds files but no run.
fn not_a_run(dir: &Path) -> String {
    format!(
        "run directory {} is not empty and holds no sqt run (no {CONFIG_FILE}); pass a new or empty --run directory",
        dir.display()
    )
}

/// A run directory opened for training.
#[derive(Debug)]
pub struct RunDir {
    /// The directory.
    pub path: PathBuf,
    /// The checkpoint to resume from, if the run has one.
    pub resume: Option<StateReader>,
    /// The directory's lock: while this lives, no other process writes into it.
    pub lock: DirLock,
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

/// A run directory whose opening for training has been decided and checked but not carried
/// out: nothing in the directory has changed yet. [`PreparedRun::open`] makes the changes, so a
/// caller that must set up more before a run may begin (`sqt-learner`'s port) does that in
/// between, and a failure there still changes no file.
pub struct PreparedRun {
    path: PathBuf,
    /// The config the directory will hold.
    config: RunConfig,
    /// The directory's lock; `None` for a directory still to be created (locked once it is).
    lock: Option<DirLock>,
    opening: Opening,
}

/// What [`PreparedRun::open`] does to the directory.
enum Opening {
    /// Creates it (it does not exist) and writes its config.
    Create,
    /// Writes the config of a new run into the directory, which holds nothing of a run.
    Start,
    /// `--force`: moves the old run aside, then starts over.
    Force {
        survey: Survey,
        /// The changes that would have blocked a resume, said.
        blocking: Vec<String>,
    },
    /// A run with no checkpoint and no results: moves its recordings aside, then starts over.
    StartOver { survey: Survey },
    /// Resumes from its checkpoint.
    Resume {
        checkpoint: Box<ReadableCheckpoint>,
        /// Whether the directory has no `config.toml` (the checkpoint's config is used).
        no_config: bool,
        /// The fields a resume changes.
        changes: Vec<ConfigChange>,
    },
}

impl RunDir {
    /// [`RunDir::prepare_training`], then [`PreparedRun::open`].
    ///
    /// # Errors
    /// As those two.
    pub fn open_for_training(
        request: &TrainRequest<'_>,
        resolve: impl Fn(&mut RunConfig) -> Result<()>,
    ) -> Result<(RunConfig, RunDir)> {
        let (config, prepared) = RunDir::prepare_training(request, resolve)?;
        Ok((config, prepared.open()?))
    }

    /// Resolves the config and decides how to open (or create) the run directory, changing
    /// nothing: a fresh run will write its config there; an existing run resumes from its
    /// checkpoint, starts from the beginning if it never wrote one, or is refused (see the
    /// module doc). `resolve` fills in what depends on the env (start steps) and validates.
    /// An existing directory is locked from here on.
    ///
    /// # Errors
    /// A directory that holds something other than a run, or another process's; changed
    /// fields, a run that cannot be resumed or an unreadable config or checkpoint without
    /// `--force`.
    pub fn prepare_training(
        request: &TrainRequest<'_>,
        resolve: impl Fn(&mut RunConfig) -> Result<()>,
    ) -> Result<(RunConfig, PreparedRun)> {
        let explicit = request.run.map(Path::to_path_buf);
        // Locked before it is read: what the survey finds stays true while this process
        // lives, and a refused second writer has changed nothing.
        let (run_lock, survey) = match &explicit {
            Some(dir) if dir.exists() => (Some(lock(dir)?), Some(Survey::of(dir)?)),
            _ => (None, None),
        };
        let (saved, run_config) = saved_configs(survey.as_ref(), request.force)?;
        let mut config = match (request.config, &saved) {
            (Some(path), _) => RunConfig::from_toml_file(path)?,
            (None, Some(saved)) => saved.clone(),
            (None, None) => run_config.clone().unwrap_or_default(),
        };
        request.overrides.apply(&mut config);
        resolve(&mut config)?;
        let prepared = |path: PathBuf, lock: Option<DirLock>, opening: Opening| PreparedRun {
            path,
            config: config.clone(),
            lock,
            opening,
        };

        let (mut survey, lock) = match (survey, run_lock) {
            (Some(s), Some(lock)) if s.is_empty() => {
                let run = prepared(s.dir, Some(lock), Opening::Start);
                return Ok((config, run));
            }
            (Some(s), Some(lock)) => (s, lock),
            _ => {
                let path = explicit.unwrap_or_else(|| fresh_run_path(&config));
                let run = prepared(path, None, Opening::Create);
                return Ok((config, run));
            }
        };
        let path = survey.dir.clone();
        if survey.config.is_none() && !survey.has_run_files() {
            bail!("{}", not_a_run(&path));
        }
        let changes = run_config
            .as_ref()
            .map(|c| config_changes(c, &config))
            .unwrap_or_default();
        let blocking: Vec<String> = changes
            .iter()
            .filter(|c| !c.is_resumable())
            .map(ToString::to_string)
            .collect();

        if request.force {
            let run = prepared(path, Some(lock), Opening::Force { survey, blocking });
            return Ok((config, run));
        }

        let checkpoint =
            survey.resumable_checkpoint(saved.as_ref(), &changes, blocking.is_empty())?;
        let opening = match checkpoint {
            Some(checkpoint) => {
                refuse_no_steps_left(&path, &checkpoint.reader, survey.finished_at(), &config)?;
                Opening::Resume {
                    checkpoint,
                    no_config: saved.is_none(),
                    changes,
                }
            }
            None => Opening::StartOver { survey },
        };
        let run = prepared(path, Some(lock), opening);
        Ok((config, run))
    }

    /// Writes a checkpoint payload atomically into the directory.
    ///
    /// # Errors
    /// If the file cannot be written.
    pub fn save_checkpoint(&self, payload: &[u8]) -> Result<PathBuf> {
        Ok(write_checkpoint(&self.path, payload)?)
    }
}

/// The run's saved config (its `config.toml`; one that cannot be read is refused unless
/// `force`) and the config it was trained with (its checkpoint's, else its `config.toml`).
fn saved_configs(
    survey: Option<&Survey>,
    force: bool,
) -> Result<(Option<RunConfig>, Option<RunConfig>)> {
    let saved = match survey.and_then(|s| s.config.as_ref()) {
        Some(Ok(config)) => Some(config.clone()),
        Some(Err(e)) if !force => bail!(
            "{} holds a run, but its {CONFIG_FILE} cannot be read (fix the file, or pass --force to start the run over): {e}",
            survey.expect("a survey").dir.display()
        ),
        _ => None,
    };
    let run_config = survey
        .and_then(Survey::checkpoint_config)
        .or(saved.as_ref())
        .cloned();
    Ok((saved, run_config))
}

impl PreparedRun {
    /// The run directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Makes the changes decided: creates the directory or moves an old run aside as needed,
    /// writes its config, and says what it did. From here on this process writes into the
    /// directory (its lock file keeps its name).
    ///
    /// # Errors
    /// A file that cannot be written or moved; a directory to create that another process has
    /// made something of since.
    pub fn open(self) -> Result<RunDir> {
        let PreparedRun {
            path,
            config,
            lock,
            opening,
        } = self;
        let mut lock = match lock {
            Some(lock) => lock,
            None => create_empty(&path)?,
        };
        lock.begin_writing();
        // The learner `sqt train` starts opens the run again: its parent said all this.
        let say = |line: String| {
            if !lock.inherited() {
                println!("{line}");
            }
        };
        let resume = match opening {
            Opening::Create | Opening::Start => None,
            Opening::Force { survey, blocking } => {
                let what = if blocking.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", blocking.join("; "))
                };
                println!(
                    "--force: starting {} over from the beginning with the new config{what}",
                    path.display()
                );
                survey.discard(&path)?;
                None
            }
            Opening::StartOver { survey } => {
                let moved = survey.discard_recordings(&path)?;
                say(format!(
                    "{} has no checkpoint yet (the run stopped before its first); starting it from the beginning{}",
                    path.display(),
                    moved.map_or_else(String::new, |(files, to)| format!(
                        "; the recording it left ({files}) is moved to {}",
                        to.display()
                    ))
                ));
                None
            }
            Opening::Resume {
                checkpoint,
                no_config,
                changes,
            } => {
                if no_config {
                    say(format!(
                        "{} has no {CONFIG_FILE}; resuming with the config its checkpoint holds",
                        path.display()
                    ));
                }
                if let (Some(e), false) = (&checkpoint.passed_over, lock.inherited()) {
                    eprintln!("warning: {e}; resuming from {}", checkpoint.file.display());
                }
                for c in &changes {
                    say(format!("resuming with {c}"));
                }
                Some(checkpoint.reader)
            }
        };
        write_config(&path, &config)?;
        Ok(RunDir { path, resume, lock })
    }
}

/// Refuses a resume with no steps left: `steps` below the env steps its checkpoint has done,
/// or equal to them in a run whose summary says it ran to its end (one killed after its final
/// checkpoint, before its summary, still resumes to write it). Such a resume stopped at once,
/// yet appended a second final evaluation, rotated the checkpoints, wrote another recording
/// segment, and (below) left `config.toml` saying fewer steps than were run.
fn refuse_no_steps_left(
    dir: &Path,
    checkpoint: &StateReader,
    finished_at: Option<u64>,
    config: &RunConfig,
) -> Result<()> {
    let done = ResumePoint::of(checkpoint)?.env_steps;
    let steps = config.steps;
    let what = if steps < done {
        format!("has already done {done} env steps (its latest checkpoint), more than the {steps} asked for (`steps`, from --steps or the config)")
    } else if steps == done && finished_at == Some(done) {
        format!("has already run its {done} env steps to the end (its {SUMMARY_FILE}); there is nothing left to do")
    } else {
        return Ok(());
    };
    bail!(
        "run {} {what}; to train it further, pass --steps above {done}; to start it over with {steps} steps, pass --force ({}), or use a new --run directory",
        dir.display(),
        force_does(dir)
    )
}

/// What `--force` does, as the refusals say it.
fn force_does(dir: &Path) -> String {
    format!(
        "the old run's config, results and recordings are moved to {}/{DISCARDED_PREFIX}<unix time>/ and its checkpoints deleted",
        dir.display()
    )
}

/// The changes that block a resume, each once: `tau: 0.005 -> 0.01 (edited in DIR/config.toml
/// after the run's checkpoint was written)` where config.toml no longer holds the checkpoint's
/// value and the command line did not change it.
fn describe_changes(
    changes: &[ConfigChange],
    checkpoint: Option<&RunConfig>,
    saved: Option<&RunConfig>,
    dir: &Path,
) -> String {
    let edited = match (checkpoint, saved) {
        (Some(checkpoint), Some(saved)) => config_changes(checkpoint, saved),
        _ => vec![],
    };
    changes
        .iter()
        .filter(|c| !c.is_resumable())
        .map(|c| {
            // Edited in the file: the file's value is the one asked for.
            let in_file = edited.iter().any(|e| e.field == c.field && e.new == c.new);
            if in_file {
                format!(
                    "{c} (edited in {} after the run's checkpoint was written)",
                    dir.join(CONFIG_FILE).display()
                )
            } else {
                c.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// ` (--tau 0.005 --actor-lr 0.0003)`: the flags that put the run's values back, if flags can.
fn restoring_flags(changes: &[ConfigChange]) -> String {
    let blocking: Vec<&ConfigChange> = changes.iter().filter(|c| !c.is_resumable()).collect();
    if blocking.iter().any(|c| c.saved == "unset") {
        return String::new();
    }
    let flags: Vec<String> = blocking
        .iter()
        .map(|c| {
            format!(
                "--{} {}",
                c.field.replace('_', "-"),
                c.saved.trim_matches('"')
            )
        })
        .collect();
    format!(" ({})", flags.join(" "))
}

/// Writes `config.toml`, whole or not at all: actors read it while a learner may be writing it
/// (a half-written file can still be valid TOML, whose missing fields would take defaults), so
/// it is written beside and renamed into place, and left alone when it already says the same.
fn write_config(dir: &Path, config: &RunConfig) -> Result<()> {
    let path = dir.join(CONFIG_FILE);
    let text = config.to_toml();
    if fs::read_to_string(&path).is_ok_and(|old| old == text) {
        return Ok(());
    }
    crate::write_whole::write_whole(&dir.join(CONFIG_TEMP_FILE), &path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// `runs/<env>-<algo>-s<seed>-<unix time>`, with a suffix if that exists.
fn fresh_run_path(config: &RunConfig) -> PathBuf {
    let base = format!(
        "{}-{}-s{}-{}",
        config.env,
        config.algo,
        config.seed,
        unix_time()
    );
    let mut candidate = Path::new("runs").join(&base);
    let mut n = 1;
    while candidate.exists() {
        candidate = Path::new("runs").join(format!("{base}-{n}"));
        n += 1;
    }
    candidate
}

/// Creates `dir` (which did not exist) and locks it, refusing it if another process has made
/// something of it since.
fn create_empty(dir: &Path) -> Result<DirLock> {
    fs::create_dir_all(dir).with_context(|| format!("creating run directory {}", dir.display()))?;
    let lock = lock(dir)?;
    if holds_anything_but_its_lock(dir)? {
        bail!("{}", not_a_run(dir));
    }
    Ok(lock)
}

/// Whether `dir` holds a file other than its lock file.
fn holds_anything_but_its_lock(dir: &Path) -> Result<bool> {
    Ok(survey::entry_names(dir)?
        .iter()
        .any(|name| name != RUN_LOCK_FILE))
}

#[cfg(test)]
mod tests {
    use super::survey::{is_recording, names};
    use super::*;

    #[test]
    fn recordings_are_run_mcap_its_numbered_segments_eval_mcap_and_the_event_files() {
        for name in [
            "run.mcap",
            "run.2.mcap",
            "run.17.mcap",
            "eval.mcap",
            "tensorboard",
        ] {
            assert!(is_recording(name), "{name}");
        }
        for name in [
            "run..mcap",
            "run.x.mcap",
            "run.mcap.bak",
            "summary.json",
            "run.2",
        ] {
            assert!(!is_recording(name), "{name}");
        }
    }

    #[test]
    fn names_are_listed_as_a_sentence() {
        let files = |n: &[&str]| n.iter().map(PathBuf::from).collect::<Vec<_>>();
        assert_eq!(names(&files(&["d/run.mcap"])), "run.mcap");
        assert_eq!(
            names(&files(&["config.toml", "d/run.mcap", "run.2.mcap"])),
            "config.toml, run.mcap and run.2.mcap"
        );
    }
}
