//! Deterministic evaluation episodes: the policy without exploration noise, from the fixed eval
//! seeds, shared by the actors' scheduled evaluations and `sqt eval`.

use sqt_common::{derive_seed, PolicyNet};
use sqt_envs::{Env, StepError};

/// Seed-path tag of the evaluation episodes: every evaluation of a run replays the same
/// `eval_episodes` start states (as `sfujim/TD3` re-seeds its eval env with `seed + 100`), and
/// no training episode shares them.
pub const EVAL_SEED_STREAM: u64 = 0xe7a1;

/// Where an evaluation episode is: after its reset (`step` 0) and after each env step.
pub struct EvalStep<'a> {
    /// Episode index within the evaluation, from 0.
    pub episode: u32,
    /// Env steps taken in the episode so far.
    pub step: u32,
    /// The env, for reading its state (body poses for recordings).
    pub env: &'a dyn Env,
}

/// Runs `episodes` deterministic episodes of `policy` on `env` from the eval seeds of
/// `run_seed`; returns each episode's return. `on_step` sees the env after every reset and
/// step.
///
/// # Errors
/// [`StepError`] if the env refuses an action (a bug: actions are produced in range).
pub fn evaluate_policy(
    env: &mut dyn Env,
    policy: &mut PolicyNet,
    run_seed: u64,
    episodes: u32,
    on_step: &mut dyn FnMut(&EvalStep<'_>),
) -> Result<Vec<f64>, StepError> {
    let spec = env.spec().clone();
    let mut normalized = vec![0.0f32; spec.act_dim];
    let mut env_action = vec![0.0f32; spec.act_dim];
    let mut returns = Vec::with_capacity(episodes as usize);
    for episode in 0..episodes {
        let mut obs = env.reset(derive_seed(
            run_seed,
            &[EVAL_SEED_STREAM, u64::from(episode)],
        ));
        on_step(&EvalStep {
            episode,
            step: 0,
            env: &*env,
        });
        let mut total = 0.0f64;
        let mut step = 0u32;
        loop {
            policy.act(&obs, &mut normalized);
            spec.action_from_normalized(&normalized, &mut env_action);
            let result = env.step(&env_action)?;
            step += 1;
            on_step(&EvalStep {
                episode,
                step,
                env: &*env,
            });
            total += f64::from(result.reward);
            if result.terminated || result.truncated {
                break;
            }
            obs = result.obs;
        }
        returns.push(total);
    }
    Ok(returns)
}
