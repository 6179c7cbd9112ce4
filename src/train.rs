//! `sqt train`: resolve the config, prepare the run directory, run the actor and learner
//! (single process: two threads joined by the in-process transport), write the summary.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::json;
use sqt_actor::{run_actor, ActorSettings};
use sqt_common::transport::in_process;
use sqt_common::{fnv1a, EvaluationReport, RunConfig};
use sqt_envs::make_env;
use sqt_learner::{build_agent, run_learner, LearnerEvent};

use crate::cli::TrainArgs;

/// Runs `sqt train`.
pub fn train(args: &TrainArgs) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => RunConfig::from_toml_file(path)?,
        None => RunConfig::default(),
    };
    args.overrides.apply(&mut config);
    config.validate()?;
    if !config.single_process {
        bail!("multi-process training needs the iceoryx2 transport, which this build does not have yet; run with --single-process");
    }
    let spec = make_env(&config.env)?.spec().clone();
    let start_steps = config.resolved_start_steps(spec.default_start_steps);
    config.start_steps = Some(start_steps);

    let run_dir = prepare_run_dir(args.run.as_deref(), &config)?;
    fs::write(run_dir.join("config.toml"), config.to_toml()).context("writing config.toml")?;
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

    let mut agent = build_agent(&config, spec.obs_dim, spec.act_dim)?;
    let expected = config.policy_layout(spec.obs_dim, spec.act_dim);
    if agent.policy_layout() != expected {
        bail!(
            "internal: the learner exports {} but actors expect {}",
            agent.policy_layout().describe(),
            expected.describe()
        );
    }
    let settings = ActorSettings::from_config(&config, &spec, 0, 0);
    let (mut learner_end, mut actor_ends) = in_process(1);
    let mut actor_end = actor_ends.pop().expect("one actor end");

    let started = Instant::now();
    let mut on_event = |event: &LearnerEvent<'_>| match event {
        LearnerEvent::Evaluation(e) => println!(
            "[{:>8} env steps | {:>7.1} s] eval return {:>9.2} (min {:.2}, max {:.2}) policy v{}",
            e.env_steps,
            started.elapsed().as_secs_f64(),
            e.mean(),
            e.min(),
            e.max(),
            e.policy_version
        ),
        LearnerEvent::Rejected { actor_id, reason } => {
            eprintln!("warning: rejected a batch from actor {actor_id}: {reason}")
        }
        LearnerEvent::Episode(_) => {}
    };
    let (outcome, actor_result) = std::thread::scope(|scope| {
        let actor = scope.spawn(|| run_actor(&mut actor_end, &settings));
        let outcome = run_learner(
            &mut learner_end,
            agent.as_mut(),
            &config,
            start_steps,
            u64::from(spec.max_episode_steps),
            &mut on_event,
        );
        (outcome, actor.join())
    });
    let wall_s = started.elapsed().as_secs_f64();
    let actor_stats = match actor_result {
        Ok(r) => r,
        Err(_) => bail!("the actor thread panicked"),
    };
    let outcome = outcome?;
    actor_stats?;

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

/// The run directory: `dir` if it is new or empty, else a fresh one under `runs/`.
fn prepare_run_dir(dir: Option<&Path>, config: &RunConfig) -> Result<PathBuf> {
    let dir = match dir {
        Some(d) => d.to_path_buf(),
        None => {
            let stamp = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0);
            let base = format!("{}-{}-s{}-{stamp}", config.env, config.algo, config.seed);
            let mut candidate = Path::new("runs").join(&base);
            let mut n = 1;
            while candidate.exists() {
                candidate = Path::new("runs").join(format!("{base}-{n}"));
                n += 1;
            }
            candidate
        }
    };
    if dir.exists()
        && fs::read_dir(&dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .next()
            .is_some()
    {
        bail!(
            "run directory {} is not empty; pass a new --run directory (resuming a run is not supported yet)",
            dir.display()
        );
    }
    fs::create_dir_all(&dir)
        .with_context(|| format!("creating run directory {}", dir.display()))?;
    Ok(dir)
}
