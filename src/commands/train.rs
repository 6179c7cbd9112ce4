//! `sqt train`: resolve the config, prepare the run directory, then either supervise a learner
//! process and `actors` actor processes joined by iceoryx2 ([`crate::supervise`]) or, with
//! `--single-process`, run the actor and learner as two threads joined by the in-process
//! transport; the learner writes the summary.

use anyhow::{bail, Result};
use sqt_actor::{run_actor, ActorSettings};
use sqt_common::{EnvSpec, RunConfig};
use sqt_envs::make_run_env;
use sqt_learner::ResumePoint;
use sqt_transport::in_process;

use crate::cli::TrainArgs;
use crate::learner_session::LearnerSession;
use crate::run_dir::{RunDir, TrainRequest};
use crate::run_end::stopped_early_error;
use crate::run_setup::{build_learner_agent, resolve};

/// Runs `sqt train`.
pub fn train(args: &TrainArgs) -> Result<()> {
    let request = TrainRequest {
        run: args.run.as_deref(),
        config: args.config.as_deref(),
        overrides: &args.overrides,
        force: args.force,
    };
    let (config, run) = RunDir::open_for_training(&request, |config| {
        if !config.listen.is_empty() {
            bail!(
                "`listen` ({}) is for `sqt-learner --run DIR --listen ENDPOINT`, which serves remote actors beside the local ones you start; `sqt train` starts every actor of its run itself",
                config.listen
            );
        }
        resolve(config).map(drop)
    })?;
    let spec = make_run_env(&config)?.spec().clone();
    println!(
        "sqt train: {} on {} (obs {}, act {}), seed {}, {} env steps{}, {}, run dir {}",
        config.algo,
        spec.name,
        spec.obs_dim,
        spec.act_dim,
        config.seed,
        config.steps,
        if config.sync { ", step-locked" } else { "" },
        if config.single_process {
            "single process".to_owned()
        } else {
            format!("{} actor process(es)", config.actors)
        },
        run.path.display()
    );
    let resume_point = match &run.resume {
        Some(c) => {
            let point = ResumePoint::of(c)?;
            println!(
                "resuming from the checkpoint at {} env steps ({} episodes)",
                point.env_steps, point.episodes
            );
            point
        }
        None => ResumePoint::default(),
    };
    if config.single_process {
        train_in_process(&run, &config, &spec, resume_point)
    } else {
        // The learner process loads the same checkpoint from the run directory.
        crate::supervise::supervise(&run, &config, resume_point)
    }
}

/// The threaded mode: one actor thread and the learner, joined by the in-process transport;
/// resumes from the run's checkpoint, writes checkpoints, records run.mcap and shows progress.
fn train_in_process(
    run: &RunDir,
    config: &RunConfig,
    spec: &EnvSpec,
    resume_point: ResumePoint,
) -> Result<()> {
    let agent = build_learner_agent(config, spec)?;
    let settings = ActorSettings {
        first_episode: resume_point.episodes,
        first_env_step: resume_point.env_steps,
        ..ActorSettings::from_config(config, spec, 0, 0)
    };
    let (mut learner_end, mut actor_ends) = in_process(1);
    let mut actor_end = actor_ends.pop().expect("one actor end");
    let mut session = LearnerSession::new(run, config, spec, agent, resume_point.env_steps, true)?;
    let (outcome, actor_result) = std::thread::scope(|scope| {
        let actor = scope.spawn(|| run_actor(&mut actor_end, &settings));
        let outcome = session.run(&mut learner_end);
        if outcome.is_err() {
            // The actor sees the learner gone at once instead of waiting out its peer timeout.
            drop(learner_end);
        }
        (outcome, actor.join())
    });
    let actor_stats = match actor_result {
        Ok(r) => r,
        Err(_) => bail!("the actor thread panicked"),
    };
    // Both failed: the actor's failure is the cause unless the learner's error says it (an
    // actor's failure report), e.g. a stuck env's timeout before the learner's own.
    if let (Err(learner), Err(actor)) = (&outcome, &actor_stats) {
        let (learner, actor) = (format!("{learner:#}"), actor.to_string());
        if !learner.contains(&actor) {
            bail!(
                "{actor}
the learner then stopped too: {learner}"
            );
        }
    }
    let outcome = outcome?;
    // Its message holds its cause's text already: as a chain it would say it twice.
    actor_stats.map_err(|e| anyhow::anyhow!("{e}"))?;
    session.finish(&outcome)?;
    stopped_early_error(
        &run.path,
        &outcome,
        &format!("`sqt train --run {}`", run.path.display()),
    )
}
