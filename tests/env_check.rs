//! `sqt env-check`: one JSON line of rollout statistics, and clear errors for bad input.

mod util;

use util::{fresh_dir, sqt_err, sqt_ok};

#[test]
fn env_check_prints_one_json_line_of_statistics() {
    let out = sqt_ok(&[
        "env-check",
        "--env",
        "hopper",
        "--policy",
        "random",
        "--episodes",
        "20",
        "--seed",
        "3",
    ]);
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 1, "{out}");
    let v: serde_json::Value = serde_json::from_str(lines[0]).unwrap();
    assert_eq!(v["env"], "hopper");
    assert_eq!(v["policy"], "random");
    assert_eq!(v["episodes"], 20);
    let len = v["length"]["mean"].as_f64().unwrap();
    assert!((5.0..100.0).contains(&len), "{v}");
    assert!(v["length"]["std"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["return"]["mean"].as_f64().is_some(), "{v}");
    assert_eq!(
        v["flipped_share"], 0.0,
        "a hopper terminates before it lies flipped"
    );
    assert!(v["steps_per_s"].as_f64().unwrap() > 0.0);

    // Zero actions: the same seed gives the same figures; pendulum has no flipped share.
    let zero = |seed: &str| {
        sqt_ok(&[
            "env-check",
            "--env",
            "pendulum",
            "--policy",
            "zero",
            "--episodes",
            "2",
            "--seed",
            seed,
        ])
    };
    let (a, b) = (zero("1"), zero("1"));
    let (a, b): (serde_json::Value, serde_json::Value) = (
        serde_json::from_str(&a).unwrap(),
        serde_json::from_str(&b).unwrap(),
    );
    assert_eq!(a["return"], b["return"]);
    assert_eq!(a["length"]["mean"], 200.0);
    assert!(a["flipped_share"].is_null(), "{a}");
}

#[test]
fn env_check_runs_a_task_file_and_explains_bad_input() {
    let dir = fresh_dir("env-check");
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("envs/models");
    std::fs::copy(models.join("swimmer.xml"), dir.join("swimmer.xml")).unwrap();
    let task = std::fs::read_to_string(models.join("swimmer.toml"))
        .unwrap()
        .replace("name = \"swimmer\"", "name = \"my-swimmer\"");
    let task = format!("max_episode_steps = 50\n{task}");
    std::fs::write(dir.join("task.toml"), task).unwrap();
    let env = format!("mjcf:{}", dir.join("task.toml").display());
    let out = sqt_ok(&["env-check", "--env", &env, "--episodes", "2"]);
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["env"], "my-swimmer");
    assert_eq!(v["length"]["mean"], 50.0);

    let err = sqt_err(&["env-check", "--env", "hoppr"]);
    assert!(
        err.contains("unknown env `hoppr`") && err.contains("mjcf:PATH"),
        "{err}"
    );
    let err = sqt_err(&["env-check", "--env", "mjcf:/nonexistent/task.toml"]);
    assert!(err.contains("/nonexistent/task.toml"), "{err}");
    let err = sqt_err(&["env-check", "--env", "hopper", "--policy", "greedy"]);
    assert!(
        err.contains("--policy greedy") && err.contains("random"),
        "{err}"
    );
}
