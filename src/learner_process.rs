//! `sqt-learner`: load or write the run's config, serve the run's iceoryx2 services as its
//! learner, train, and write the summary like a single-process run.

use std::fs;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use sqt_common::{RowLayout, RunConfig};
use sqt_learner::{
    latest_checkpoint, run_learner_from, CheckpointLoadError, LearnerStart, ResumePoint,
};
use sqt_transport::ipc::{IpcDomain, IpcLearner, LearnerEndpoint};

use crate::cli::LearnerArgs;
use crate::progress::ProgressPrinter;
use crate::run_dir::RunDir;
use crate::stop_signal::{self, SecondSignal, STOP_REQUESTED};
use crate::train::{build_checked_agent, finish_run, resolve, stopped_by_signal_error, RunOutputs};

/// Runs the learner process.
///
/// # Errors
/// A bad config, a transport that cannot be set up, or a learner that stopped early.
pub fn run(args: &LearnerArgs) -> Result<()> {
    let config_path = args.run.join(crate::run_dir::CONFIG_FILE);
    let mut config = if config_path.exists() {
        let written = RunConfig::from_toml_file(&config_path)?;
        let mut config = match &args.config {
            Some(path) => RunConfig::from_toml_file(path)?,
            None => written.clone(),
        };
        args.overrides.apply(&mut config);
        if config != written {
            bail!(
                "{} already sets this run's config and the flags or --config change it; edit the file or use a new run directory",
                config_path.display()
            );
        }
        config
    } else {
        let mut config = match &args.config {
            Some(path) => RunConfig::from_toml_file(path)?,
            None => RunConfig::default(),
        };
        args.overrides.apply(&mut config);
        config
    };
    config.single_process = false;
    let spec = resolve(&mut config)?;
    if !config_path.exists() {
        fs::create_dir_all(&args.run)
            .with_context(|| format!("creating run directory {}", args.run.display()))?;
        fs::write(&config_path, config.to_toml()).context("writing config.toml")?;
    }
    let mut agent = build_checked_agent(&config, &spec)?;
    let layout = agent.policy_layout();
    let domain = IpcDomain::for_run_dir(&args.run)
        .with_context(|| format!("resolving run directory {}", args.run.display()))?;
    let mut transport = IpcLearner::open(LearnerEndpoint {
        domain,
        num_actors: config.actors,
        rows: RowLayout {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
        },
        policy_params: layout.num_params(),
    })?;
    println!(
        "sqt-learner: {} on {}, serving {} actor(s) for run {}",
        config.algo,
        spec.name,
        config.actors,
        args.run.display()
    );
    // A run directory with a checkpoint resumes from it (`sqt train` passes the actors the
    // same checkpoint's resume point).
    let resume = match latest_checkpoint(&args.run) {
        Ok((file, reader, passed_over)) => {
            if let Some(e) = passed_over {
                eprintln!(
                    "sqt-learner: warning: {e}; resuming from {}",
                    file.display()
                );
            }
            println!("sqt-learner: resuming from {}", file.display());
            Some(reader)
        }
        Err(CheckpointLoadError::NoCheckpoint(_)) => None,
        Err(e) => bail!(
            "no checkpoint of {} can be read: {e}; start the run over (`sqt train --run {} --force`) or in a new directory",
            args.run.display(),
            args.run.display()
        ),
    };
    let run = RunDir {
        path: args.run.clone(),
        resume,
    };
    let mut outputs = RunOutputs::new(&run, &config, layout.clone())?;
    let first_env_steps = match &run.resume {
        Some(checkpoint) => ResumePoint::of(checkpoint)?.env_steps,
        None => 0,
    };
    let mut printer = ProgressPrinter::new(config.steps, config.batch_size, first_env_steps, false);
    // The supervisor's SIGTERM (or a Ctrl-C of a learner started by hand) stops the run at the
    // next safe point with a final checkpoint and summary.
    stop_signal::install(SecondSignal::Exit);
    let started = Instant::now();
    let outcome = run_learner_from(
        &mut transport,
        agent.as_mut(),
        &config,
        config.start_steps.unwrap_or(0),
        u64::from(spec.max_episode_steps),
        LearnerStart {
            checkpoint: run.resume.as_ref(),
            stop: Some(&STOP_REQUESTED),
        },
        &mut |e| {
            outputs.on_event(e);
            printer.on_event(e);
        },
    )
    // Its message holds its cause's text already: as a chain it would say it twice.
    .map_err(|e| anyhow!("{e}"))?;
    let wall_s = started.elapsed().as_secs_f64();
    finish_run(outputs, &config, &spec, &outcome, wall_s)?;
    // Keep the ports alive a moment so the Stop commands reach the actors (a publisher that
    // exits right after sending can lose the sample).
    std::thread::sleep(std::time::Duration::from_millis(200));
    stopped_by_signal_error(&args.run, &outcome)
}
