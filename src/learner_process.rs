//! `sqt-learner`: load or write the run's config, serve the run's iceoryx2 services as its
//! learner, train, and write the summary like a single-process run.

use std::fs;

use anyhow::{bail, Context, Result};
use sqt_common::{RowLayout, RunConfig};
use sqt_learner::{latest_checkpoint, CheckpointLoadError, ResumePoint};
use sqt_transport::ipc::{IpcDomain, IpcLearner, LearnerEndpoint};

use crate::cli::LearnerArgs;
use crate::learner_session::LearnerSession;
use crate::run_dir::RunDir;
use crate::train::{build_learner_agent, resolve, stopped_by_signal_error};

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
    let agent = build_learner_agent(&config, &spec)?;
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
    let first_env_steps = match &run.resume {
        Some(checkpoint) => ResumePoint::of(checkpoint)?.env_steps,
        None => 0,
    };
    // The supervisor's SIGTERM (or a Ctrl-C of a learner started by hand) stops the run at the
    // next safe point with a final checkpoint and summary.
    let mut session = LearnerSession::new(&run, &config, &spec, agent, first_env_steps, false)?;
    let outcome = session.run(&mut transport)?;
    session.finish(&outcome)?;
    // Keep the ports alive a moment so the Stop commands reach the actors (a publisher that
    // exits right after sending can lose the sample).
    std::thread::sleep(std::time::Duration::from_millis(200));
    stopped_by_signal_error(&args.run, &outcome)
}
