//! `sqt env-check`: rollout statistics of a fixed policy on a task, as one JSON line.

use anyhow::{bail, Result};
use sqt_envs::check::{check_env, CheckPolicy};
use sqt_envs::gym::GymOptions;

use crate::cli::EnvCheckArgs;

/// Runs `sqt env-check` and prints one JSON line.
pub fn env_check(args: &EnvCheckArgs) -> Result<()> {
    let policy = match args.policy.as_str() {
        "random" => CheckPolicy::Random,
        "zero" => CheckPolicy::Zero,
        other => bail!("--policy {other}: expected `random` or `zero`"),
    };
    if args.episodes == 0 {
        bail!("--episodes 0: run at least one episode");
    }
    let gym = GymOptions {
        python: args.python.clone(),
        kwargs: args.gym_kwargs.clone(),
        ..GymOptions::default()
    };
    let report = check_env(
        &args.env,
        args.physics,
        &gym,
        policy,
        args.episodes,
        args.seed,
    )?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
