//! The [`Agent`] trait every learning algorithm implements, its per-iteration metrics, and
//! [`build_agent`], which configures libtorch (threads, seed) and builds the agent a
//! [`RunConfig`] asks for: [`Td3`] for `ddpg`, `td3` and `sqt-td3`, [`Td7`] for `td7` and
//! `sqt-td7`.
//!
//! libtorch's thread settings are process-wide and awkward: the intra-op count of an OpenMP
//! build is an OpenMP per-thread setting (so agents re-apply it on the thread that trains, see
//! [`ensure_intra_threads`]), and the inter-op count can be set only once per process, before
//! any inter-op work. [`build_agent`] sets the inter-op count the first time it runs; later
//! agents asking for another count keep the first (it has no effect on this eager-mode
//! workload), and [`torch_threads`] reports what is in effect so a run can record it.

use std::sync::{Mutex, OnceLock};

use sqt_common::{Algo, ConfigError, DeviceChoice, PolicyLayout, Precision, RunConfig};
use tch::{Device, Tensor};

use crate::checkpoint::Checkpointable;
use crate::replay::ReplayBuffer;
use crate::td3::{Td3, Td3Mode};
use crate::td7::Td7;

/// Seed stream of the agent's own randomness (network init, target noise), as the first element
/// of the [`sqt_common::derive_seed`] path. The replay sampler should use another path.
pub const AGENT_SEED_STREAM: u64 = 0x4147_454e_5400; // "AGENT"

/// What one training iteration measured. Fields an algorithm does not have are `None`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdateMetrics {
    /// The critic loss of this iteration (TD3: Σ_i MSE(Q_i, y); TD7: LAP-Huber summed over
    /// the heads, mean over the batch).
    pub critic_loss: f64,
    /// The actor loss if the actor was updated this iteration (TD3: −mean Q1(s, π(s)); TD7
    /// and the SQT variants: −mean over the batch and all heads).
    pub actor_loss: Option<f64>,
    /// Mean over the batch and the heads of the online Q(s, a) of the critic step.
    pub mean_q: f64,
    /// TD7: the SALE encoder loss, MSE(g(f(s), a), f(s')).
    pub encoder_loss: Option<f64>,
    /// With a penalty (`sqt`, `sqta`): the mean over the batch of the penalty term pen_b
    /// (α·SQT\[B\] for `sqt`), 0 before `penalty_start`.
    pub penalty: Option<f64>,
    /// With N ≥ 2 heads: the mean over the batch of the unbiased across-head std of the
    /// target Q values, std_i Q'_{b,i}.
    pub target_std: Option<f64>,
    /// TD7: the value-clip bounds (lo, hi) this iteration's target used.
    pub clip_bounds: Option<(f64, f64)>,
    /// TD7: LAP's max priority (the priority of new transitions) after this iteration.
    pub max_priority: Option<f64>,
}

/// Gathers the scalars and small vectors an update reports, so that they reach the host in
/// one copy (one device synchronisation per update).
#[derive(Debug, Default)]
pub(crate) struct HostSync {
    parts: Vec<Tensor>,
    len: usize,
}

impl HostSync {
    /// Queues `t` (any shape, f32); returns the range its values will occupy.
    pub(crate) fn add(&mut self, t: &Tensor) -> std::ops::Range<usize> {
        let flat = t.detach().reshape([-1]);
        let n = flat.numel();
        self.parts.push(flat);
        self.len += n;
        self.len - n..self.len
    }

    /// Queues an optional scalar; returns its position.
    pub(crate) fn add_opt(&mut self, t: Option<&Tensor>) -> Option<usize> {
        t.map(|t| self.add(t).start)
    }

    /// Every queued value, in order, as f32 on the host.
    pub(crate) fn fetch(self) -> Vec<f32> {
        if self.parts.is_empty() {
            return Vec::new();
        }
        let all = Tensor::cat(&self.parts, 0).to_device(Device::Cpu);
        Vec::<f32>::try_from(&all).expect("f32 metrics")
    }
}

/// When an agent may begin training ([`Agent::train_start`]). The actors leave the uniform-random
/// phase at the same point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrainStart {
    /// At `start_steps`: an update follows every step from the one that stores the
    /// `start_steps`-th transition, and the policy acts from step index `start_steps` on
    /// (`sfujim/TD3`'s `t < start_timesteps`). TD3, OurDDPG and SQT-TD3.
    AtStartSteps,
    /// From the step after the first episode end past `start_steps` (TD7.py's `allow_train`,
    /// checked at episode ends), which is also where the policy starts to act. TD7 and
    /// SQT-TD7.
    AfterEpisodeEnd,
}

/// A learning algorithm: owns its networks, optimisers and targets, and saves and restores
/// them as checkpoints ([`Checkpointable`]).
pub trait Agent: Send + Checkpointable {
    /// One training iteration: sample one batch of `batch_size` from `replay`, update the
    /// critics, and (when the algorithm's schedule says so) the actor and the targets.
    ///
    /// # Panics
    /// If `replay` is empty or has other widths than the agent.
    fn train(&mut self, replay: &mut ReplayBuffer) -> UpdateMetrics;

    /// The layout of [`Agent::policy_weights`].
    fn policy_layout(&self) -> PolicyLayout;

    /// The actor's weights in [`PolicyLayout`]'s flat order, exactly what
    /// [`sqt_common::PolicyNet`] reads.
    fn policy_weights(&self) -> Vec<f32>;

    /// Training iterations done so far.
    fn updates(&self) -> u64;

    /// When training may begin, and with it the policy's actions (the end of the run's
    /// uniform-random phase).
    fn train_start(&self) -> TrainStart {
        TrainStart::AtStartSteps
    }

    /// Whether the agent trains in bursts at episode ends ([`Agent::end_episode`]) instead of
    /// once per env step (TD7 with policy checkpoints).
    fn trains_at_episode_ends(&self) -> bool {
        false
    }

    /// A training episode of `length` steps and exploration return `episode_return` ended;
    /// returns how many training iterations to run now (TD7's `maybe_train_and_checkpoint`).
    /// Agents that train per step return 0.
    fn end_episode(&mut self, length: u64, episode_return: f64) -> u64 {
        let _ = (length, episode_return);
        0
    }

    /// The weights evaluations should use when they are not [`Agent::policy_weights`] (TD7:
    /// the checkpoint policy), same layout.
    fn eval_policy_weights(&self) -> Option<Vec<f32>> {
        None
    }

    /// The online critic's Q(s, a) of every head for the (state, action) pairs given back to
    /// back (`obs_dim` and `act_dim` floats each, actions normalised to [-1, 1]): `[pairs,
    /// heads]`, row-major, computed without gradients. The overestimation probe's estimate
    /// (TD7: with z_s and z_sa of the fixed encoder, as in its critic step).
    ///
    /// # Panics
    /// If the slices do not hold the same whole number of pairs.
    fn critic_values(&self, states: &[f32], actions: &[f32]) -> Vec<f32>;
}

/// `values`, `width` floats a row, as a `[rows, width]` f32 tensor on `device`.
pub(crate) fn host_rows(values: &[f32], width: usize, device: Device) -> Tensor {
    assert!(
        width > 0 && values.len().is_multiple_of(width),
        "{} floats are not rows of {width}",
        values.len()
    );
    Tensor::from_slice(values)
        .view([(values.len() / width) as i64, width as i64])
        .to_device(device)
}

/// A `[rows, heads]` f32 tensor's values, row-major, on the host.
pub(crate) fn host_values(q: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(
        q.to_kind(tch::Kind::Float)
            .to_device(Device::Cpu)
            .reshape([-1]),
    )
    .expect("f32 critic values")
}

/// Why no agent could be built.
#[derive(Debug, thiserror::Error)]
pub enum AgentBuildError {
    /// The config does not pass [`RunConfig::validate`].
    #[error("invalid run config: {0}")]
    Config(#[from] ConfigError),
    /// An observation or action width is zero.
    #[error("cannot build an agent for obs_dim {obs_dim} and act_dim {act_dim}: both must be at least 1")]
    Dimensions {
        /// Observation width asked for.
        obs_dim: usize,
        /// Action width asked for.
        act_dim: usize,
    },
    /// A thread count does not fit libtorch's `int`.
    #[error("torch thread count {0} is too large")]
    Threads(usize),
    /// `--device cuda` on a machine where libtorch sees no CUDA GPU.
    #[error("device `cuda` asked for, but libtorch sees no CUDA GPU: {reason}; or run with `--device cpu` (`--device auto` takes a GPU only when there is one)")]
    NoCuda {
        /// Why, and what to do about it.
        reason: &'static str,
    },
    /// libtorch failed while building networks or optimisers.
    #[error("libtorch failed to build the agent: {0}")]
    Torch(#[from] tch::TchError),
}

/// libtorch's thread counts in effect.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TorchThreads {
    /// Intra-op threads on the calling thread.
    pub intra: i32,
    /// Inter-op threads of the process.
    pub interop: i32,
}

/// The thread counts libtorch uses now (intra-op as seen from the calling thread).
pub fn torch_threads() -> TorchThreads {
    TorchThreads {
        intra: tch::get_num_threads(),
        interop: tch::get_num_interop_threads(),
    }
}

/// Sets the intra-op thread count on the calling thread if it differs (cheap to call every
/// iteration: with OpenMP the count is per thread, so a learner thread started after
/// [`build_agent`] would otherwise run with libtorch's default of one thread per core).
pub fn ensure_intra_threads(n: i32) {
    // Fewer while other processes use the cores (free-running runs, see `core_share`).
    let n = crate::core_share::capped_threads(n);
    if tch::get_num_threads() != n {
        tch::set_num_threads(n);
    }
}

/// The inter-op count this process asked for first; libtorch refuses a second setting.
static INTEROP_SET: OnceLock<i32> = OnceLock::new();
/// Serialises [`set_interop_once`] so two agents built at once do not both try.
static INTEROP_LOCK: Mutex<()> = Mutex::new(());

/// Keeps libtorch's freed tensor memory in the process (glibc `mallopt`): with glibc's
/// defaults, buffers of a few hundred KiB (a 256×256 activation) are often served by `mmap`
/// and handed back at every free, so each update page-faults and zeroes fresh pages for them;
/// about 10% of a TD7 update. Heap memory then stays at the peak of one update. Applied once
/// per process; with other C libraries nothing changes.
fn keep_freed_tensor_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            // SAFETY: mallopt only changes glibc's allocator thresholds; any value is valid.
            unsafe {
                libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 20);
                libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
            }
        });
    }
}

fn set_interop_once(n: i32) {
    let _guard = INTEROP_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    if INTEROP_SET.get().is_some() {
        return;
    }
    if tch::get_num_interop_threads() != n {
        // libtorch throws (tch panics) if inter-op work already started or someone else set
        // it; then the existing count stays, which [`torch_threads`] reports.
        let _ = std::panic::catch_unwind(|| tch::set_num_interop_threads(n));
    }
    let _ = INTEROP_SET.set(n);
}

/// The libtorch device of `choice`: the CPU, the first CUDA GPU, or (`auto`) the GPU when
/// libtorch sees one.
///
/// # Errors
/// [`AgentBuildError::NoCuda`] for `cuda` without a GPU.
pub fn resolve_device(choice: DeviceChoice) -> Result<Device, AgentBuildError> {
    match choice {
        DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Auto => Ok(Device::cuda_if_available()),
        DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        DeviceChoice::Cuda => Err(AgentBuildError::NoCuda {
            reason: if tch::utils::has_cuda() {
                "this libtorch has CUDA but finds no device (check `nvidia-smi` and \
                 CUDA_VISIBLE_DEVICES)"
            } else {
                "this libtorch was built without CUDA (install a CUDA build of PyTorch into \
                 .venv, then rebuild)"
            },
        }),
    }
}

/// A warning for a run whose `precision` has no fast path on this machine, or `None`.
///
/// bf16 products are fast on CPUs with AMX or AVX512-BF16 (every AMX CPU has both). Without
/// them libtorch takes a scalar fallback: on a 2-core AVX2-only EPYC a TD7 update took about
/// 1 s in bf16 against 37 ms in f32, which a user would otherwise only notice as a hung run.
pub fn precision_warning(config: &RunConfig) -> Option<String> {
    let device = resolve_device(config.device).ok()?;
    slow_precision(config.precision, device, cpu_has_fast_bf16()).then(|| {
        "--precision bf16 on a CPU without AMX or AVX512-BF16: libtorch's bf16 products take a \
         slow fallback here (about 30x slower than f32 for TD7); use --precision f32 on this \
         machine"
            .to_string()
    })
}

fn slow_precision(precision: Precision, device: Device, fast_bf16: bool) -> bool {
    precision == Precision::Bf16 && device == Device::Cpu && !fast_bf16
}

#[cfg(target_arch = "x86_64")]
fn cpu_has_fast_bf16() -> bool {
    std::arch::is_x86_feature_detected!("avx512bf16")
}

/// Elsewhere (aarch64's BF16 extensions vary by core) no warning is given.
#[cfg(not(target_arch = "x86_64"))]
fn cpu_has_fast_bf16() -> bool {
    true
}

/// Builds the agent of `config.algo` for `obs_dim` observations and `act_dim` actions on the
/// device of `config.device` ([`resolve_device`]). Sets libtorch's intra-op threads (`torch_threads`) on the calling thread and its
/// inter-op threads (`torch_interop_threads`, first call per process only), and seeds libtorch's
/// global generator with `config.seed`. The agent's own randomness (init, target noise) comes
/// from RNGs seeded by [`sqt_common::derive_seed`]`(config.seed, [AGENT_SEED_STREAM, …])`, so it
/// does not depend on what else in the process uses libtorch's generator.
///
/// # Errors
/// [`AgentBuildError`] if the config is invalid, a width is zero, a thread count overflows, or
/// CUDA is asked for and there is no GPU.
pub fn build_agent(
    config: &RunConfig,
    obs_dim: usize,
    act_dim: usize,
) -> Result<Box<dyn Agent>, AgentBuildError> {
    config.validate()?;
    if obs_dim == 0 || act_dim == 0 {
        return Err(AgentBuildError::Dimensions { obs_dim, act_dim });
    }
    let intra = i32::try_from(config.torch_threads)
        .map_err(|_| AgentBuildError::Threads(config.torch_threads))?;
    let interop = i32::try_from(config.torch_interop_threads)
        .map_err(|_| AgentBuildError::Threads(config.torch_interop_threads))?;
    set_interop_once(interop);
    ensure_intra_threads(intra);
    keep_freed_tensor_memory();
    // Wrapping into i64 keeps every u64 seed distinct.
    tch::manual_seed(config.seed as i64);
    let device = resolve_device(config.device)?;
    let td3 = |mode| -> Result<Box<dyn Agent>, AgentBuildError> {
        Ok(Box::new(Td3::new(config, mode, obs_dim, act_dim, device)?))
    };
    match config.algo {
        Algo::Ddpg => td3(Td3Mode::OurDdpg),
        Algo::Td3 => td3(Td3Mode::Td3),
        Algo::SqtTd3 => td3(Td3Mode::SqtTd3),
        Algo::Td7 | Algo::SqtTd7 => Ok(Box::new(Td7::new(config, obs_dim, act_dim, device)?)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_bf16_on_a_cpu_without_bf16_hardware_is_slow() {
        assert!(slow_precision(Precision::Bf16, Device::Cpu, false));
        assert!(!slow_precision(Precision::Bf16, Device::Cpu, true));
        assert!(!slow_precision(Precision::F32, Device::Cpu, false));
        assert!(!slow_precision(Precision::Bf16, Device::Cuda(0), false));
        let f32_run = RunConfig::default();
        assert_eq!(precision_warning(&f32_run), None);
        let bf16_run = RunConfig {
            precision: Precision::Bf16,
            ..RunConfig::default()
        };
        assert_eq!(precision_warning(&bf16_run).is_some(), !cpu_has_fast_bf16());
    }

    #[test]
    fn bad_inputs_are_refused_with_a_reason() {
        let c = RunConfig::default();
        let err = build_agent(&c, 0, 1).err().expect("zero obs refused");
        assert!(err.to_string().contains("obs_dim 0"), "{err}");
        let bad = RunConfig {
            tau: 0.0,
            ..RunConfig::default()
        };
        let err = build_agent(&bad, 3, 1).err().expect("bad tau refused");
        assert!(err.to_string().contains("tau"), "{err}");
    }

    #[test]
    fn build_agent_dispatches_all_five_algos() {
        use crate::test_util::synthetic_replay;
        for algo in [Algo::Ddpg, Algo::Td3, Algo::SqtTd3, Algo::Td7, Algo::SqtTd7] {
            let c = RunConfig {
                algo,
                hidden_dim: 16,
                zs_dim: 8,
                batch_size: 16,
                torch_threads: 1,
                ..RunConfig::default()
            };
            let mut agent = build_agent(&c, 4, 2).expect("agent");
            assert_eq!(agent.policy_layout(), c.policy_layout(4, 2), "{algo}");
            let mut rb = synthetic_replay(4, 2, 64, 1);
            let m1 = agent.train(&mut rb);
            let m2 = agent.train(&mut rb);
            assert_eq!(agent.updates(), 2);
            assert_eq!(m1.actor_loss.is_some(), algo == Algo::Ddpg, "{algo}");
            assert!(m2.actor_loss.is_some(), "{algo}");
            assert_eq!(m1.penalty.is_some(), algo.is_sqt(), "{algo}");
            assert_eq!(m1.clip_bounds.is_some(), algo.is_td7(), "{algo}");
            assert_eq!(m1.max_priority.is_some(), algo.is_td7(), "{algo}");
            assert_eq!(m1.encoder_loss.is_some(), algo.is_td7(), "{algo}");
            // The loop used to ask `is_td7()`; the agent answers the same now.
            let waits = agent.train_start() == TrainStart::AfterEpisodeEnd;
            assert_eq!(waits, algo.is_td7(), "{algo}");
            assert_eq!(m1.target_std.is_some(), algo != Algo::Ddpg, "{algo}");
            assert_eq!(
                agent.policy_weights().len(),
                agent.policy_layout().num_params()
            );
        }
        let one_head = RunConfig {
            algo: Algo::SqtTd7,
            ensemble: 1,
            ..RunConfig::default()
        };
        let err = build_agent(&one_head, 3, 1).err().expect("refused");
        assert!(err.to_string().contains("std of one head"), "{err}");
    }

    /// `cuda` is refused with a reason where libtorch sees no GPU (and built where it sees
    /// one); `auto` takes the GPU exactly when there is one; `cpu` is always the CPU.
    #[test]
    fn devices_resolve_to_what_libtorch_has() {
        let gpu = tch::Cuda::is_available();
        assert_eq!(resolve_device(DeviceChoice::Cpu).unwrap(), Device::Cpu);
        let auto = resolve_device(DeviceChoice::Auto).unwrap();
        assert_eq!(auto.is_cuda(), gpu);
        let config = |device| RunConfig {
            algo: Algo::Td7,
            device,
            hidden_dim: 16,
            zs_dim: 8,
            batch_size: 16,
            torch_threads: 1,
            ..RunConfig::default()
        };
        match build_agent(&config(DeviceChoice::Cuda), 3, 1) {
            Ok(mut agent) => {
                assert!(gpu);
                let mut rb = crate::test_util::synthetic_replay(3, 1, 64, 1);
                assert!(agent.train(&mut rb).critic_loss.is_finite());
            }
            Err(err) => {
                assert!(!gpu, "{err}");
                let msg = err.to_string();
                assert!(
                    msg.contains("no CUDA GPU") && msg.contains("--device cpu"),
                    "{msg}"
                );
            }
        }
        assert!(build_agent(&config(DeviceChoice::Auto), 3, 1).is_ok());
    }

    #[test]
    fn threads_follow_the_config() {
        let c = RunConfig {
            torch_threads: 2,
            ..RunConfig::default()
        };
        let agent = build_agent(&c, 3, 1).expect("agent");
        assert_eq!(tch::get_num_threads(), 2);
        assert_eq!(agent.updates(), 0);
        // A second agent asking for another inter-op count is still built.
        let c2 = RunConfig {
            torch_interop_threads: 3,
            ..c
        };
        assert!(build_agent(&c2, 3, 1).is_ok());
        // A fresh thread gets the intra-op count re-applied by `ensure_intra_threads`.
        std::thread::spawn(|| {
            ensure_intra_threads(2);
            assert_eq!(tch::get_num_threads(), 2);
        })
        .join()
        .unwrap();
    }
}
