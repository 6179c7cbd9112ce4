//! The `sqt train` command line: a tiny complete run, and clear errors for bad input.

mod util;

use util::{evaluations_without_wall_clock, fresh_dir, sqt_err, sqt_ok, summary};

#[test]
fn tiny_sync_run_writes_a_consistent_summary() {
    let dir = fresh_dir("tiny");
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    let stdout = sqt_ok(&[
        "train",
        "--run",
        run_s,
        "--env",
        "pendulum",
        "--algo",
        "td3",
        "--steps",
        "300",
        "--start-steps",
        "200",
        "--eval-every",
        "100",
        "--eval-episodes",
        "2",
        "--sync",
        "--hidden-dim",
        "32",
        "--batch-size",
        "32",
    ]);
    assert!(stdout.contains("final evaluation return:"), "{stdout}");
    let s = summary(&run);
    assert_eq!(s["env"], "pendulum");
    assert_eq!(s["algo"], "td3");
    assert_eq!(s["env_steps"], 300);
    // One update after each env step from the 201st on, the first policy step (step-locked,
    // as TD3's main.py: `if t >= start_timesteps: train` after storing step t).
    assert_eq!(s["updates"], 100);
    assert_eq!(s["training_from_step"], 201);
    // Pendulum episodes are 200 steps: one finished by step 300.
    assert_eq!(s["episodes"], 1);
    assert_eq!(s["stopped_early"], false);
    // TD3 has no SQT penalty; the summary says so, with the placement it would have used.
    assert_eq!(s["penalty"], "none");
    assert_eq!(s["critic_heads"], 2);
    assert_eq!(s["penalty_placement"], "outside");
    let evals = s["evaluations"].as_array().unwrap();
    let at: Vec<u64> = evals
        .iter()
        .map(|e| e["env_steps"].as_u64().unwrap())
        .collect();
    assert_eq!(at, vec![0, 100, 200, 300]);
    for e in evals {
        assert_eq!(e["returns"].as_array().unwrap().len(), 2);
        // A pendulum return lies in [-16.3 * 200, 0].
        let mean = e["mean"].as_f64().unwrap();
        assert!((-3300.0..=0.0).contains(&mean), "{mean}");
    }
    assert_eq!(s["final_eval_return"], evals[3]["mean"]);
    let best = evals
        .iter()
        .map(|e| e["mean"].as_f64().unwrap())
        .fold(f64::MIN, f64::max);
    assert_eq!(s["best_eval_return"].as_f64().unwrap(), best);
    // The resolved config is written back, start_steps included.
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("start_steps = 200"), "{config}");
    assert!(config.contains("hidden_dim = 32"), "{config}");
    // Final weights: 3-32-32-1 MLP.
    let weights = std::fs::metadata(run.join("final_policy.bin"))
        .unwrap()
        .len();
    assert_eq!(weights, 4 * (3 * 32 + 32 + 32 * 32 + 32 + 32 + 1));
}

#[test]
fn a_written_config_reloads_and_flags_override_it() {
    let dir = fresh_dir("reload");
    let config = dir.join("my.toml");
    std::fs::write(&config, "env = \"pendulum\"\nsteps = 50\nstart_steps = 50\neval_every = 50\neval_episodes = 1\nsync = true\nhidden_dim = 8\nbatch_size = 16\n").unwrap();
    let run = dir.join("run");
    sqt_ok(&[
        "train",
        "--config",
        config.to_str().unwrap(),
        "--run",
        run.to_str().unwrap(),
        "--steps",
        "60",
    ]);
    let s = summary(&run);
    assert_eq!(s["env_steps"], 60);
    // The written config reloads as a config file to the same run.
    let again = dir.join("again");
    sqt_ok(&[
        "train",
        "--config",
        run.join("config.toml").to_str().unwrap(),
        "--run",
        again.to_str().unwrap(),
    ]);
    assert_eq!(
        evaluations_without_wall_clock(&summary(&again)),
        evaluations_without_wall_clock(&s)
    );
}

#[test]
fn unknown_env_is_named_with_the_known_ones() {
    let err = sqt_err(&[
        "train",
        "--env",
        "moon-lander",
        "--run",
        fresh_dir("env").join("r").to_str().unwrap(),
    ]);
    assert!(err.contains("unknown env `moon-lander`"), "{err}");
    assert!(
        err.contains("pendulum") && err.contains("inverted-pendulum"),
        "{err}"
    );
}

#[test]
fn unknown_algo_is_refused_with_the_choices() {
    let err = sqt_err(&["train", "--algo", "sac"]);
    assert!(err.contains("invalid value 'sac'"), "{err}");
    assert!(err.contains("td3") && err.contains("ddpg"), "{err}");
}

#[test]
fn zero_or_negative_counts_are_refused() {
    for (flag, value) in [
        ("--batch-size", "0"),
        ("--batch-size", "-8"),
        ("--steps", "0"),
        ("--steps", "-100"),
    ] {
        let err = sqt_err(&["train", flag, value]);
        assert!(
            err.contains(flag) && err.contains("must be a positive integer"),
            "{flag} {value}: {err}"
        );
    }
}

#[test]
fn bad_config_files_are_refused_with_the_reason() {
    let dir = fresh_dir("configs");
    let cases = [
        ("malformed.toml", "steps = = 3\n", "line 1"),
        ("unknown.toml", "stepz = 3\n", "unknown field `stepz`"),
        ("mistyped.toml", "batch_size = \"big\"\n", "batch_size"),
        (
            "zero.toml",
            "batch_size = 0\n",
            "`batch_size` = 0 is invalid",
        ),
        ("negative.toml", "steps = -4\n", "steps"),
    ];
    for (name, text, expected) in cases {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let err = sqt_err(&["train", "--config", path.to_str().unwrap()]);
        assert!(err.contains(expected), "{name}: {err}");
        assert!(
            err.contains(name) || name == "zero.toml",
            "{name}: the error names the file: {err}"
        );
    }
    let err = sqt_err(&[
        "train",
        "--config",
        dir.join("missing.toml").to_str().unwrap(),
    ]);
    assert!(err.contains("cannot read config file"), "{err}");
}

#[test]
fn a_non_empty_run_directory_is_left_alone() {
    let dir = fresh_dir("nonempty");
    std::fs::write(dir.join("notes.txt"), "keep me").unwrap();
    let err = sqt_err(&["train", "--run", dir.to_str().unwrap(), "--steps", "300"]);
    assert!(err.contains("is not empty"), "{err}");
    assert_eq!(
        std::fs::read_to_string(dir.join("notes.txt")).unwrap(),
        "keep me"
    );
    assert!(!dir.join("config.toml").exists());
    assert!(!dir.join(".run.lock").exists(), "a lock file was put there");
}

#[test]
fn bench_learner_prints_one_json_line_with_rates_and_flops() {
    let stdout = sqt_ok(&[
        "bench",
        "learner",
        "--algo",
        "td3",
        "--obs",
        "3",
        "--act",
        "1",
        "--batch",
        "8",
        "--updates",
        "5",
        "--warmup",
        "1",
        "--replay",
        "100",
    ]);
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "{stdout}");
    let v: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
    assert_eq!(v["algo"], "td3");
    assert!(v["updates_per_s"].as_f64().unwrap() > 0.0);
    // TD3, batch 8, 3 obs, 1 act, 256 hidden: actor 3·256 + 256·256 + 256 MACs, a critic head
    // 4·256 + 256·256 + 256 MACs; target (actor + 2 heads), critic fwd+bwd (3 × 2 heads), actor
    // step (3 × actor + 2 × head 1) every second iteration.
    let actor = 2 * 8 * (3 * 256 + 256 * 256 + 256);
    let head = 2 * 8 * (4 * 256 + 256 * 256 + 256);
    let expected = actor + 2 * head + 6 * head + (3 * actor + 2 * head) / 2;
    assert_eq!(v["flop_per_update"].as_u64().unwrap(), expected as u64);
    let gflops = v["gflops"].as_f64().unwrap();
    let implied = expected as f64 * v["updates_per_s"].as_f64().unwrap() / 1e9;
    assert!(
        (gflops - implied).abs() < 1e-9 * implied.max(1.0),
        "{gflops} vs {implied}"
    );
    assert!(v["sgemm_256x768x256_gflops"].as_f64().unwrap() > 0.0);
}

#[test]
fn bench_learner_runs_td7_in_bf16_and_refuses_cuda_without_a_gpu() {
    let small = [
        "bench",
        "learner",
        "--algo",
        "td7",
        "--obs",
        "3",
        "--act",
        "1",
        "--batch",
        "8",
        "--updates",
        "3",
        "--warmup",
        "1",
        "--replay",
        "100",
    ];
    let stdout = sqt_ok(&[&small[..], &["--precision", "bf16"]].concat());
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["precision"], "bf16");
    assert_eq!(v["device"], "cpu");
    assert!(v["updates_per_s"].as_f64().unwrap() > 0.0);
    assert!(v["matmul_gflops"].as_f64().unwrap() > 0.0);
    if !tch::Cuda::is_available() {
        let err = sqt_err(&[&small[..], &["--device", "cuda"]].concat());
        assert!(
            err.contains("no CUDA GPU") && err.contains("--device cpu"),
            "{err}"
        );
    }
}

#[test]
fn sqt_with_one_head_is_refused() {
    let err = sqt_err(&[
        "train",
        "--algo",
        "sqt-td7",
        "--ensemble",
        "1",
        "--steps",
        "10",
    ]);
    assert!(err.contains("ensemble") && err.contains("std"), "{err}");
    let err = sqt_err(&[
        "train", "--algo", "sqt-td3", "--alpha", "1.5", "--steps", "10",
    ]);
    assert!(err.contains("alpha"), "{err}");
}

#[test]
fn tiny_sqt_td7_runs_train_in_checkpoint_bursts_or_per_step() {
    let dir = fresh_dir("tiny-sqt-td7");
    let run = |name: &str, checkpoints: &str| {
        let run = dir.join(name);
        sqt_ok(&[
            "train",
            "--run",
            run.to_str().unwrap(),
            "--algo",
            "sqt-td7",
            "--steps",
            "700",
            "--start-steps",
            "250",
            "--eval-every",
            "350",
            "--eval-episodes",
            "1",
            "--sync",
            "--hidden-dim",
            "16",
            "--zs-dim",
            "16",
            "--batch-size",
            "16",
            "--ensemble",
            "3",
            "--penalty-placement",
            "inside",
            "--use-checkpoints",
            checkpoints,
        ]);
        summary(&run)
    };
    // Pendulum episodes are 200 steps. With checkpoints (TD7.py's loop): episodes end at 200,
    // 400, 600; training is allowed from the episode after the one that crosses 250 (ends at
    // 400), so the only burst is the 200 updates after the episode ending at 600.
    let s = run("bursts", "true");
    assert_eq!(s["algo"], "sqt-td7");
    assert_eq!(s["use_checkpoints"], true);
    assert_eq!(s["updates"], 200);
    assert_eq!(s["penalty"], "sqt");
    assert_eq!(s["critic_heads"], 3);
    assert_eq!(s["penalty_placement"], "inside");
    // Without checkpoints (TD7.py's `allow_train` all the same): one update per env step
    // from the step after the episode end at 400, steps 401..=700.
    let per_step = run("per-step", "false");
    assert_eq!(per_step["updates"], 300);
    assert_eq!(per_step["training_from_step"], 401);
    assert_eq!(s["training_from_step"], 401);
    // TD7 policy = fixed encoder f (3→16→16→16) + actor (3→16, [16+16]→16→16→1).
    let f = (3 * 16 + 16) + (16 * 16 + 16) + (16 * 16 + 16);
    let actor = (3 * 16 + 16) + (32 * 16 + 16) + (16 * 16 + 16) + (16 + 1);
    let bytes = std::fs::metadata(dir.join("bursts").join("final_policy.bin"))
        .unwrap()
        .len();
    assert_eq!(bytes, 4 * (f + actor) as u64);
    assert!(
        s["policy_layout"].as_str().unwrap().starts_with("td7:"),
        "{}",
        s["policy_layout"]
    );
}
