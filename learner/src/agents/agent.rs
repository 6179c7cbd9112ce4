//! The [`Agent`] trait every learning algorithm implements, its per-iteration metrics, when it
//! may start training ([`TrainStart`]), why building one can fail ([`AgentBuildError`]), and
//! the host-transfer helpers the agents share.

use sqt_common::{ConfigError, PolicyLayout};
use tch::{Device, Tensor};

use crate::checkpoint::Checkpointable;
use crate::replay::ReplayBuffer;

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

/// What [`Agent::critic_values`] is given, as `[rows, obs_dim]` states and `[rows, act_dim]`
/// actions on `device`.
pub(crate) fn state_action_rows(
    states: &[f32],
    actions: &[f32],
    (obs_dim, act_dim): (usize, usize),
    device: Device,
) -> (Tensor, Tensor) {
    let s = host_rows(states, obs_dim, device);
    let a = host_rows(actions, act_dim, device);
    assert_eq!(s.size()[0], a.size()[0], "as many actions as states");
    (s, a)
}

/// `values`, `width` floats a row, as a `[rows, width]` f32 tensor on `device`.
fn host_rows(values: &[f32], width: usize, device: Device) -> Tensor {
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
    /// The config does not pass [`sqt_common::RunConfig::validate`].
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
    /// libtorch's threads or device cannot be set up.
    #[error(transparent)]
    Runtime(#[from] crate::torch_runtime::TorchRuntimeError),
    /// An agent type asked to run an algo it does not implement ([`crate::build_agent`] picks
    /// the right one).
    #[error("the {agent} agent does not run `{algo}`: build agents with `build_agent`")]
    NotThisAgent {
        /// The config's algo.
        algo: &'static str,
        /// The agent type asked.
        agent: &'static str,
    },
    /// libtorch failed while building networks or optimisers.
    #[error("libtorch failed to build the agent: {0}")]
    Torch(#[from] tch::TchError),
}
