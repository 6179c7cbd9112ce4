//! TD7 (Fujimoto et al. 2023, "For SALE: State-Action Representation Learning for Deep
//! Reinforcement Learning", `sfujim/TD7/TD7.py`), and SQT on TD7 (`docs/algorithms.md#sqt`)
//! as the same agent with the SQT target rule ([`crate::sqt_target`]).
//!
//! TD7 = TD3 + SALE embeddings + LAP replay + value clipping + hard target copies every
//! `target_interval` (250) updates (+ policy checkpoints, see below). Networks (docs/algorithms.md#td7-networks, widths
//! `hidden_dim` = `zs_dim` = 256 by default): the SALE encoder f, g ([`SaleEncoder`]), the TD7
//! actor ([`Td7Actor`]) and N critic heads as one batched [`Td7Critic`]. Adam with PyTorch's
//! defaults, `encoder_lr`, `critic_lr`, `actor_lr` (3e-4), as one fused pass per parameter
//! ([`Adam`]); gradients are asked of autograd for each optimiser's own parameters only.
//!
//! Network copies (docs/algorithms.md#td7-copies): `encoder` (trained by the SALE loss), `fixed_encoder` (gives z_s,
//! z_sa to the current actor and critic, in training and acting), `fixed_encoder_target` (for
//! the target), `actor_target`, `critic_target`. The copies are never trained: their
//! parameters do not track gradients.
//!
//! One [`Agent::train`](crate::Agent::train) call, in order, on one LAP-sampled batch
//! ([`LapSampler`]):
//! 1. **Encoder**: loss = MSE(g(f(s), a), f(s')), f(s') from the current encoder under no-grad;
//!    one Adam step on the encoder.
//! 2. **Critic**: target under no-grad: z_s' = fixed_encoder_target.f(s'); ã' = clip(π'(s',
//!    z_s') + clip(ε, ±noise_clip), −1, 1), ε ~ N(0, policy_noise²); z_s'a' =
//!    fixed_encoder_target.g(z_s', ã'); Q' = critic_target(s', ã', z_s'a', z_s') `[B, N]`;
//!    y = [`sqt_target`](crate::sqt_target) (TD7: r + γ·not_done·clamp(min_i Q', lo, hi);
//!    SQT: minus the penalty). With z_s = fixed_encoder.f(s), z_sa = fixed_encoder.g(z_s, a)
//!    (no-grad): δ = |Q_i(s, a) − y|, loss = LAP-Huber(δ) summed over heads, mean over the
//!    batch; one Adam step.
//! 3. **Priorities**: priority = max(max_i δ_i, min_priority)^lap_alpha for each sampled slot.
//! 4. **Actor**, every `policy_freq` (2) updates: a_π = actor(s, z_s) (the z_s of step 2,
//!    reused); loss = −mean over the batch and all N heads of Q(s, a_π,
//!    fixed_encoder.g(z_s, a_π), z_s); one Adam step. Gradients reach a_π through g and the
//!    critic, but neither gets weight gradients (the fixed encoder never tracks them; the
//!    critic's are switched off for the step).
//! 5. **Targets**, every `target_interval` updates, in this order (docs/algorithms.md#td7-copies): actor_target ←
//!    actor; critic_target ← critic; fixed_encoder_target ← fixed_encoder; fixed_encoder ←
//!    encoder; LAP max priority ← max stored priority; value-clip bounds ← running min / max
//!    of all targets y so far (docs/algorithms.md#td7-value-clipping, [`ValueClip`]).
//!
//! The host sees each update once: the losses, the metrics, the priorities and the min / max
//! of y travel together in one copy after step 4 (steps 3 and 5 use them on the host; nothing
//! in step 4 reads the replay or the clip, so the order of effects is TD7's).
//!
//! Deviations from `TD7.py`:
//! - The LAP-Huber threshold is `lap_min_priority` (TD7.py hard-codes the default 1 in the
//!   loss while the priority uses `min_priority`; both are 1 by default).
//! - The actor loss averages all N heads for TD7 as well as for SQT-TD7 (TD7's −Q.mean() over
//!   its 2 heads is the same thing for N = 2).
//!
//! Policy checkpoints (docs/algorithms.md#policy-checkpoints) are the agent's
//! ([`Agent::end_episode`](crate::Agent::end_episode),
//! [`Agent::eval_policy_weights`](crate::Agent::eval_policy_weights)); the learner loop runs the
//! training bursts.
//!
//! Precision (`--precision bf16`): every network's products and the activations between them
//! run in bfloat16; the weights, gradients, Adam moments, losses, the target y and the
//! networks' outputs (z_s, z_sa, actions, Q) are f32.
//!
//! Threads: with two libtorch threads on the CPU (the default), stage 1 and the no-grad part
//! of stage 2 (the target and the fixed encoder's z_s, z_sa) run at the same time, one on each
//! of libtorch's OpenMP threads ([`run_pair`](crate::omp_pair::run_pair)): neither reads what
//! the other writes, and at batch 256 much of each is serial work that one thread alone cannot
//! spread over two. The values are those of running them one after the other, up to the
//! rounding of single- and two-threaded kernels.
//!
//! Beside this file: `train.rs` (one update, stages 1–5 above, and the rest of the agent's
//! [`Agent`](crate::Agent) implementation), `value_clip.rs` ([`ValueClip`]),
//! `policy_checkpoints.rs` (the assessment that picks the checkpoint policy), `state.rs` (the
//! agent's checkpoint state) and `tests.rs`.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sqt_common::{derive_seed, PolicyLayout, RunConfig};
use tch::{nn, Device, Kind, Tensor};

use super::agent::{AgentBuildError, AGENT_SEED_STREAM};
use super::sqt::SqtRule;
use crate::adam::Adam;
use crate::ensemble::Td7Critic;
use crate::nets::compute_kind;
use crate::replay::{Batch, LapSampler};
use crate::sale::{flatten_params, SaleEncoder, Td7Actor};

mod policy_checkpoints;
mod state;
mod train;
mod value_clip;

use policy_checkpoints::PolicyCheckpoints;
pub use train::hard_update;
use train::pairing_pays;
pub use value_clip::ValueClip;

/// The acting policy of `encoder` (its f) and `actor` in [`PolicyLayout::Td7`]'s flat order:
/// f's layers, then the actor's, each weight `[out, in]` row-major then bias.
pub fn td7_policy_weights(encoder: &SaleEncoder, actor: &Td7Actor) -> Vec<f32> {
    let mut params = encoder.zs_params();
    params.extend(actor.params());
    flatten_params(&params)
}

/// The TD7 / SQT-TD7 agent.
pub struct Td7 {
    device: Device,
    obs_dim: usize,
    act_dim: usize,
    /// What [`Agent::policy_weights`](crate::Agent::policy_weights) exports:
    /// [`RunConfig::policy_layout`].
    layout: PolicyLayout,
    rule: SqtRule,
    policy_noise: f64,
    noise_clip: f64,
    policy_freq: u64,
    target_interval: u64,
    min_priority: f64,
    intra_threads: i32,
    /// Whether the encoder step and the critic's target run side by side
    /// ([`run_pair`](crate::omp_pair::run_pair)): on the CPU with exactly two libtorch threads
    /// (with more, each stage's own products use them better than one thread each would).
    pair_stages: bool,
    /// The number format of the products ([`compute_kind`]).
    compute: Kind,
    encoder: SaleEncoder,
    encoder_opt: Adam,
    fixed_encoder: SaleEncoder,
    fixed_encoder_target: SaleEncoder,
    actor: Td7Actor,
    actor_target: Td7Actor,
    actor_opt: Adam,
    critic: Td7Critic,
    critic_params: Vec<Tensor>,
    critic_target: Td7Critic,
    critic_opt: Adam,
    // The var stores that registered the trainable parameters.
    _encoder_vs: nn::VarStore,
    _actor_vs: nn::VarStore,
    _critic_vs: nn::VarStore,
    lap: LapSampler,
    /// The replay's capacity (`replay_capacity`): the only LAP tree size a checkpoint of this
    /// run may hold.
    replay_capacity: usize,
    value_clip: ValueClip,
    batch: Batch,
    noise_rng: ChaCha8Rng,
    noise_buf: Vec<f32>,
    /// ε of the last update's target, kept for cross-checks.
    last_noise: Option<Tensor>,
    training_steps: u64,
    policy_checkpoints: Option<PolicyCheckpoints>,
}

impl std::fmt::Debug for Td7 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Td7")
            .field("obs_dim", &self.obs_dim)
            .field("act_dim", &self.act_dim)
            .field("layout", &self.layout)
            .field("heads", &self.critic.heads())
            .field("rule", &self.rule)
            .field("training_steps", &self.training_steps)
            .finish_non_exhaustive()
    }
}

impl Td7 {
    /// A fresh agent on `device` with the hyperparameters of `config`: `ensemble` critic
    /// heads, [`SqtRule::from_config`] (so `td7` has no penalty and `sqt-td7` the SQT one),
    /// batch size, γ, target noise and clip, `policy_freq`, `target_interval`, LAP
    /// `lap_alpha` / `lap_min_priority`, `hidden_dim`, `zs_dim`, the three learning rates and
    /// torch threads. Networks are drawn from `derive_seed(config.seed, [AGENT_SEED_STREAM,
    /// 0])` (encoder, actor, critic in that order), target noise from `[AGENT_SEED_STREAM, 1]`,
    /// LAP sampling from `[AGENT_SEED_STREAM, 2]`. Does not validate `config`
    /// ([`crate::build_agent`] does).
    ///
    /// # Errors
    /// [`AgentBuildError::NotThisAgent`] for an algo outside the TD7 family;
    /// [`AgentBuildError::Torch`] if libtorch fails while building the networks (it panics
    /// rather than failing today; the `Result` matches [`crate::Td3::new`]).
    pub fn new(
        config: &RunConfig,
        obs_dim: usize,
        act_dim: usize,
        device: Device,
    ) -> Result<Self, AgentBuildError> {
        if !config.algo.is_td7() {
            return Err(AgentBuildError::NotThisAgent {
                algo: config.algo.name(),
                agent: "Td7",
            });
        }
        let (h, zs) = (config.hidden_dim, config.zs_dim);
        let seed = |i| derive_seed(config.seed, &[AGENT_SEED_STREAM, i]);
        let mut init_rng = ChaCha8Rng::seed_from_u64(seed(0));
        let kind = compute_kind(config.precision);
        let encoder_vs = nn::VarStore::new(device);
        let encoder = SaleEncoder::new(&encoder_vs.root(), obs_dim, act_dim, h, zs, &mut init_rng)
            .compute_in(kind);
        let actor_vs = nn::VarStore::new(device);
        let actor = Td7Actor::new(&actor_vs.root(), obs_dim, act_dim, h, zs, &mut init_rng)
            .compute_in(kind);
        let critic_vs = nn::VarStore::new(device);
        let critic = Td7Critic::new(
            &critic_vs.root(),
            config.ensemble,
            obs_dim,
            act_dim,
            zs,
            h,
            &mut init_rng,
        )
        .compute_in(kind);
        // TD7.py starts with checkpoint copies of the initial actor and encoder.
        let policy_checkpoints = config
            .use_checkpoints
            .then(|| PolicyCheckpoints::new(config, td7_policy_weights(&encoder, &actor)));
        Ok(Td7 {
            device,
            obs_dim,
            act_dim,
            layout: config.policy_layout(obs_dim, act_dim),
            rule: SqtRule::from_config(config),
            policy_noise: config.policy_noise,
            noise_clip: config.noise_clip,
            policy_freq: config.policy_freq.max(1),
            target_interval: config.target_interval.max(1),
            min_priority: config.lap_min_priority,
            intra_threads: i32::try_from(config.torch_threads).unwrap_or(i32::MAX),
            pair_stages: device == Device::Cpu
                && config.torch_threads == 2
                && pairing_pays(config, obs_dim, act_dim),
            compute: kind,
            fixed_encoder: encoder.detached_copy(),
            fixed_encoder_target: encoder.detached_copy(),
            encoder_opt: Adam::new(encoder.params(), config.encoder_lr),
            encoder,
            actor_target: actor.detached_copy(),
            actor_opt: Adam::new(actor.params(), config.actor_lr),
            actor,
            critic_params: critic.params(),
            critic_target: critic.detached_copy(),
            critic_opt: Adam::new(critic.params(), config.critic_lr),
            critic,
            _encoder_vs: encoder_vs,
            _actor_vs: actor_vs,
            _critic_vs: critic_vs,
            lap: LapSampler::new(config.lap_alpha, config.lap_min_priority, seed(2)),
            replay_capacity: config.replay_capacity,
            value_clip: ValueClip::default(),
            batch: Batch::new(obs_dim, act_dim, config.batch_size, device),
            noise_rng: ChaCha8Rng::seed_from_u64(seed(1)),
            noise_buf: vec![0.0; config.batch_size * act_dim],
            last_noise: None,
            training_steps: 0,
            policy_checkpoints,
        })
    }

    /// The SQT target rule in use ([`Penalty::None`](sqt_common::Penalty::None) for plain TD7).
    pub fn rule(&self) -> &SqtRule {
        &self.rule
    }

    /// The SALE encoder being trained.
    pub fn encoder(&self) -> &SaleEncoder {
        &self.encoder
    }

    /// The encoder of the current actor and critic (and of acting).
    pub fn fixed_encoder(&self) -> &SaleEncoder {
        &self.fixed_encoder
    }

    /// The encoder of the target computation.
    pub fn fixed_encoder_target(&self) -> &SaleEncoder {
        &self.fixed_encoder_target
    }

    /// The online actor.
    pub fn actor(&self) -> &Td7Actor {
        &self.actor
    }

    /// The target actor.
    pub fn actor_target(&self) -> &Td7Actor {
        &self.actor_target
    }

    /// The online critic ensemble.
    pub fn critic(&self) -> &Td7Critic {
        &self.critic
    }

    /// The target critic ensemble.
    pub fn critic_target(&self) -> &Td7Critic {
        &self.critic_target
    }

    /// The LAP priorities and sampler.
    pub fn lap(&self) -> &LapSampler {
        &self.lap
    }

    /// The value-clip state.
    pub fn value_clip(&self) -> ValueClip {
        self.value_clip
    }

    /// The batch of the last iteration.
    pub fn last_batch(&self) -> &Batch {
        &self.batch
    }

    /// The target-policy noise ε `[B, A]` of the last update, before its clip (`None` before
    /// the first): with [`Td7::last_batch`], what a reference implementation needs to repeat
    /// the update (`learner/tests/pytorch_parity.rs`).
    pub fn last_target_noise(&self) -> Option<&Tensor> {
        self.last_noise.as_ref()
    }
}

#[cfg(test)]
mod tests;
