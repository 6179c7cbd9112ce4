//! `sqt train --envs-per-actor N`: several envs per actor in a real run, and the combinations
//! it refuses.

mod util;

use util::{fresh_dir, sqt_err, sqt_ok, summary};

/// Four pendulum envs (200-step episodes) share 1,000 rate-limited env steps: credits count
/// transitions, so the run takes exactly its `--steps`, and the round robin gives each env
/// about 250 of them, one finished episode each.
#[test]
fn a_single_process_run_with_four_envs_per_actor_counts_every_env_step() {
    let dir = fresh_dir("envs-per-actor");
    let run = dir.join("run");
    sqt_ok(&[
        "train",
        "--run",
        run.to_str().unwrap(),
        "--single-process",
        "--envs-per-actor",
        "4",
        "--env",
        "pendulum",
        "--algo",
        "td3",
        "--steps",
        "1000",
        "--start-steps",
        "300",
        "--eval-every",
        "1000",
        "--eval-episodes",
        "1",
        "--hidden-dim",
        "16",
        "--batch-size",
        "16",
        "--samples-per-insert",
        "16",
        "--torch-threads",
        "1",
    ]);
    let s = summary(&run);
    assert_eq!(s["env_steps"], 1000, "{s}");
    assert_eq!(s["episodes"], 4, "{s}");
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("envs_per_actor = 4"), "{config}");
}

#[test]
fn several_envs_per_actor_are_refused_with_sync_and_td7_episodic_training() {
    let err = sqt_err(&["train", "--envs-per-actor", "2", "--sync"]);
    assert!(
        err.contains("envs_per_actor") && err.contains("--sync"),
        "{err}"
    );
    let err = sqt_err(&["train", "--envs-per-actor", "2", "--algo", "td7"]);
    assert!(
        err.contains("envs_per_actor") && err.contains("--use-checkpoints false"),
        "{err}"
    );
    let err = sqt_err(&["train", "--envs-per-actor", "0"]);
    assert!(
        err.contains("--envs-per-actor") && err.contains("must be a positive integer"),
        "{err}"
    );
}
