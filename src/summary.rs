//! `summary.json`: what a finished (or signal-stopped) run reports, as one typed record that
//! `sqt train` writes, the supervisor completes with the actors' restarts, and `sqt table`,
//! `sqt plot`, `sqt sweep` and the run-directory checks read back.
//!
//! The file is JSON for the user's own tools (jq, pandas); reading it back goes through
//! [`RunSummary::read`], whose errors name the file and the key path that is wrong
//! (`evaluations[1].mean: invalid type: string "x", expected f64`).

use std::fs;
use std::io::Write as _;
use std::path::Path;

use serde::{Deserialize, Serialize};
use sqt_common::{ClipOrder, EvaluationReport, PenaltyPlacement};
use thiserror::Error;

/// One evaluation, as `summary.json`'s `evaluations` and the recordings' `/evaluations` topic
/// hold it: the returns and episode lengths, and the overestimation probe where one was taken.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvaluationSummary {
    /// Total env steps of the run when it was requested.
    pub env_steps: u64,
    /// Policy version evaluated.
    pub policy_version: u64,
    /// Mean return over the episodes.
    pub mean: f64,
    /// Lowest return.
    pub min: f64,
    /// Highest return.
    pub max: f64,
    /// One return per episode.
    pub returns: Vec<f64>,
    /// One length (env steps) per episode, beside `returns`; empty in runs made before
    /// lengths were recorded.
    #[serde(default)]
    pub lengths: Vec<u32>,
    /// Mean episode length (absent where `lengths` is empty).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_length: Option<f64>,
    /// Learner wall-clock seconds since the run began, across resumes (absent in runs made
    /// before it was recorded).
    #[serde(default)]
    pub wall_s: Option<f64>,
    /// The overestimation probe; its keys sit beside the returns' (`q_estimate`, `q_bias`, …)
    /// and are absent where no probe was taken.
    #[serde(flatten)]
    pub probe: ProbeSummary,
}

/// The overestimation probe of one evaluation (`docs/statistics.md`): every field is `None`
/// together, where no state was eligible or the run predates the probe.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ProbeSummary {
    /// Mean over the probe states of min over the heads of Q(s, π(s)).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_estimate: Option<f64>,
    /// Mean over the states and the heads of Q(s, π(s)).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_estimate_mean_heads: Option<f64>,
    /// Mean discounted return obtained from the states.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mc_return: Option<f64>,
    /// `q_estimate − mc_return`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_bias: Option<f64>,
    /// `q_bias / mean |mc_return|`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_bias_relative: Option<f64>,
    /// States the estimate averages over.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probe_states: Option<u64>,
    /// States far enough from a truncation (before thinning).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probe_eligible: Option<u64>,
    /// States the evaluation visited.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probe_visited: Option<u64>,
}

impl From<&EvaluationReport> for EvaluationSummary {
    fn from(e: &EvaluationReport) -> Self {
        let probe = e
            .q_probe
            .as_ref()
            .map_or_else(ProbeSummary::default, |p| ProbeSummary {
                q_estimate: Some(p.q_estimate),
                q_estimate_mean_heads: Some(p.q_estimate_mean_heads),
                mc_return: Some(p.mc_return),
                q_bias: Some(p.q_bias()),
                q_bias_relative: Some(p.q_bias_relative()),
                probe_states: Some(p.states),
                probe_eligible: Some(p.eligible),
                probe_visited: Some(p.visited),
            });
        EvaluationSummary {
            env_steps: e.env_steps,
            policy_version: e.policy_version,
            mean: e.mean(),
            min: e.min(),
            max: e.max(),
            returns: e.returns.clone(),
            lengths: e.lengths.clone(),
            mean_length: e.mean_length(),
            wall_s: e.wall_s,
            probe,
        }
    }
}

/// The remote actors of a run served by `sqt-learner --listen`, as its last learner process
/// counted them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RemoteSummary {
    /// Actor ids that joined over zenoh.
    pub actors: Vec<u32>,
    /// Joins refused (a wrong key, another sqt version, an id out of range or taken).
    pub refused_joins: u64,
    /// Messages dropped unread (a code that does not check, a replay, a sender not in the run).
    pub refused_messages: u64,
    /// Connections to the port that zenoh closed before they were a session: no zenoh peer
    /// (random bytes, another protocol). Absent from the summaries of older sqt builds.
    #[serde(default)]
    pub refused_connections: u64,
}

/// The learner's policy lag: how many versions behind the newest the policy that acted a
/// batch was.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyLagSummary {
    /// Smallest lag.
    pub min: u64,
    /// Mean lag over the batches.
    pub mean: f64,
    /// Largest lag.
    pub max: u64,
    /// Batches measured.
    pub batches: u64,
}

/// Where the learner's wall-clock time went, in seconds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerTimeSummary {
    /// Blocked in the transport, waiting for transitions or reports.
    pub waiting: f64,
    /// Taking queued messages, validating batches and storing their rows.
    pub ingest: f64,
    /// Training iterations.
    pub update: f64,
    /// Exporting and broadcasting policy weights.
    pub publish: f64,
    /// Everything else.
    pub other: f64,
}

/// The sqt build that runs: its version and the git commit it was built from
/// (`0.1.0 (commit 1234abcd5678)`).
pub const SQT_BUILD: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (commit ",
    env!("SQT_COMMIT"),
    ")"
);

/// The run's results in its directory, written at its end.
pub const SUMMARY_FILE: &str = "summary.json";

/// A run's `summary.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// The sqt build that wrote it ([`SQT_BUILD`]; absent from summaries older than it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sqt_version: Option<String>,
    /// Env name.
    pub env: String,
    /// Algorithm name (`td3`, `sqt-td7`, …).
    pub algo: String,
    /// Run seed.
    pub seed: u64,
    /// Whether the actors and the learner were step-locked (`--sync`).
    pub sync: bool,
    /// Uniform-random steps before the policy acts (`0`: the env's default).
    pub start_steps: u64,
    /// Critic heads.
    pub critic_heads: usize,
    /// Target penalty name (`none`, `sqt`, …).
    pub penalty: String,
    /// SQT's α.
    pub alpha: f64,
    /// Where SQT's penalty enters the target.
    pub penalty_placement: PenaltyPlacement,
    /// Whether SQT's penalty comes before or after the clip.
    pub clip_order: ClipOrder,
    /// Env step from which the penalty applies.
    pub penalty_start: u64,
    /// Whether TD7's policy checkpoints were used.
    pub use_checkpoints: bool,
    /// Env steps at the end.
    pub env_steps: u64,
    /// Updates at the end.
    pub updates: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// The last evaluation's mean return (`None`: stopped by a signal before any).
    pub final_eval_return: Option<f64>,
    /// The last evaluation's lowest return.
    pub final_eval_min: Option<f64>,
    /// The last evaluation's highest return.
    pub final_eval_max: Option<f64>,
    /// The best evaluation's mean return.
    pub best_eval_return: Option<f64>,
    /// Stopped at the return threshold before its steps.
    pub stopped_early: bool,
    /// Stopped by a signal: resumable, not finished.
    pub stopped_by_signal: bool,
    /// Stopped because training diverged: where and how (`diverged at update 12: the critic
    /// loss is NaN; …`). Its evaluations are those before; the newest checkpoint holds the
    /// last good weights, and no `final_policy.bin` is written.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diverged: Option<String>,
    /// Every evaluation, in the order taken.
    pub evaluations: Vec<EvaluationSummary>,
    /// Transition batches the learner refused (malformed rows).
    pub rejected_batches: u64,
    /// Run in one process.
    pub single_process: bool,
    /// Actor processes (1 in one process).
    pub actors: usize,
    /// Actor processes that died.
    pub actor_failures: u64,
    /// Restarts per actor (multi-process runs; written by the supervisor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_restarts: Option<Vec<u64>>,
    /// Actors that joined over zenoh (runs of `sqt-learner --listen`; written by it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub remote: Option<RemoteSummary>,
    /// Env step from which the learner trained.
    pub training_from_step: Option<u64>,
    /// Samples drawn per inserted transition, measured.
    pub measured_utd: Option<f64>,
    /// Samples drawn per inserted transition, asked for.
    pub target_utd: f64,
    /// The policy lag.
    pub policy_lag: PolicyLagSummary,
    /// The policy weights' layout (`final_policy.bin`).
    pub policy_layout: String,
    /// FNV-1a hash of `final_policy.bin`, for bit-identical comparisons.
    pub policy_weights_fnv1a: String,
    /// Where the learner's time went.
    pub learner_time_s: LearnerTimeSummary,
    /// Wall-clock seconds of the run's last segment.
    pub wall_s: f64,
    /// Env steps per wall-clock second.
    pub env_steps_per_s: f64,
    /// Updates per wall-clock second.
    pub updates_per_s: f64,
}

/// A `summary.json` that could not be read or written.
#[derive(Debug, Error)]
pub enum SummaryError {
    /// The file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// Why (in the message, so not also a `source`, which would print it twice).
        error: std::io::Error,
    },
    /// Not JSON at all.
    #[error("{path} is not valid JSON: {error}")]
    NotJson {
        /// The file.
        path: String,
        /// Where parsing stopped (in the message, not also a `source`).
        error: serde_json::Error,
    },
    /// JSON, but a key is missing or of the wrong type.
    #[error("{path}: {}{message}", if key.is_empty() { String::new() } else { format!("{key}: ") })]
    Malformed {
        /// The file.
        path: String,
        /// The key path that is wrong (`evaluations[1].mean`); empty for the top level (a
        /// missing key).
        key: String,
        /// What is wrong with it.
        message: String,
    },
}

impl RunSummary {
    /// Reads `path`.
    ///
    /// # Errors
    /// The file cannot be read, is not JSON, or a key is missing or of the wrong type (the
    /// error names the key's path).
    pub fn read(path: &Path) -> Result<RunSummary, SummaryError> {
        let text = fs::read_to_string(path).map_err(|error| SummaryError::Io {
            path: path.display().to_string(),
            error,
        })?;
        Self::parse(&text, path)
    }

    /// Parses `text`, read from `path` (named in errors).
    ///
    /// # Errors
    /// See [`RunSummary::read`].
    pub fn parse(text: &str, path: &Path) -> Result<RunSummary, SummaryError> {
        let path = path.display().to_string();
        // Syntax first, so that a truncated file says so rather than naming a key.
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|error| SummaryError::NotJson {
                path: path.clone(),
                error,
            })?;
        let summary: RunSummary = serde_path_to_error::deserialize(value).map_err(|e| {
            let key = e.path().to_string();
            SummaryError::Malformed {
                path: path.clone(),
                key: if key == "." { String::new() } else { key },
                message: e.into_inner().to_string(),
            }
        })?;
        // Lengths pair with returns episode by episode, or are absent (older runs).
        for (i, e) in summary.evaluations.iter().enumerate() {
            if !e.lengths.is_empty() && e.lengths.len() != e.returns.len() {
                return Err(SummaryError::Malformed {
                    path,
                    key: format!("evaluations[{i}].lengths"),
                    message: format!(
                        "{} lengths for {} returns: one per episode, or none",
                        e.lengths.len(),
                        e.returns.len()
                    ),
                });
            }
        }
        Ok(summary)
    }

    /// Writes it to `path`, pretty-printed, with a closing newline.
    ///
    /// # Errors
    /// The file cannot be written.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).expect("a summary serialises to JSON");
        fs::File::create(path).and_then(|mut file| writeln!(file, "{text}"))
    }

    /// Reads the summary of run directory `run_dir`, lets `change` add to it what another
    /// process knows (the supervisor its restarts, a listening learner its remote actors) and
    /// writes it back.
    ///
    /// # Errors
    /// The summary cannot be read or written.
    pub fn amend(run_dir: &Path, change: impl FnOnce(&mut RunSummary)) -> anyhow::Result<()> {
        use anyhow::Context as _;
        let path = run_dir.join(SUMMARY_FILE);
        let mut summary = Self::read(&path).context("reading the learner's summary.json")?;
        change(&mut summary);
        summary
            .write(&path)
            .with_context(|| format!("writing {}", path.display()))
    }

    /// Whether the run ran its `steps` (or stopped early at its return threshold), rather
    /// than being stopped by a signal to be resumed.
    pub fn finished(&self, steps: u64) -> bool {
        !self.stopped_by_signal && (self.stopped_early || self.env_steps >= steps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn evaluation(env_steps: u64, mean: f64) -> EvaluationSummary {
        EvaluationSummary {
            env_steps,
            policy_version: env_steps,
            mean,
            min: mean - 1.0,
            max: mean + 1.0,
            returns: vec![mean - 1.0, mean + 1.0],
            lengths: vec![1000, 20],
            mean_length: Some(510.0),
            wall_s: Some(1.5),
            probe: ProbeSummary::default(),
        }
    }

    #[test]
    fn an_evaluation_without_a_probe_has_no_probe_keys() {
        let v = serde_json::to_value(evaluation(100, 3.0)).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                "env_steps",
                "lengths",
                "max",
                "mean",
                "mean_length",
                "min",
                "policy_version",
                "returns",
                "wall_s"
            ]
        );
        let back: EvaluationSummary = serde_json::from_value(v).unwrap();
        assert_eq!(back, evaluation(100, 3.0));
    }

    #[test]
    fn a_probe_round_trips_beside_the_returns() {
        let mut e = evaluation(100, 3.0);
        e.probe = ProbeSummary {
            q_estimate: Some(12.0),
            q_estimate_mean_heads: Some(13.0),
            mc_return: Some(10.0),
            q_bias: Some(2.0),
            q_bias_relative: Some(0.2),
            probe_states: Some(64),
            probe_eligible: Some(80),
            probe_visited: Some(100),
        };
        let v = serde_json::to_value(&e).unwrap();
        assert_eq!(v["q_bias"], 2.0);
        assert_eq!(v["probe_visited"], 100);
        assert_eq!(serde_json::from_value::<EvaluationSummary>(v).unwrap(), e);
    }

    #[test]
    fn an_evaluation_from_before_lengths_reads_without_them() {
        let old = r#"{"env_steps": 5000, "policy_version": 3, "mean": 1.0, "min": 0.5,
                      "max": 1.5, "returns": [0.5, 1.5]}"#;
        let e: EvaluationSummary = serde_json::from_str(old).unwrap();
        assert_eq!((e.lengths.len(), e.mean_length), (0, None));
    }

    #[test]
    fn lengths_that_do_not_pair_with_the_returns_are_refused() {
        let text = r#"{"evaluations": [{"env_steps": 1, "policy_version": 0, "mean": 1.0,
            "min": 1.0, "max": 1.0, "returns": [1.0, 1.0], "lengths": [5]}]}"#;
        let committed = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("experiments/parity-hopper-v5/td3/s0/summary.json");
        let mut summary: serde_json::Value =
            serde_json::from_str(&fs::read_to_string(committed).unwrap()).unwrap();
        summary["evaluations"] =
            serde_json::from_str::<serde_json::Value>(text).unwrap()["evaluations"].clone();
        let err = RunSummary::parse(&summary.to_string(), Path::new("s.json")).unwrap_err();
        assert_eq!(
            err.to_string(),
            "s.json: evaluations[0].lengths: 1 lengths for 2 returns: one per episode, or none"
        );
    }

    #[test]
    fn an_amended_summary_keeps_every_float_to_the_bit() {
        // Doubles that a best-effort decimal parse reads one ulp off, and that one ulp then
        // moves across an f32 rounding boundary (TensorBoard's tags hold f32s).
        let doubles = [1.7707380652427673, 1.9255813956260681, 1.8948212265968323];
        let dir = std::env::temp_dir().join(format!("sqt-summary-bits-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let committed = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("experiments/parity-hopper-v5/td3/s0/summary.json");
        let mut summary = RunSummary::read(&committed).unwrap();
        let e = &mut summary.evaluations[0];
        (e.mean, e.returns[0]) = (doubles[0], doubles[1]);
        e.probe.q_estimate = Some(doubles[2]);
        summary.write(&dir.join(SUMMARY_FILE)).unwrap();
        RunSummary::amend(&dir, |_| {}).unwrap();
        let back = RunSummary::read(&dir.join(SUMMARY_FILE)).unwrap();
        fs::remove_dir_all(&dir).unwrap();
        let e = &back.evaluations[0];
        let read = [e.mean, e.returns[0], e.probe.q_estimate.unwrap()];
        assert_eq!(
            read.map(f64::to_bits),
            doubles.map(f64::to_bits),
            "{read:?}"
        );
    }

    #[test]
    fn a_wrong_key_is_named_with_its_path() {
        let text = r#"{"evaluations": [{"env_steps": 1, "mean": "x"}]}"#;
        let err = RunSummary::parse(text, Path::new("run/summary.json")).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.starts_with("run/summary.json: evaluations[0].mean: invalid type: string"),
            "{msg}"
        );
        assert!(matches!(err, SummaryError::Malformed { .. }), "{msg}");
        let err = RunSummary::parse("{}", Path::new("s.json")).unwrap_err();
        assert!(
            err.to_string().starts_with("s.json: missing field `env`"),
            "{err}"
        );
        let err = RunSummary::parse("{\"env\": ", Path::new("s.json")).unwrap_err();
        assert!(
            err.to_string().contains("s.json is not valid JSON"),
            "{err}"
        );
    }

    #[test]
    fn every_committed_summary_reads() {
        // The studies' summaries were written by earlier builds: the type must read them all.
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments");
        let mut stack = vec![root];
        let mut read = 0;
        while let Some(dir) = stack.pop() {
            for entry in fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    stack.push(path);
                } else if path.file_name() == Some("summary.json".as_ref()) {
                    let s = RunSummary::read(&path).unwrap_or_else(|e| panic!("{e}"));
                    assert!(!s.evaluations.is_empty(), "{}", path.display());
                    // Written again, it reads back the same.
                    let again = serde_json::to_string(&s).unwrap();
                    assert_eq!(RunSummary::parse(&again, &path).unwrap(), s);
                    read += 1;
                }
            }
        }
        assert!(read >= 20, "only {read} committed summaries found");
    }
}
