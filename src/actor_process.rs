//! `sqt-actor`: wait for the run's config, join its iceoryx2 services as actor K, and act
//! until the learner says stop (or disappears); or, with `--connect`, join a learner on another
//! machine over zenoh, act, and rejoin when the link to it breaks.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use sqt_actor::{run_actor, ActorError, ActorSettings, ActorStats};
use sqt_common::{RowLayout, RunConfig};
use sqt_envs::make_run_env;
use sqt_transport::ipc::{ActorEndpoint, IpcActor, IpcDomain};
use sqt_transport::remote::{RemoteOpenError, RunKey, ZenohActor, ZenohActorEndpoint, ZenohLink};
use sqt_transport::{seconds, TransportError};

use crate::cli::ActorArgs;

/// Runs one actor process.
///
/// # Errors
/// No config within the deadline, a bad id or env, no learner within the peer timeout, a
/// learner that went away, or a policy that does not fit this actor's env.
pub fn run(args: &ActorArgs) -> Result<()> {
    match (&args.connect, &args.run) {
        (Some(endpoint), _) => run_remote(args, endpoint),
        (None, Some(run)) => run_local(args, run),
        (None, None) => bail!("give the run directory (`--run DIR`) or a learner to join (`--connect tcp/HOST:PORT --key-file run.key`)"),
    }
}

/// A local actor: the run's config from its directory, iceoryx2 to the learner.
fn run_local(args: &ActorArgs, run: &Path) -> Result<()> {
    let mut config = wait_for_config(run, Duration::from_secs_f64(args.config_timeout_s))?;
    if let Some(env) = &args.env {
        config.env.clone_from(env);
    }
    if args.id as usize >= config.actors {
        bail!(
            "actor id {} is out of range: run {} is configured for {} actor(s) (ids 0 to {})",
            args.id,
            run.display(),
            config.actors,
            config.actors - 1
        );
    }
    let spec = make_run_env(&config)?.spec().clone();
    let settings = ActorSettings {
        first_episode: args.first_episode,
        first_env_step: args.first_env_step,
        ..ActorSettings::from_config(&config, &spec, args.id, args.incarnation)
    };
    let domain = IpcDomain::for_run_dir(run)
        .with_context(|| format!("resolving run directory {}", run.display()))?;
    let mut transport = IpcActor::open(ActorEndpoint {
        domain,
        num_actors: config.actors,
        actor_id: args.id,
        incarnation: args.incarnation,
        rows: RowLayout {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
        },
        transitions_per_batch: settings.transitions_per_batch,
        peer_timeout: settings.peer_timeout,
    })?;
    eprintln!(
        "sqt-actor {}: {} (incarnation {}), waiting up to {} for the learner's first policy on run {}",
        args.id,
        spec.name,
        args.incarnation,
        seconds(settings.peer_timeout),
        run.display()
    );
    let result = run_actor(&mut transport, &settings);
    // Keep the ports alive a moment so the last batch and report (a failure report too) reach
    // the learner: a publisher that exits right after sending can lose the sample.
    std::thread::sleep(Duration::from_millis(300));
    stopped(args.id, result)
}

/// A remote actor: admitted by the learner at `endpoint` under the run key, which sends it
/// the run's config and its incarnation (above any its id had in the run, so a restarted
/// process gets seeds of its own). When the link breaks (or the learner restarts), it joins
/// again as its next incarnation for up to the run's `peer_timeout_s`; a learner that stays away
/// ends it with the same message as a local actor's.
fn run_remote(args: &ActorArgs, endpoint: &str) -> Result<()> {
    let key_file = args
        .key_file
        .as_deref()
        .ok_or_else(|| anyhow!("--connect needs --key-file: the `run.key` of the learner's run directory, copied to this machine"))?;
    let key = RunKey::read(key_file)?;
    let link = ZenohLink {
        endpoints: vec![endpoint.to_owned()],
        config_file: args.zenoh_config.clone(),
    };
    let mut incarnation = args.incarnation;
    let mut wait = Duration::from_secs_f64(args.config_timeout_s);
    loop {
        let admission = ZenohActor::join(ZenohActorEndpoint {
            link: link.clone(),
            key: key.clone(),
            actor_id: args.id,
            incarnation,
            peer_timeout: wait,
        })
        .map_err(|e| match e {
            RemoteOpenError::NoLearner { .. } | RemoteOpenError::Session { .. }
                if incarnation > args.incarnation =>
            {
                anyhow!(
                "the link to the learner at {endpoint} broke and it did not take the actor back within {}: {e}",
                    seconds(wait)
                )
            }
            e => e.into(),
        })?;
        // The learner may give a higher incarnation than asked (this id ran before).
        incarnation = admission.incarnation;
        let mut config = RunConfig::from_toml_str(&admission.config_text).map_err(|e| {
            anyhow!("the learner at {endpoint} sent a config this sqt cannot read: {e}")
        })?;
        if let Some(env) = &args.env {
            config.env.clone_from(env);
        }
        let spec = make_run_env(&config)?.spec().clone();
        let settings = ActorSettings {
            first_episode: args.first_episode,
            first_env_step: args.first_env_step,
            ..ActorSettings::from_config(&config, &spec, args.id, incarnation)
        };
        let mut transport = admission.into_actor(RowLayout {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
        });
        eprintln!(
            "sqt-actor {}: {} (incarnation {incarnation}), joined the learner at {endpoint} as a remote actor",
            args.id, spec.name
        );
        let result = run_actor(&mut transport, &settings);
        std::thread::sleep(Duration::from_millis(300));
        match result {
            Err(ActorError::Transport {
                error: TransportError::PeerGone { .. },
                ..
            }) => {
                wait = settings.peer_timeout;
                incarnation += 1;
                eprintln!(
                    "sqt-actor {}: lost the learner at {endpoint}; joining again as incarnation {incarnation} for up to {}",
                    args.id,
                    seconds(wait)
                );
            }
            result => return stopped(args.id, result),
        }
    }
}

/// The actor's last word: its counts, or its error without the `actor K:` its line starts with.
fn stopped(actor_id: u32, result: Result<ActorStats, ActorError>) -> Result<()> {
    // The message already holds its cause's text (as a chain it would say it twice), and
    // `sqt-actor K:` starts the line already.
    let stats = result.map_err(|e| {
        let text = e.to_string();
        let prefix = format!("actor {actor_id}: ");
        anyhow!("{}", text.strip_prefix(&prefix).unwrap_or(&text))
    })?;
    eprintln!(
        "sqt-actor {actor_id}: stopped by the learner after {} env steps, {} episodes, {} evaluations",
        stats.env_steps, stats.episodes, stats.evaluations
    );
    Ok(())
}

/// The run's config, once `sqt train` or `sqt-learner` has written it.
fn wait_for_config(run: &Path, timeout: Duration) -> Result<RunConfig> {
    let path = run.join(crate::run_dir::CONFIG_FILE);
    let deadline = Instant::now() + timeout;
    let mut said = false;
    loop {
        if path.exists() {
            // The writer may be mid-write: retry a partial file until the deadline.
            match RunConfig::from_toml_file(&path) {
                Ok(config) => return Ok(config),
                Err(e) if Instant::now() >= deadline => return Err(e.into()),
                Err(_) => {}
            }
        } else if Instant::now() >= deadline {
            bail!(
                "no {} after {}: start `sqt-learner --run {}` (or `sqt train --run {}`) first",
                path.display(),
                seconds(timeout),
                run.display(),
                run.display()
            );
        }
        if !said {
            eprintln!(
                "waiting for {} (written by sqt-learner or sqt train)",
                path.display()
            );
            said = true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}
