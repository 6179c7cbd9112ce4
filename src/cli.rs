//! The command line.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use serde::{Deserialize, Serialize};
use sqt_common::{Algo, DeviceChoice, Precision, RunConfigOverrides};

/// Train continuous-control policies (DDPG, TD3) on rapier3d tasks.
#[derive(Debug, Parser)]
#[command(name = "sqt", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train a policy; writes config.toml, summary.json and final_policy.bin into the run
    /// directory.
    Train(Box<TrainArgs>),
    /// Evaluate a saved run's policy (its latest checkpoint) on the run's fixed eval seeds;
    /// prints one JSON line.
    Eval(EvalArgs),
    /// Plot evaluation return (or the probe's Q bias) against env steps: one panel per env,
    /// one curve per cell (mean over seeds, 95% bootstrap band); DIR may be a study folder.
    Plot(PlotArgs),
    /// Compare finished runs: per cell (env × algo × differing config fields) mean ± std of
    /// the best and final evaluation return, IQM of normalised scores across envs and the
    /// probability of improvement, with bootstrap CIs. Markdown, `--csv` or `--json`.
    Table(TableArgs),
    /// Export a run's recorded metrics (`--csv`) or its policy as an ONNX model (`--onnx`).
    Export(ExportArgs),
    /// Run a study: a grid of runs from a study file, a few at a time here or as a Slurm job
    /// array (`--slurm`); re-running resumes it.
    Sweep(SweepArgs),
    /// One task of a Slurm job array of `sqt sweep --slurm`.
    #[command(hide = true)]
    SlurmTask(SlurmTaskArgs),
    /// Measure a component.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Roll out a fixed policy on a task and print one JSON line: mean and spread of episode
    /// length and return, the flipped share (locomotion), env steps/s. For calibrating a
    /// task against MuJoCo's figures, or a model of your own (`--env mjcf:PATH`).
    EnvCheck(EnvCheckArgs),
}

/// `sqt env-check`.
#[derive(Debug, clap::Args)]
pub struct EnvCheckArgs {
    /// A registered task, `mjcf:PATH` for a task file, or `gym:ENV_ID` for a Gymnasium env.
    #[arg(long)]
    pub env: String,
    /// Physics engine: `rapier` or `mujoco`.
    #[arg(long, value_enum, default_value_t = sqt_common::PhysicsEngine::Rapier)]
    pub physics: sqt_common::PhysicsEngine,
    /// The Python of a `gym:ENV_ID` env (as `sqt train --python`).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// `gymnasium.make` keyword arguments of a `gym:ENV_ID` env, a JSON object.
    #[arg(long)]
    pub gym_kwargs: Option<String>,
    /// `random` (uniform over the action box) or `zero`.
    #[arg(long, default_value = "random")]
    pub policy: String,
    /// Episodes to run.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Episode i resets with seed S + i; random actions are drawn from S.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// `sqt eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The run directory.
    #[arg(long)]
    pub run: PathBuf,
    /// Episodes (default: the run's eval_episodes).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub episodes: Option<u32>,
    /// Also write the episodes, every body's pose per step, to DIR/eval.mcap.
    #[arg(long)]
    pub record: bool,
    /// Also write every env step to FILE, one JSON line each: `episode`, `step` (from 0),
    /// `obs` (what the policy saw), `action` (what the env got, in its units), `reward`.
    #[arg(long, value_name = "FILE")]
    pub trace: Option<PathBuf>,
}

/// What `sqt table` and `sqt plot` measure.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Metric {
    /// Evaluation return (the mean over an evaluation's episodes).
    Return,
    /// The overestimation probe: critic Q estimate minus the Monte-Carlo return.
    #[value(name = "q_bias", alias = "q-bias")]
    QBias,
    /// Evaluation episode length (the mean over an evaluation's episodes), which tells a
    /// policy that holds still until the time limit from one that moves.
    Length,
}

/// A float flag that must be a number: `nan` and `inf` parse as `f64` but no return reaches
/// them, so a table asked for one would count no run and say nothing of why.
fn parse_finite(text: &str) -> Result<f64, String> {
    match text.trim().parse::<f64>() {
        Ok(value) if value.is_finite() => Ok(value),
        Ok(value) => Err(format!("must be a finite number, not {value}")),
        Err(e) => Err(e.to_string()),
    }
}

/// The longest wait a seconds flag takes: 31 years, far inside what `Instant + Duration` holds.
const MAX_WAIT_S: f64 = 1e9;

/// A wait in seconds, from 0 to [`MAX_WAIT_S`] (`Duration::from_secs_f64` panics on a NaN or a
/// negative one, and adding a huge one to `Instant::now()` overflows).
fn parse_seconds(text: &str) -> Result<f64, String> {
    let seconds = parse_finite(text)?;
    if !(0.0..=MAX_WAIT_S).contains(&seconds) {
        return Err(format!(
            "must lie in [0, {MAX_WAIT_S:e}] seconds, not {seconds}"
        ));
    }
    Ok(seconds)
}

/// `sqt table`.
#[derive(Debug, clap::Args)]
pub struct TableArgs {
    /// Run directories, or folders searched recursively for them (a study's).
    #[arg(required = true, value_name = "DIR")]
    pub runs: Vec<PathBuf>,
    /// Env-step budgets B1,B2,...: also the best evaluation up to each and the last at or
    /// before it, over the runs that reached it.
    #[arg(long, value_delimiter = ',', value_name = "B1,B2")]
    pub at: Vec<u64>,
    /// Also count the runs whose evaluation mean reached R, with the median env steps and
    /// wall-clock seconds at which they first did.
    #[arg(long, value_name = "R", allow_negative_numbers = true, value_parser = parse_finite)]
    pub target_return: Option<f64>,
    /// `return`; `q_bias` to tabulate the overestimation probe; `length` the episode lengths
    /// alone (the return table shows them too).
    #[arg(long, value_enum, default_value = "return")]
    pub metric: Metric,
    /// One CSV row per run instead of the Markdown table.
    #[arg(long, conflicts_with = "json")]
    pub csv: bool,
    /// The whole table as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write to FILE instead of standard output.
    #[arg(short, long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Random-policy and reference return of an env for normalised scores, overriding the
    /// defaults (repeatable).
    #[arg(long = "reference", value_name = "ENV=RANDOM:REF")]
    pub references: Vec<String>,
    /// Seed of the bootstrap's random numbers.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub seed_bootstrap: u64,
    /// Bootstrap resamples.
    #[arg(long, default_value_t = 2000)]
    pub resamples: usize,
}

/// `sqt plot`.
#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// Run directories, or folders searched recursively for them (a study's).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// `return`; `q_bias` to plot the overestimation probe; `length` the mean evaluation
    /// episode length.
    #[arg(long, value_enum, default_value = "return")]
    pub metric: Metric,
    /// The PNG to write (its name must end in `.png`).
    #[arg(short, long, default_value = "curves.png")]
    pub output: PathBuf,
    /// Image width in pixels, 200 to 10,000.
    #[arg(long, default_value_t = 1024)]
    pub width: u32,
    /// Image height in pixels, 150 to 10,000.
    #[arg(long, default_value_t = 640)]
    pub height: u32,
}

/// `sqt sweep`.
#[derive(Debug, clap::Args)]
pub struct SweepArgs {
    /// The study file (TOML: `[base]` config fields, `[[grid]]` tables of field = [values],
    /// optional `name`, `dir`, `runs_at_once`).
    pub study: PathBuf,
    /// Runs at once (default: the study file's, else the cores over each run's torch_threads).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub runs_at_once: Option<u64>,
    /// List the cells and where each one is, and start nothing; with `--slurm`, print the
    /// batch script that would be submitted.
    #[arg(long)]
    pub dry_run: bool,
    /// Submit the study's unfinished cells that Slurm does not already hold as one Slurm job
    /// array, and return (settings: the study file's `[slurm]` table, and the flags below).
    #[arg(long)]
    pub slurm: bool,
    /// Print every cell's state (finished, running with its env steps and latest evaluation,
    /// queued, failed with its log, stopped, interrupted, new), for local and Slurm sweeps,
    /// and start nothing.
    #[arg(long, conflicts_with_all = ["slurm", "dry_run", "cancel"])]
    pub status: bool,
    /// Cancel every Slurm task of the study (each run keeps its latest checkpoint).
    #[arg(long, conflicts_with_all = ["slurm", "dry_run"])]
    pub cancel: bool,
    /// Slurm settings (with `--slurm`).
    #[command(flatten)]
    pub slurm_settings: SlurmSettings,
}

/// The `[slurm]` table of a study file; each key is also a `sqt sweep` flag, which overrides
/// the file's value. These settings may change between submissions of one study.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq, clap::Args)]
#[serde(deny_unknown_fields)]
pub struct SlurmSettings {
    /// Slurm partition (sbatch --partition; default: the cluster's default partition).
    #[arg(long)]
    pub partition: Option<String>,
    /// Time limit of each task, in Slurm's format: `MM`, `HH:MM:SS`, `D-HH:MM` (sbatch
    /// --time; default: the partition's). A run longer than this goes on in a requeued task.
    #[arg(long)]
    pub time: Option<String>,
    /// CPUs per task (default: the runs' torch_threads, plus their actor processes).
    #[arg(long)]
    pub cpus_per_task: Option<u32>,
    /// Memory per task, e.g. `8G` (sbatch --mem; default: the partition's).
    #[arg(long)]
    pub mem: Option<String>,
    /// Generic resources per task, e.g. `gpu:1` (sbatch --gres); with a GPU, cells whose
    /// `device` is `cpu` (the default) run on `cuda`.
    #[arg(long)]
    pub gres: Option<String>,
    /// Account to charge (sbatch --account).
    #[arg(long)]
    pub account: Option<String>,
    /// Quality of service (sbatch --qos).
    #[arg(long)]
    pub qos: Option<String>,
    /// The most tasks of one submission running at once (the array's `%N`; default: no limit).
    #[arg(long)]
    pub max_running: Option<u32>,
    /// Seconds before the time limit that a task is told to stop and requeue (default 300, or
    /// a quarter of a shorter limit). Slurm checks every 30 s or so: the signal may come up to
    /// a minute earlier.
    #[arg(long)]
    pub signal_before_end_s: Option<u64>,
    /// Further sbatch arguments, each as one argument (`--sbatch-arg=--constraint=avx512`).
    #[arg(long = "sbatch-arg", allow_hyphen_values = true)]
    #[serde(default)]
    pub sbatch_args: Vec<String>,
    /// The sqt binary the tasks run (default: a copy of this one in `<dir>/slurm/bin/`, made
    /// at submission, so a rebuild while tasks wait changes nothing).
    #[arg(long)]
    pub sqt_binary: Option<PathBuf>,
}

/// `sqt slurm-task`: one task of a job array that `sqt sweep --slurm` submitted (its batch
/// script runs it; not for use by hand).
#[derive(Debug, clap::Args)]
pub struct SlurmTaskArgs {
    /// The study directory.
    #[arg(long)]
    pub study_dir: PathBuf,
    /// The submission's cells file: task i runs the cell on its line i + 1.
    #[arg(long)]
    pub cells: PathBuf,
}

/// `sqt export`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("what").required(true).args(["csv", "onnx"])))]
pub struct ExportArgs {
    /// The run directory.
    pub run: PathBuf,
    /// Write the training metrics (every recorded `/metrics` message) as CSV.
    #[arg(long)]
    pub csv: bool,
    /// Write the run's evaluation policy as an ONNX model (opset 17) to PATH: input `obs`
    /// [batch, obs_dim] f32, output `action` [batch, act_dim] in the env's units. The policy
    /// is the one `sqt eval` runs, its latest checkpoint's (TD7: the checkpoint policy); a
    /// finished run's is its final policy, a run still training gives its newest checkpoint's,
    /// and one that has not written its first checkpoint has none to export yet.
    #[arg(long, value_name = "PATH")]
    pub onnx: Option<PathBuf>,
    /// Output file of `--csv` (default: standard output).
    #[arg(short, long, conflicts_with = "onnx")]
    pub output: Option<PathBuf>,
}

/// `sqt bench`.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Learner training iterations per second on random data; prints one JSON line with
    /// `updates_per_s`, `flop_per_update` (from the layer shapes) and `gflops`.
    Learner(BenchLearnerArgs),
}

/// `sqt bench learner`.
#[derive(Debug, clap::Args)]
pub struct BenchLearnerArgs {
    /// Algorithm.
    #[arg(long, default_value = "td3")]
    pub algo: Algo,
    /// Observation width.
    #[arg(long, default_value_t = 17)]
    pub obs: usize,
    /// Action width.
    #[arg(long, default_value_t = 6)]
    pub act: usize,
    /// Minibatch size.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Critic heads (SQT variants; default: the config's 2).
    #[arg(long)]
    pub ensemble: Option<usize>,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Timed iterations.
    #[arg(long, default_value_t = 300)]
    pub updates: u64,
    /// Untimed iterations first (allocator and optimiser warm-up).
    #[arg(long, default_value_t = 30)]
    pub warmup: u64,
    /// Rows in the random replay.
    #[arg(long, default_value_t = 100_000)]
    pub replay: usize,
    /// Number format of the matrix products.
    #[arg(long, default_value = "f32")]
    pub precision: Precision,
    /// Device of the networks.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceChoice,
}

/// `sqt train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// TOML file with config fields; flags given on the command line override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory (default: a fresh folder under `runs/`). New or empty: a fresh run; one
    /// holding a run (its config.toml): resume it from its latest checkpoint.
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Start the run over in the same directory with the config given, whatever it holds; the
    /// old run's files move to DIR/discarded-<unix time>/ (its checkpoints are deleted).
    #[arg(long)]
    pub force: bool,
    /// Config fields.
    #[command(flatten)]
    pub overrides: RunConfigOverrides,
}

/// `sqt-learner`: the learner process of a multi-process run.
#[derive(Debug, Parser)]
#[command(name = "sqt-learner", version, about, long_about = None)]
pub struct LearnerArgs {
    /// Run directory. Its `config.toml` is the run's config; without one, the config is
    /// resolved from `--config` and the flags and written there.
    #[arg(long)]
    pub run: PathBuf,
    /// TOML file with config fields. For an existing run, as with `sqt train`: a resume may
    /// change only `steps`, `listen` and the other resumable fields.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Config fields (an existing run: only the resumable ones may change). `--listen
    /// ENDPOINT` also serves remote actors over zenoh.
    #[command(flatten)]
    pub overrides: RunConfigOverrides,
    /// zenoh configuration file (JSON5) for the `listen` endpoint: TLS certificates, lease.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Start an existing run over with the config given (as `sqt train --force`).
    #[arg(long)]
    pub force: bool,
}

/// `sqt-actor`: one actor process of a multi-process run.
#[derive(Debug, Parser)]
#[command(name = "sqt-actor", version, about, long_about = None)]
pub struct ActorArgs {
    /// Run directory of a local actor; it waits for its `config.toml` (written by `sqt train`
    /// or `sqt-learner`). Not with `--connect`.
    #[arg(long, required_unless_present = "connect", conflicts_with = "connect")]
    pub run: Option<PathBuf>,
    /// zenoh endpoint of a learner on another machine (`sqt-learner --listen`), e.g.
    /// `tcp/HOST:7447`: the actor joins it as a remote actor and gets the run's config from
    /// it.
    #[arg(long, requires = "key_file")]
    pub connect: Option<String>,
    /// The run key of the learner's run directory (`run.key`, copied here), with `--connect`.
    #[arg(long)]
    pub key_file: Option<PathBuf>,
    /// zenoh configuration file (JSON5) for `--connect`: TLS certificates, lease.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Actor id, from 0 to the config's `actors` − 1; actor 0 also runs the evaluations.
    #[arg(long)]
    pub id: u32,
    /// Which process of this actor id this is, from 0: a restarted actor's is higher (part of
    /// every seed the actor derives; `sqt train` counts them up as it restarts the actor).
    #[arg(long, alias = "restart", default_value_t = 0)]
    pub incarnation: u64,
    /// Task to step instead of the config's (it must match the learner's, or the actor is
    /// refused when it receives the first policy).
    #[arg(long)]
    pub env: Option<String>,
    /// Seconds to wait for the run's `config.toml` to appear (or, with `--connect`, for the
    /// learner to admit the actor).
    #[arg(long, default_value_t = 60.0, value_parser = parse_seconds)]
    pub config_timeout_s: f64,
    /// Number of this actor's first episode (a resumed run's episodes so far).
    #[arg(long, default_value_t = 0)]
    pub first_episode: u64,
    /// Env steps the run had taken before this actor's first step (a resumed run's).
    #[arg(long, default_value_t = 0)]
    pub first_env_step: u64,
}
