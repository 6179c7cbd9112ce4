//! sqt's TD3 update against sfujim's own, run in PyTorch: the same initial networks, batches and
//! target noise, iteration for iteration.
//!
//! The test trains sqt's [`Td3`] for a few hundred iterations on a random replay and writes a
//! trace: the initial parameters, each iteration's batch, target noise and losses, and the final
//! parameters of the networks and their targets. `scripts/td3_parity.py` loads the initial
//! parameters into `scripts/td3_reference.py`'s TD3 (sfujim's `TD3.py`: `nn.Linear`,
//! `F.mse_loss`, `torch.optim.Adam`), repeats every iteration from the trace and compares. It
//! needs the venv's python with torch and numpy, which `make test` installs.

use std::path::{Path, PathBuf};
use std::process::Command;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqt_common::{RowLayout, RunConfig};
use sqt_learner::{Agent, ReplayBuffer, Td3, Td3Mode};
use tch::{Device, Tensor};

/// Hopper's dims and sfujim's settings (TD3.py's defaults, batch 256, 256-wide networks).
const OBS: usize = 11;
const ACT: usize = 3;
const ITERATIONS: usize = 300;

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

/// Writes tensors as raw little-endian f32 files in `dir` and keeps their shapes for the
/// manifest.
struct TraceWriter {
    dir: PathBuf,
    shapes: serde_json::Map<String, serde_json::Value>,
}

impl TraceWriter {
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

#[test]
fn td3_updates_match_sfujim_td3_in_pytorch() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("td3-pytorch-parity");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    tch::set_num_threads(1);

    let config = RunConfig {
        seed: 3,
        torch_threads: 1,
        ..RunConfig::default()
    };
    let mut agent = Td3::new(&config, Td3Mode::Td3, OBS, ACT, Device::Cpu).unwrap();
    let mut replay = random_replay(5_000);
    let mut trace = TraceWriter {
        dir: dir.clone(),
        shapes: serde_json::Map::new(),
    };
    trace.tensors("init.actor", agent.actor().params());
    trace.tensors("init.critic", &agent.critic().params());

    let (mut critic_losses, mut actor_losses) = (Vec::new(), Vec::new());
    for k in 0..ITERATIONS {
        let metrics = agent.train(&mut replay);
        let b = agent.last_batch();
        for (name, t) in [
            ("state", &b.state),
            ("action", &b.action),
            ("next_state", &b.next_state),
            ("reward", &b.reward),
            ("not_done", &b.not_done),
        ] {
            trace.tensor(&format!("it{k}.{name}"), t);
        }
        let noise = agent.last_target_noise().expect("TD3 draws target noise");
        trace.tensor(&format!("it{k}.noise"), noise);
        critic_losses.push(metrics.critic_loss);
        actor_losses.push(metrics.actor_loss);
    }
    trace.tensors("final.actor", agent.actor().params());
    trace.tensors("final.actor_target", agent.actor_target().params());
    trace.tensors("final.critic", &agent.critic().params());
    trace.tensors("final.critic_target", &agent.critic_target().params());
    let manifest = serde_json::json!({
        "obs_dim": OBS,
        "act_dim": ACT,
        "iterations": ITERATIONS,
        "batch_size": config.batch_size,
        "discount": config.discount,
        "tau": config.tau,
        "policy_noise": config.policy_noise,
        "noise_clip": config.noise_clip,
        "policy_freq": config.policy_freq,
        "actor_lr": config.actor_lr,
        "critic_lr": config.critic_lr,
        "critic_losses": critic_losses,
        "actor_losses": actor_losses,
        "tensors": trace.shapes,
    });
    std::fs::write(dir.join("manifest.json"), manifest.to_string()).unwrap();

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/td3_parity.py");
    let out = Command::new(python())
        .arg(&script)
        .arg(&dir)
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
    let report: serde_json::Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("td3_parity.py printed no JSON ({e}):\n{stdout}\n{stderr}"));
    eprintln!("{report}");
    // What the script asserts, checked here too so a change to it cannot weaken the test.
    let worst = |key: &str| report[key].as_f64().unwrap();
    assert!(worst("critic_loss_rel_err") < 1e-3, "{report}");
    assert!(worst("actor_loss_rel_err") < 1e-3, "{report}");
    assert!(worst("param_update_rel_err") < 1e-2, "{report}");
}
