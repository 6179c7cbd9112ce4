//! Env steps per second on one thread, for every registered task: uniform random actions,
//! a reset (with a fresh seed) whenever an episode ends.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqt_envs::{make_env, ENV_NAMES};

/// Env steps per measured iteration.
const STEPS: u64 = 1000;

fn env_steps(c: &mut Criterion) {
    let mut group = c.benchmark_group("env_steps");
    group.throughput(Throughput::Elements(STEPS));
    for name in ENV_NAMES {
        let mut env = make_env(name).expect("registered env");
        let spec = env.spec().clone();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut seed = 0u64;
        env.reset(seed);
        let mut action = vec![0.0f32; spec.act_dim];
        group.bench_function(*name, |b| {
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
