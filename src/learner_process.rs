//! `sqt-learner`: load or write the run's config, serve the run's iceoryx2 services as its
//! learner (and, with `listen`, remote actors over zenoh), train, and write the summary like a
//! single-process run.

use std::fs;

use anyhow::{bail, Context, Result};
use sqt_common::{RowLayout, RunConfig};
use sqt_learner::{latest_checkpoint, CheckpointLoadError, ResumePoint};
use sqt_transport::ipc::{IpcDomain, IpcLearner, LearnerEndpoint};
use sqt_transport::remote::{
    RemoteCensus, RunKey, ZenohLearner, ZenohLearnerEndpoint, ZenohLink, KEY_FILE,
};
use sqt_transport::LocalAndRemote;

use crate::cli::LearnerArgs;
use crate::learner_session::LearnerSession;
use crate::run_dir::{self, RunDir};
use crate::summary::{RemoteSummary, RunSummary};
use crate::train::{build_learner_agent, resolve, stopped_early_error};

/// How long a finished learner waits for its remote actors to leave.
const REMOTE_DEPARTURES: std::time::Duration = std::time::Duration::from_secs(3);

/// Runs the learner process.
///
/// # Errors
/// A bad config, a transport that cannot be set up, or a learner that stopped early.
pub fn run(args: &LearnerArgs) -> Result<()> {
    // Locked before it is read and held to the end (a new directory: once it is created); a
    // learner that `sqt train` started adopts the lock it inherited.
    let existing_lock = if args.run.exists() {
        Some(run_dir::lock(&args.run)?)
    } else {
        None
    };
    let config_path = args.run.join(run_dir::CONFIG_FILE);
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
    let lock = match existing_lock {
        Some(lock) => lock,
        None => {
            fs::create_dir_all(&args.run)
                .with_context(|| format!("creating run directory {}", args.run.display()))?;
            let lock = run_dir::lock(&args.run)?;
            if config_path.exists() {
                bail!(
                    "another process set up a run in {} meanwhile; run this again to check its config",
                    args.run.display()
                );
            }
            lock
        }
    };
    if !config_path.exists() {
        fs::write(&config_path, config.to_toml()).context("writing config.toml")?;
    }
    let agent = build_learner_agent(&config, &spec)?;
    let layout = agent.policy_layout();
    let domain = IpcDomain::for_run_dir(&args.run)
        .with_context(|| format!("resolving run directory {}", args.run.display()))?;
    let rows = RowLayout {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
    };
    let local = IpcLearner::open(LearnerEndpoint {
        domain,
        num_actors: config.actors,
        rows,
        policy_params: layout.num_params(),
    })?;
    let remote = if config.listen.is_empty() {
        None
    } else {
        let key_path = args.run.join(KEY_FILE);
        let key = RunKey::read_or_create(&key_path)?;
        let zenoh = ZenohLearner::open(ZenohLearnerEndpoint {
            link: ZenohLink {
                endpoints: vec![config.listen.clone()],
                config_file: args.zenoh_config.clone(),
            },
            key,
            num_actors: config.actors,
            rows,
            config_text: config.to_toml(),
        })?;
        println!(
            "sqt-learner: serving remote actors at {}: on their machines, `sqt-actor --connect tcp/THIS_HOST:PORT --key-file run.key --id K` with a copy of {}",
            config.listen,
            key_path.display()
        );
        Some(zenoh)
    };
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
        lock,
    };
    let first_env_steps = match &run.resume {
        Some(checkpoint) => ResumePoint::of(checkpoint)?.env_steps,
        None => 0,
    };
    // The supervisor's SIGTERM (or a Ctrl-C of a learner started by hand) stops the run at the
    // next safe point with a final checkpoint and summary.
    let mut session = LearnerSession::new(&run, &config, &spec, agent, first_env_steps, false)?;
    let outcome = match remote {
        None => {
            let mut transport = local;
            let outcome = session.run(&mut transport)?;
            session.finish(&outcome)?;
            outcome
        }
        Some(remote) => {
            let mut transport = LocalAndRemote::new(local, remote);
            let outcome = session.run(&mut transport)?;
            session.finish(&outcome)?;
            // The Stop commands travel over TCP: keep the session until the remote actors
            // have taken them and left.
            transport.wait_remote_departures(REMOTE_DEPARTURES);
            record_remote(&args.run, transport.census())?;
            outcome
        }
    };
    // Keep the ports alive a moment so the Stop commands reach the actors (a publisher that
    // exits right after sending can lose the sample).
    std::thread::sleep(std::time::Duration::from_millis(200));
    stopped_early_error(&args.run, &outcome)
}

/// Adds who joined over zenoh to the learner's summary.json.
fn record_remote(run_dir: &std::path::Path, census: &RemoteCensus) -> Result<()> {
    RunSummary::amend(run_dir, |summary| {
        summary.remote = Some(RemoteSummary {
            actors: census.joined.iter().copied().collect(),
            refused_joins: census.refused_joins,
            refused_messages: census.refused_messages,
        });
    })
}
