//! Serves one registered task over standard input and output, so that a program in another
//! language can train on exactly the env `sqt train` uses (reset noise, health rule and time
//! limit included). `scripts/td3_reference.py --env sqt:NAME` drives it to run sfujim's TD3 on
//! our physics, the other half of a comparison with Gymnasium + MuJoCo (docs/parity.md).
//!
//! ```text
//! cargo build --release -p sqt-envs --example env_server
//! target/release/examples/env_server hopper          # rapier
//! target/release/examples/env_server hopper mujoco   # MuJoCo
//! ```
//!
//! One command per line, one answer per line, comma separated, flushed at once:
//! - `reset SEED` answers the first observation.
//! - `a1,a2,...` (one control per actuator, in the task's units) answers
//!   `reward,terminated,truncated,obs...` with the flags as 0 or 1.
//!
//! The first line written, before any command, is `obs_dim,act_dim,low...,high...` (the
//! action bounds). A bad command or action ends the process with a message on stderr.

use std::io::{BufRead, Write};
use std::process::ExitCode;

mod common;

use common::{join_csv, parse_action};
use sqt_common::PhysicsEngine;
use sqt_envs::make_env;

fn serve(name: &str, physics: PhysicsEngine) -> Result<(), String> {
    let mut env = make_env(name, physics).map_err(|e| e.to_string())?;
    let spec = env.spec().clone();
    let mut out = std::io::stdout().lock();
    let mut answer = |line: String| {
        writeln!(out, "{line}")
            .and_then(|()| out.flush())
            .map_err(|e| format!("writing stdout: {e}"))
    };
    answer(format!(
        "{},{},{},{}",
        spec.obs_dim,
        spec.act_dim,
        join_csv(spec.action_low.iter().copied()),
        join_csv(spec.action_high.iter().copied())
    ))?;
    for (i, line) in std::io::stdin().lock().lines().enumerate() {
        let line = line.map_err(|e| format!("reading stdin: {e}"))?;
        let line = line.trim();
        if let Some(seed) = line.strip_prefix("reset") {
            let seed: u64 = seed
                .trim()
                .parse()
                .map_err(|e| format!("stdin line {}: `reset SEED` needs a u64 seed: {e}", i + 1))?;
            answer(join_csv(env.reset(seed)))?;
            continue;
        }
        let action = parse_action(line, i + 1)?;
        let step = env.step(&action).map_err(|e| e.to_string())?;
        let flags = [
            f32::from(u8::from(step.terminated)),
            f32::from(u8::from(step.truncated)),
        ];
        answer(join_csv(
            std::iter::once(step.reward)
                .chain(flags)
                .chain(step.obs.iter().copied()),
        ))?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: env_server ENV [rapier|mujoco]  (commands on stdin: `reset SEED` or an \
                 action)";
    let (name, physics) = match args.as_slice() {
        [name] => (name, PhysicsEngine::Rapier),
        [name, p] if p == "rapier" => (name, PhysicsEngine::Rapier),
        [name, p] if p == "mujoco" => (name, PhysicsEngine::Mujoco),
        _ => {
            eprintln!("{usage}");
            return ExitCode::from(2);
        }
    };
    match serve(name, physics) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("env_server: {e}");
            ExitCode::FAILURE
        }
    }
}
