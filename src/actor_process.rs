//! `sqt-actor`: wait for the run's config, join its iceoryx2 services as actor K, and act
//! until the learner says stop (or disappears).

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use sqt_actor::{run_actor, ActorSettings};
use sqt_common::{RowLayout, RunConfig};
use sqt_envs::make_env;
use sqt_transport::ipc::{ActorEndpoint, IpcActor, IpcDomain};
use sqt_transport::seconds;

use crate::cli::ActorArgs;

/// Runs one actor process.
///
/// # Errors
/// No config within the deadline, a bad id or env, no learner within the peer timeout, a
/// learner that went away, or a policy that does not fit this actor's env.
pub fn run(args: &ActorArgs) -> Result<()> {
    let mut config = wait_for_config(&args.run, Duration::from_secs_f64(args.config_timeout_s))?;
    if let Some(env) = &args.env {
        config.env.clone_from(env);
    }
    if args.id as usize >= config.actors {
        bail!(
            "actor id {} is out of range: run {} is configured for {} actor(s) (ids 0 to {})",
            args.id,
            args.run.display(),
            config.actors,
            config.actors - 1
        );
    }
    let spec = make_env(&config.env, config.physics)?.spec().clone();
    let settings = ActorSettings {
        first_episode: args.first_episode,
        first_env_step: args.first_env_step,
        ..ActorSettings::from_config(&config, &spec, args.id, args.restart)
    };
    let domain = IpcDomain::for_run_dir(&args.run)
        .with_context(|| format!("resolving run directory {}", args.run.display()))?;
    let mut transport = IpcActor::open(ActorEndpoint {
        domain,
        num_actors: config.actors,
        actor_id: args.id,
        incarnation: args.restart,
        rows: RowLayout {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
        },
        transitions_per_batch: settings.transitions_per_batch,
        peer_timeout: settings.peer_timeout,
    })?;
    eprintln!(
        "sqt-actor {}: {} (restart {}), waiting up to {} for the learner's first policy on run {}",
        args.id,
        spec.name,
        args.restart,
        seconds(settings.peer_timeout),
        args.run.display()
    );
    let result = run_actor(&mut transport, &settings);
    // Keep the ports alive a moment so the last batch and report (a failure report too) reach
    // the learner: a publisher that exits right after sending can lose the sample.
    std::thread::sleep(Duration::from_millis(300));
    // The message already holds its cause's text (as a chain it would say it twice), and
    // `sqt-actor K:` starts the line already.
    let stats = result.map_err(|e| {
        let text = e.to_string();
        let prefix = format!("actor {}: ", args.id);
        anyhow!("{}", text.strip_prefix(&prefix).unwrap_or(&text))
    })?;
    eprintln!(
        "sqt-actor {}: stopped by the learner after {} env steps, {} episodes, {} evaluations",
        args.id, stats.env_steps, stats.episodes, stats.evaluations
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
