//! The study file, its cells, and where each cell is on disk.

use std::collections::{BTreeSet, HashMap, HashSet};
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sqt_common::{config_changes, ConfigError, PhysicsEngine, RunConfig, RESUMABLE_FIELDS};
use sqt_envs::gym::GymOptions;
use sqt_envs::make_run_env;

use crate::cli::SlurmSettings;
use crate::run_dir::{CONFIG_FILE, SUMMARY_FILE};
use crate::summary::RunSummary;

use super::field_lines::FieldLines;

/// The study file as the sweep keeps it in the study directory.
pub const STUDY_FILE: &str = "study.toml";

/// libtorch threads per run when the study's base does not say: with several runs at once,
/// more than one thread each oversubscribes the cores and libtorch's busy-waiting OpenMP
/// threads spin against each other.
const DEFAULT_TORCH_THREADS: usize = 1;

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
    /// How `sqt sweep --slurm` submits the cells (free to change between submissions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slurm: Option<SlurmSettings>,
    /// Where the file gives each field, for the cells' errors.
    #[serde(skip)]
    lines: FieldLines,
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
        Self::parse(&text, path)
    }

    /// Parses and checks a study file's text, read from `path` (named in errors, and its
    /// stem the study's name where the file gives none).
    ///
    /// # Errors
    /// As [`StudyFile::from_file`], but for reading the file.
    pub(crate) fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut study: StudyFile =
            toml::from_str(text).with_context(|| format!("study file {}", path.display()))?;
        if study.name.is_none() {
            study.name = path.file_stem().map(|s| s.to_string_lossy().into_owned());
        }
        study.lines = FieldLines::of(text, path);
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
    /// A field that is no config field, a value of the wrong type or out of range, an env that
    /// cannot be built on the cell's physics engine (the cell is named), two grids that define
    /// one cell differently.
    pub fn cells(&self) -> Result<Vec<Cell>> {
        let dir = self.dir();
        let base = self.base_table();
        let mut cells: Vec<Cell> = Vec::new();
        let mut seen: HashMap<String, String> = HashMap::new();
        let mut usable_envs: HashSet<(String, PhysicsEngine, GymOptions)> = HashSet::new();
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
                // The cell, and where the study file gives the field at fault.
                let taken = value_indexes(grid, &combo);
                let cell = |field: Option<&str>| {
                    let at = field.map_or_else(String::new, |f| self.lines.locate(g, &taken, f));
                    format!("grid {}, cell {}{at}", g + 1, describe(&combo))
                };
                let config = config_of(table)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", cell(e.field.as_deref())))?;
                config.validate().map_err(|e| {
                    let field = invalid_field(&e);
                    anyhow::Error::new(e).context(cell(field))
                })?;
                // The task is built here, before any cell runs: a misspelt env or one its
                // physics engine lacks failed only when its cell started, after the good ones.
                if usable_envs.insert((config.env.clone(), config.physics, GymOptions::of(&config)))
                {
                    make_run_env(&config).with_context(|| cell(Some("env")))?;
                }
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
    pub(crate) fn runs_at_once(&self, cells: &[Cell]) -> usize {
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
            config_of(s.base_table()).map_err(|e| anyhow::anyhow!("[base]: {e}"))
        };
        for c in config_changes(&as_config(saved)?, &as_config(self)?) {
            if !c.is_resumable() {
                changes.push(format!("[base] {c}"));
            }
        }
        // `dir` may differ: the saved copy was found in this file's `dir`, so the study was
        // moved there (and its saved copy then names the new place).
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

/// Why a cell's table of fields is no config.
#[derive(Debug)]
struct CellConfigError {
    /// The field whose value does not read (or that is no config field), if the error is
    /// about one.
    field: Option<String>,
    /// What is wrong.
    message: String,
}

impl std::fmt::Display for CellConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.field {
            Some(field) => write!(f, "`{field}`: {}", self.message),
            None => f.write_str(&self.message),
        }
    }
}

/// The config a cell's table of fields gives. Read from the table itself, not from TOML text
/// made of it, so an error names the field and its value rather than a line of text the user
/// never wrote.
fn config_of(table: toml::Table) -> Result<RunConfig, CellConfigError> {
    serde_path_to_error::deserialize(table).map_err(|e| {
        let field = e.path().to_string();
        CellConfigError {
            field: (field != ".").then_some(field),
            message: e.into_inner().message().trim_end().to_owned(),
        }
    })
}

/// The field a failed check is about.
fn invalid_field(e: &ConfigError) -> Option<&'static str> {
    match e {
        ConfigError::Invalid { field, .. } => Some(field),
        ConfigError::BatchLargerThanReplay { .. } => Some("batch_size"),
        _ => None,
    }
}

/// Each of the cell's axes with the index of the value it takes in the axis's list.
fn value_indexes<'a>(
    grid: &toml::Table,
    combo: &[(&'a String, &toml::Value)],
) -> Vec<(&'a str, usize)> {
    combo
        .iter()
        .filter_map(|(field, value)| {
            let values = grid.get(field.as_str())?.as_array()?;
            let index = values.iter().position(|v| std::ptr::eq(v, *value))?;
            Some((field.as_str(), index))
        })
        .collect()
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
    let done = RunSummary::read(&summary)?.finished(cell.config.steps);
    Ok(if done {
        CellState::Finished
    } else {
        CellState::Started
    })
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
        // A value of the wrong type is named by field, with no line of TOML the study file
        // does not have.
        let s = study("[base]\ntau = \"fast\"\n[[grid]]\nseed = [0]\n");
        let e = format!("{:#}", s.cells().unwrap_err());
        assert!(e.contains("tau") && e.contains("fast"), "{e}");
        assert!(!e.contains("line"), "{e}");
        // Read from its file, a cell's error also gives the line of the value at fault: the
        // `[base]` field's, or the grid value the cell takes.
        let file = Path::new("s.toml");
        let cases = [
            (
                "[base]\nsteps = 300\ntau = \"fast\"\n[[grid]]\nseed = [0]\n",
                "cell seed=0 (s.toml line 3): `tau`",
            ),
            (
                "[[grid]]\nseed = [0]\nhidden_dim = [\n  64,\n  0,\n]\n",
                "cell seed=0,hidden_dim=0 (s.toml line 5): config field `hidden_dim` = 0",
            ),
            (
                "[[grid]]\nseed = [0]\n\n[[grid]]\nseed = [1]\nnot_a_field = [1]\n",
                "grid 2, cell seed=1,not_a_field=1 (s.toml line 6): `not_a_field`: unknown field",
            ),
        ];
        for (text, needle) in cases {
            let s = StudyFile::parse(text, file).unwrap();
            let e = format!("{:#}", s.cells().unwrap_err());
            assert!(e.contains(needle), "{e}");
        }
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
        // A finished run's summary from the committed study, edited.
        let template = RunSummary::read(
            &Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("experiments/td7-vs-sqt-td7-mujoco/hopper/td7/s0")
                .join(SUMMARY_FILE),
        )
        .unwrap();
        let summary = |steps: u64, signal: bool| {
            RunSummary {
                env_steps: steps,
                stopped_by_signal: signal,
                stopped_early: false,
                ..template.clone()
            }
            .write(&tmp.join(SUMMARY_FILE))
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
