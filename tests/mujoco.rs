//! `--physics mujoco` through the whole pipeline: a multi-process run on MuJoCo, its
//! evaluation replayed by `sqt eval` with a recording of MuJoCo's geoms, `sqt env-check` on
//! MuJoCo, and the engine as part of the run's identity (a resume on the other one is refused).

mod util;

use util::{fresh_dir, sqt_err, sqt_ok, summary, with_small_nets};

#[test]
fn a_mujoco_run_trains_evaluates_records_and_keeps_its_engine() {
    let dir = fresh_dir("mujoco");
    let run = dir.join("hopper");
    let run_s = run.to_str().unwrap();
    let args = |steps: &'static str, physics: &'static str| {
        with_small_nets(&[
            "train",
            "--run",
            run_s,
            "--env",
            "hopper",
            "--physics",
            physics,
            "--steps",
            steps,
            "--start-steps",
            "300",
            "--eval-every",
            "300",
            "--eval-episodes",
            "2",
        ])
    };
    // The default layout: an actor process and a learner process over iceoryx2.
    sqt_ok(&args("600", "mujoco"));
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("physics = \"mujoco\""), "{config}");
    let s = summary(&run);
    assert_eq!(s["env_steps"], 600);
    let evals = s["evaluations"].as_array().unwrap();
    assert_eq!(evals.last().unwrap()["env_steps"], 600, "{s}");

    // `sqt eval` replays the last evaluation on MuJoCo: the same returns.
    let out = sqt_ok(&["eval", "--run", run_s, "--record"]);
    let e: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(e["returns"], evals.last().unwrap()["returns"]);
    // The recording draws MuJoCo's geoms: hopper's torso, thigh, leg and foot capsules.
    let bytes = std::fs::read(run.join("eval.mcap")).unwrap();
    let scene = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(Result::unwrap)
        .find(|m| m.channel.topic == "/eval/scene")
        .map(|m| serde_json::from_slice::<serde_json::Value>(&m.data).unwrap())
        .expect("a scene");
    let ids: Vec<&str> = scene["entities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["torso", "thigh", "leg", "foot"], "{scene}");

    // The engine is part of what the run is: resuming it on rapier is refused, naming it.
    let err = sqt_err(&args("900", "rapier"));
    assert!(err.contains("physics: \"mujoco\" -> \"rapier\""), "{err}");

    // env-check on MuJoCo; the pendulums are rapier's only, and the error says so.
    let out = sqt_ok(&[
        "env-check",
        "--env",
        "swimmer",
        "--physics",
        "mujoco",
        "--episodes",
        "1",
    ]);
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["length"]["mean"], 1000.0);
    let err = sqt_err(&["env-check", "--env", "pendulum", "--physics", "mujoco"]);
    assert!(
        err.contains("has no MuJoCo model") && err.contains("--physics rapier"),
        "{err}"
    );
}
