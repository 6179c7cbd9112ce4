//! Dumps one open-loop trajectory of a locomotion task as CSV, for step-by-step comparison
//! against MuJoCo under the same actions (see docs/calibration.md, "Step by step under control").
//!
//! ```text
//! cargo run --release -p sqt-envs --example dump_trajectory -- TASK.toml < ACTIONS.csv > out.csv
//! ```
//!
//! Standard input has one env step per line, the actuators' controls separated by commas;
//! each row is written (and flushed) as soon as its step is done, so a controller in another
//! process can drive the env closed-loop through a pipe (read a row, write an action). The
//! episode starts from the model's `qpos0` with zero velocity (no reset noise) and runs every
//! line: the health rule is switched off so the dynamics can be compared past the point where
//! the task would terminate. Each output row is `step, qpos..., qvel..., reward`, the reward
//! without the healthy bonus (`forward·vx − ctrl·‖a‖² − contact cost`); row 0 is the reset
//! state with reward 0.

use std::io::{BufRead, Write};
use std::path::Path;
use std::process::ExitCode;

mod common;

use common::{join_csv, parse_action};
use sqt_envs::{Env, Locomotion, TaskFile};

fn run(task_path: &Path) -> Result<(), String> {
    let mut task = TaskFile::read(task_path).map_err(|e| e.to_string())?;
    task.healthy = None;
    let dir = task_path.parent().unwrap_or(Path::new("."));
    let model_path = dir.join(&task.model);
    let xml = std::fs::read_to_string(&model_path)
        .map_err(|e| format!("reading {}: {e}", model_path.display()))?;
    let mut env = Locomotion::from_mjcf_str(task, &xml, dir).map_err(|e| e.to_string())?;
    let act_dim = env.spec().act_dim;
    let nq = env.qpos().len();
    env.reset_to(&vec![0.0; nq], &vec![0.0; env.nv()]);
    let mut out = std::io::stdout().lock();
    let mut row = |step: usize, env: &Locomotion, reward: f32| {
        let state = env.qpos().iter().chain(env.qvel()).copied();
        let cells = join_csv(state.chain(std::iter::once(reward)));
        writeln!(out, "{step},{cells}")
            .and_then(|()| out.flush())
            .map_err(|e| format!("writing stdout: {e}"))
    };
    row(0, &env, 0.0)?;
    let lines = std::io::stdin().lock().lines();
    let lines = lines.map(|l| l.map_err(|e| format!("reading stdin: {e}")));
    for (i, line) in lines.enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let action = parse_action(&line, i + 1)?;
        if action.len() != act_dim {
            return Err(format!(
                "stdin line {}: {} controls, the task has {act_dim} actuators",
                i + 1,
                action.len()
            ));
        }
        let step = env.step(&action).map_err(|e| e.to_string())?;
        row(i + 1, &env, step.reward)?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [task] = args.as_slice() else {
        eprintln!(
            "usage: dump_trajectory TASK.toml < ACTIONS.csv  (CSV of qpos, qvel, reward on stdout)"
        );
        return ExitCode::from(2);
    };
    match run(Path::new(task)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("dump_trajectory: {e}");
            ExitCode::FAILURE
        }
    }
}
