//! `sqt table DIR...`: compare finished runs. Each DIR is a run directory or a folder searched
//! recursively for them (a study's `studies/<study>/<env>/<cell>/s<seed>/`). Runs are grouped
//! into cells (env × algo × every config field that differs between runs of the same env and
//! algo, see [`NOT_AXES`]); the table gives per cell the mean ± sample std over runs of the best
//! and the final evaluation return (and at `--at` budgets), across envs the interquartile mean
//! of normalised scores with a stratified-bootstrap CI, and the probability of improvement of
//! every pair of cells; `--target-return` adds how many runs reached a return and when,
//! `--metric q_bias` tabulates the overestimation probe instead. Markdown by default, `--csv`
//! one row per run, `--json` the whole table. The statistics are in [`crate::stats`];
//! `docs/statistics.md` describes the methods.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde::Serialize;
use serde_json::Value;
use sqt_common::{RunConfig, RESUMABLE_FIELDS};

use crate::cli::{Metric, TableArgs};
use crate::run_dir::{CONFIG_FILE, SUMMARY_FILE};
use crate::stats;

/// Config fields that never split runs into separate cells: they decide how a run is executed,
/// saved or stopped, not what it learns. Besides these, `seed` (the runs of a cell are its
/// seeds) and every field of [`RESUMABLE_FIELDS`] except `steps` (which may change on resume)
/// are ignored; see [`is_axis`]. Every other field that differs between two runs of the same env
/// and algo puts them in different cells.
///
/// - `single_process`, `actors`, `envs_per_actor`, `max_actor_restarts`: process layout and
///   supervision (the rate limiter holds the updates per env step either way);
/// - `transitions_per_batch`, `policy_every`: transport batching and weight broadcasts;
/// - `torch_threads`, `torch_interop_threads`, `device`: where and on how many threads the
///   same arithmetic runs.
///
/// Kept as axes, among others: `sync` (one update per step exactly against ±`rate_tolerance`),
/// `precision` (bf16 products change the arithmetic), `eval_every` and `eval_episodes` (they
/// change the measure: more evaluations give a higher best).
pub const OPERATIONAL_FIELDS: &[&str] = &[
    "single_process",
    "actors",
    "envs_per_actor",
    "max_actor_restarts",
    "transitions_per_batch",
    "policy_every",
    "torch_threads",
    "torch_interop_threads",
    "device",
];

/// Whether a config field splits runs into cells: not `seed`, not a [`RESUMABLE_FIELDS`] entry
/// other than `steps`, not one of [`OPERATIONAL_FIELDS`], and not `env` or `algo` (which are
/// the cell's own coordinates).
pub fn is_axis(field: &str) -> bool {
    !(matches!(field, "seed" | "env" | "algo")
        || (RESUMABLE_FIELDS.contains(&field) && field != "steps")
        || OPERATIONAL_FIELDS.contains(&field))
}

/// Every config field that does not split cells (`seed`, `env`, `algo` aside), for messages.
pub const NOT_AXES: &str =
    "seed, the resumable fields but steps, and the operational fields (OPERATIONAL_FIELDS)";

/// Random-policy and reference returns of one task: a score is normalised as
/// `(return − random) / (reference − random)`, so 0 is a random policy and 1 the reference.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TaskReference {
    /// The task.
    pub env: String,
    /// Mean return of the uniform random policy.
    pub random: f64,
    /// Where `random` comes from.
    pub random_source: String,
    /// Reference return.
    pub reference: f64,
    /// Where `reference` comes from.
    pub reference_source: String,
}

/// The default (random, reference) returns of sqt's tasks. Random-policy returns:
/// `sqt env-check --env NAME --policy random --seed 0 --episodes N`, run on this code (the
/// locomotion figures are the table of docs/calibration.md; pendulum −1216.4 ± 292.5 and
/// inverted-pendulum 5.03 ± 2.96 over 100 episodes; ant's mean moves with the seed, −38 at
/// seed 1000). Reference returns:
/// - MuJoCo locomotion: TD7 at 1M env steps, TD7 paper (Fujimoto et al. 2023, "For SALE",
///   arXiv 2306.02451) Table 1, on Gym MuJoCo v4: as given in `reference/algorithms.md` §6.2
///   (there marked "recalled, not verified") and as the `seungju-k1m/sac-td3-td7` README quotes
///   the paper ("TD7(Paper)" column); not checked against the PDF itself;
/// - swimmer: neither paper has it; TD7 on Swimmer-v2 at 1M steps from the SQT raw-results
///   archive (mean of 5 seeds' final evaluations, `reference/algorithms.md` §6.3);
/// - inverted-pendulum: 1000, the maximum (1 per step for 1000 steps), which TD3 reaches (TD3
///   paper Table 1);
/// - pendulum: −150, the task's known best (TD3/SAC on Gymnasium Pendulum-v1 reach about
///   −140 to −150 over 200 steps).
pub fn default_references() -> Vec<TaskReference> {
    // (env, random, episodes of the env-check, reference, reference source)
    const TD7: &str = "TD7 paper Table 1, TD7 at 1M steps";
    let rows: [(&str, f64, u32, f64, &str); 8] = [
        (
            "pendulum",
            -1_216.4,
            100,
            -150.0,
            "the task's known best, about −150",
        ),
        (
            "inverted-pendulum",
            5.03,
            100,
            1_000.0,
            "the maximum, reached by TD3 (TD3 paper Table 1)",
        ),
        ("hopper", 17.3, 1000, 3_512.0, TD7),
        ("walker2d", 0.25, 1000, 6_097.0, TD7),
        ("half-cheetah", -310.0, 200, 17_434.0, TD7),
        (
            "swimmer",
            -0.06,
            300,
            127.7,
            "SQT raw results, TD7 on Swimmer-v2 at 1M steps; neither paper has swimmer",
        ),
        ("ant", -60.0, 200, 8_509.0, TD7),
        ("humanoid", 109.4, 1000, 7_429.0, TD7),
    ];
    rows.iter()
        .map(
            |&(env, random, episodes, reference, source)| TaskReference {
                env: env.to_owned(),
                random,
                random_source: format!("sqt env-check, {episodes} episodes"),
                reference,
                reference_source: source.to_owned(),
            },
        )
        .collect()
}

/// Parses `--reference ENV=RANDOM:REF`.
fn parse_reference(text: &str) -> Result<TaskReference> {
    let bad = || anyhow!("--reference {text}: expected ENV=RANDOM:REF, e.g. hopper=17.3:3512");
    let (env, numbers) = text.rsplit_once('=').ok_or_else(bad)?;
    let (random, reference) = numbers.split_once(':').ok_or_else(bad)?;
    let (random, reference): (f64, f64) = (
        random.trim().parse().map_err(|_| bad())?,
        reference.trim().parse().map_err(|_| bad())?,
    );
    if env.is_empty() || !random.is_finite() || !reference.is_finite() || random == reference {
        bail!("--reference {text}: needs an env name and two different finite returns");
    }
    Ok(TaskReference {
        env: env.to_owned(),
        random,
        random_source: "--reference".to_owned(),
        reference,
        reference_source: "--reference".to_owned(),
    })
}

// ---------------------------------------------------------------------------------------------
// Runs
// ---------------------------------------------------------------------------------------------

/// One evaluation of a run, from `summary.json` or a recording's `/evaluations`.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    /// Env steps when it was taken.
    pub env_steps: u64,
    /// Its nominal step: a free-running run evaluates a few steps after each multiple of
    /// `eval_every` (the steps of the batch in flight); an evaluation within `eval_every / 10`
    /// past a multiple counts as taken at the multiple. Budgets (`--at`) and curves use it.
    pub at: u64,
    /// Mean return over its episodes.
    pub mean: f64,
    /// Learner wall-clock seconds since the run began, across resumes (newer runs).
    pub wall_s: Option<f64>,
    /// The overestimation probe: the critic's estimate of the evaluated policy's value.
    pub q_estimate: Option<f64>,
    /// The discounted return actually obtained from the probe states.
    pub mc_return: Option<f64>,
    /// `q_estimate − mc_return`.
    pub q_bias: Option<f64>,
    /// `q_bias / mean |mc_return|`.
    pub q_bias_relative: Option<f64>,
    /// Probe states used.
    pub probe_states: Option<u64>,
}

/// The nominal step of an evaluation at `env_steps` (see [`Evaluation::at`]).
pub fn nominal_step(env_steps: u64, eval_every: u64) -> u64 {
    let every = eval_every.max(1);
    let floor = env_steps / every * every;
    if env_steps - floor <= every / 10 {
        floor
    } else {
        env_steps
    }
}

impl Evaluation {
    /// Reads one evaluation object; `from` names the file in errors.
    ///
    /// # Errors
    /// `env_steps` or `mean` missing or of the wrong type, or an optional key present with a
    /// value that is neither null nor a number.
    pub fn from_json(e: &Value, index: usize, eval_every: u64, from: &Path) -> Result<Evaluation> {
        let env_steps = e["env_steps"].as_u64().ok_or_else(|| {
            anyhow!(
                "{}: evaluations[{index}].env_steps is missing or not a whole number",
                from.display()
            )
        })?;
        let mean = e["mean"].as_f64().ok_or_else(|| {
            anyhow!(
                "{}: evaluations[{index}].mean is missing or not a number",
                from.display()
            )
        })?;
        let optional = |key: &str| -> Result<Option<f64>> {
            match &e[key] {
                Value::Null => Ok(None),
                v => v.as_f64().map(Some).ok_or_else(|| {
                    anyhow!(
                        "{}: evaluations[{index}].{key} is {v}, not a number",
                        from.display()
                    )
                }),
            }
        };
        Ok(Evaluation {
            env_steps,
            at: nominal_step(env_steps, eval_every),
            mean,
            wall_s: optional("wall_s")?,
            q_estimate: optional("q_estimate")?,
            mc_return: optional("mc_return")?,
            q_bias: optional("q_bias")?,
            q_bias_relative: optional("q_bias_relative")?,
            probe_states: optional("probe_states")?.map(|v| v as u64),
        })
    }
}

/// A run directory's config and, if it has one, its summary.
#[derive(Clone, Debug)]
pub struct Run {
    /// The directory.
    pub dir: PathBuf,
    /// Its `config.toml`.
    pub config: RunConfig,
    /// Its cell label (algo plus the splitting fields), set by [`label_cells`].
    pub cell: String,
    /// Env steps at the end (from `summary.json`).
    pub env_steps: u64,
    /// Evaluations in env-step order.
    pub evaluations: Vec<Evaluation>,
}

/// What [`find_run_dirs`] and [`load_runs`] found.
#[derive(Debug, Default)]
pub struct Found {
    /// Finished runs.
    pub runs: Vec<Run>,
    /// Run directories left out: no `summary.json` yet, stopped by a signal (to be resumed),
    /// or without evaluations.
    pub unfinished: Vec<PathBuf>,
}

/// Every run directory (a folder holding `config.toml`) that `dirs` name or hold, in path
/// order, each once. A run directory is not searched further.
///
/// # Errors
/// A DIR that does not exist, is not a directory, or holds no run directory.
pub fn find_run_dirs(dirs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    fn walk(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
        if dir.join(CONFIG_FILE).is_file() {
            out.push(dir.to_path_buf());
            return Ok(());
        }
        if depth == 0 {
            return Ok(());
        }
        let mut subdirs: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        subdirs.sort();
        for sub in subdirs {
            walk(&sub, depth - 1, out)?;
        }
        Ok(())
    }
    let mut out = vec![];
    for dir in dirs {
        if !dir.exists() {
            bail!("{} does not exist", dir.display());
        }
        if !dir.is_dir() {
            bail!("{} is not a directory", dir.display());
        }
        let before = out.len();
        walk(dir, 16, &mut out)?;
        if out.len() == before {
            bail!(
                "{} is not an sqt run directory (no {CONFIG_FILE}) and holds none",
                dir.display()
            );
        }
    }
    let mut seen = BTreeSet::new();
    out.retain(|p| seen.insert(p.canonicalize().unwrap_or_else(|_| p.clone())));
    Ok(out)
}

/// Reads a run directory's config.
///
/// # Errors
/// A missing or invalid `config.toml`.
pub fn read_config(dir: &Path) -> Result<RunConfig> {
    RunConfig::from_toml_file(&dir.join(CONFIG_FILE))
        .with_context(|| format!("{} is not an sqt run directory", dir.display()))
}

/// A finished run's summary: `None` if the run has no `summary.json`, stopped by a signal, or
/// has no evaluation.
///
/// # Errors
/// A `summary.json` that is not JSON or lacks `env_steps` or `evaluations`, or an evaluation in
/// it that is malformed; the message names the file and the key.
pub fn read_summary(dir: &Path, config: &RunConfig) -> Result<Option<(u64, Vec<Evaluation>)>> {
    let path = dir.join(SUMMARY_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let s: Value = serde_json::from_str(&text)
        .with_context(|| format!("{} is not valid JSON", path.display()))?;
    if !s.is_object() {
        bail!("{}: expected a JSON object", path.display());
    }
    if s["stopped_by_signal"].as_bool() == Some(true) {
        return Ok(None);
    }
    let env_steps = s["env_steps"].as_u64().ok_or_else(|| {
        anyhow!(
            "{}: env_steps is missing or not a whole number",
            path.display()
        )
    })?;
    let list = s["evaluations"]
        .as_array()
        .ok_or_else(|| anyhow!("{}: evaluations is missing or not an array", path.display()))?;
    let mut evaluations = list
        .iter()
        .enumerate()
        .map(|(i, e)| Evaluation::from_json(e, i, config.eval_every, &path))
        .collect::<Result<Vec<_>>>()?;
    evaluations.sort_by_key(|e| e.env_steps);
    if evaluations.is_empty() {
        return Ok(None);
    }
    Ok(Some((env_steps, evaluations)))
}

/// Loads the runs of `dirs` ([`find_run_dirs`]) that have finished, labelled with their cells.
///
/// # Errors
/// See [`find_run_dirs`], [`read_config`], [`read_summary`]; no finished run at all.
pub fn load_runs(dirs: &[PathBuf]) -> Result<(Found, Vec<String>)> {
    let mut found = Found::default();
    for dir in find_run_dirs(dirs)? {
        let config = read_config(&dir)?;
        match read_summary(&dir, &config)? {
            Some((env_steps, evaluations)) => found.runs.push(Run {
                dir,
                config,
                cell: String::new(),
                env_steps,
                evaluations,
            }),
            None => found.unfinished.push(dir),
        }
    }
    if found.runs.is_empty() {
        bail!(
            "none of the {} run directories found has finished (no {SUMMARY_FILE} with an \
             evaluation): {}",
            found.unfinished.len(),
            list_paths(&found.unfinished)
        );
    }
    let configs: Vec<&RunConfig> = found.runs.iter().map(|r| &r.config).collect();
    let (labels, notes) = label_cells(&configs);
    for (run, label) in found.runs.iter_mut().zip(labels) {
        run.cell = label;
    }
    Ok((found, notes))
}

/// Up to five paths, then a count.
pub fn list_paths(paths: &[PathBuf]) -> String {
    let mut text = paths
        .iter()
        .take(5)
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(", ");
    if paths.len() > 5 {
        let _ = write!(text, " and {} more", paths.len() - 5);
    }
    text
}

/// A config field's value as a label: strings unquoted, `unset` for an absent option.
fn show_value(v: Option<&toml::Value>) -> String {
    match v {
        None => "unset".to_owned(),
        Some(toml::Value::String(s)) => s.clone(),
        Some(v) => v.to_string(),
    }
}

/// The cell label of each config, and a note per algo whose runs were split.
///
/// An algo's splitting fields are the axis fields ([`is_axis`]) whose value differs between two
/// of its runs on the same env; every run of that algo, on every env, is labelled
/// `algo,field=value,...` with those fields in name order, so the same variant has the same
/// label on every env. Fields that differ only between envs (a per-env `steps`) do not split.
pub fn label_cells(configs: &[&RunConfig]) -> (Vec<String>, Vec<String>) {
    let tables: Vec<toml::Table> = configs
        .iter()
        .map(|c| toml::Table::try_from(*c).expect("RunConfig serialises to a TOML table"))
        .collect();
    // algo -> field -> envs where it differs.
    let mut splits: BTreeMap<String, BTreeMap<String, BTreeSet<String>>> = BTreeMap::new();
    let mut by_env_algo: BTreeMap<(String, String), Vec<usize>> = BTreeMap::new();
    for (i, c) in configs.iter().enumerate() {
        by_env_algo
            .entry((c.env.clone(), c.algo.name().to_owned()))
            .or_default()
            .push(i);
    }
    for ((env, algo), members) in &by_env_algo {
        let fields: BTreeSet<&String> = members.iter().flat_map(|&i| tables[i].keys()).collect();
        for field in fields.into_iter().filter(|f| is_axis(f)) {
            let first = tables[members[0]].get(field);
            if members.iter().any(|&i| tables[i].get(field) != first) {
                splits
                    .entry(algo.clone())
                    .or_default()
                    .entry(field.clone())
                    .or_default()
                    .insert(env.clone());
            }
        }
    }
    let labels = configs
        .iter()
        .zip(&tables)
        .map(|(c, t)| {
            let mut label = c.algo.name().to_owned();
            for field in splits.get(c.algo.name()).into_iter().flat_map(|f| f.keys()) {
                let _ = write!(label, ",{field}={}", show_value(t.get(field)));
            }
            label
        })
        .collect();
    let notes = splits
        .iter()
        .map(|(algo, fields)| {
            format!(
                "not pooled: runs of {algo} differ in {}, so each value is a cell of its own",
                fields
                    .iter()
                    .map(|(f, envs)| format!(
                        "{f} (on {})",
                        envs.iter().cloned().collect::<Vec<_>>().join(", ")
                    ))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })
        .collect();
    (labels, notes)
}

// ---------------------------------------------------------------------------------------------
// Measures
// ---------------------------------------------------------------------------------------------

/// A number taken from each run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Measure {
    /// The best evaluation return of the run (the paper's measure).
    Best,
    /// The last evaluation return.
    Final,
    /// The best evaluation up to the budget (nominal step ≤ B); runs that did not reach B have
    /// none.
    BestAt(u64),
    /// The last evaluation at or before the budget.
    FinalAt(u64),
}

/// `50k`, `1M`, `1.5M`, or the number.
pub fn short_steps(steps: u64) -> String {
    if steps >= 1_000_000 && steps.is_multiple_of(100_000) {
        let m = steps as f64 / 1e6;
        format!("{}M", trim_float(m))
    } else if steps >= 1_000 && steps.is_multiple_of(1_000) {
        format!("{}k", steps / 1000)
    } else {
        steps.to_string()
    }
}

fn trim_float(v: f64) -> String {
    let s = format!("{v:.1}");
    s.strip_suffix(".0").map(str::to_owned).unwrap_or(s)
}

impl Measure {
    /// Markdown name: `best`, `final`, `best@50k`.
    pub fn name(self) -> String {
        match self {
            Measure::Best => "best".into(),
            Measure::Final => "final".into(),
            Measure::BestAt(b) => format!("best@{}", short_steps(b)),
            Measure::FinalAt(b) => format!("final@{}", short_steps(b)),
        }
    }

    /// CSV and JSON key: `best`, `final`, `best_at_50000`.
    pub fn key(self) -> String {
        match self {
            Measure::Best => "best".into(),
            Measure::Final => "final".into(),
            Measure::BestAt(b) => format!("best_at_{b}"),
            Measure::FinalAt(b) => format!("final_at_{b}"),
        }
    }

    /// The measure of one run, if it has one.
    pub fn of(self, run: &Run) -> Option<f64> {
        let best = |e: &mut dyn Iterator<Item = &Evaluation>| e.map(|e| e.mean).reduce(f64::max);
        match self {
            Measure::Best => best(&mut run.evaluations.iter()),
            Measure::Final => run.evaluations.last().map(|e| e.mean),
            Measure::BestAt(b) => reached(run, b).then(|| best(&mut up_to(run, b)))?,
            Measure::FinalAt(b) => reached(run, b)
                .then(|| up_to(run, b).last().map(|e| e.mean))
                .flatten(),
        }
    }
}

/// Whether the run got to `budget` env steps.
pub fn reached(run: &Run, budget: u64) -> bool {
    let last = run.evaluations.last().map_or(0, |e| e.at);
    run.env_steps.max(last) >= budget
}

fn up_to(run: &Run, budget: u64) -> impl Iterator<Item = &Evaluation> {
    run.evaluations.iter().filter(move |e| e.at <= budget)
}

fn measures(budgets: &[u64]) -> Vec<Measure> {
    let mut m = vec![Measure::Best, Measure::Final];
    for &b in budgets {
        m.push(Measure::BestAt(b));
        m.push(Measure::FinalAt(b));
    }
    m
}

/// The first evaluation whose mean reached `target`.
fn first_reaching(run: &Run, target: f64) -> Option<&Evaluation> {
    run.evaluations.iter().find(|e| e.mean >= target)
}

/// Probe figures of one run.
#[derive(Clone, Debug, Default)]
struct Probe {
    /// The last evaluation with a `q_bias`.
    last: Option<Evaluation>,
    /// The mean of `q_bias` over the evaluations that have one.
    mean_q_bias: Option<f64>,
    /// The mean of `q_bias_relative` over the evaluations that have one.
    mean_q_bias_relative: Option<f64>,
}

fn probe(run: &Run) -> Probe {
    let with: Vec<&Evaluation> = run
        .evaluations
        .iter()
        .filter(|e| e.q_bias.is_some())
        .collect();
    let avg = |f: fn(&Evaluation) -> Option<f64>| {
        let v: Vec<f64> = with.iter().filter_map(|e| f(e)).collect();
        (!v.is_empty()).then(|| stats::mean(&v))
    };
    Probe {
        last: with.last().map(|e| (*e).clone()),
        mean_q_bias: avg(|e| e.q_bias),
        mean_q_bias_relative: avg(|e| e.q_bias_relative),
    }
}

/// The last probe at or before `budget`, for runs that reached it.
fn probe_at(run: &Run, budget: u64) -> Option<(f64, Option<f64>)> {
    if !reached(run, budget) {
        return None;
    }
    up_to(run, budget)
        .filter_map(|e| e.q_bias.map(|q| (q, e.q_bias_relative)))
        .last()
}

// ---------------------------------------------------------------------------------------------
// The report
// ---------------------------------------------------------------------------------------------

/// Mean ± sample std over `n` values (NaN where undefined; JSON null).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Stat {
    /// Values.
    pub n: usize,
    /// Their mean.
    pub mean: f64,
    /// Their sample std (n − 1).
    pub std: f64,
}

impl Stat {
    fn of(values: &[f64]) -> Stat {
        Stat {
            n: values.len(),
            mean: stats::mean(values),
            std: stats::sample_std(values),
        }
    }
}

/// One measure of one cell.
#[derive(Clone, Debug, Serialize)]
struct MeasureStat {
    measure: String,
    #[serde(flatten)]
    stat: Stat,
}

/// `--target-return` of one cell.
#[derive(Clone, Debug, Serialize)]
struct TargetStat {
    reached: usize,
    runs: usize,
    median_env_steps: f64,
    median_wall_s: f64,
    runs_with_wall_s: usize,
}

/// `--metric q_bias` of one cell.
#[derive(Clone, Debug, Serialize)]
struct QBiasStat {
    runs_with_probe: usize,
    final_q_bias: Stat,
    final_q_bias_relative: Stat,
    mean_q_bias: Stat,
    mean_q_bias_relative: Stat,
    at: Vec<QBiasAt>,
}

#[derive(Clone, Debug, Serialize)]
struct QBiasAt {
    env_steps: u64,
    q_bias: Stat,
    q_bias_relative: Stat,
}

#[derive(Clone, Debug, Serialize)]
struct CellReport {
    env: String,
    cell: String,
    runs: usize,
    seeds: Vec<u64>,
    measures: Vec<MeasureStat>,
    #[serde(skip_serializing_if = "Option::is_none")]
    target: Option<TargetStat>,
    #[serde(skip_serializing_if = "Option::is_none")]
    q_bias: Option<QBiasStat>,
}

#[derive(Clone, Debug, Serialize)]
struct IqmValue {
    measure: String,
    runs: usize,
    iqm: f64,
    ci_low: f64,
    ci_high: f64,
}

#[derive(Clone, Debug, Serialize)]
struct IqmRow {
    cell: String,
    envs: Vec<String>,
    values: Vec<IqmValue>,
}

#[derive(Clone, Debug, Serialize)]
struct PairValue {
    measure: String,
    envs: usize,
    p: f64,
    ci_low: f64,
    ci_high: f64,
    per_env: BTreeMap<String, f64>,
}

#[derive(Clone, Debug, Serialize)]
struct PairRow {
    a: String,
    b: String,
    values: Vec<PairValue>,
}

#[derive(Clone, Debug, Serialize)]
struct Report {
    runs: usize,
    left_out: Vec<PathBuf>,
    notes: Vec<String>,
    metric: &'static str,
    measures: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    target_return: Option<f64>,
    cells: Vec<CellReport>,
    resamples: usize,
    bootstrap_seed: u64,
    normalisation: Vec<TaskReference>,
    not_normalised: Vec<String>,
    iqm: Vec<IqmRow>,
    probability_of_improvement: Vec<PairRow>,
}

/// Runs `sqt table`.
///
/// # Errors
/// See [`load_runs`]; a bad `--reference`; the output file cannot be written.
pub fn table(args: &TableArgs) -> Result<()> {
    let mut references = default_references();
    for text in &args.references {
        let r = parse_reference(text)?;
        references.retain(|d| d.env != r.env);
        references.push(r);
    }
    if args.resamples == 0 {
        bail!("--resamples must be at least 1");
    }
    let mut budgets = args.at.clone();
    budgets.sort_unstable();
    budgets.dedup();
    let (found, notes) = load_runs(&args.runs)?;
    let report = build_report(
        &found,
        notes,
        &budgets,
        args.target_return,
        args.metric,
        &references,
        args.resamples,
        args.seed_bootstrap,
    );
    let text = if args.csv {
        for note in report_lines(&report) {
            eprintln!("{note}");
        }
        csv(&found.runs, &budgets, args.target_return)
    } else if args.json {
        for note in report_lines(&report) {
            eprintln!("{note}");
        }
        serde_json::to_string_pretty(&report)? + "\n"
    } else {
        markdown(&report, &budgets)
    };
    match &args.output {
        Some(path) => {
            std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?
        }
        None => print!("{text}"),
    }
    Ok(())
}

/// The lines above the tables: runs left out, cells split.
fn report_lines(report: &Report) -> Vec<String> {
    let mut lines = vec![];
    if !report.left_out.is_empty() {
        lines.push(format!(
            "left out {} unfinished run{} (no {SUMMARY_FILE} with an evaluation, or stopped by \
             a signal): {}",
            report.left_out.len(),
            plural(report.left_out.len()),
            list_paths(&report.left_out)
        ));
    }
    lines.extend(report.notes.iter().cloned());
    lines
}

fn plural(n: usize) -> &'static str {
    if n == 1 {
        ""
    } else {
        "s"
    }
}

/// The bootstrap's settings.
#[derive(Clone, Copy, Debug)]
struct Bootstrap {
    resamples: usize,
    seed: u64,
}

impl Bootstrap {
    /// The 95 % interval of `statistic` over `strata`; NaN ends without data.
    fn ci<F: FnMut(&[Vec<f64>]) -> f64>(
        self,
        strata: &[Vec<f64>],
        statistic: F,
    ) -> stats::Interval {
        if strata.iter().all(Vec::is_empty) {
            return stats::Interval {
                lo: f64::NAN,
                hi: f64::NAN,
            };
        }
        let refs: Vec<&[f64]> = strata.iter().map(Vec::as_slice).collect();
        stats::bootstrap_ci(&refs, self.resamples, self.seed, statistic)
    }
}

/// The measure `m` of every run of cell `label` on `env`.
fn scores(runs: &[Run], label: &str, env: &str, m: Measure) -> Vec<f64> {
    runs.iter()
        .filter(|r| r.cell == label && r.config.env == env)
        .filter_map(|r| m.of(r))
        .collect()
}

#[allow(clippy::too_many_arguments)]
fn build_report(
    found: &Found,
    mut notes: Vec<String>,
    budgets: &[u64],
    target: Option<f64>,
    metric: Metric,
    references: &[TaskReference],
    resamples: usize,
    seed: u64,
) -> Report {
    let measures = measures(budgets);
    let boot = Bootstrap { resamples, seed };
    // (env, cell) -> runs.
    let mut cells: BTreeMap<(String, String), Vec<&Run>> = BTreeMap::new();
    for run in &found.runs {
        cells
            .entry((run.config.env.clone(), run.cell.clone()))
            .or_default()
            .push(run);
    }
    let cell_reports = cells
        .iter()
        .map(|((env, cell), runs)| {
            let mut seeds: Vec<u64> = runs.iter().map(|r| r.config.seed).collect();
            seeds.sort_unstable();
            if seeds.windows(2).any(|w| w[0] == w[1]) {
                notes.push(format!(
                    "warning: two runs of {env} {cell} have the same seed (seeds {seeds:?})"
                ));
            }
            CellReport {
                env: env.clone(),
                cell: cell.clone(),
                runs: runs.len(),
                seeds,
                measures: measures
                    .iter()
                    .map(|m| MeasureStat {
                        measure: m.key(),
                        stat: Stat::of(&runs.iter().filter_map(|r| m.of(r)).collect::<Vec<_>>()),
                    })
                    .collect(),
                target: target.map(|t| target_stat(runs, t)),
                q_bias: (metric == Metric::QBias).then(|| q_bias_stat(runs, budgets)),
            }
        })
        .collect();

    let envs: BTreeSet<&str> = found.runs.iter().map(|r| r.config.env.as_str()).collect();
    let normalisation: Vec<TaskReference> = references
        .iter()
        .filter(|r| envs.contains(r.env.as_str()))
        .cloned()
        .collect();
    let not_normalised: Vec<String> = envs
        .iter()
        .filter(|e| !references.iter().any(|r| r.env == **e))
        .map(|e| e.to_string())
        .collect();
    let (iqm, pairs) = if metric == Metric::Return {
        (
            iqm_rows(&found.runs, &normalisation, &measures, boot),
            pair_rows(&found.runs, &measures, boot),
        )
    } else {
        (vec![], vec![])
    };
    Report {
        runs: found.runs.len(),
        left_out: found.unfinished.clone(),
        notes,
        metric: match metric {
            Metric::Return => "return",
            Metric::QBias => "q_bias",
        },
        measures: measures.iter().map(|m| m.key()).collect(),
        target_return: target,
        cells: cell_reports,
        resamples,
        bootstrap_seed: seed,
        normalisation,
        not_normalised,
        iqm,
        probability_of_improvement: pairs,
    }
}

/// Per cell label: the IQM of its runs' normalised scores pooled over the envs that have
/// references, with a stratified-bootstrap CI (one stratum per env).
fn iqm_rows(
    runs: &[Run],
    normalisation: &[TaskReference],
    measures: &[Measure],
    boot: Bootstrap,
) -> Vec<IqmRow> {
    let labels: BTreeSet<&str> = runs.iter().map(|r| r.cell.as_str()).collect();
    let mut rows = vec![];
    for label in labels {
        let envs: Vec<&TaskReference> = normalisation
            .iter()
            .filter(|r| {
                runs.iter()
                    .any(|x| x.cell == label && x.config.env == r.env)
            })
            .collect();
        if envs.is_empty() {
            continue;
        }
        let values = measures
            .iter()
            .map(|&m| {
                // One stratum per env: (score − random) / (reference − random).
                let strata: Vec<Vec<f64>> = envs
                    .iter()
                    .map(|r| {
                        scores(runs, label, &r.env, m)
                            .into_iter()
                            .map(|s| (s - r.random) / (r.reference - r.random))
                            .collect()
                    })
                    .collect();
                let all = strata.concat();
                let ci = boot.ci(&strata, |s| stats::iqm(&s.concat()));
                IqmValue {
                    measure: m.key(),
                    runs: all.len(),
                    iqm: stats::iqm(&all),
                    ci_low: ci.lo,
                    ci_high: ci.hi,
                }
            })
            .collect();
        rows.push(IqmRow {
            cell: label.to_owned(),
            envs: envs.iter().map(|r| r.env.clone()).collect(),
            values,
        });
    }
    rows
}

/// P(A > B) of one pair for each measure: the mean over shared envs of the per-env
/// Mann-Whitney statistic, with a stratified-bootstrap CI (A's and B's runs of each env are
/// strata of their own).
fn pair_values(
    runs: &[Run],
    a: &str,
    b: &str,
    measures: &[Measure],
    boot: Bootstrap,
) -> Vec<PairValue> {
    let envs: BTreeSet<&str> = runs.iter().map(|r| r.config.env.as_str()).collect();
    measures
        .iter()
        .map(|&m| {
            let mut per_env = BTreeMap::new();
            // [A on env 1, B on env 1, A on env 2, ...]
            let mut strata = vec![];
            for env in &envs {
                let (x, y) = (scores(runs, a, env, m), scores(runs, b, env, m));
                if !x.is_empty() && !y.is_empty() {
                    per_env.insert(env.to_string(), stats::prob_improvement(&x, &y));
                    strata.push(x);
                    strata.push(y);
                }
            }
            let ci = boot.ci(&strata, |s| {
                let per: Vec<f64> = s
                    .chunks(2)
                    .map(|p| stats::prob_improvement(&p[0], &p[1]))
                    .collect();
                stats::mean(&per)
            });
            PairValue {
                measure: m.key(),
                envs: per_env.len(),
                p: stats::mean(&per_env.values().copied().collect::<Vec<_>>()),
                ci_low: ci.lo,
                ci_high: ci.hi,
                per_env,
            }
        })
        .collect()
}

/// Every pair of cell labels that share an env, once, the better by the first measure as A.
fn pair_rows(runs: &[Run], measures: &[Measure], boot: Bootstrap) -> Vec<PairRow> {
    let labels: Vec<&str> = runs
        .iter()
        .map(|r| r.cell.as_str())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let mut rows = vec![];
    for (i, &first) in labels.iter().enumerate() {
        for &second in &labels[i + 1..] {
            let (mut a, mut b) = (first, second);
            let mut values = pair_values(runs, a, b, measures, boot);
            if values[0].p < 0.5 {
                (a, b) = (b, a);
                values = pair_values(runs, a, b, measures, boot);
            }
            if values.iter().any(|v| v.envs > 0) {
                rows.push(PairRow {
                    a: a.to_owned(),
                    b: b.to_owned(),
                    values,
                });
            }
        }
    }
    rows
}

fn target_stat(runs: &[&Run], target: f64) -> TargetStat {
    let hits: Vec<&Evaluation> = runs
        .iter()
        .filter_map(|r| first_reaching(r, target))
        .collect();
    let steps: Vec<f64> = hits.iter().map(|e| e.env_steps as f64).collect();
    let walls: Vec<f64> = hits.iter().filter_map(|e| e.wall_s).collect();
    TargetStat {
        reached: hits.len(),
        runs: runs.len(),
        median_env_steps: stats::median(&steps),
        median_wall_s: stats::median(&walls),
        runs_with_wall_s: walls.len(),
    }
}

fn q_bias_stat(runs: &[&Run], budgets: &[u64]) -> QBiasStat {
    let probes: Vec<Probe> = runs.iter().map(|r| probe(r)).collect();
    let collect = |f: &dyn Fn(&Probe) -> Option<f64>| -> Stat {
        Stat::of(&probes.iter().filter_map(f).collect::<Vec<_>>())
    };
    QBiasStat {
        runs_with_probe: probes.iter().filter(|p| p.last.is_some()).count(),
        final_q_bias: collect(&|p| p.last.as_ref().and_then(|l| l.q_bias)),
        final_q_bias_relative: collect(&|p| p.last.as_ref().and_then(|l| l.q_bias_relative)),
        mean_q_bias: collect(&|p| p.mean_q_bias),
        mean_q_bias_relative: collect(&|p| p.mean_q_bias_relative),
        at: budgets
            .iter()
            .map(|&b| {
                let at: Vec<(f64, Option<f64>)> =
                    runs.iter().filter_map(|r| probe_at(r, b)).collect();
                QBiasAt {
                    env_steps: b,
                    q_bias: Stat::of(&at.iter().map(|a| a.0).collect::<Vec<_>>()),
                    q_bias_relative: Stat::of(&at.iter().filter_map(|a| a.1).collect::<Vec<_>>()),
                }
            })
            .collect(),
    }
}

// ---------------------------------------------------------------------------------------------
// Output
// ---------------------------------------------------------------------------------------------

/// `1,234.5` with `decimals` places; `—` for NaN.
pub fn fmt_num(v: f64, decimals: usize) -> String {
    if !v.is_finite() {
        return "—".to_owned();
    }
    let text = format!("{:.*}", decimals, v.abs());
    let (int, frac) = text
        .split_once('.')
        .map_or((text.as_str(), ""), |(i, f)| (i, f));
    let mut grouped = String::new();
    for (i, c) in int.chars().enumerate() {
        if i > 0 && (int.len() - i) % 3 == 0 {
            grouped.push(',');
        }
        grouped.push(c);
    }
    let negative = v < 0.0 && text.chars().any(|c| c.is_ascii_digit() && c != '0');
    format!(
        "{}{grouped}{}{frac}",
        if negative { "−" } else { "" },
        if frac.is_empty() { "" } else { "." }
    )
}

/// `v` with as many decimals as it has (at most 3), grouped: `3,512`, `17.3`, `−1,226.6`.
pub fn fmt_plain(v: f64) -> String {
    let decimals = format!("{v}")
        .split_once('.')
        .map_or(0, |(_, f)| f.len().min(3));
    fmt_num(v, decimals)
}

/// `mean ± std`, the mean alone for one value, `—` for none.
fn fmt_stat(s: &Stat, decimals: usize) -> String {
    match s.n {
        0 => "—".to_owned(),
        1 => fmt_num(s.mean, decimals),
        _ => format!(
            "{} ± {}",
            fmt_num(s.mean, decimals),
            fmt_num(s.std, decimals)
        ),
    }
}

fn fmt_ci(v: f64, lo: f64, hi: f64) -> String {
    if v.is_nan() {
        return "—".to_owned();
    }
    format!("{} [{}, {}]", fmt_num(v, 3), fmt_num(lo, 3), fmt_num(hi, 3))
}

fn row(cells: &[String]) -> String {
    format!("| {} |\n", cells.join(" | "))
}

fn header(cells: &[&str]) -> String {
    let names: Vec<String> = cells.iter().map(|c| c.to_string()).collect();
    row(&names) + &row(&vec!["---".to_owned(); cells.len()])
}

fn markdown(report: &Report, budgets: &[u64]) -> String {
    let mut out = String::new();
    let envs: BTreeSet<&str> = report.cells.iter().map(|c| c.env.as_str()).collect();
    let _ = writeln!(
        out,
        "{} finished run{} in {} cell{} over {} env{}",
        report.runs,
        plural(report.runs),
        report.cells.len(),
        plural(report.cells.len()),
        envs.len(),
        plural(envs.len())
    );
    for line in report_lines(report) {
        let _ = writeln!(out, "{line}");
    }
    let measures = measures(budgets);
    if report.metric == "return" {
        let _ = writeln!(
            out,
            "\n## Evaluation return per cell\n\nbest: the run's best evaluation (each \
             evaluation is the mean over its episodes); final: its last one; mean ± std over \
             the runs (sample std, n − 1). With a budget B: the best evaluation up to B and the \
             last at or before B, over the runs that reached B (n@B of them).\n"
        );
        let mut cols: Vec<String> = ["env", "cell", "n", "best", "final"]
            .map(String::from)
            .to_vec();
        for &b in budgets {
            let s = short_steps(b);
            cols.extend([format!("n@{s}"), format!("best@{s}"), format!("final@{s}")]);
        }
        out += &header(&cols.iter().map(String::as_str).collect::<Vec<_>>());
        for c in &report.cells {
            let mut cells = vec![c.env.clone(), c.cell.clone(), c.runs.to_string()];
            for (i, m) in c.measures.iter().enumerate() {
                if let Measure::BestAt(_) = measures[i] {
                    cells.push(m.stat.n.to_string());
                }
                cells.push(fmt_stat(&m.stat, 1));
            }
            out += &row(&cells);
        }
    }
    if let Some(target) = report.target_return {
        let _ = writeln!(
            out,
            "\n## Reaching return {}\n\nruns whose evaluation mean reached it at least once, \
             and the median env steps and learner wall-clock seconds of their first such \
             evaluation (wall clock where the run recorded it).\n",
            fmt_num(target, 1)
        );
        out += &header(&[
            "env",
            "cell",
            "reached",
            "median env steps",
            "median wall s",
        ]);
        for c in &report.cells {
            let t = c
                .target
                .as_ref()
                .expect("target stats with --target-return");
            out += &row(&[
                c.env.clone(),
                c.cell.clone(),
                format!("{} of {}", t.reached, t.runs),
                fmt_num(t.median_env_steps, 0),
                if t.runs_with_wall_s == 0 {
                    "—".to_owned()
                } else {
                    fmt_num(t.median_wall_s, 0)
                },
            ]);
        }
    }
    if report.metric == "q_bias" {
        let _ = writeln!(
            out,
            "\n## Overestimation probe per cell\n\nq_bias = Q estimate − Monte-Carlo return of \
             the evaluated policy from the probe states; relative: q_bias / mean |MC return|. \
             final: the run's last probed evaluation; mean: the mean over its probed \
             evaluations; mean ± std over the runs with probe data.\n"
        );
        let mut cols: Vec<String> = [
            "env",
            "cell",
            "n",
            "probed",
            "final q_bias",
            "final relative",
            "mean q_bias",
            "mean relative",
        ]
        .map(String::from)
        .to_vec();
        for &b in budgets {
            let s = short_steps(b);
            cols.extend([format!("q_bias@{s}"), format!("relative@{s}")]);
        }
        out += &header(&cols.iter().map(String::as_str).collect::<Vec<_>>());
        for c in &report.cells {
            let q = c
                .q_bias
                .as_ref()
                .expect("q_bias stats with --metric q_bias");
            let mut cells = vec![c.env.clone(), c.cell.clone(), c.runs.to_string()];
            if q.runs_with_probe == 0 {
                cells.push("0: no probe data".to_owned());
                cells.extend(std::iter::repeat_n("—".to_owned(), 4 + 2 * budgets.len()));
            } else {
                cells.push(q.runs_with_probe.to_string());
                cells.push(fmt_stat(&q.final_q_bias, 1));
                cells.push(fmt_stat(&q.final_q_bias_relative, 3));
                cells.push(fmt_stat(&q.mean_q_bias, 1));
                cells.push(fmt_stat(&q.mean_q_bias_relative, 3));
                for a in &q.at {
                    cells.push(fmt_stat(&a.q_bias, 1));
                    cells.push(fmt_stat(&a.q_bias_relative, 3));
                }
            }
            out += &row(&cells);
        }
    }
    if report.metric == "return" {
        let _ = writeln!(
            out,
            "\n## Across envs: IQM of normalised scores\n\nnormalised: (return − random) / \
             (reference − random); {}.{}\nIQM: the mean of the middle 50 % of the normalised \
             scores of all runs of a cell, pooled over envs, with the two edge values weighted \
             fractionally (when the count is a multiple of 4 this equals rliable's \
             scipy.stats.trim_mean(x, 0.25)). 95 % CI: stratified bootstrap (runs resampled \
             with replacement within each env, {} resamples, seed {}), percentile interval.\n",
            report
                .normalisation
                .iter()
                .map(|r| {
                    let source = if r.random_source == r.reference_source {
                        format!(
                            "random {}, reference {} ({})",
                            fmt_plain(r.random),
                            fmt_plain(r.reference),
                            r.random_source
                        )
                    } else {
                        format!(
                            "random {} ({}), reference {} ({})",
                            fmt_plain(r.random),
                            r.random_source,
                            fmt_plain(r.reference),
                            r.reference_source
                        )
                    };
                    format!("{}: {source}", r.env)
                })
                .collect::<Vec<_>>()
                .join("; "),
            if report.not_normalised.is_empty() {
                String::new()
            } else {
                format!(
                    " Left out (no random/reference returns; give them with --reference \
                     ENV=RANDOM:REF): {}.",
                    report.not_normalised.join(", ")
                )
            },
            fmt_num(report.resamples as f64, 0),
            report.bootstrap_seed
        );
        if report.iqm.is_empty() {
            out += "no env with random and reference returns\n";
        } else {
            let mut cols = vec!["cell".to_owned(), "envs".to_owned()];
            cols.extend(
                measures
                    .iter()
                    .map(|m| format!("IQM {} [95% CI]", m.name())),
            );
            out += &header(&cols.iter().map(String::as_str).collect::<Vec<_>>());
            for r in &report.iqm {
                let mut cells = vec![r.cell.clone(), r.envs.join(", ")];
                cells.extend(r.values.iter().map(|v| fmt_ci(v.iqm, v.ci_low, v.ci_high)));
                out += &row(&cells);
            }
        }
        let _ = writeln!(
            out,
            "\n## Probability of improvement\n\nP(A > B): on each env the Mann-Whitney \
             statistic over the runs (P(X > Y) + ½ P(X = Y) over all pairs of an A run and a B \
             run), averaged over the envs where both have runs; P(B > A) = 1 − P(A > B). 95 % \
             CI: stratified bootstrap (each env's A runs and B runs resampled apart, {} \
             resamples, seed {}), percentile interval.\n",
            fmt_num(report.resamples as f64, 0),
            report.bootstrap_seed
        );
        if report.probability_of_improvement.is_empty() {
            out += "no two cells share an env\n";
        } else {
            let mut cols = vec!["A".to_owned(), "B".to_owned(), "envs".to_owned()];
            cols.extend(
                measures
                    .iter()
                    .map(|m| format!("P(A > B) {} [95% CI]", m.name())),
            );
            out += &header(&cols.iter().map(String::as_str).collect::<Vec<_>>());
            for p in &report.probability_of_improvement {
                let mut cells = vec![p.a.clone(), p.b.clone(), p.values[0].envs.to_string()];
                cells.extend(p.values.iter().map(|v| fmt_ci(v.p, v.ci_low, v.ci_high)));
                out += &row(&cells);
            }
        }
    }
    out
}

/// A CSV field, quoted when it holds a comma, quote or newline.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

fn csv_num(v: Option<f64>) -> String {
    v.filter(|v| v.is_finite())
        .map_or_else(String::new, |v| v.to_string())
}

/// One row per run.
fn csv(runs: &[Run], budgets: &[u64], target: Option<f64>) -> String {
    let measures = measures(budgets);
    let mut cols: Vec<String> = ["env", "algo", "cell", "seed", "env_steps", "evaluations"]
        .map(String::from)
        .to_vec();
    cols.extend(measures.iter().map(|m| m.key()));
    if target.is_some() {
        cols.extend(["target_reached", "target_env_steps", "target_wall_s"].map(String::from));
    }
    cols.extend(
        [
            "wall_s",
            "final_q_estimate",
            "final_mc_return",
            "final_q_bias",
            "final_q_bias_relative",
            "mean_q_bias",
            "mean_q_bias_relative",
            "probe_states",
            "dir",
        ]
        .map(String::from),
    );
    let mut out = cols.join(",") + "\n";
    let mut sorted: Vec<&Run> = runs.iter().collect();
    sorted.sort_by(|a, b| {
        (&a.config.env, &a.cell, a.config.seed, &a.dir).cmp(&(
            &b.config.env,
            &b.cell,
            b.config.seed,
            &b.dir,
        ))
    });
    for run in sorted {
        let mut cells = vec![
            csv_field(&run.config.env),
            run.config.algo.name().to_owned(),
            csv_field(&run.cell),
            run.config.seed.to_string(),
            run.env_steps.to_string(),
            run.evaluations.len().to_string(),
        ];
        cells.extend(measures.iter().map(|m| csv_num(m.of(run))));
        if let Some(t) = target {
            let hit = first_reaching(run, t);
            cells.push(hit.is_some().to_string());
            cells.push(hit.map_or_else(String::new, |e| e.env_steps.to_string()));
            cells.push(csv_num(hit.and_then(|e| e.wall_s)));
        }
        let p = probe(run);
        cells.push(csv_num(run.evaluations.last().and_then(|e| e.wall_s)));
        cells.push(csv_num(p.last.as_ref().and_then(|l| l.q_estimate)));
        cells.push(csv_num(p.last.as_ref().and_then(|l| l.mc_return)));
        cells.push(csv_num(p.last.as_ref().and_then(|l| l.q_bias)));
        cells.push(csv_num(p.last.as_ref().and_then(|l| l.q_bias_relative)));
        cells.push(csv_num(p.mean_q_bias));
        cells.push(csv_num(p.mean_q_bias_relative));
        cells.push(
            p.last
                .and_then(|l| l.probe_states)
                .map_or_else(String::new, |n| n.to_string()),
        );
        cells.push(csv_field(&run.dir.display().to_string()));
        out += &(cells.join(",") + "\n");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqt_common::Algo;

    #[test]
    fn axes_leave_out_seed_resumable_and_operational_fields() {
        for f in [
            "seed",
            "checkpoint_every",
            "stop_at_return",
            "torch_threads",
            "actors",
        ] {
            assert!(!is_axis(f), "{f}");
        }
        for f in ["steps", "alpha", "tau", "sync", "eval_every", "precision"] {
            assert!(is_axis(f), "{f}");
        }
        // Every name in the lists is a real field.
        let fields = toml::Table::try_from(RunConfig::default()).unwrap();
        for f in OPERATIONAL_FIELDS {
            assert!(fields.contains_key(*f), "{f}");
        }
    }

    #[test]
    fn cells_split_on_differing_fields_only_where_they_differ() {
        let base = RunConfig {
            env: "hopper".into(),
            algo: Algo::SqtTd7,
            ..RunConfig::default()
        };
        let configs = [
            RunConfig {
                seed: 1,
                ..base.clone()
            },
            RunConfig {
                seed: 2,
                torch_threads: 1,
                ..base.clone()
            },
            RunConfig {
                alpha: 0.5,
                ..base.clone()
            },
            RunConfig {
                env: "walker2d".into(),
                steps: 5,
                ..base.clone()
            },
            RunConfig {
                algo: Algo::Td3,
                seed: 3,
                ..base.clone()
            },
            RunConfig {
                algo: Algo::Td3,
                steps: 7,
                env: "walker2d".into(),
                ..base.clone()
            },
        ];
        let (labels, notes) = label_cells(&configs.iter().collect::<Vec<_>>());
        assert_eq!(
            labels,
            [
                "sqt-td7,alpha=1.0",
                "sqt-td7,alpha=1.0",
                "sqt-td7,alpha=0.5",
                "sqt-td7,alpha=1.0",
                "td3",
                "td3"
            ]
        );
        assert_eq!(
            notes,
            ["not pooled: runs of sqt-td7 differ in alpha (on hopper), so each value is a cell of its own"]
        );
    }

    #[test]
    fn nominal_steps_snap_free_running_evaluations() {
        assert_eq!(nominal_step(5_032, 5_000), 5_000);
        assert_eq!(nominal_step(5_000, 5_000), 5_000);
        assert_eq!(nominal_step(1_000, 300), 1_000);
        assert_eq!(nominal_step(0, 200), 0);
    }

    #[test]
    fn numbers_and_references_format_and_parse() {
        assert_eq!(fmt_num(3512.0, 1), "3,512.0");
        assert_eq!(fmt_num(-1234567.25, 2), "−1,234,567.25");
        assert_eq!(fmt_num(-0.0001, 1), "0.0");
        assert_eq!(fmt_num(f64::NAN, 1), "—");
        assert_eq!(fmt_num(999.96, 1), "1,000.0");
        assert_eq!(fmt_plain(3512.0), "3,512");
        assert_eq!(fmt_plain(-1226.6), "−1,226.6");
        assert_eq!(fmt_plain(0.25), "0.25");
        assert_eq!(short_steps(50_000), "50k");
        assert_eq!(short_steps(1_500_000), "1.5M");
        assert_eq!(short_steps(1_234), "1234");
        let r = parse_reference("pendulum=-1200:-150").unwrap();
        assert_eq!((r.random, r.reference), (-1200.0, -150.0));
        let r = parse_reference("mjcf:a=b.toml=0:10").unwrap();
        assert_eq!(r.env, "mjcf:a=b.toml");
        assert!(parse_reference("hopper=1").is_err());
        assert!(parse_reference("hopper=1:1").is_err());
        let defaults = default_references();
        assert!(defaults.iter().all(|r| r.reference > r.random));
    }
}
