//! `sqt train`: resolve the config, prepare the run directory, run the actor and learner
//! (single process: two threads joined by the in-process transport), write the summary.

use std::fs;
use std::io::Write;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::json;
use sqt_actor::{run_actor, ActorSettings};
use sqt_common::transport::in_process;
use sqt_common::{fnv1a, EvaluationReport};
use sqt_envs::make_env;
use sqt_learner::{build_agent, run_learner_from, LearnerEvent, ResumePoint};

use crate::cli::TrainArgs;
use crate::progress::Progress;
use crate::record::{next_recording_path, RunRecorder};
use crate::run_dir::{RunDir, TrainRequest};

/// Runs `sqt train`.
pub fn train(args: &TrainArgs) -> Result<()> {
    let request = TrainRequest {
        run: args.run.as_deref(),
        config: args.config.as_deref(),
        overrides: &args.overrides,
        force: args.force,
    };
    let (config, run) = RunDir::open_for_training(&request, |config| {
        config.validate()?;
        if !config.single_process {
            bail!("multi-process training needs the iceoryx2 transport, which this build does not have yet; run with --single-process");
        }
        let spec = make_env(&config.env)?.spec().clone();
        config.start_steps = Some(config.resolved_start_steps(spec.default_start_steps));
        Ok(())
    })?;
    let spec = make_env(&config.env)?.spec().clone();
    let start_steps = config.resolved_start_steps(spec.default_start_steps);
    let run_dir = run.path.clone();
    let resume_point = match &run.resume {
        Some(c) => ResumePoint::of(c)?,
        None => ResumePoint::default(),
    };
    println!(
        "sqt train: {} on {} (obs {}, act {}), seed {}, {} env steps{}, run dir {}",
        config.algo,
        spec.name,
        spec.obs_dim,
        spec.act_dim,
        config.seed,
        config.steps,
        if config.sync { ", step-locked" } else { "" },
        run_dir.display()
    );
    if run.resume.is_some() {
        println!(
            "resuming from the checkpoint at {} env steps ({} episodes)",
            resume_point.env_steps, resume_point.episodes
        );
    }

    let mut agent = build_agent(&config, spec.obs_dim, spec.act_dim)?;
    let expected = config.policy_layout(spec.obs_dim, spec.act_dim);
    if agent.policy_layout() != expected {
        bail!(
            "internal: the learner exports {} but actors expect {}",
            agent.policy_layout().describe(),
            expected.describe()
        );
    }
    let settings = ActorSettings {
        first_episode: resume_point.episodes,
        first_env_step: resume_point.env_steps,
        ..ActorSettings::from_config(&config, &spec, 0, 0)
    };
    let (mut learner_end, mut actor_ends) = in_process(1);
    let mut actor_end = actor_ends.pop().expect("one actor end");

    let mut recorder = if config.record {
        Some(RunRecorder::create(
            &next_recording_path(&run_dir),
            &config,
            expected.clone(),
        )?)
    } else {
        None
    };
    let mut progress = Progress::new(config.steps, resume_point.env_steps);
    let started = Instant::now();
    let mut checkpoint_error = None;
    let mut on_event = |event: &LearnerEvent<'_>| {
        if let Some(r) = recorder.as_mut() {
            r.on_event(event);
        }
        progress.on_event(event);
        match event {
            LearnerEvent::Evaluation(e) => progress.println(&format!(
            "[{:>8} env steps | {:>7.1} s] eval return {:>9.2} (min {:.2}, max {:.2}) policy v{}",
            e.env_steps,
            started.elapsed().as_secs_f64(),
            e.mean(),
            e.min(),
            e.max(),
            e.policy_version
        )),
            LearnerEvent::Rejected { actor_id, reason } => {
                eprintln!("warning: rejected a batch from actor {actor_id}: {reason}")
            }
            LearnerEvent::Checkpoint { payload, .. } => {
                if let Err(e) = run.save_checkpoint(payload) {
                    checkpoint_error.get_or_insert(e);
                }
            }
            LearnerEvent::Episode(_)
            | LearnerEvent::Metrics { .. }
            | LearnerEvent::EvaluatedPolicy { .. } => {}
        }
    };
    let (outcome, actor_result) = std::thread::scope(|scope| {
        let actor = scope.spawn(|| run_actor(&mut actor_end, &settings));
        let outcome = run_learner_from(
            &mut learner_end,
            agent.as_mut(),
            &config,
            start_steps,
            u64::from(spec.max_episode_steps),
            run.resume.as_ref(),
            &mut on_event,
        );
        (outcome, actor.join())
    });
    progress.finish();
    let wall_s = started.elapsed().as_secs_f64();
    let actor_stats = match actor_result {
        Ok(r) => r,
        Err(_) => bail!("the actor thread panicked"),
    };
    let outcome = outcome?;
    actor_stats?;
    if let Some(r) = recorder {
        r.finish().context("recording run.mcap")?;
    }
    if let Some(e) = checkpoint_error {
        return Err(e.context("the run finished, but a checkpoint could not be written"));
    }

    let policy_bytes: Vec<u8> = outcome
        .final_policy
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    fs::write(run_dir.join("final_policy.bin"), &policy_bytes)
        .context("writing final_policy.bin")?;
    let final_eval = outcome
        .final_evaluation()
        .context("the run ended without an evaluation")?;
    let summary = json!({
        "env": config.env,
        "algo": config.algo.name(),
        "seed": config.seed,
        "sync": config.sync,
        "start_steps": start_steps,
        "critic_heads": config.critic_heads(),
        "penalty": config.resolved_penalty().name(),
        "alpha": config.alpha,
        "penalty_placement": config.penalty_placement,
        "clip_order": config.clip_order,
        "penalty_start": config.penalty_start,
        "use_checkpoints": config.algo.is_td7() && config.use_checkpoints,
        "env_steps": outcome.env_steps,
        "updates": outcome.updates,
        "episodes": outcome.episodes,
        "final_eval_return": final_eval.mean(),
        "final_eval_min": final_eval.min(),
        "final_eval_max": final_eval.max(),
        "best_eval_return": outcome.best_eval_return(),
        "stopped_early": outcome.stopped_early,
        "evaluations": outcome.evaluations.iter().map(evaluation_json).collect::<Vec<_>>(),
        "rejected_batches": outcome.rejected_batches,
        "policy_layout": expected.describe(),
        "policy_weights_fnv1a": format!("{:016x}", fnv1a(&policy_bytes)),
        "wall_s": wall_s,
        "env_steps_per_s": outcome.env_steps as f64 / wall_s,
        "updates_per_s": outcome.updates as f64 / wall_s,
    });
    let mut file =
        fs::File::create(run_dir.join("summary.json")).context("writing summary.json")?;
    writeln!(file, "{}", serde_json::to_string_pretty(&summary)?)?;
    println!(
        "done: {} env steps, {} updates in {:.1} s ({:.0} updates/s){}",
        outcome.env_steps,
        outcome.updates,
        wall_s,
        outcome.updates as f64 / wall_s,
        if outcome.stopped_early {
            ", stopped early at the return threshold"
        } else {
            ""
        }
    );
    println!("final evaluation return: {:.2}", final_eval.mean());
    Ok(())
}

fn evaluation_json(e: &EvaluationReport) -> serde_json::Value {
    json!({
        "env_steps": e.env_steps,
        "policy_version": e.policy_version,
        "mean": e.mean(),
        "min": e.min(),
        "max": e.max(),
        "returns": e.returns,
    })
}
