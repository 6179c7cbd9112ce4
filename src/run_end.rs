//! The end of a run, in either mode: its recording and event files closed, `final_policy.bin` and
//! `summary.json` written, what could not be saved reported, and the error that a run stopped
//! early ends with.

use std::fs;
use std::path::Path;

use anyhow::{bail, Result};
use sqt_common::{fnv1a, EnvSpec, EvaluationReport, PolicyLayout, RunConfig};
use sqt_learner::{LearnerEvent, LearnerOutcome, ResumePoint};

use crate::record::{next_recording_path, RunMessages, RunRecorder};
use crate::run_dir::{RunDir, FINAL_POLICY_FILE, SUMMARY_FILE};
use crate::stop_signal;
use crate::summary::{EvaluationSummary, LearnerTimeSummary, PolicyLagSummary, RunSummary};
use crate::tensorboard::{cut_after, Cut, EventWriter, TENSORBOARD_DIR};

/// The end of a run in either mode: closes its recording, writes `final_policy.bin` and
/// `summary.json`, and reports every output that could not be saved, with what that leaves.
pub(crate) fn finish_run(
    outputs: RunOutputs<'_>,
    config: &RunConfig,
    spec: &EnvSpec,
    outcome: &LearnerOutcome,
    wall_s: f64,
) -> Result<()> {
    let run_dir = outputs.run.path.clone();
    let (mut failed, resume) = outputs.finish();
    let unsaved = write_results(&run_dir, config, spec, outcome, wall_s)?;
    failed.extend(
        unsaved
            .iter()
            .map(|(file, e)| format!("{file} could not be written ({e})")),
    );
    if failed.is_empty() {
        return Ok(());
    }
    let mut left = vec![];
    if !unsaved.is_empty() {
        left.push("its results are not saved".to_owned());
    }
    left.extend(resume);
    bail!(
        "the run {} at {} env steps, but not everything could be saved in {}: {}{}",
        if outcome.stopped_by_signal {
            "was stopped"
        } else {
            "finished"
        },
        outcome.env_steps,
        run_dir.display(),
        failed.join("; "),
        if left.is_empty() {
            String::new()
        } else {
            format!(". So {}.", left.join(", and "))
        }
    )
}

/// The error a run stopped by a signal or by divergence ends with (after its summary, and
/// for a signal its checkpoint, are written); `resume` says what to run to resume it.
pub(crate) fn stopped_early_error(
    run_dir: &Path,
    outcome: &LearnerOutcome,
    resume: &str,
) -> Result<()> {
    if let Some(d) = &outcome.diverged {
        bail!(
            "{d}. summary.json in {} holds the evaluations before it, and any checkpoint there predates it",
            run_dir.display()
        );
    }
    if outcome.stopped_by_signal {
        let signal = stop_signal::first_signal().unwrap_or(libc::SIGTERM);
        return Err(stop_signal::StoppedBySignal {
            signal,
            message: format!(
                "stopped by {} at {} env steps ({} updates): the checkpoint and summary.json (stopped_by_signal: true) are in {}; run {resume} again to resume",
                stop_signal::signal_name(signal),
                outcome.env_steps,
                outcome.updates,
                run_dir.display(),
            ),
        }
        .into());
    }
    Ok(())
}

/// What a run's learner keeps besides the summary, in either mode: the run.mcap recording
/// (with `record`), the TensorBoard event files (with `tensorboard`), both fed the same
/// messages, and its checkpoints.
pub(crate) struct RunOutputs<'r> {
    run: &'r RunDir,
    messages: RunMessages,
    recorder: Option<RunRecorder>,
    tensorboard: Option<EventWriter>,
    /// Checkpoints that could not be written, and the latest one's error.
    failed_checkpoints: u64,
    checkpoint_error: Option<anyhow::Error>,
    /// Env steps of the newest checkpoint on disk (the one resumed from, until one is written).
    saved_at: Option<u64>,
}

impl<'r> RunOutputs<'r> {
    /// The outputs of a run segment. A resumed one first cuts the event files back to its
    /// checkpoint, whether or not it writes any itself, so that they hold one timeline.
    ///
    /// # Errors
    /// A checkpoint without its resume point, or a file that cannot be cut or created.
    pub(crate) fn new(run: &'r RunDir, config: &RunConfig, layout: PolicyLayout) -> Result<Self> {
        let resumed = run.resume.as_ref().map(ResumePoint::of).transpose()?;
        let resumed_at = resumed.map(|p| p.env_steps);
        let (tensorboard, cut) = match (config.tensorboard, resumed_at) {
            (true, _) => {
                let (writer, cut) = EventWriter::create(&run.path, resumed_at)?;
                (Some(writer), cut)
            }
            (false, Some(at)) => (None, cut_after(&run.path, at)?),
            (false, None) => (None, Cut::default()),
        };
        if let (Some(at), true) = (resumed_at, cut != Cut::default()) {
            println!(
                "{TENSORBOARD_DIR}/: cut back to the checkpoint at {at} env steps: {} event(s) past it{} dropped (the stopped run wrote them after its checkpoint; this run writes those steps again)",
                cut.events,
                if cut.unreadable_bytes > 0 {
                    format!(" and {} byte(s) of an unfinished record", cut.unreadable_bytes)
                } else {
                    String::new()
                }
            );
        }
        let recorder = if config.record {
            Some(RunRecorder::create(
                &next_recording_path(&run.path),
                config,
                layout,
            )?)
        } else {
            None
        };
        Ok(RunOutputs {
            run,
            messages: RunMessages::new(resumed),
            recorder,
            tensorboard,
            failed_checkpoints: 0,
            checkpoint_error: None,
            saved_at: resumed_at,
        })
    }

    pub(crate) fn on_event(&mut self, event: &LearnerEvent<'_>) {
        let message = self.messages.of(event);
        if let Some(r) = self.recorder.as_mut() {
            r.on_event(event, message.as_ref());
        }
        if let (Some(t), Some(m)) = (self.tensorboard.as_mut(), &message) {
            t.on_message(m);
        }
        if let LearnerEvent::Checkpoint {
            payload, env_steps, ..
        } = event
        {
            match self.run.save_checkpoint(payload) {
                Ok(_) => self.saved_at = Some(*env_steps),
                Err(e) => {
                    self.failed_checkpoints += 1;
                    eprintln!(
                        "warning: the checkpoint at {env_steps} env steps could not be written ({} so far): {e:#}; stopped now, the run {}",
                        self.failed_checkpoints,
                        self.resumes_from()
                    );
                    self.checkpoint_error = Some(e);
                }
            }
        }
    }

    /// Where the run would resume if it stopped now.
    fn resumes_from(&self) -> String {
        match self.saved_at {
            Some(n) => format!("would resume from the checkpoint at {n} env steps"),
            None => "would have no checkpoint to resume from".to_owned(),
        }
    }

    /// Closes the recording and the event file; returns what could not be saved (recording,
    /// event files, checkpoints) and, if checkpoints were lost, where the run would resume.
    pub(crate) fn finish(self) -> (Vec<String>, Option<String>) {
        let mut failed = vec![];
        if let Some(r) = &self.checkpoint_error {
            failed.push(format!(
                "{} checkpoint(s) could not be written (the latest: {r:#})",
                self.failed_checkpoints
            ));
        }
        let resume = self.checkpoint_error.as_ref().map(|_| match self.saved_at {
            Some(n) => format!("a resume starts from the checkpoint at {n} env steps"),
            None => "it has no checkpoint to resume from".to_owned(),
        });
        if let Some(r) = self.recorder {
            if let Err(e) = r.finish() {
                failed.push(format!("the recording could not be finished ({e:#})"));
            }
        }
        if let Some(t) = self.tensorboard {
            if let Err(e) = t.finish() {
                failed.push(format!(
                    "the TensorBoard event files could not be written ({e:#})"
                ));
            }
        }
        (failed, resume)
    }
}

/// Writes `final_policy.bin` and `summary.json` and prints the closing lines (those too if
/// a file cannot be written: the figures are not lost with it); returns the files that could
/// not be written, each with why.
pub(crate) fn write_results(
    run_dir: &Path,
    config: &RunConfig,
    spec: &EnvSpec,
    outcome: &LearnerOutcome,
    wall_s: f64,
) -> Result<Vec<(&'static str, std::io::Error)>> {
    let policy_bytes: Vec<u8> = outcome
        .final_policy
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let mut unsaved = vec![];
    // A diverged run's weights are not finite: its newest checkpoint holds the last good ones.
    if outcome.diverged.is_none() {
        if let Err(e) = fs::write(run_dir.join(FINAL_POLICY_FILE), &policy_bytes) {
            unsaved.push((FINAL_POLICY_FILE, e));
        }
    }
    // A run stopped by a signal or by divergence may stop before its first evaluation is in.
    let final_eval = match outcome.final_evaluation() {
        Some(e) => Some(e),
        None if outcome.stopped_by_signal || outcome.diverged.is_some() => None,
        None => bail!("the run ended without an evaluation"),
    };
    let summary = summary_of(config, spec, outcome, final_eval, &policy_bytes, wall_s);
    if let Err(e) = summary.write(&run_dir.join(SUMMARY_FILE)) {
        unsaved.push((SUMMARY_FILE, e));
    }
    print_closing(outcome, final_eval, wall_s);
    Ok(unsaved)
}

/// The run's `summary.json`: its settings, what it did, its evaluations and its timings.
fn summary_of(
    config: &RunConfig,
    spec: &EnvSpec,
    outcome: &LearnerOutcome,
    final_eval: Option<&EvaluationReport>,
    policy_bytes: &[u8],
    wall_s: f64,
) -> RunSummary {
    RunSummary {
        sqt_version: Some(crate::summary::SQT_BUILD.to_owned()),
        env: config.env.clone(),
        algo: config.algo.name().to_owned(),
        seed: config.seed,
        sync: config.sync,
        start_steps: config.start_steps.unwrap_or(0),
        critic_heads: config.critic_heads(),
        penalty: config.resolved_penalty().name().to_owned(),
        alpha: config.alpha,
        penalty_placement: config.penalty_placement,
        clip_order: config.clip_order,
        penalty_start: config.penalty_start,
        use_checkpoints: config.algo.is_td7() && config.use_checkpoints,
        env_steps: outcome.env_steps,
        updates: outcome.updates,
        episodes: outcome.episodes,
        final_eval_return: final_eval.map(EvaluationReport::mean),
        final_eval_min: final_eval.map(EvaluationReport::min),
        final_eval_max: final_eval.map(EvaluationReport::max),
        best_eval_return: outcome.best_eval_return(),
        stopped_early: outcome.stopped_early,
        stopped_by_signal: outcome.stopped_by_signal,
        diverged: outcome.diverged.map(|d| d.to_string()),
        evaluations: outcome
            .evaluations
            .iter()
            .map(EvaluationSummary::from)
            .collect(),
        rejected_batches: outcome.rejected_batches,
        single_process: config.single_process,
        actors: if config.single_process {
            1
        } else {
            config.actors
        },
        actor_failures: outcome.actor_failures,
        // The supervisor adds them, once its actors have stopped.
        actor_restarts: None,
        remote: None,
        training_from_step: outcome.train_from,
        measured_utd: outcome.measured_utd(),
        target_utd: config.samples_per_insert / config.batch_size as f64,
        policy_lag: PolicyLagSummary {
            min: outcome.policy_lag.min,
            mean: outcome.policy_lag.mean(),
            max: outcome.policy_lag.max,
            batches: outcome.policy_lag.batches,
        },
        policy_layout: config.policy_layout(spec.obs_dim, spec.act_dim).describe(),
        policy_weights_fnv1a: format!("{:016x}", fnv1a(policy_bytes)),
        learner_time_s: LearnerTimeSummary {
            waiting: outcome.time.waiting.as_secs_f64(),
            ingest: outcome.time.ingest.as_secs_f64(),
            update: outcome.time.update.as_secs_f64(),
            publish: outcome.time.publish.as_secs_f64(),
            other: outcome.time.other.as_secs_f64(),
        },
        wall_s,
        env_steps_per_s: outcome.env_steps as f64 / wall_s,
        updates_per_s: outcome.updates as f64 / wall_s,
    }
}

/// The closing lines: how the run ended, its steps and updates, its last evaluation.
fn print_closing(outcome: &LearnerOutcome, final_eval: Option<&EvaluationReport>, wall_s: f64) {
    println!(
        "{}: {} env steps, {} updates in {:.1} s ({:.0} updates/s){}",
        if outcome.diverged.is_some() {
            "diverged"
        } else if outcome.stopped_by_signal {
            "stopped"
        } else {
            "done"
        },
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
    if let Some(e) = final_eval {
        let ended_early = outcome.stopped_by_signal || outcome.diverged.is_some();
        let which = if ended_early { "latest" } else { "final" };
        println!("{which} evaluation return: {:.2}", e.mean());
    }
}
