//! Per-task checks of the locomotion suite.

use super::*;
use crate::check::{run, CheckPolicy};

fn stats(name: &str, episodes: usize) -> crate::check::CheckReport {
    let mut env = Locomotion::builtin(name).unwrap();
    run(&mut env, CheckPolicy::Random, episodes, 1000, |e| {
        Some(e.torso_up_z() < 0.0)
    })
}

#[test]
fn explore_calibration() {
    for name in builtin_names() {
        let r = stats(name, 300);
        eprintln!("{name}: {}", serde_json::to_string(&r).unwrap());
    }
}
