//! Env steps per second on one thread, for every registered task on each physics engine
//! (`rapier/NAME`, `mujoco/NAME` for the locomotion tasks): uniform random actions, a reset
//! (with a fresh seed) whenever an episode ends. `scripts/gym_env_speed.py` measures
//! Gymnasium and MuJoCo's own step loop the same way, for the same-machine ratio
//! (docs/benchmarks.md).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqt_common::PhysicsEngine;
use sqt_envs::{make_env, ENV_NAMES};

/// Env steps per measured iteration.
const STEPS: u64 = 1000;

fn env_steps(c: &mut Criterion) {
    let mut group = c.benchmark_group("env_steps");
    group.throughput(Throughput::Elements(STEPS));
    let engines = [PhysicsEngine::Rapier, PhysicsEngine::Mujoco];
    for (physics, name) in engines
        .iter()
        .flat_map(|&p| ENV_NAMES.iter().map(move |n| (p, n)))
    {
        // The pendulums are rapier's only.
        let Ok(mut env) = make_env(name, physics) else {
            continue;
        };
        let spec = env.spec().clone();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut seed = 0u64;
        env.reset(seed);
        let mut action = vec![0.0f32; spec.act_dim];
        group.bench_function(format!("{physics}/{name}"), |b| {
            b.iter(|| {
                for _ in 0..STEPS {
                    for (i, a) in action.iter_mut().enumerate() {
                        *a = rng.random_range(spec.action_low[i]..=spec.action_high[i]);
                    }
                    let step = env.step(&action).expect("valid action on a live episode");
                    if step.terminated || step.truncated {
                        seed += 1;
                        env.reset(seed);
                    }
                }
            });
        });
    }
    group.finish();
}

criterion_group!(benches, env_steps);
criterion_main!(benches);
