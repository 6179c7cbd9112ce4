//! `sqt export DIR --onnx PATH` over the real binary. For every algorithm, a tiny run's model
//! passes `onnx.checker` (full check) and onnxruntime gives, on 1,000 random observations, the
//! actions sqt's own policy net gives (`PolicyNet::act`, then the env's action map) within
//! 1e-5. The TD7 model of a committed study's run gives the actions of that run's evaluation
//! (`sqt eval --trace`). The documented onnxruntime example (docs/architecture.md) runs. What cannot be exported is
//! refused, saying why. onnxruntime runs in the venv's python (`scripts/onnx_check.py`).

mod util;

use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};
use sqt_common::{EnvSpec, PolicyNet, RunConfig};
use sqt_envs::make_env;
use sqt_learner::{build_agent, latest_checkpoint};

use util::{fresh_dir, sqt, sqt_err, sqt_ok, summary, venv_bin, with_small_nets};

/// The largest difference allowed between onnxruntime's action and sqt's, in the env's units.
const TOLERANCE: f64 = 1e-5;
const ALGOS: [&str; 5] = ["ddpg", "td3", "sqt-td3", "td7", "sqt-td7"];

/// A finished tiny run of `algo` on the pendulum: 1,500 steps, the first 1,000 random.
fn tiny_run(dir: &Path, algo: &str) -> PathBuf {
    let run = dir.join(algo);
    let mut args = with_small_nets(&[
        "train",
        "--run",
        run.to_str().unwrap(),
        "--env",
        "pendulum",
        "--algo",
        algo,
        "--sync",
        "--seed",
        "3",
        "--steps",
        "1500",
        "--start-steps",
        "1000",
        "--eval-every",
        "500",
        "--eval-episodes",
        "2",
        "--record",
        "false",
    ]);
    if algo.contains("td7") {
        // z_s narrower than h (32), so that a concat in the wrong order cannot pass.
        args.extend(["--zs-dim", "24"]);
    }
    sqt_ok(&args);
    run
}

/// `sqt export RUN --onnx MODEL`, asserting success; returns stderr.
fn export(run: &Path, model: &Path) -> String {
    let out = sqt(&[
        "export",
        run.to_str().unwrap(),
        "--onnx",
        model.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "export failed: {stderr}");
    stderr
}

/// The weights of `final_policy.bin`.
fn final_policy(run: &Path) -> Vec<f32> {
    fs::read(run.join("final_policy.bin"))
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

/// The run's task and the layout of its policy, from its config.
fn task(run: &Path) -> (RunConfig, EnvSpec) {
    let config = RunConfig::from_toml_file(&run.join("config.toml")).unwrap();
    let spec = make_env(&config.env, config.physics)
        .unwrap()
        .spec()
        .clone();
    (config, spec)
}

/// The policy the run's evaluations run, read with sqt's own types: for TD7 with checkpoints
/// the checkpoint policy of its latest checkpoint (`Agent::eval_policy_weights`, which the
/// learner's evaluations take), otherwise `final_policy.bin`.
fn evaluated_policy(run: &Path) -> (PolicyNet, EnvSpec) {
    let (config, spec) = task(run);
    let weights = if config.algo.is_td7() && config.use_checkpoints {
        let (_, checkpoint, _) = latest_checkpoint(run).unwrap();
        let mut agent = build_agent(&config, spec.obs_dim, spec.act_dim).unwrap();
        agent.load_state(&checkpoint).unwrap();
        agent
            .eval_policy_weights()
            .expect("TD7 with checkpoints has a checkpoint policy")
    } else {
        final_policy(run)
    };
    let layout = config.policy_layout(spec.obs_dim, spec.act_dim);
    (PolicyNet::new(layout, weights).unwrap(), spec)
}

/// `n` observations uniform in [-3, 3]^dim.
fn random_observations(n: usize, dim: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| (0..dim).map(|_| rng.random_range(-3.0..=3.0)).collect())
        .collect()
}

/// The actions sqt takes for `observations`: the policy's, mapped onto the env's bounds as
/// the actors do.
fn sqt_actions(net: &mut PolicyNet, spec: &EnvSpec, observations: &[Vec<f32>]) -> Vec<Vec<f32>> {
    observations
        .iter()
        .map(|obs| {
            let mut normalized = vec![0.0; spec.act_dim];
            net.act(obs, &mut normalized);
            let mut action = vec![0.0; spec.act_dim];
            spec.action_from_normalized(&normalized, &mut action);
            action
        })
        .collect()
}

/// `scripts/onnx_check.py` on `model`: the checker, then onnxruntime on `observations`
/// against `actions`; its report.
fn onnxruntime_check(model: &Path, observations: &[Vec<f32>], actions: &[Vec<f32>]) -> Value {
    let cases = model.with_extension("cases.json");
    fs::write(
        &cases,
        json!({ "obs": observations, "actions": actions }).to_string(),
    )
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/onnx_check.py");
    let out = Command::new(venv_bin("python"))
        .arg(&script)
        .arg(model)
        .arg(&cases)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{} refused {}:\n{stdout}\n{stderr}",
        script.display(),
        model.display()
    );
    serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("onnx_check.py printed no JSON ({e}):\n{stdout}\n{stderr}"))
}

/// Asserts onnxruntime's actions are sqt's within [`TOLERANCE`]; returns the report.
fn assert_same_actions(
    what: &str,
    model: &Path,
    observations: &[Vec<f32>],
    actions: &[Vec<f32>],
) -> Value {
    let report = onnxruntime_check(model, observations, actions);
    eprintln!("{what}: {report}");
    let diff = report["max_abs_diff"].as_f64().unwrap();
    assert!(
        diff <= TOLERANCE,
        "{what}: onnxruntime is {diff} from sqt's actions"
    );
    assert_eq!(
        report["shape"],
        json!([observations.len(), actions[0].len()]),
        "{what}"
    );
    report
}

#[test]
fn every_algo_exports_a_model_that_onnxruntime_runs_as_sqt_does() {
    let dir = fresh_dir("onnx");
    for algo in ALGOS {
        let run = tiny_run(&dir, algo);
        let model = dir.join(format!("{algo}.onnx"));
        let said = export(&run, &model);
        let td7 = algo.contains("td7");
        let which = if td7 {
            "checkpoint policy"
        } else {
            "current policy"
        };
        assert!(
            said.contains(&format!("the {which} of")) && said.contains("at 1500 env steps"),
            "{said}"
        );

        let (mut net, spec) = evaluated_policy(&run);
        let observations = random_observations(1000, spec.obs_dim, 7);
        let actions = sqt_actions(&mut net, &spec, &observations);
        let report = assert_same_actions(algo, &model, &observations, &actions);

        assert_eq!(report["ir_version"], 8, "{algo}");
        assert_eq!(report["opsets"], json!([["", 17]]), "{algo}");
        assert_eq!(report["inputs"], json!([["obs", ["batch", 3]]]), "{algo}");
        assert_eq!(
            report["outputs"],
            json!([["action", ["batch", 1]]]),
            "{algo}"
        );
        let meta = &report["metadata"];
        assert_eq!(report["producer"][0], "sqt");
        assert_eq!(report["producer"][1], meta["sqt_version"]);
        for (key, value) in [
            ("env", "pendulum"),
            ("physics", "rapier"),
            ("algo", algo),
            ("seed", "3"),
            ("obs_dim", "3"),
            ("act_dim", "1"),
            ("action_low", "[-2.0]"),
            ("action_high", "[2.0]"),
            ("policy", which),
            ("env_steps", "1500"),
        ] {
            assert_eq!(meta[key], value, "{algo}: {key} in {meta}");
        }
        assert_eq!(meta["sqt_version"], summary(&run)["sqt_version"], "{algo}");
        let ops: Vec<&str> = report["ops"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| o.as_str().unwrap())
            .collect();
        if td7 {
            assert_eq!(
                meta["policy_layout"],
                "td7:3-1:h32:zs24:elu-avgl1:relu:tanh"
            );
            for op in ["Elu", "ReduceMean", "Abs", "Max", "Div", "Concat", "Relu"] {
                assert!(ops.contains(&op), "{algo}: no {op} in {ops:?}");
            }
            // What is exported is the checkpoint policy, not final_policy.bin's current one.
            let (config, spec) = task(&run);
            let layout = config.policy_layout(spec.obs_dim, spec.act_dim);
            let mut current = PolicyNet::new(layout, final_policy(&run)).unwrap();
            let current = sqt_actions(&mut current, &spec, &observations);
            let apart = current
                .iter()
                .zip(&actions)
                .map(|(c, a)| (c[0] - a[0]).abs())
                .fold(0.0f32, f32::max);
            assert!(
                apart > 1e-3,
                "{algo}: the current policy is the checkpoint's"
            );
        } else {
            assert_eq!(meta["policy_layout"], "mlp:3-32-32-1:relu:tanh");
            assert_eq!(
                ops,
                ["Add", "Clip", "Gemm", "Mul", "Relu", "Tanh"],
                "{algo}"
            );
        }
    }

    // The five lines of docs/architecture.md#the-onnx-export, as they stand, on one of the models.
    let doc =
        fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/architecture.md"))
            .unwrap();
    let block = doc
        .split("```python\n")
        .skip(1)
        .map(|block| block.split("```").next().unwrap())
        .find(|block| block.contains("onnxruntime"))
        .expect("docs/architecture.md has an onnxruntime example");
    // Trimmed, as the block may be indented in a list item.
    let lines: Vec<&str> = block
        .lines()
        .map(str::trim_start)
        .filter(|l| !l.is_empty())
        .collect();
    assert_eq!(lines.len(), 5, "{block}");
    let example = lines.join("\n");
    fs::copy(dir.join("td7.onnx"), dir.join("policy.onnx")).unwrap();
    let out = Command::new(venv_bin("python"))
        .args(["-c", &example])
        .current_dir(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.starts_with("pendulum [["),
        "the documented example:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// One line of `sqt eval --trace`.
struct TracedStep {
    episode: u64,
    step: u64,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: f32,
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// The committed studies keep each run's config.toml and summary.json, not its checkpoints:
/// the run of `experiments/parity-hopper-v5/td7/s0` (MuJoCo's Hopper-v5, TD7's full-size
/// networks, h = z_s = 256) is trained again from its own config.toml for 1,300 steps, and
/// its exported model, on every observation of the run's evaluation, gives the action that
/// evaluation took.
#[test]
fn the_td7_model_of_a_study_run_gives_its_evaluation_actions() {
    let dir = fresh_dir("onnx-study");
    let run = dir.join("td7-s0");
    let run_s = run.to_str().unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("experiments/parity-hopper-v5/td7/s0/config.toml");
    sqt_ok(&[
        "train",
        "--run",
        run_s,
        "--config",
        config.to_str().unwrap(),
        "--steps",
        "1300",
        "--start-steps",
        "1000",
        "--eval-every",
        "650",
        "--eval-episodes",
        "2",
        "--save-replay",
        "false",
        "--record",
        "false",
    ]);
    let model = dir.join("policy.onnx");
    let said = export(&run, &model);
    assert!(said.contains("the checkpoint policy of"), "{said}");

    // `sqt eval` repeats the run's final evaluation (the same returns), tracing every step.
    let trace_path = dir.join("trace.jsonl");
    let eval: Value = serde_json::from_str(
        sqt_ok(&[
            "eval",
            "--run",
            run_s,
            "--trace",
            trace_path.to_str().unwrap(),
        ])
        .trim(),
    )
    .unwrap();
    let s = summary(&run);
    let last = s["evaluations"].as_array().unwrap().last().unwrap();
    assert_eq!(eval["returns"], last["returns"], "{eval}");
    let trace: Vec<TracedStep> = fs::read_to_string(&trace_path)
        .unwrap()
        .lines()
        .map(|line| {
            let v: Value = serde_json::from_str(line).unwrap();
            TracedStep {
                episode: v["episode"].as_u64().unwrap(),
                step: v["step"].as_u64().unwrap(),
                obs: floats(&v["obs"]),
                action: floats(&v["action"]),
                reward: v["reward"].as_f64().unwrap() as f32,
            }
        })
        .collect();
    // The trace is that evaluation: each episode's steps in order, summing to its return.
    let lengths: Vec<u64> = eval["lengths"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l.as_u64().unwrap())
        .collect();
    assert_eq!(trace.len() as u64, lengths.iter().sum::<u64>());
    let mut at = 0;
    for (episode, &length) in lengths.iter().enumerate() {
        let steps = &trace[at..at + length as usize];
        at += length as usize;
        assert!(steps
            .iter()
            .enumerate()
            .all(|(i, t)| t.episode == episode as u64 && t.step == i as u64));
        let total: f64 = steps.iter().map(|t| f64::from(t.reward)).sum();
        let logged = eval["returns"][episode].as_f64().unwrap();
        assert!(
            (total - logged).abs() <= 1e-6 * logged.abs().max(1.0),
            "{total} vs {logged}"
        );
    }
    let observations: Vec<Vec<f32>> = trace.iter().map(|t| t.obs.clone()).collect();
    let actions: Vec<Vec<f32>> = trace.iter().map(|t| t.action.clone()).collect();
    let report = assert_same_actions("the evaluation", &model, &observations, &actions);
    let meta = &report["metadata"];
    for (key, value) in [
        ("env", "hopper"),
        ("physics", "mujoco"),
        ("algo", "td7"),
        ("seed", "0"),
        ("obs_dim", "11"),
        ("act_dim", "3"),
        ("policy", "checkpoint policy"),
        ("policy_layout", "td7:11-3:h256:zs256:elu-avgl1:relu:tanh"),
        ("env_steps", "1300"),
    ] {
        assert_eq!(meta[key], value, "{key} in {meta}");
    }

    // And on random observations, as for the tiny runs.
    let (mut net, spec) = evaluated_policy(&run);
    let observations = random_observations(1000, spec.obs_dim, 11);
    let actions = sqt_actions(&mut net, &spec, &observations);
    assert_same_actions("random observations", &model, &observations, &actions);
}

/// A copy of the run's files (not its folders), less those named in `without`.
fn copy_run(run: &Path, to: &Path, without: &[&str]) -> PathBuf {
    fs::create_dir_all(to).unwrap();
    for entry in fs::read_dir(run).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name();
        let name = name.to_str().unwrap();
        if entry.file_type().unwrap().is_file() && name != ".run.lock" && !without.contains(&name) {
            fs::copy(run.join(name), to.join(name)).unwrap();
        }
    }
    to.to_owned()
}

#[test]
fn export_says_which_policy_it_writes_and_refuses_what_it_cannot() {
    let dir = fresh_dir("onnx-refusals");
    let td3 = tiny_run(&dir, "td3");
    let td7 = tiny_run(&dir, "td7");
    let td3_s = td3.to_str().unwrap();
    let model = dir.join("x.onnx");
    let model_s = model.to_str().unwrap();

    // One of --csv and --onnx, and -o only with --csv.
    let err = sqt_err(&["export", td3_s]);
    assert!(err.contains("<--csv|--onnx <PATH>>"), "{err}");
    let err = sqt_err(&["export", td3_s, "--csv", "--onnx", model_s]);
    assert!(
        err.contains("'--csv' cannot be used with '--onnx <PATH>'"),
        "{err}"
    );
    let err = sqt_err(&["export", td3_s, "--onnx", model_s, "-o", "m.csv"]);
    assert!(err.contains("cannot be used with '--output"), "{err}");

    // Not a run; a run that has not written its first checkpoint.
    let empty = dir.join("empty");
    fs::create_dir_all(&empty).unwrap();
    let err = sqt_err(&["export", empty.to_str().unwrap(), "--onnx", model_s]);
    assert!(err.contains("is not an sqt run directory"), "{err}");
    let fresh = copy_run(
        &td3,
        &dir.join("fresh"),
        &[
            "checkpoint.bin",
            "checkpoint.prev.bin",
            "final_policy.bin",
            "summary.json",
        ],
    );
    let err = sqt_err(&["export", fresh.to_str().unwrap(), "--onnx", model_s]);
    assert!(
        err.contains("has no policy yet: no checkpoint and no final_policy.bin")
            && err.contains("`checkpoint_every` (10000) updates"),
        "{err}"
    );
    assert!(!model.exists());

    let (mut net, spec) = evaluated_policy(&td3);
    let observations = random_observations(200, spec.obs_dim, 5);
    let actions = sqt_actions(&mut net, &spec, &observations);

    // A run killed before its end (a checkpoint, no final policy, no summary): its latest
    // checkpoint's policy, which here is the final one.
    let killed = copy_run(
        &td3,
        &dir.join("killed"),
        &["final_policy.bin", "summary.json"],
    );
    let said = export(&killed, &model);
    assert!(said.contains("the run has no final policy yet"), "{said}");
    assert_same_actions("killed", &model, &observations, &actions);

    // Checkpoints gone: TD3 evaluates its current policy, final_policy.bin; TD7 evaluates its
    // checkpoint policy, which only a checkpoint holds.
    let checkpoints = ["checkpoint.bin", "checkpoint.prev.bin"];
    let bare = copy_run(&td3, &dir.join("bare"), &checkpoints);
    let said = export(&bare, &model);
    assert!(
        said.contains("final_policy.bin (the run has no checkpoint left"),
        "{said}"
    );
    let report = assert_same_actions("final_policy.bin", &model, &observations, &actions);
    assert!(report["metadata"].get("env_steps").is_none(), "{report}");
    let bare7 = copy_run(&td7, &dir.join("bare7"), &checkpoints);
    let err = sqt_err(&["export", bare7.to_str().unwrap(), "--onnx", model_s]);
    assert!(
        err.contains("a td7 run with `use_checkpoints` evaluates its checkpoint policy"),
        "{err}"
    );

    // A damaged final_policy.bin is refused.
    let mut bytes = fs::read(bare.join("final_policy.bin")).unwrap();
    bytes.truncate(bytes.len() - 2);
    fs::write(bare.join("final_policy.bin"), &bytes).unwrap();
    let err = sqt_err(&["export", bare.to_str().unwrap(), "--onnx", model_s]);
    assert!(err.contains("is damaged"), "{err}");
    bytes.truncate(bytes.len() - 2);
    fs::write(bare.join("final_policy.bin"), &bytes).unwrap();
    let err = sqt_err(&["export", bare.to_str().unwrap(), "--onnx", model_s]);
    assert!(err.contains("does not fit the run's config"), "{err}");
}
