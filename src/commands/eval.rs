//! `sqt eval --run DIR`: deterministic evaluation episodes of a saved run's evaluation policy
//! (TD7: its checkpoint policy) from its latest checkpoint, on the run's fixed eval seeds;
//! `--record` writes them, every body's pose per step, to `DIR/eval.mcap`, and `--trace FILE`
//! every step's observation, action and reward to FILE.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::json;
use sqt_actor::{evaluate_policy, EvalStep};
use sqt_common::{EvaluationReport, RunConfig};
use sqt_envs::make_run_env;

use crate::cli::EvalArgs;
use crate::record::{record_rollouts, Recorder};
use crate::run_dir::{self, CONFIG_FILE};
use crate::run_policy::{checkpoint_policy, CheckpointPolicy};

/// Runs `sqt eval` and prints one JSON line: `env_steps` of the checkpoint, `episodes`,
/// `mean`, `min`, `max`, `returns`, and each episode's length with their mean (`lengths`,
/// `mean_length`).
pub fn eval(args: &EvalArgs) -> Result<()> {
    let config = RunConfig::from_toml_file(&args.run.join(CONFIG_FILE))
        .with_context(|| format!("{} is not an sqt run directory", args.run.display()))?;
    // A recording writes into the run directory: only while no other process does.
    let mut lock = args.record.then(|| run_dir::lock(&args.run)).transpose()?;
    let mut env = make_run_env(&config)?;
    let spec = env.spec().clone();
    let CheckpointPolicy {
        net: mut policy,
        path,
        env_steps,
        passed_over,
    } = checkpoint_policy(&args.run, &config, &spec)?;
    if let Some(e) = passed_over {
        eprintln!("warning: {e}; evaluating {}", path.display());
    }
    let episodes = args.episodes.unwrap_or(config.eval_episodes);
    let mut recording = args
        .record
        .then(|| {
            let file = args.run.join("eval.mcap");
            if let Some(lock) = lock.as_mut() {
                lock.begin_writing();
            }
            Recorder::create(&file).map(|recorder| (recorder, file))
        })
        .transpose()?;
    let mut trace = args.trace.as_deref().map(StepTrace::create).transpose()?;
    let mut on_step = |s: &EvalStep<'_>| {
        if let Some(t) = trace.as_mut() {
            t.on_step(s);
        }
    };
    let done = match recording.as_mut() {
        Some((recorder, _)) => record_rollouts(
            recorder,
            env.as_mut(),
            &mut policy,
            config.seed,
            episodes,
            &mut on_step,
        )?,
        None => evaluate_policy(
            env.as_mut(),
            &mut policy,
            config.seed,
            episodes,
            &mut on_step,
            None,
        )?,
    };
    if let Some(t) = trace {
        t.finish()?;
    }
    let report = EvaluationReport {
        request: 0,
        policy_version: 0,
        env_steps,
        returns: done.returns,
        lengths: done.lengths,
        ..EvaluationReport::default()
    };
    if let Some((mut recorder, file)) = recording {
        recorder.evaluation(&report)?;
        recorder.finish()?;
        eprintln!("recorded {episodes} episodes into {}", file.display());
    }
    print_report(&report, episodes);
    Ok(())
}

/// The JSON line `sqt eval` prints.
fn print_report(report: &EvaluationReport, episodes: u32) {
    println!(
        "{}",
        json!({
            "env_steps": report.env_steps,
            "episodes": episodes,
            "mean": report.mean(),
            "min": report.min(),
            "max": report.max(),
            "returns": report.returns,
            "lengths": report.lengths,
            "mean_length": report.mean_length(),
        })
    );
}

/// `--trace FILE`: one JSON line per env step of the evaluation, `{"episode", "step" (its
/// index in the episode, from 0), "obs" (what the policy saw), "action" (what the env got, in
/// its units), "reward"}`. f32 values are written in their shortest exact form, so a reader
/// gets the very numbers sqt used.
struct StepTrace {
    out: BufWriter<File>,
    path: PathBuf,
    /// The first write that failed (the episodes go on; `finish` reports it).
    error: Option<std::io::Error>,
}

impl StepTrace {
    fn create(path: &Path) -> Result<Self> {
        let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        Ok(StepTrace {
            out: BufWriter::new(file),
            path: path.to_owned(),
            error: None,
        })
    }

    fn on_step(&mut self, s: &EvalStep<'_>) {
        let Some(taken) = &s.taken else { return };
        if self.error.is_some() {
            return;
        }
        let line = json!({
            "episode": s.episode,
            "step": s.step - 1,
            "obs": taken.obs,
            "action": taken.action,
            "reward": taken.reward,
        });
        if let Err(e) = writeln!(self.out, "{line}") {
            self.error = Some(e);
        }
    }

    fn finish(mut self) -> Result<()> {
        let flushed = match self.error.take() {
            Some(e) => Err(e),
            None => self.out.flush(),
        };
        flushed.with_context(|| format!("writing {}", self.path.display()))
    }
}
