//! `sqt`: train continuous-control policies with TD3-family ensemble actor-critics on rapier3d
//! robots. Thin: parse arguments, run the subcommand, map its result to an exit code.

use clap::Parser;
use sqt::{bench, cli, train};

fn main() {
    let cli = cli::Cli::parse();
    let result = match cli.command {
        cli::Command::Train(args) => train::train(&args),
        cli::Command::Bench(cli::BenchCommand::Learner(args)) => bench::bench_learner(&args),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
