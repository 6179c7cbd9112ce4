//! sqt's DDPG, TD3 and TD7 updates against the reference code's own, run in PyTorch: the same
//! initial networks, batches and target noise, update for update.
//!
//! Each test trains an sqt agent for a few hundred updates on a random replay and writes a
//! trace: the initial parameters, each update's batch, target noise and losses (TD7: and the
//! new priorities of the sampled rows), and the final parameters of every network copy.
//! `scripts/pytorch_parity.py` loads the initial parameters into the reference agent
//! (`scripts/td3_reference.py`'s TD3 and OurDDPG, sfujim's `TD3.py` and `OurDDPG.py`;
//! `scripts/td7_pytorch_reference.py`'s TD7, sfujim's `TD7.py`: `nn.Linear`, the reference
//! losses, `torch.optim.Adam`), repeats every update from the trace and compares. It needs the venv's python with torch and numpy, which
//! `make test` installs.

use std::path::{Path, PathBuf};
use std::process::Command;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqt_common::{Algo, RowLayout, RunConfig};
use sqt_learner::{Agent, Batch, ReplayBuffer, Td3, Td3Mode, Td7};
use tch::{Device, Tensor};

/// Hopper's dims; the reference settings (batch 256, 256-wide networks).
const OBS: usize = 11;
const ACT: usize = 3;

/// A replay of random rows with a reward that depends on state and action, some rows
/// terminated and some truncated (which must bootstrap).
fn random_replay(rows: usize) -> ReplayBuffer {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let layout = RowLayout {
        obs_dim: OBS,
        act_dim: ACT,
    };
    let mut replay = ReplayBuffer::new(OBS, ACT, rows, 11);
    let mut row = Vec::new();
    for k in 0..rows {
        let s: Vec<f32> = (0..OBS).map(|_| rng.random_range(-2.0..2.0)).collect();
        let a: Vec<f32> = (0..ACT).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2: Vec<f32> = s.iter().map(|x| x + rng.random_range(-0.1..0.1)).collect();
        let r = 1.0 + s[0] - (a[0] - s[1]).powi(2) - 0.1 * a[1] * a[2];
        row.clear();
        layout.push(&mut row, &s, &a, r, &s2, k % 17 == 0, k % 29 == 0);
        replay.push_row(&row);
    }
    replay
}

/// A trace directory: raw little-endian f32 files, one per tensor, and `manifest.json` with
/// their shapes, the settings and sqt's losses.
struct Trace {
    dir: PathBuf,
    shapes: serde_json::Map<String, serde_json::Value>,
    manifest: serde_json::Map<String, serde_json::Value>,
}

impl Trace {
    fn new(name: &str, config: &RunConfig) -> Self {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let serde_json::Value::Object(mut manifest) = serde_json::json!({
            "obs_dim": OBS,
            "act_dim": ACT,
            "batch_size": config.batch_size,
            "discount": config.discount,
            "tau": config.tau,
            "policy_noise": config.policy_noise,
            "noise_clip": config.noise_clip,
            "policy_freq": config.policy_freq,
            "target_interval": config.target_interval,
            "lap_alpha": config.lap_alpha,
            "lap_min_priority": config.lap_min_priority,
            "hidden_dim": config.hidden_dim,
            "zs_dim": config.zs_dim,
            "actor_lr": config.actor_lr,
            "critic_lr": config.critic_lr,
            "encoder_lr": config.encoder_lr,
        }) else {
            unreachable!()
        };
        manifest.insert("algo".into(), config.algo.name().into());
        Trace {
            dir,
            shapes: serde_json::Map::new(),
            manifest,
        }
    }

    fn tensor(&mut self, name: &str, t: &Tensor) {
        let values = Vec::<f32>::try_from(t.detach().to_device(Device::Cpu).reshape([-1])).unwrap();
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(self.dir.join(format!("{name}.f32")), bytes).unwrap();
        self.shapes
            .insert(name.to_owned(), serde_json::json!(t.size()));
    }

    fn tensors(&mut self, prefix: &str, ts: &[Tensor]) {
        for (i, t) in ts.iter().enumerate() {
            self.tensor(&format!("{prefix}.{i}"), t);
        }
    }

    /// Update `k`'s batch and target noise (none for OurDDPG).
    fn update(&mut self, k: usize, b: &Batch, noise: Option<&Tensor>) {
        for (name, t) in [
            ("state", &b.state),
            ("action", &b.action),
            ("next_state", &b.next_state),
            ("reward", &b.reward),
            ("not_done", &b.not_done),
        ] {
            self.tensor(&format!("it{k}.{name}"), t);
        }
        if let Some(noise) = noise {
            self.tensor(&format!("it{k}.noise"), noise);
        }
    }

    fn set(&mut self, key: &str, value: serde_json::Value) {
        self.manifest.insert(key.to_owned(), value);
    }

    /// Writes the manifest, runs `scripts/pytorch_parity.py` on the trace and returns its
    /// report, failing if the script does.
    fn check_with_pytorch(mut self) -> serde_json::Value {
        self.manifest
            .insert("tensors".into(), serde_json::Value::Object(self.shapes));
        let manifest = serde_json::Value::Object(self.manifest).to_string();
        std::fs::write(self.dir.join("manifest.json"), manifest).unwrap();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/pytorch_parity.py");
        let out = Command::new(python())
            .arg(&script)
            .arg(&self.dir)
            .env("OMP_NUM_THREADS", "1")
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success(),
            "{} failed ({}):\n{stdout}\n{stderr}",
            script.display(),
            out.status
        );
        let report: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| {
            panic!("pytorch_parity.py printed no JSON ({e}):\n{stdout}\n{stderr}")
        });
        eprintln!("{report}");
        report
    }
}

fn python() -> PathBuf {
    let venv = std::env::var_os("VIRTUAL_ENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv"));
    let python = venv.join("bin/python");
    assert!(
        python.exists(),
        "{} is missing: this test runs the PyTorch reference in the venv that `make test` \
         creates (torch and numpy); run `make test`, or set VIRTUAL_ENV to a venv with both",
        python.display()
    );
    python
}

/// The script's verdict, checked here too: every figure within its bound of the reference,
/// or within 3× the spread that float rounding alone gives two reference runs (`excess` < 1).
fn assert_close(report: &serde_json::Value, keys: &[&str]) {
    for key in keys {
        assert!(report[key].is_number(), "no {key} in {report}");
    }
    let excess = report["excess"].as_f64().unwrap();
    assert!(
        excess < 1.0,
        "sqt is further from the reference than allowed: {report}"
    );
}

fn config(algo: Algo) -> RunConfig {
    tch::set_num_threads(1);
    RunConfig {
        algo,
        seed: 3,
        torch_threads: 1,
        ..RunConfig::default()
    }
}

/// TD3 or OurDDPG for `updates` updates, checked against `TD3.py` or `OurDDPG.py`.
fn check_td3_family(algo: Algo, mode: Td3Mode, updates: usize) {
    let config = config(algo);
    let mut agent = Td3::new(&config, OBS, ACT, Device::Cpu).unwrap();
    let mut replay = random_replay(5_000);
    let mut trace = Trace::new(&format!("parity-{}", algo.name()), &config);
    trace.tensors("init.actor", agent.actor().params());
    trace.tensors("init.critic", &agent.critic().params());
    let (mut critic_losses, mut actor_losses) = (Vec::new(), Vec::new());
    for k in 0..updates {
        let metrics = agent.train(&mut replay);
        let noise = agent.last_target_noise();
        assert_eq!(
            noise.is_some(),
            mode == Td3Mode::Td3,
            "target noise of {mode:?}"
        );
        trace.update(k, agent.last_batch(), noise);
        critic_losses.push(metrics.critic_loss);
        actor_losses.push(metrics.actor_loss);
    }
    trace.tensors("final.actor", agent.actor().params());
    trace.tensors("final.actor_target", agent.actor_target().params());
    trace.tensors("final.critic", &agent.critic().params());
    trace.tensors("final.critic_target", &agent.critic_target().params());
    trace.set("updates", updates.into());
    trace.set("critic_losses", critic_losses.into());
    trace.set("actor_losses", actor_losses.into());
    let report = trace.check_with_pytorch();
    assert_close(
        &report,
        &[
            "critic_loss_rel_err",
            "actor_loss_rel_err",
            "param_update_rel_err",
        ],
    );
}

#[test]
fn td3_updates_match_sfujim_td3_in_pytorch() {
    check_td3_family(Algo::Td3, Td3Mode::Td3, 300);
}

#[test]
fn ddpg_updates_match_sfujim_our_ddpg_in_pytorch() {
    // OurDDPG steps its actor at every update, with no delay or target smoothing to damp it:
    // two runs a rounding apart separate about three times as fast as TD3's (at 30 updates
    // sqt and the reference agree to 1e-7; by 300 the actor's weight updates differ by a few
    // percent in either, reference against reference too), so the check stops at 100.
    check_td3_family(Algo::Ddpg, Td3Mode::OurDdpg, 100);
}

#[test]
fn td7_updates_match_sfujim_td7_in_pytorch() {
    let config = RunConfig {
        ensemble: 2,
        ..config(Algo::Td7)
    };
    let mut agent = Td7::new(&config, OBS, ACT, Device::Cpu).unwrap();
    let mut replay = random_replay(5_000);
    let mut trace = Trace::new("parity-td7", &config);
    trace.tensors("init.encoder", &agent.encoder().params());
    trace.tensors("init.actor", &agent.actor().params());
    trace.tensors("init.critic", &agent.critic().params());
    // Past the first hard target copy (update 250), where the value clip starts to bite.
    let updates = 300;
    let (mut encoder_losses, mut critic_losses, mut actor_losses) =
        (Vec::new(), Vec::new(), Vec::new());
    for k in 0..updates {
        let metrics = agent.train(&mut replay);
        let noise = agent.last_target_noise().expect("TD7 draws target noise");
        trace.update(k, agent.last_batch(), Some(noise));
        // The priorities just written for the sampled slots, in batch order.
        let indices = agent.last_batch().indices();
        let priorities: Vec<f32> = indices
            .iter()
            .map(|&i| agent.lap().slot_priority(i) as f32)
            .collect();
        let indices: Vec<f32> = indices.iter().map(|&i| i as f32).collect();
        trace.tensor(&format!("it{k}.indices"), &Tensor::from_slice(&indices));
        trace.tensor(&format!("it{k}.priority"), &Tensor::from_slice(&priorities));
        encoder_losses.push(metrics.encoder_loss.expect("TD7 trains its encoder"));
        critic_losses.push(metrics.critic_loss);
        actor_losses.push(metrics.actor_loss);
    }
    trace.tensors("final.encoder", &agent.encoder().params());
    trace.tensors("final.fixed_encoder", &agent.fixed_encoder().params());
    trace.tensors(
        "final.fixed_encoder_target",
        &agent.fixed_encoder_target().params(),
    );
    trace.tensors("final.actor", &agent.actor().params());
    trace.tensors("final.actor_target", &agent.actor_target().params());
    trace.tensors("final.critic", &agent.critic().params());
    trace.tensors("final.critic_target", &agent.critic_target().params());
    trace.set("updates", updates.into());
    trace.set("encoder_losses", encoder_losses.into());
    trace.set("critic_losses", critic_losses.into());
    trace.set("actor_losses", actor_losses.into());
    let report = trace.check_with_pytorch();
    assert_close(
        &report,
        &[
            "encoder_loss_rel_err",
            "critic_loss_rel_err",
            "actor_loss_rel_err",
            "priority_rel_err",
            "param_update_rel_err",
        ],
    );
}
