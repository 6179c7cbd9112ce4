//! Learner update throughput at batch 256 (the reference default) with libtorch on 2 intra-op
//! threads, on random replay rows; one element = one training iteration, so the mean covers
//! each algorithm's full schedule (actor and target steps every `policy_freq`-th iteration).
//! - TD3 for the pendulum's widths (3 obs, 1 act) and a MuJoCo-sized task (17 obs, 6 act, as
//!   HalfCheetah / Walker2d).
//! - TD7 and SQT-TD7 (N = 2 and 5 heads) at 17 / 6, in f32 and with bf16 products
//!   (`--precision bf16`): the code `sqt bench learner` times.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use sqt_common::{Algo, Precision, RunConfig};
use sqt_learner::bench::random_replay;
use sqt_learner::build_agent;

fn bench_agent(
    c: &mut Criterion,
    group: &str,
    name: &str,
    config: &RunConfig,
    dims: (usize, usize),
) {
    let mut group = c.benchmark_group(group);
    group.throughput(Throughput::Elements(1));
    let (obs_dim, act_dim) = dims;
    let mut agent = build_agent(config, obs_dim, act_dim).expect("agent");
    let mut replay = random_replay(obs_dim, act_dim, 100_000, 0);
    // Warm libtorch's allocator and the Adam state.
    for _ in 0..20 {
        agent.train(&mut replay);
    }
    group.bench_function(name, |b| {
        b.iter(|| std::hint::black_box(agent.train(&mut replay)))
    });
    group.finish();
}

fn td3_updates(c: &mut Criterion) {
    for (obs_dim, act_dim) in [(3, 1), (17, 6)] {
        let config = RunConfig {
            algo: Algo::Td3,
            batch_size: 256,
            torch_threads: 2,
            ..RunConfig::default()
        };
        let name = format!("obs{obs_dim}_act{act_dim}");
        bench_agent(
            c,
            "learner/td3_update_b256_t2",
            &name,
            &config,
            (obs_dim, act_dim),
        );
    }
}

fn td7_updates(c: &mut Criterion) {
    for precision in [Precision::F32, Precision::Bf16] {
        for (algo, ensemble) in [(Algo::Td7, 2), (Algo::SqtTd7, 2), (Algo::SqtTd7, 5)] {
            let config = RunConfig {
                algo,
                ensemble,
                precision,
                batch_size: 256,
                torch_threads: 2,
                ..RunConfig::default()
            };
            let name = format!("{algo}_n{ensemble}_{precision}");
            bench_agent(
                c,
                "learner/td7_update_b256_t2_obs17_act6",
                &name,
                &config,
                (17, 6),
            );
        }
    }
}

criterion_group!(benches, td3_updates, td7_updates);
criterion_main!(benches);
