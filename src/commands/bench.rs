//! `sqt bench learner`: training iterations per second of one agent on random data, with the
//! FLOPs counted from its layer shapes and a plain matmul measured in the same run for scale.

use anyhow::Result;
use serde_json::json;
use sqt_common::RunConfig;
use sqt_learner::bench::{flop_per_update, matmul_gflops, random_replay, updates_per_second};
use sqt_learner::{build_agent, compute_kind, precision_warning};
use tch::Kind;

use crate::cli::BenchLearnerArgs;

/// Runs `sqt bench learner` and prints one JSON line.
pub fn bench_learner(args: &BenchLearnerArgs) -> Result<()> {
    let mut config = RunConfig {
        algo: args.algo,
        batch_size: args.batch,
        torch_threads: args.threads,
        seed: 0,
        precision: args.precision,
        device: args.device,
        ..RunConfig::default()
    };
    if let Some(n) = args.ensemble {
        config.ensemble = n;
    }
    config.validate()?;
    if let Some(warning) = precision_warning(&config) {
        eprintln!("warning: {warning}");
    }
    let mut agent = build_agent(&config, args.obs, args.act)?;
    let mut replay = random_replay(args.obs, args.act, args.replay, 0);
    updates_per_second(agent.as_mut(), &mut replay, args.warmup);
    let updates_per_s = updates_per_second(agent.as_mut(), &mut replay, args.updates);
    let flop = flop_per_update(&config, args.obs, args.act);
    // The reference matmuls: a 256×768×256 product, the shape of TD7's widest layer at batch
    // 256, in f32 (sgemm) and in the precision asked for.
    let sgemm = matmul_gflops(Kind::Float, 256, 768, 256, 200);
    let matmul = matmul_gflops(compute_kind(args.precision), 256, 768, 256, 200);
    let line = json!({
        "algo": config.algo.name(),
        "obs": args.obs,
        "act": args.act,
        "batch": args.batch,
        "ensemble": config.ensemble,
        "torch_threads": args.threads,
        "updates": args.updates,
        "updates_per_s": updates_per_s,
        "ms_per_update": 1e3 / updates_per_s,
        "flop_per_update": flop,
        "gflops": flop as f64 * updates_per_s / 1e9,
        "precision": args.precision.to_string(),
        "device": args.device.to_string(),
        "sgemm_256x768x256_gflops": sgemm,
        "matmul_gflops": matmul,
    });
    println!("{line}");
    Ok(())
}
