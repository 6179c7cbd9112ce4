//! `sqt export DIR --onnx PATH`: the run's evaluation policy ([`crate::run_policy`]: its
//! latest checkpoint's, TD7's checkpoint policy where it keeps one) as an ONNX model
//! ([`crate::onnx`]) whose metadata names the run and the policy.

use std::path::Path;

use anyhow::{bail, Context, Result};
use sqt_common::RunConfig;
use sqt_envs::make_run_env;

use crate::onnx::policy_model;
use crate::run_dir::{CONFIG_FILE, FINAL_POLICY_FILE};
use crate::run_policy::{evaluates_checkpoint_policy, evaluation_policy, RunPolicy};
use crate::summary::SQT_BUILD;

/// Writes the evaluation policy of the run in `run` to `path` as an ONNX model, and says on
/// stderr which policy it was.
///
/// # Errors
/// `run` holds no run or no policy yet (see [`evaluation_policy`]); its policy does not fit
/// its task; `path` cannot be written.
pub(super) fn export_policy_onnx(run: &Path, path: &Path) -> Result<()> {
    let config = RunConfig::from_toml_file(&run.join(CONFIG_FILE))
        .with_context(|| format!("{} is not an sqt run directory", run.display()))?;
    let env = make_run_env(&config)?;
    let spec = env.spec();
    let policy = evaluation_policy(run, &config, spec)?;
    let layout = policy.net().layout();
    if (layout.obs_dim(), layout.act_dim()) != (spec.obs_dim, spec.act_dim) {
        bail!(
            "the policy of {} reads {} and writes {} values, but {} observes {} and takes {}",
            run.display(),
            layout.obs_dim(),
            layout.act_dim(),
            config.env,
            spec.obs_dim,
            spec.act_dim
        );
    }
    let which = if evaluates_checkpoint_policy(&config) {
        "checkpoint policy"
    } else {
        "current policy"
    };
    let (from, env_steps) = match &policy {
        RunPolicy::Checkpoint(c) => {
            if let Some(e) = &c.passed_over {
                eprintln!("warning: {e}; exporting {}", c.path.display());
            }
            let unfinished = if run.join(FINAL_POLICY_FILE).exists() {
                ""
            } else {
                " (the run has no final policy yet: it is still training, or was stopped before its end)"
            };
            (
                format!(
                    "the {which} of {}, at {} env steps{unfinished}",
                    c.path.display(),
                    c.env_steps
                ),
                Some(c.env_steps),
            )
        }
        RunPolicy::FinalPolicy { path, .. } => (
            format!(
                "{} (the run has no checkpoint left; its evaluations ran this policy)",
                path.display()
            ),
            None,
        ),
    };
    let mut metadata = vec![
        ("env", config.env.clone()),
        ("physics", config.physics.to_string()),
        ("algo", config.algo.to_string()),
        ("seed", config.seed.to_string()),
        ("obs_dim", spec.obs_dim.to_string()),
        ("act_dim", spec.act_dim.to_string()),
        ("action_low", serde_json::json!(spec.action_low).to_string()),
        (
            "action_high",
            serde_json::json!(spec.action_high).to_string(),
        ),
        ("policy", which.to_owned()),
        ("policy_layout", layout.describe()),
        ("sqt_version", SQT_BUILD.to_owned()),
    ];
    if let Some(steps) = env_steps {
        metadata.push(("env_steps", steps.to_string()));
    }
    let model = policy_model(policy.net(), spec, SQT_BUILD, &metadata);
    std::fs::write(path, model).with_context(|| format!("writing {}", path.display()))?;
    eprintln!("wrote {}: {from}", path.display());
    Ok(())
}
