//! A whole `--sync` run of sqt's TD3 or TD7, traced for `scripts/loop_parity.py`, which drives
//! sfujim's own `TD3.py` / `TD7.py` through their `main.py` loop on the same transitions and
//! compares after every update ([docs/parity.md](../docs/parity.md#the-whole-loop)).
//!
//! ```sh
//! cargo run --release --example loop_trace -- --algo td7 --seed 0 --steps 45000 --out /tmp/trace
//! ```
//!
//! The run is `sqt train --single-process --sync --physics mujoco --torch-threads 1` of the
//! same seed: the same learner loop, actor and env; the agent is wrapped so that every call
//! the loop makes is recorded on the way through. What `DIR` holds (little-endian):
//! - `manifest.json`: the settings, the counts, the update numbers whose weights were dumped;
//! - `rows.f32`: every stored transition in order (obs, action in [-1, 1], reward, next obs,
//!   terminated, truncated);
//! - `det.f32`: for each row, the deterministic action of the policy the learner had published
//!   when the row was collected (what the actor acted on, before its noise);
//! - `indices.u32`, `noise.f32`, `scalars.f64`, `priority.f32`: per update, the sampled slots,
//!   the target-policy noise ε before its clip, (critic loss, actor loss, encoder loss, LAP
//!   max priority, value-clip low, high, rows stored, mean Q; NaN where the agent has none),
//!   and TD7's new priorities of the sampled slots;
//! - `episodes.jsonl`: TD7's episode ends as the agent saw them (`maybe_train_and_checkpoint`);
//! - `w{K}.{net}.{i}.f32`: every network copy's parameters after update K (K = 0: initial),
//!   and TD7's priorities of all stored slots, `w{K}.priorities.f32`.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use sqt_actor::{run_actor, ActorSettings};
use sqt_common::{Algo, EnvSpec, PhysicsEngine, PolicyNet, RunConfig};
use sqt_envs::make_env;
use sqt_learner::{
    run_learner, Agent, Batch, CheckpointLoadError, Checkpointable, ReplayBuffer, StateReader,
    StateWriter, Td3, Td7, TrainStart, UpdateMetrics,
};
use sqt_transport::in_process;
use tch::{Device, Tensor};

/// What the trace needs of an agent beyond [`Agent`].
trait Traceable: Agent {
    fn batch(&self) -> &Batch;
    fn noise(&self) -> Option<&Tensor>;
    /// The new priorities of the sampled slots (TD7).
    fn sampled_priorities(&self) -> Option<Vec<f32>>;
    /// Every network copy, by the reference's names.
    fn networks(&self) -> Vec<(&'static str, Vec<Tensor>)>;
    /// The priorities of the first `len` slots (TD7).
    fn all_priorities(&self, len: usize) -> Option<Vec<f32>>;
}

impl Traceable for Td3 {
    fn batch(&self) -> &Batch {
        self.last_batch()
    }
    fn noise(&self) -> Option<&Tensor> {
        self.last_target_noise()
    }
    fn sampled_priorities(&self) -> Option<Vec<f32>> {
        None
    }
    fn networks(&self) -> Vec<(&'static str, Vec<Tensor>)> {
        vec![
            (
                "actor",
                self.actor()
                    .params()
                    .iter()
                    .map(Tensor::shallow_clone)
                    .collect(),
            ),
            (
                "actor_target",
                self.actor_target()
                    .params()
                    .iter()
                    .map(Tensor::shallow_clone)
                    .collect(),
            ),
            ("critic", self.critic().params()),
            ("critic_target", self.critic_target().params()),
        ]
    }
    fn all_priorities(&self, _len: usize) -> Option<Vec<f32>> {
        None
    }
}

impl Traceable for Td7 {
    fn batch(&self) -> &Batch {
        self.last_batch()
    }
    fn noise(&self) -> Option<&Tensor> {
        self.last_target_noise()
    }
    fn sampled_priorities(&self) -> Option<Vec<f32>> {
        let lap = self.lap();
        Some(
            self.last_batch()
                .indices()
                .iter()
                .map(|&i| lap.slot_priority(i) as f32)
                .collect(),
        )
    }
    fn networks(&self) -> Vec<(&'static str, Vec<Tensor>)> {
        vec![
            ("encoder", self.encoder().params()),
            ("fixed_encoder", self.fixed_encoder().params()),
            ("fixed_encoder_target", self.fixed_encoder_target().params()),
            ("actor", self.actor().params()),
            ("actor_target", self.actor_target().params()),
            ("critic", self.critic().params()),
            ("critic_target", self.critic_target().params()),
        ]
    }
    fn all_priorities(&self, len: usize) -> Option<Vec<f32>> {
        Some(
            (0..len)
                .map(|i| self.lap().slot_priority(i) as f32)
                .collect(),
        )
    }
}

/// The agent, recording every call of the learner loop's on the way through.
struct Traced<A> {
    inner: A,
    dir: PathBuf,
    dump_at: BTreeSet<u64>,
    policy: PolicyNet,
    rows_seen: usize,
    rows: BufWriter<File>,
    det: BufWriter<File>,
    indices: BufWriter<File>,
    noise: BufWriter<File>,
    scalars: BufWriter<File>,
    priority: BufWriter<File>,
    episodes: BufWriter<File>,
    shapes: serde_json::Map<String, serde_json::Value>,
}

fn f32s(w: &mut impl Write, values: &[f32]) {
    for v in values {
        w.write_all(&v.to_le_bytes()).expect("trace write");
    }
}

fn values(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.detach().to_device(Device::Cpu).reshape([-1])).expect("f32 tensor")
}

impl<A: Traceable> Traced<A> {
    fn new(inner: A, dir: &Path, dump_at: BTreeSet<u64>) -> Result<Self> {
        let open = |name: &str| -> Result<BufWriter<File>> {
            Ok(BufWriter::new(File::create(dir.join(name))?))
        };
        let policy = PolicyNet::new(inner.policy_layout(), inner.policy_weights())?;
        let mut traced = Traced {
            dir: dir.to_owned(),
            dump_at,
            policy,
            rows_seen: 0,
            rows: open("rows.f32")?,
            det: open("det.f32")?,
            indices: open("indices.u32")?,
            noise: open("noise.f32")?,
            scalars: open("scalars.f64")?,
            priority: open("priority.f32")?,
            episodes: open("episodes.jsonl")?,
            shapes: serde_json::Map::new(),
            inner,
        };
        traced.dump(0, 0);
        Ok(traced)
    }

    /// Every network copy (and TD7's priorities) after `updates` updates.
    fn dump(&mut self, updates: u64, stored: usize) {
        for (net, params) in self.inner.networks() {
            for (i, p) in params.iter().enumerate() {
                let name = format!("w{updates}.{net}.{i}");
                let mut f =
                    BufWriter::new(File::create(self.dir.join(format!("{name}.f32"))).unwrap());
                f32s(&mut f, &values(p));
                self.shapes.insert(name, serde_json::json!(p.size()));
            }
        }
        if let Some(p) = self.inner.all_priorities(stored) {
            let name = format!("w{updates}.priorities");
            let mut f = BufWriter::new(File::create(self.dir.join(format!("{name}.f32"))).unwrap());
            f32s(&mut f, &p);
            self.shapes.insert(name, serde_json::json!([p.len()]));
        }
    }

    /// The rows stored since the last update, with the deterministic action of the policy
    /// published now (the one they were collected with: nothing has trained since).
    fn take_rows(&mut self, replay: &ReplayBuffer) {
        self.policy
            .set_weights(&self.inner.policy_weights())
            .expect("the agent's own layout");
        let mut det = vec![0.0f32; self.policy.layout().act_dim()];
        for i in self.rows_seen..replay.len() {
            let (obs, action, reward, next_obs, terminated, truncated) = replay.slot(i);
            f32s(&mut self.rows, obs);
            f32s(&mut self.rows, action);
            f32s(&mut self.rows, &[reward]);
            f32s(&mut self.rows, next_obs);
            f32s(
                &mut self.rows,
                &[
                    f32::from(u8::from(terminated)),
                    f32::from(u8::from(truncated)),
                ],
            );
            self.policy.act(obs, &mut det);
            f32s(&mut self.det, &det);
        }
        self.rows_seen = replay.len();
    }

    fn finish(mut self, manifest: serde_json::Value) -> Result<()> {
        for w in [
            &mut self.rows,
            &mut self.det,
            &mut self.indices,
            &mut self.noise,
            &mut self.scalars,
            &mut self.priority,
            &mut self.episodes,
        ] {
            w.flush()?;
        }
        let mut manifest = manifest;
        manifest["rows"] = self.rows_seen.into();
        manifest["updates"] = self.inner.updates().into();
        manifest["dumped"] = serde_json::json!(self
            .dump_at
            .iter()
            .copied()
            .filter(|&k| k <= self.inner.updates())
            .chain([0])
            .collect::<BTreeSet<u64>>());
        manifest["tensors"] = serde_json::Value::Object(std::mem::take(&mut self.shapes));
        std::fs::write(self.dir.join("manifest.json"), manifest.to_string())?;
        Ok(())
    }
}

impl<A: Checkpointable> Checkpointable for Traced<A> {
    fn save_state(&self, w: &mut StateWriter, with_replay: bool) {
        self.inner.save_state(w, with_replay);
    }
    fn load_state(&mut self, r: &StateReader) -> Result<(), CheckpointLoadError> {
        self.inner.load_state(r)
    }
}

impl<A: Traceable> Agent for Traced<A> {
    fn train(&mut self, replay: &mut ReplayBuffer) -> UpdateMetrics {
        self.take_rows(replay);
        let m = self.inner.train(replay);
        let b = self.inner.batch();
        for &i in b.indices() {
            self.indices
                .write_all(&u32::try_from(i).expect("slot fits u32").to_le_bytes())
                .unwrap();
        }
        if let Some(noise) = self.inner.noise() {
            f32s(&mut self.noise, &values(noise));
        }
        if let Some(p) = self.inner.sampled_priorities() {
            f32s(&mut self.priority, &p);
        }
        let (lo, hi) = m.clip_bounds.unwrap_or((f64::NAN, f64::NAN));
        for v in [
            m.critic_loss,
            m.actor_loss.unwrap_or(f64::NAN),
            m.encoder_loss.unwrap_or(f64::NAN),
            m.max_priority.unwrap_or(f64::NAN),
            lo,
            hi,
            replay.len() as f64,
            m.mean_q,
        ] {
            self.scalars.write_all(&v.to_le_bytes()).unwrap();
        }
        let k = self.inner.updates();
        if self.dump_at.contains(&k) {
            self.dump(k, replay.len());
        }
        m
    }
    fn policy_layout(&self) -> sqt_common::PolicyLayout {
        self.inner.policy_layout()
    }
    fn policy_weights(&self) -> Vec<f32> {
        self.inner.policy_weights()
    }
    fn updates(&self) -> u64 {
        self.inner.updates()
    }
    fn train_start(&self) -> TrainStart {
        self.inner.train_start()
    }
    fn trains_at_episode_ends(&self) -> bool {
        self.inner.trains_at_episode_ends()
    }
    fn end_episode(&mut self, length: u64, episode_return: f64) -> u64 {
        let before = self.inner.eval_policy_weights();
        let owed = self.inner.end_episode(length, episode_return);
        let accepted = before != self.inner.eval_policy_weights();
        let line = serde_json::json!({
            "updates": self.inner.updates(),
            "length": length,
            "return": episode_return,
            "owed": owed,
            "accepted": accepted,
        });
        writeln!(self.episodes, "{line}").unwrap();
        owed
    }
    fn eval_policy_weights(&self) -> Option<Vec<f32>> {
        self.inner.eval_policy_weights()
    }
    fn critic_values(&self, states: &[f32], actions: &[f32]) -> Vec<f32> {
        self.inner.critic_values(states, actions)
    }
}

struct Args {
    algo: Algo,
    seed: u64,
    steps: u64,
    out: PathBuf,
    dump_at: BTreeSet<u64>,
}

fn parse_args() -> Result<Args> {
    let mut args = Args {
        algo: Algo::Td7,
        seed: 0,
        steps: 45_000,
        out: PathBuf::from("loop-trace"),
        dump_at: [
            1, 10, 100, 250, 251, 1000, 2500, 5000, 10_000, 15_000, 20_000, 30_000, 50_000, 75_000,
        ]
        .into(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let value = it.next().with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--algo" => {
                args.algo = match value.as_str() {
                    "td3" => Algo::Td3,
                    "td7" => Algo::Td7,
                    other => bail!("--algo {other}: the reference loops are td3 and td7"),
                }
            }
            "--seed" => args.seed = value.parse()?,
            "--steps" => args.steps = value.parse()?,
            "--out" => args.out = value.into(),
            "--dump-at" => {
                args.dump_at = value.split(',').map(str::parse).collect::<Result<_, _>>()?
            }
            other => bail!("unknown flag {other}: --algo, --seed, --steps, --out, --dump-at"),
        }
    }
    Ok(args)
}

/// What the trace's `manifest.json` says of the run: its task and every setting the
/// reference's side needs to replay it.
fn manifest(config: &RunConfig, spec: &EnvSpec, start_steps: u64) -> serde_json::Value {
    serde_json::json!({
        "algo": config.algo.name(),
        "seed": config.seed,
        "env": "Hopper-v5",
        "obs_dim": spec.obs_dim,
        "act_dim": spec.act_dim,
        "max_action": spec.action_high[0],
        "max_episode_steps": spec.max_episode_steps,
        "start_steps": start_steps,
        "steps": config.steps,
        "batch_size": config.batch_size,
        "discount": config.discount,
        "tau": config.tau,
        "policy_noise": config.policy_noise,
        "noise_clip": config.noise_clip,
        "policy_freq": config.policy_freq,
        "exploration_noise": config.exploration_noise,
        "hidden_dim": config.hidden_dim,
        "zs_dim": config.zs_dim,
    })
}

fn main() -> Result<()> {
    let args = parse_args()?;
    let mut config = RunConfig {
        env: "hopper".into(),
        physics: PhysicsEngine::Mujoco,
        algo: args.algo,
        seed: args.seed,
        steps: args.steps,
        sync: true,
        single_process: true,
        torch_threads: 1,
        eval_every: args.steps,
        eval_episodes: 1,
        record: false,
        ..RunConfig::default()
    };
    config.validate()?;
    let spec = make_env(&config.env, config.physics)?.spec().clone();
    let start_steps = config.resolved_start_steps(spec.default_start_steps);
    config.start_steps = Some(start_steps);
    tch::set_num_threads(1);
    std::fs::create_dir_all(&args.out)?;
    let manifest = manifest(&config, &spec, start_steps);
    let settings = ActorSettings::from_config(&config, &spec, 0, 0);
    let (mut learner_end, mut actor_ends) = in_process(1);
    let mut actor_end = actor_ends.pop().expect("one actor end");
    let episode_limit = u64::from(spec.max_episode_steps);
    let mut run = |agent: &mut dyn Agent| {
        std::thread::scope(|scope| {
            let actor = scope.spawn(|| run_actor(&mut actor_end, &settings));
            let outcome = run_learner(
                &mut learner_end,
                agent,
                &config,
                start_steps,
                episode_limit,
                &mut |_| {},
            );
            (outcome, actor.join())
        })
    };
    let (outcome, finish): (_, Box<dyn FnOnce() -> Result<()>>) = match args.algo {
        Algo::Td7 => {
            let mut agent = Traced::new(
                Td7::new(&config, spec.obs_dim, spec.act_dim, Device::Cpu)?,
                &args.out,
                args.dump_at,
            )?;
            let (outcome, actor) = run(&mut agent);
            actor.map_err(|_| anyhow::anyhow!("the actor panicked"))??;
            (outcome?, Box::new(move || agent.finish(manifest)))
        }
        _ => {
            let mut agent = Traced::new(
                Td3::new(&config, spec.obs_dim, spec.act_dim, Device::Cpu)?,
                &args.out,
                args.dump_at,
            )?;
            let (outcome, actor) = run(&mut agent);
            actor.map_err(|_| anyhow::anyhow!("the actor panicked"))??;
            (outcome?, Box::new(move || agent.finish(manifest)))
        }
    };
    finish()?;
    println!(
        "{} env steps, {} updates, final evaluation {:?}: trace in {}",
        outcome.env_steps,
        outcome.updates,
        outcome.evaluations.last().map(|e| e.mean()),
        args.out.display()
    );
    Ok(())
}
