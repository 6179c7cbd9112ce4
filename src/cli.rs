//! The command line.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use sqt_common::{Algo, RunConfigOverrides};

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
    /// Measure a component.
    #[command(subcommand)]
    Bench(BenchCommand),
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
}

/// `sqt train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// TOML file with config fields; flags given on the command line override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory (default: a fresh folder under `runs/`). Must be new or empty.
    #[arg(long)]
    pub run: Option<PathBuf>,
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
    /// TOML file with config fields (only when the run directory has no `config.toml` yet).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Config fields (only when the run directory has no `config.toml` yet).
    #[command(flatten)]
    pub overrides: RunConfigOverrides,
}

/// `sqt-actor`: one actor process of a multi-process run.
#[derive(Debug, Parser)]
#[command(name = "sqt-actor", version, about, long_about = None)]
pub struct ActorArgs {
    /// Run directory; the actor waits for its `config.toml` (written by `sqt train` or
    /// `sqt-learner`).
    #[arg(long)]
    pub run: PathBuf,
    /// Actor id, from 0 to the config's `actors` − 1; actor 0 also runs the evaluations.
    #[arg(long)]
    pub id: u32,
    /// Restart count (part of every seed the actor derives; `sqt train` counts restarts).
    #[arg(long, default_value_t = 0)]
    pub restart: u64,
    /// Task to step instead of the config's (it must match the learner's, or the actor is
    /// refused when it receives the first policy).
    #[arg(long)]
    pub env: Option<String>,
    /// Seconds to wait for the run's `config.toml` to appear.
    #[arg(long, default_value_t = 60.0)]
    pub config_timeout_s: f64,
}
