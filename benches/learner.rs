//! Learner update throughput: TD3 training iterations per second at batch 256 (the reference
//! default), for the pendulum's widths (3 obs, 1 act) and a MuJoCo-sized task (17 obs, 6 act,
//! as HalfCheetah / Walker2d), with libtorch on 2 intra-op threads. The replay holds random
//! rows; one element = one iteration (critic step every time, actor and target step every
//! second one, so the mean covers TD3's full schedule).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use sqt_common::{Algo, RunConfig};
use sqt_learner::bench::random_replay;
use sqt_learner::build_agent;

fn td3_updates(c: &mut Criterion) {
    let mut group = c.benchmark_group("learner/td3_update_b256_t2");
    group.throughput(Throughput::Elements(1));
    for (obs_dim, act_dim) in [(3, 1), (17, 6)] {
        let config = RunConfig {
            algo: Algo::Td3,
            batch_size: 256,
            torch_threads: 2,
            ..RunConfig::default()
        };
        let mut agent = build_agent(&config, obs_dim, act_dim).expect("agent");
        let mut replay = random_replay(obs_dim, act_dim, 100_000, 0);
        // Warm libtorch's allocator and the Adam state.
        for _ in 0..20 {
            agent.train(&mut replay);
        }
        group.bench_function(format!("obs{obs_dim}_act{act_dim}"), |b| {
            b.iter(|| std::hint::black_box(agent.train(&mut replay)))
        });
    }
    group.finish();
}

criterion_group!(benches, td3_updates);
criterion_main!(benches);
