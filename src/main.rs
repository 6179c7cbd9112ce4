//! `sqt`: train continuous-control policies with TD3-family ensemble actor-critics on rapier3d
//! robots. Thin: parse arguments, run the subcommand, map its result to an exit code.

use clap::Parser;
use sqt::cli;
use sqt::commands::{bench, env_check, eval, export, plot, slurm_task, sweep, table, train};

fn main() {
    let cli = cli::Cli::parse();
    let result = match cli.command {
        cli::Command::Train(args) => train::train(&args),
        cli::Command::Eval(args) => eval::eval(&args),
        cli::Command::Plot(args) => plot::plot(&args),
        cli::Command::Table(args) => table::table(&args),
        cli::Command::Export(args) => export::export(&args),
        cli::Command::Sweep(args) => sweep::sweep(&args),
        cli::Command::SlurmTask(args) => slurm_task::slurm_task(&args),
        cli::Command::Bench(cli::BenchCommand::Learner(args)) => bench::bench_learner(&args),
        cli::Command::EnvCheck(args) => env_check::env_check(&args),
    };
    if let Err(e) = result {
        eprintln!("error: {}", sqt_common::error_message(e.as_ref()));
        std::process::exit(sqt::stop_signal::exit_code(&e));
    }
}
