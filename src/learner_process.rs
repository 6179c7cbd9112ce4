//! `sqt-learner`: load or write the run's config, serve the run's iceoryx2 services as its
//! learner (and, with `listen`, remote actors over zenoh), train, and write the summary like a
//! single-process run.

use anyhow::{Context, Result};
use std::path::PathBuf;

use sqt_common::{RowLayout, RunConfig};
use sqt_envs::make_run_env;
use sqt_learner::ResumePoint;
use sqt_transport::ipc::{IpcDomain, IpcLearner, LearnerEndpoint};
use sqt_transport::remote::{
    NewKeyFile, RemoteCensus, RunKey, ZenohLearner, ZenohLearnerEndpoint, ZenohLink, KEY_FILE,
};
use sqt_transport::LocalAndRemote;

use crate::cli::LearnerArgs;
use crate::learner_session::LearnerSession;
use crate::run_dir::{RunDir, TrainRequest};
use crate::run_end::stopped_early_error;
use crate::run_setup::{build_learner_agent, resolve};
use crate::summary::{RemoteSummary, RunSummary};

/// How long a finished learner waits for its remote actors to leave.
const REMOTE_DEPARTURES: std::time::Duration = std::time::Duration::from_secs(3);

/// Runs the learner process.
///
/// # Errors
/// A bad config, a transport that cannot be set up, or a learner that stopped early.
pub fn run(args: &LearnerArgs) -> Result<()> {
    // The same rules as `sqt train --run`: a new run writes its config; an existing one
    // resumes, changing only what a resume may change (naming any other field, with the flags
    // that put it back), or starts over with --force. A learner that `sqt train` started
    // adopts the lock it inherited, and its parent has said what it found.
    let request = TrainRequest {
        run: Some(&args.run),
        config: args.config.as_deref(),
        overrides: &args.overrides,
        force: args.force,
    };
    let (config, prepared) = RunDir::prepare_training(&request, |config| {
        config.single_process = false;
        resolve(config).map(drop)
    })?;
    let spec = make_run_env(&config)?.spec().clone();
    let agent = build_learner_agent(&config, &spec)?;
    let layout = agent.policy_layout();
    let rows = RowLayout {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
    };
    // The port is taken before the run directory changes: a learner refused there (another
    // learner on the port) leaves the run's files, and its key, as they were.
    let remote = open_remote(args, &config, rows)?;
    let run = prepared.open()?;
    let domain = IpcDomain::for_run_dir(&args.run)
        .with_context(|| format!("resolving run directory {}", args.run.display()))?;
    let local = IpcLearner::open(LearnerEndpoint {
        domain,
        num_actors: config.actors,
        rows,
        policy_params: layout.num_params(),
    })?;
    let remote = remote.map(|r| r.announce(&config.listen)).transpose()?;
    println!(
        "sqt-learner: {} on {}, serving {} actor(s) for run {}",
        config.algo,
        spec.name,
        config.actors,
        args.run.display()
    );
    let first_env_steps = match &run.resume {
        Some(checkpoint) => ResumePoint::of(checkpoint)?.env_steps,
        None => 0,
    };
    if run.resume.is_some() {
        println!(
            "sqt-learner: resuming from its latest checkpoint, at {first_env_steps} env steps"
        );
    }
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
    stopped_early_error(&args.run, &outcome, &resume_command(args, &config))
}

/// The zenoh side of a learner with `listen`, open and its key ready, not yet announced.
struct Remote {
    zenoh: ZenohLearner,
    key_path: PathBuf,
    /// A key generated for this run, written once the run directory is open.
    new_key: Option<NewKeyFile>,
}

/// Opens the zenoh side if the run listens (`listen`), reading or generating the run key.
fn open_remote(args: &LearnerArgs, config: &RunConfig, rows: RowLayout) -> Result<Option<Remote>> {
    if config.listen.is_empty() {
        return Ok(None);
    }
    let key_path = args.run.join(KEY_FILE);
    let (key, new_key) = RunKey::read_or_generate(&key_path)?;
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
    Ok(Some(Remote {
        zenoh,
        key_path,
        new_key,
    }))
}

impl Remote {
    /// Writes a new key into the run directory and says how remote actors join.
    fn announce(self, listen: &str) -> Result<ZenohLearner> {
        if let Some(new_key) = self.new_key {
            new_key.write()?;
        }
        println!(
            "sqt-learner: serving remote actors at {listen}: on their machines, `sqt-actor --connect tcp/THIS_HOST:PORT --key-file run.key --id K` with a copy of {}",
            self.key_path.display()
        );
        Ok(self.zenoh)
    }
}

/// The command that resumes this run: `sqt train` refuses a config with `listen`, so such a
/// run resumes with `sqt-learner`.
fn resume_command(args: &LearnerArgs, config: &RunConfig) -> String {
    if config.listen.is_empty() {
        format!(
            "`sqt train --run {0}` (or `sqt-learner --run {0}`, for a learner started by hand)",
            args.run.display()
        )
    } else {
        format!(
            "`sqt-learner --run {} --listen {}` and its actors",
            args.run.display(),
            config.listen
        )
    }
}

/// Adds who joined over zenoh to the learner's summary.json.
fn record_remote(run_dir: &std::path::Path, census: &RemoteCensus) -> Result<()> {
    RunSummary::amend(run_dir, |summary| {
        summary.remote = Some(RemoteSummary {
            actors: census.joined.iter().copied().collect(),
            refused_joins: census.refused_joins,
            refused_messages: census.refused_messages,
            refused_connections: census.refused_connections,
        });
    })
}
