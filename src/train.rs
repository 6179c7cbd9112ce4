//! `sqt train`: resolve the config, prepare the run directory, then either supervise a learner
//! process and `actors` actor processes joined by iceoryx2 ([`crate::supervise`]) or, with
//! `--single-process`, run the actor and learner as two threads joined by the in-process
//! transport; the learner writes the summary.

use std::collections::VecDeque;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::json;
use sqt_actor::{run_actor, ActorSettings};
use sqt_common::transport::in_process;
use sqt_common::{fnv1a, EnvSpec, EvaluationReport, RunConfig};
use sqt_envs::make_env;
use sqt_learner::{build_agent, run_learner, Agent, LearnerEvent, LearnerOutcome, Progress};

use crate::cli::TrainArgs;

/// Runs `sqt train`.
pub fn train(args: &TrainArgs) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => RunConfig::from_toml_file(path)?,
        None => RunConfig::default(),
    };
    args.overrides.apply(&mut config);
    let spec = resolve(&mut config)?;
    let run_dir = prepare_run_dir(args.run.as_deref(), &config)?;
    fs::write(run_dir.join("config.toml"), config.to_toml()).context("writing config.toml")?;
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
        run_dir.display()
    );
    if config.single_process {
        train_in_process(&run_dir, &config, &spec)
    } else {
        crate::supervise::supervise(&run_dir, &config)
    }
}

/// Validates `config`, resolves its start-up steps from the env, and returns the env's spec.
pub(crate) fn resolve(config: &mut RunConfig) -> Result<EnvSpec> {
    config.validate()?;
    let spec = make_env(&config.env)?.spec().clone();
    config.start_steps = Some(config.resolved_start_steps(spec.default_start_steps));
    Ok(spec)
}

/// The learner's agent, checked to export the policy layout the actors expect.
pub(crate) fn build_checked_agent(config: &RunConfig, spec: &EnvSpec) -> Result<Box<dyn Agent>> {
    let agent = build_agent(config, spec.obs_dim, spec.act_dim)?;
    let expected = config.policy_layout(spec.obs_dim, spec.act_dim);
    if agent.policy_layout() != expected {
        bail!(
            "internal: the learner exports {} but actors expect {}",
            agent.policy_layout().describe(),
            expected.describe()
        );
    }
    Ok(agent)
}

fn train_in_process(run_dir: &Path, config: &RunConfig, spec: &EnvSpec) -> Result<()> {
    let mut agent = build_checked_agent(config, spec)?;
    let start_steps = config.start_steps.unwrap_or(0);
    let settings = ActorSettings::from_config(config, spec, 0, 0);
    let (mut learner_end, mut actor_ends) = in_process(1);
    let mut actor_end = actor_ends.pop().expect("one actor end");

    let mut printer = EventPrinter::new(config);
    let started = Instant::now();
    let (outcome, actor_result) = std::thread::scope(|scope| {
        let actor = scope.spawn(|| run_actor(&mut actor_end, &settings));
        let outcome = run_learner(
            &mut learner_end,
            agent.as_mut(),
            config,
            start_steps,
            u64::from(spec.max_episode_steps),
            &mut |e| printer.show(e),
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
    write_results(run_dir, config, spec, &outcome, wall_s)
}

/// Prints a run's events: evaluations, rejected batches, actor failures and joins, and a
/// progress line (rates, measured UTD, policy lag, latest returns) every few seconds.
pub(crate) struct EventPrinter {
    started: Instant,
    batch_size: usize,
    last: Option<(Instant, Progress)>,
    latest_returns: VecDeque<f64>,
}

impl EventPrinter {
    pub(crate) fn new(config: &RunConfig) -> Self {
        EventPrinter {
            started: Instant::now(),
            batch_size: config.batch_size,
            last: None,
            latest_returns: VecDeque::new(),
        }
    }

    pub(crate) fn show(&mut self, event: &LearnerEvent<'_>) {
        let t = self.started.elapsed().as_secs_f64();
        match event {
            LearnerEvent::Evaluation(e) => println!(
                "[{:>8} env steps | {t:>7.1} s] eval return {:>9.2} (min {:.2}, max {:.2}) policy v{}",
                e.env_steps,
                e.mean(),
                e.min(),
                e.max(),
                e.policy_version
            ),
            LearnerEvent::Rejected { actor_id, reason } => {
                eprintln!("warning: rejected a batch from actor {actor_id}: {reason}")
            }
            LearnerEvent::ActorFailed { actor_id, message } => {
                eprintln!("warning: actor {actor_id} failed, the run goes on without it until it is back: {message}")
            }
            LearnerEvent::Joined { actor_id } => {
                println!("[{t:>7.1} s] actor {actor_id} joined")
            }
            LearnerEvent::Left { actor_id } => {
                eprintln!("warning: actor {actor_id}'s process is gone; the run goes on without it until it is back")
            }
            LearnerEvent::Episode(e) => {
                self.latest_returns.push_back(e.episode_return);
                if self.latest_returns.len() > 3 {
                    self.latest_returns.pop_front();
                }
            }
            LearnerEvent::Progress(p) => {
                let now = Instant::now();
                let (since, before) = match &self.last {
                    Some((at, before)) => (*at, before.clone()),
                    None => (self.started, Progress::default()),
                };
                let dt = now.duration_since(since).as_secs_f64().max(1e-9);
                let steps = p.env_steps - before.env_steps;
                let updates = p.updates - before.updates;
                let utd = if steps > 0 {
                    format!("{:.2}", updates as f64 / steps as f64)
                } else {
                    "-".to_owned()
                };
                let lag = &p.recent_lag;
                let returns: Vec<String> = self
                    .latest_returns
                    .iter()
                    .map(|r| format!("{r:.1}"))
                    .collect();
                println!(
                    "[{:>8} env steps | {t:>7.1} s] {:.0} env steps/s, {:.0} updates/s ({:.0} samples/s), UTD {utd}, policy lag min/avg/max {}/{:.1}/{}, latest returns [{}]",
                    p.env_steps,
                    steps as f64 / dt,
                    updates as f64 / dt,
                    (updates as f64 * self.batch_size as f64) / dt,
                    lag.min,
                    lag.mean(),
                    lag.max,
                    returns.join(", ")
                );
                self.last = Some((now, (*p).clone()));
            }
        }
    }
}

/// Writes `final_policy.bin` and `summary.json` and prints the closing lines.
pub(crate) fn write_results(
    run_dir: &Path,
    config: &RunConfig,
    spec: &EnvSpec,
    outcome: &LearnerOutcome,
    wall_s: f64,
) -> Result<()> {
    let start_steps = config.start_steps.unwrap_or(0);
    let expected = config.policy_layout(spec.obs_dim, spec.act_dim);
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
        "single_process": config.single_process,
        "actors": if config.single_process { 1 } else { config.actors },
        "actor_failures": outcome.actor_failures,
        "measured_utd": outcome.measured_utd(start_steps),
        "target_utd": config.samples_per_insert / config.batch_size as f64,
        "policy_lag": {
            "min": outcome.policy_lag.min,
            "mean": outcome.policy_lag.mean(),
            "max": outcome.policy_lag.max,
            "batches": outcome.policy_lag.batches,
        },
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
