//! The command line.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use sqt_common::RunConfigOverrides;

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
    Train(TrainArgs),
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
