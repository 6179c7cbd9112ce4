//! `examples/env_server`: the line protocol `scripts/td3_reference.py` trains through serves
//! exactly the registry's env.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};

use sqt_envs::make_env;

/// The example binary `cargo test` builds beside this test's own directory.
fn env_server() -> PathBuf {
    let deps = std::env::current_exe().unwrap();
    let path = deps
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .join("examples/env_server");
    assert!(path.exists(), "{} is built by `cargo test`", path.display());
    path
}

fn floats(line: &str) -> Vec<f32> {
    line.trim().split(',').map(|c| c.parse().unwrap()).collect()
}

#[test]
fn env_server_serves_the_registry_env_step_for_step() {
    let mut child = Command::new(env_server())
        .arg("hopper")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut read = || {
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        floats(&line)
    };
    let mut env = make_env("hopper", sqt_common::PhysicsEngine::Rapier).unwrap();
    let spec = env.spec().clone();

    // Before any command: obs_dim, act_dim, the action bounds.
    let head = read();
    let bounds: Vec<f32> = spec
        .action_low
        .iter()
        .chain(&spec.action_high)
        .copied()
        .collect();
    assert_eq!(head[..2], [spec.obs_dim as f32, spec.act_dim as f32]);
    assert_eq!(head[2..], bounds[..]);

    writeln!(stdin, "reset 7").unwrap();
    assert_eq!(read(), env.reset(7), "the reset of seed 7");
    let action = [0.3f32, -0.8, 1.0];
    let mut steps = 0;
    loop {
        writeln!(stdin, "0.3,-0.8,1").unwrap();
        let got = read();
        let step = env.step(&action).unwrap();
        let flags = [step.terminated, step.truncated].map(|f| f32::from(u8::from(f)));
        let want: Vec<f32> = std::iter::once(step.reward)
            .chain(flags)
            .chain(step.obs)
            .collect();
        assert_eq!(got, want, "step {steps}");
        steps += 1;
        if step.terminated {
            break;
        }
    }
    // This action throws the hopper: the health rule ends the episode there too.
    assert!((2..1000).contains(&steps), "{steps} steps");
    writeln!(stdin, "reset 7").unwrap();
    assert_eq!(
        read(),
        env.reset(7),
        "a second reset of seed 7 is the first"
    );
    drop(stdin);
    assert!(child.wait().unwrap().success());
}

#[test]
fn env_server_refuses_a_bad_action_with_a_message() {
    let out = Command::new(env_server())
        .arg("hopper")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .and_then(|mut child| {
            writeln!(child.stdin.as_mut().unwrap(), "reset 0\n0.1,0.2").unwrap();
            child.wait_with_output()
        })
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("action has 2 values but the action space has 3"),
        "{stderr}"
    );
}
