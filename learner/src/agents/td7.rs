//! TD7 (Fujimoto et al. 2023, "For SALE: State-Action Representation Learning for Deep
//! Reinforcement Learning", `sfujim/TD7/TD7.py`), and SQT on TD7 (`reference/algorithms.md`
//! §1) as the same agent with the SQT target rule ([`crate::sqt_target`]).
//!
//! TD7 = TD3 + SALE embeddings + LAP replay + value clipping + hard target copies every
//! `target_interval` (250) updates (+ policy checkpoints, see below). Networks (§4.2, widths
//! `hidden_dim` = `zs_dim` = 256 by default): the SALE encoder f, g ([`SaleEncoder`]), the TD7
//! actor ([`Td7Actor`]) and N critic heads as one batched [`Td7Critic`]. Adam with PyTorch's
//! defaults, `encoder_lr`, `critic_lr`, `actor_lr` (3e-4), as one fused pass per parameter
//! ([`Adam`]); gradients are asked of autograd for each optimiser's own parameters only.
//!
//! Network copies (§4.3): `encoder` (trained by the SALE loss), `fixed_encoder` (gives z_s,
//! z_sa to the current actor and critic, in training and acting), `fixed_encoder_target` (for
//! the target), `actor_target`, `critic_target`. The copies are never trained: their
//! parameters do not track gradients.
//!
//! One [`Agent::train`] call, in order, on one LAP-sampled batch ([`LapSampler`]):
//! 1. **Encoder**: loss = MSE(g(f(s), a), f(s')), f(s') from the current encoder under no-grad;
//!    one Adam step on the encoder.
//! 2. **Critic**: target under no-grad: z_s' = fixed_encoder_target.f(s'); ã' = clip(π'(s',
//!    z_s') + clip(ε, ±noise_clip), −1, 1), ε ~ N(0, policy_noise²); z_s'a' =
//!    fixed_encoder_target.g(z_s', ã'); Q' = critic_target(s', ã', z_s'a', z_s') `[B, N]`;
//!    y = [`sqt_target`] (TD7: r + γ·not_done·clamp(min_i Q', lo, hi); SQT: minus the
//!    penalty). With z_s = fixed_encoder.f(s), z_sa = fixed_encoder.g(z_s, a) (no-grad):
//!    δ = |Q_i(s, a) − y|, loss = LAP-Huber(δ) summed over heads, mean over the batch; one Adam
//!    step.
//! 3. **Priorities**: priority = max(max_i δ_i, min_priority)^lap_alpha for each sampled slot.
//! 4. **Actor**, every `policy_freq` (2) updates: a_π = actor(s, z_s) (the z_s of step 2,
//!    reused); loss = −mean over the batch and all N heads of Q(s, a_π,
//!    fixed_encoder.g(z_s, a_π), z_s); one Adam step. Gradients reach a_π through g and the
//!    critic, but neither gets weight gradients (the fixed encoder never tracks them; the
//!    critic's are switched off for the step).
//! 5. **Targets**, every `target_interval` updates, in this order (§4.3): actor_target ←
//!    actor; critic_target ← critic; fixed_encoder_target ← fixed_encoder; fixed_encoder ←
//!    encoder; LAP max priority ← max stored priority; value-clip bounds ← running min / max
//!    of all targets y so far (§4.5, [`ValueClip`]).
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
//! Policy checkpoints (§4.8) are the agent's ([`Agent::end_episode`],
//! [`Agent::eval_policy_weights`]); the learner loop runs the training bursts.
//!
//! Precision (`--precision bf16`): every network's products and the activations between them
//! run in bfloat16; the weights, gradients, Adam moments, losses, the target y and the
//! networks' outputs (z_s, z_sa, actions, Q) are f32.
//!
//! Threads: with two libtorch threads on the CPU (the default), stage 1 and the no-grad part
//! of stage 2 (the target and the fixed encoder's z_s, z_sa) run at the same time, one on each
//! of libtorch's OpenMP threads ([`run_pair`]): neither reads what the other writes, and at
//! batch 256 much of each is serial work that one thread alone cannot spread over two. The
//! values are those of running them one after the other, up to the rounding of single- and
//! two-threaded kernels.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sqt_common::{derive_seed, Penalty, PolicyLayout, Precision, RunConfig};
use tch::{nn, Device, Kind, Tensor};

use super::agent::{
    host_rows, host_values, Agent, AgentBuildError, HostSync, TrainStart, UpdateMetrics,
    AGENT_SEED_STREAM,
};
use super::sqt::{sqt_target, SqtRule};
use super::td3_steps::{actor_step, smoothed_target_action, target_noise};
use crate::adam::Adam;
use crate::checkpoint::{CheckpointLoadError, Checkpointable, StateReader, StateWriter};
use crate::ensemble::Td7Critic;
use crate::nets::compute_kind;
use crate::omp_pair::run_pair;
use crate::replay::{lap_huber, Batch, LapSampler, ReplayBuffer};
use crate::sale::{flatten_params, SaleEncoder, Td7Actor};
use crate::torch_runtime::ensure_intra_threads;

/// Copies `online` into `target` in place, pair by pair (a hard target update).
///
/// # Panics
/// If the lists differ in length or a pair in shape.
pub fn hard_update(target: &[Tensor], online: &[Tensor]) {
    assert_eq!(target.len(), online.len(), "parameter lists differ");
    tch::no_grad(|| {
        for (t, o) in target.iter().zip(online) {
            t.shallow_clone().copy_(o);
        }
    });
}

/// The acting policy of `encoder` (its f) and `actor` in [`PolicyLayout::Td7`]'s flat order:
/// f's layers, then the actor's, each weight `[out, in]` row-major then bias.
pub fn td7_policy_weights(encoder: &SaleEncoder, actor: &Td7Actor) -> Vec<f32> {
    let mut params = encoder.zs_params();
    params.extend(actor.params());
    flatten_params(&params)
}

/// TD7's value clipping (`reference/algorithms.md` §4.5): the bootstrap term is clamped to
/// [`min_target`, `max_target`], which start at 0 and are set every target interval to the
/// running min / max of every target y seen so far (cumulative over the run).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ValueClip {
    /// Lower clip bound in use.
    pub min_target: f64,
    /// Upper clip bound in use.
    pub max_target: f64,
    /// Smallest y so far (starts at +1e8, as TD7's `self.min`).
    pub running_min: f64,
    /// Largest y so far (starts at −1e8, as TD7's `self.max`).
    pub running_max: f64,
}

impl Default for ValueClip {
    fn default() -> Self {
        ValueClip {
            min_target: 0.0,
            max_target: 0.0,
            running_min: 1e8,
            running_max: -1e8,
        }
    }
}

impl ValueClip {
    /// The bounds (lo, hi) in use.
    pub fn bounds(&self) -> (f64, f64) {
        (self.min_target, self.max_target)
    }

    /// Folds one batch's min and max of y into the running range.
    pub fn observe(&mut self, y_min: f64, y_max: f64) {
        self.running_min = self.running_min.min(y_min);
        self.running_max = self.running_max.max(y_max);
    }

    /// Bounds ← running range (every target interval).
    pub fn refresh(&mut self) {
        self.min_target = self.running_min;
        self.max_target = self.running_max;
    }
}

/// TD7's policy checkpoints (reference/algorithms.md §4.8). The current policy collects data
/// and is frozen while it is assessed; a candidate that survives its assessment episodes with
/// a minimum return at least the best one so far becomes the checkpoint, which is the policy
/// evaluated. Training runs in bursts of one update per collected step when an assessment ends.
#[derive(Debug)]
struct Checkpoints {
    /// Assessment episodes after the switch (TD7 `max_eps_when_checkpointing`).
    max_episodes_after_switch: u64,
    /// Training steps at which the switch happens (TD7 `steps_before_checkpointing`).
    switch_at: u64,
    /// Factor on the best minimum at the switch (TD7 `reset_weight`).
    reset_weight: f64,
    eps_since_update: u64,
    timesteps_since_update: u64,
    max_eps_before_update: u64,
    min_return: f64,
    best_min_return: f64,
    /// The checkpoint policy (`checkpoint_encoder.f` + `checkpoint_actor`) in the flat layout:
    /// it is only ever run by the actors, so no tch copy is kept.
    weights: Vec<f32>,
}

impl Checkpoints {
    /// TD7 `train_and_reset` without the training: the updates owed, and a fresh assessment.
    fn reset_assessment(&mut self) -> u64 {
        let owed = self.timesteps_since_update;
        self.eps_since_update = 0;
        self.timesteps_since_update = 0;
        self.min_return = 1e8;
        owed
    }
}

/// The TD7 / SQT-TD7 agent.
pub struct Td7 {
    device: Device,
    obs_dim: usize,
    act_dim: usize,
    hidden: usize,
    zs_dim: usize,
    rule: SqtRule,
    policy_noise: f64,
    noise_clip: f64,
    policy_freq: u64,
    target_interval: u64,
    min_priority: f64,
    intra_threads: i32,
    /// Whether the encoder step and the critic's target run side by side ([`run_pair`]): on
    /// the CPU with exactly two libtorch threads (with more, each stage's own products use
    /// them better than one thread each would).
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
    value_clip: ValueClip,
    batch: Batch,
    noise_rng: ChaCha8Rng,
    noise_buf: Vec<f32>,
    /// ε of the last update's target, kept for cross-checks.
    last_noise: Option<Tensor>,
    training_steps: u64,
    checkpoints: Option<Checkpoints>,
}

impl std::fmt::Debug for Td7 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Td7")
            .field("obs_dim", &self.obs_dim)
            .field("act_dim", &self.act_dim)
            .field("hidden", &self.hidden)
            .field("zs_dim", &self.zs_dim)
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
    /// [`AgentBuildError::Torch`] if libtorch fails while building the networks (it panics
    /// rather than failing today; the `Result` matches [`crate::Td3::new`]).
    pub fn new(
        config: &RunConfig,
        obs_dim: usize,
        act_dim: usize,
        device: Device,
    ) -> Result<Self, AgentBuildError> {
        let (h, zs) = (config.hidden_dim, config.zs_dim);
        let stream =
            |i| ChaCha8Rng::seed_from_u64(derive_seed(config.seed, &[AGENT_SEED_STREAM, i]));
        let mut init_rng = stream(0);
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
        let encoder_opt = Adam::new(encoder.params(), config.encoder_lr);
        let actor_opt = Adam::new(actor.params(), config.actor_lr);
        let critic_opt = Adam::new(critic.params(), config.critic_lr);
        let lap_seed = derive_seed(config.seed, &[AGENT_SEED_STREAM, 2]);
        // TD7.py starts with checkpoint copies of the initial actor and encoder.
        let checkpoints = config.use_checkpoints.then(|| Checkpoints {
            max_episodes_after_switch: config.checkpoint_max_episodes,
            switch_at: config.checkpoint_switch_updates,
            reset_weight: config.checkpoint_reset_weight,
            eps_since_update: 0,
            timesteps_since_update: 0,
            max_eps_before_update: 1,
            min_return: 1e8,
            best_min_return: -1e8,
            weights: td7_policy_weights(&encoder, &actor),
        });
        Ok(Td7 {
            device,
            obs_dim,
            act_dim,
            hidden: h,
            zs_dim: zs,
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
            encoder,
            encoder_opt,
            actor_target: actor.detached_copy(),
            actor,
            actor_opt,
            critic_params: critic.params(),
            critic_target: critic.detached_copy(),
            critic,
            critic_opt,
            _encoder_vs: encoder_vs,
            _actor_vs: actor_vs,
            _critic_vs: critic_vs,
            lap: LapSampler::new(config.lap_alpha, config.lap_min_priority, lap_seed),
            value_clip: ValueClip::default(),
            batch: Batch::new(obs_dim, act_dim, config.batch_size, device),
            noise_rng: stream(1),
            noise_buf: vec![0.0; config.batch_size * act_dim],
            last_noise: None,
            training_steps: 0,
            checkpoints,
        })
    }

    /// The SQT target rule in use ([`Penalty::None`] for plain TD7).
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

    /// ε ~ N(0, policy_noise²) of shape `[B, A]` from the agent's noise RNG.
    fn target_noise(&mut self) -> Tensor {
        let (b, a) = (self.batch.batch_size() as i64, self.act_dim as i64);
        target_noise(
            &mut self.noise_rng,
            &mut self.noise_buf,
            self.policy_noise,
            [b, a],
            self.device,
        )
    }

    /// Stage 4, the actor step on z_s = fixed_encoder.f(s) of this update (f32 or already in
    /// the compute format); returns the detached loss.
    fn actor_step(&mut self, fixed_zs: &Tensor) -> Tensor {
        let (b, actor, encoder, critic) =
            (&self.batch, &self.actor, &self.fixed_encoder, &self.critic);
        actor_step(&self.critic_params, &mut self.actor_opt, || {
            let action = actor.forward(&b.state, fixed_zs);
            let zsa = encoder.zsa(fixed_zs, &action);
            critic.forward(&b.state, &action, &zsa, fixed_zs)
        })
    }

    /// Stage 5, the hard copies of §4.3, in TD7's order (the priority reset and the clip
    /// refresh follow in [`Agent::train`]).
    fn copy_targets(&mut self) {
        hard_update(&self.actor_target.params(), &self.actor.params());
        hard_update(&self.critic_target.params(), &self.critic_params);
        hard_update(
            &self.fixed_encoder_target.params(),
            &self.fixed_encoder.params(),
        );
        hard_update(&self.fixed_encoder.params(), &self.encoder.params());
        self.actor_target.refresh_compute_copies();
        self.critic_target.refresh_compute_copies();
        self.fixed_encoder_target.refresh_compute_copies();
        self.fixed_encoder.refresh_compute_copies();
    }
}

/// Whether running the encoder step and the critic's target side by side, one thread each,
/// beats running each on both threads. It does while neither side dominates: the serial work
/// of both then overlaps. In f32, with many heads, the target's products (one more head per
/// head) outweigh the encoder step's, and that side is faster on two threads: so f32 pairs only
/// while the target has at most 1.5× the encoder step's multiply-adds (N ≤ 3 at TD7's widths).
/// bf16 products are about 3× faster, so the serial work dominates both sides and pairing pays
/// for any N.
fn pairing_pays(config: &RunConfig, obs_dim: usize, act_dim: usize) -> bool {
    if config.precision != Precision::F32 {
        return true;
    }
    let (s, a, h, z) = (obs_dim, act_dim, config.hidden_dim, config.zs_dim);
    let f = s * h + h * h + h * z;
    let g = (z + a) * h + h * h + h * z;
    let head = (s + a) * h + (h + 2 * z) * h + h * h + h;
    let actor = s * h + (h + z) * h + h * h + h * a;
    // Per row: f(s') and f(s) forward, g forward, and the backward of both (2× each).
    let encoder_step = 4 * f + 3 * g;
    // f(s'), π'(s'), g(z_s', ã'), N target heads; the fixed encoder's f(s), g(z_s, a).
    let target = 2 * f + 2 * g + actor + config.ensemble * head;
    2 * target <= 3 * encoder_step
}

/// Stage 1, the SALE loss MSE(g(f(s), a), f(s')), f(s') from the current encoder under
/// no-grad; one encoder step. Returns the detached loss.
fn sale_step(
    encoder: &SaleEncoder,
    opt: &mut Adam,
    state: &Tensor,
    action: &Tensor,
    next_state: &Tensor,
) -> Tensor {
    let next_zs = tch::no_grad(|| encoder.zs(next_state));
    let zs = encoder.zs(state);
    let pred_zs = encoder.zsa(&zs, action);
    let loss = pred_zs.mse_loss(&next_zs, tch::Reduction::Mean);
    opt.backward_step(&loss);
    loss.detach()
}

impl Agent for Td7 {
    fn train(&mut self, replay: &mut ReplayBuffer) -> UpdateMetrics {
        ensure_intra_threads(self.intra_threads);
        if let Some(c) = self
            .checkpoints
            .as_mut()
            .filter(|c| self.training_steps == c.switch_at)
        {
            // The one-time switch to long assessments (inside TD7's `train_and_reset` loop).
            c.best_min_return *= c.reset_weight;
            c.max_eps_before_update = c.max_episodes_after_switch;
        }
        self.lap.sample(replay, &mut self.batch);
        let updates_done = self.training_steps;
        self.training_steps += 1;
        let mut host = HostSync::default();

        // ---- Encoder, and the critic's target and embeddings ----
        // Neither reads what the other computes (the encoder step changes only the encoder,
        // which this update's target and embeddings do not use), so with two threads they run
        // side by side, one thread each ([`run_pair`]).
        let noise = self.target_noise();
        let clip = self.value_clip.bounds();
        let b = &self.batch;
        let (state, action, next_state) = (
            b.state.shallow_clone(),
            b.action.shallow_clone(),
            b.next_state.shallow_clone(),
        );
        let (encoder, encoder_opt) = (&mut self.encoder, &mut self.encoder_opt);
        let mut sale = move || sale_step(encoder, encoder_opt, &state, &action, &next_state);
        let k = self.compute;
        let critic_inputs = || {
            tch::no_grad(|| {
                // z_s' and z_s feed three networks each; cast to the compute format once
                // (every network casts its inputs, a no-op on these).
                let next_zs = self.fixed_encoder_target.zs(&b.next_state).to_kind(k);
                let next_action = self.actor_target.forward(&b.next_state, &next_zs);
                let next_action =
                    smoothed_target_action(&next_action, Some(&noise), self.noise_clip);
                let next_zsa = self.fixed_encoder_target.zsa(&next_zs, &next_action);
                let target_q =
                    self.critic_target
                        .forward(&b.next_state, &next_action, &next_zsa, &next_zs);
                let target = sqt_target(
                    &target_q,
                    &b.reward,
                    &b.not_done,
                    &self.rule,
                    Some(clip),
                    updates_done,
                );
                let fixed_zs = self.fixed_encoder.zs(&b.state).to_kind(k);
                let fixed_zsa = self.fixed_encoder.zsa(&fixed_zs, &b.action);
                (target, fixed_zs, fixed_zsa)
            })
        };
        let ((target, fixed_zs, fixed_zsa), encoder_loss) = if self.pair_stages {
            run_pair(critic_inputs, sale)
        } else {
            let encoder_loss = sale();
            (critic_inputs(), encoder_loss)
        };
        self.last_noise = Some(noise);

        // ---- Critic ----
        let q = self
            .critic
            .forward(&b.state, &b.action, &fixed_zsa, &fixed_zs);
        let td = (&q - &target.y).abs();
        let critic_loss = lap_huber(&td, self.min_priority);
        self.critic_opt.backward_step(&critic_loss);

        // ---- Priorities (written after the host copy below) ----
        let td_max = td.detach().amax(1, false);

        // ---- Actor ----
        let actor_loss = self
            .training_steps
            .is_multiple_of(self.policy_freq)
            .then(|| self.actor_step(&fixed_zs));

        // ---- One host copy of everything the host needs ----
        let at_loss = host.add(&critic_loss).start;
        let at_q = host.add(&q.detach().mean(Kind::Float)).start;
        let at_encoder = host.add(&encoder_loss).start;
        let at_actor = host.add_opt(actor_loss.as_ref());
        let at_std = host.add_opt(target.mean_std.as_ref());
        let at_penalty = host.add_opt(target.mean_penalty.as_ref());
        let at_y = host
            .add(&Tensor::stack(&[target.y.min(), target.y.max()], 0))
            .start;
        let at_td = host.add(&td_max);
        let values = host.fetch();
        let value = |i: usize| f64::from(values[i]);
        self.lap
            .update_priorities(self.batch.indices(), &values[at_td]);
        self.value_clip.observe(value(at_y), value(at_y + 1));

        // ---- Targets ----
        if self.training_steps.is_multiple_of(self.target_interval) {
            self.copy_targets();
            self.lap.reset_max_priority();
            self.value_clip.refresh();
        }

        let penalty = (self.rule.penalty != Penalty::None).then(|| at_penalty.map_or(0.0, value));
        UpdateMetrics {
            critic_loss: value(at_loss),
            actor_loss: at_actor.map(value),
            mean_q: value(at_q),
            encoder_loss: Some(value(at_encoder)),
            penalty,
            target_std: at_std.map(value),
            clip_bounds: Some(clip),
            max_priority: Some(self.lap.max_priority()),
        }
    }

    fn policy_layout(&self) -> PolicyLayout {
        PolicyLayout::Td7 {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            hidden: self.hidden,
            zs_dim: self.zs_dim,
        }
    }

    fn critic_values(&self, states: &[f32], actions: &[f32]) -> Vec<f32> {
        let s = host_rows(states, self.obs_dim, self.device);
        let a = host_rows(actions, self.act_dim, self.device);
        assert_eq!(s.size()[0], a.size()[0], "as many actions as states");
        host_values(&tch::no_grad(|| {
            let zs = self.fixed_encoder.zs(&s).to_kind(self.compute);
            let zsa = self.fixed_encoder.zsa(&zs, &a);
            self.critic.forward(&s, &a, &zsa, &zs)
        }))
    }

    /// The acting policy: `fixed_encoder`'s f and the current actor.
    fn policy_weights(&self) -> Vec<f32> {
        td7_policy_weights(&self.fixed_encoder, &self.actor)
    }

    fn updates(&self) -> u64 {
        self.training_steps
    }

    fn train_start(&self) -> TrainStart {
        TrainStart::AfterEpisodeEnd
    }

    fn trains_at_episode_ends(&self) -> bool {
        self.checkpoints.is_some()
    }

    /// TD7's `maybe_train_and_checkpoint`.
    fn end_episode(&mut self, length: u64, episode_return: f64) -> u64 {
        let Some(c) = self.checkpoints.as_mut() else {
            return 0;
        };
        c.eps_since_update += 1;
        c.timesteps_since_update += length;
        c.min_return = c.min_return.min(episode_return);
        if c.min_return < c.best_min_return {
            // Worse than the checkpoint: stop assessing, train.
            c.reset_assessment()
        } else if c.eps_since_update == c.max_eps_before_update {
            // Survived its assessment: it becomes the checkpoint.
            c.best_min_return = c.min_return;
            c.weights = td7_policy_weights(&self.fixed_encoder, &self.actor);
            c.reset_assessment()
        } else {
            0
        }
    }

    /// The checkpoint policy while checkpoints are on.
    fn eval_policy_weights(&self) -> Option<Vec<f32>> {
        self.checkpoints.as_ref().map(|c| c.weights.clone())
    }
}

/// Checkpoint state (issue 6): the SALE encoder and its fixed and fixed-target copies, actor,
/// critic and their targets, the three optimisers, value-clip bounds, the target-noise RNG, the
/// iteration counter, TD7's policy checkpoint, and the LAP priorities when the replay is saved
/// too (they belong to its slots).
impl Checkpointable for Td7 {
    fn save_state(&self, w: &mut StateWriter, with_replay: bool) {
        w.tensors("td7.encoder", &self.encoder.params());
        w.tensors("td7.fixed_encoder", &self.fixed_encoder.params());
        w.tensors(
            "td7.fixed_encoder_target",
            &self.fixed_encoder_target.params(),
        );
        w.tensors("td7.actor", &self.actor.params());
        w.tensors("td7.actor_target", &self.actor_target.params());
        w.tensors("td7.critic", &self.critic_params);
        w.tensors("td7.critic_target", &self.critic_target.params());
        self.encoder_opt.save_state(w, "td7.encoder_opt");
        self.actor_opt.save_state(w, "td7.actor_opt");
        self.critic_opt.save_state(w, "td7.critic_opt");
        let v = &self.value_clip;
        w.f64s(
            "td7.value_clip",
            &[v.min_target, v.max_target, v.running_min, v.running_max],
        );
        w.rng("td7.noise_rng", &self.noise_rng);
        w.u64("td7.training_steps", self.training_steps);
        if let Some(c) = &self.checkpoints {
            w.u64("td7.ckpt.eps_since_update", c.eps_since_update);
            w.u64("td7.ckpt.timesteps_since_update", c.timesteps_since_update);
            w.u64("td7.ckpt.max_eps_before_update", c.max_eps_before_update);
            w.f64("td7.ckpt.min_return", c.min_return);
            w.f64("td7.ckpt.best_min_return", c.best_min_return);
            w.f32s("td7.ckpt.weights", &c.weights);
        }
        if with_replay {
            self.lap.save_state(w, "td7.lap");
        }
    }

    fn load_state(&mut self, r: &StateReader) -> Result<(), CheckpointLoadError> {
        r.tensors_into("td7.encoder", &self.encoder.params())?;
        r.tensors_into("td7.fixed_encoder", &self.fixed_encoder.params())?;
        r.tensors_into(
            "td7.fixed_encoder_target",
            &self.fixed_encoder_target.params(),
        )?;
        r.tensors_into("td7.actor", &self.actor.params())?;
        r.tensors_into("td7.actor_target", &self.actor_target.params())?;
        r.tensors_into("td7.critic", &self.critic_params)?;
        r.tensors_into("td7.critic_target", &self.critic_target.params())?;
        self.encoder_opt.load_state(r, "td7.encoder_opt")?;
        self.actor_opt.load_state(r, "td7.actor_opt")?;
        self.critic_opt.load_state(r, "td7.critic_opt")?;
        match r.f64s("td7.value_clip")? {
            &[min_target, max_target, running_min, running_max] => {
                self.value_clip = ValueClip {
                    min_target,
                    max_target,
                    running_min,
                    running_max,
                }
            }
            other => {
                return Err(CheckpointLoadError::Mismatch {
                    name: "td7.value_clip".into(),
                    expected: "4 f64s".into(),
                    found: format!("{} f64s", other.len()),
                })
            }
        }
        self.noise_rng = r.rng("td7.noise_rng")?;
        self.training_steps = r.u64("td7.training_steps")?;
        if let Some(c) = self.checkpoints.as_mut() {
            c.eps_since_update = r.u64("td7.ckpt.eps_since_update")?;
            c.timesteps_since_update = r.u64("td7.ckpt.timesteps_since_update")?;
            c.max_eps_before_update = r.u64("td7.ckpt.max_eps_before_update")?;
            c.min_return = r.f64("td7.ckpt.min_return")?;
            c.best_min_return = r.f64("td7.ckpt.best_min_return")?;
            r.f32s_into("td7.ckpt.weights", &mut c.weights)?;
        }
        if r.has("td7.lap.max_priority") {
            self.lap.load_state(r, "td7.lap")?;
        }
        // bf16: the frozen copies' cached compute weights must follow the loaded values.
        self.actor_target.refresh_compute_copies();
        self.critic_target.refresh_compute_copies();
        self.fixed_encoder_target.refresh_compute_copies();
        self.fixed_encoder.refresh_compute_copies();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sale::num_params;
    use crate::test_util::{snapshot, synthetic_replay, values};
    use rand::Rng;
    use sqt_common::{Algo, PolicyNet, Precision};

    fn small_config(seed: u64, algo: Algo) -> RunConfig {
        RunConfig {
            seed,
            algo,
            hidden_dim: 16,
            zs_dim: 8,
            batch_size: 16,
            torch_threads: 1,
            ..RunConfig::default()
        }
    }

    fn agent(config: &RunConfig, obs: usize, act: usize) -> Td7 {
        Td7::new(config, obs, act, Device::Cpu).unwrap()
    }

    /// The probe's values: the online critic on z_s and z_sa of the fixed encoder, as the
    /// critic step sees them.
    #[test]
    fn critic_values_use_the_fixed_encoder_and_every_head() {
        let config = RunConfig {
            ensemble: 3,
            ..small_config(6, Algo::SqtTd7)
        };
        let a = agent(&config, 4, 2);
        let n = 5;
        let s: Vec<f32> = (0..n * 4).map(|i| (i as f32 * 0.37).sin()).collect();
        let act: Vec<f32> = (0..n * 2).map(|i| (i as f32 * 0.11).cos()).collect();
        let got = a.critic_values(&s, &act);
        let want = tch::no_grad(|| {
            let s = Tensor::from_slice(&s).view([n as i64, 4]);
            let act = Tensor::from_slice(&act).view([n as i64, 2]);
            let zs = a.fixed_encoder().zs(&s);
            let zsa = a.fixed_encoder().zsa(&zs, &act);
            a.critic().forward(&s, &act, &zsa, &zs)
        });
        assert_eq!(want.size(), [n as i64, 3]);
        // The same products, up to the kernels' rounding (the thread counts may differ).
        let want = values(&want);
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g - w).abs() <= 1e-5 * w.abs().max(1.0),
                "{got:?}\n{want:?}"
            );
        }
    }

    #[test]
    fn parameter_counts_match_td7_for_17_obs_6_act() {
        let a = agent(&RunConfig::default(), 17, 6);
        // algorithms.md §4.2, HalfCheetah (17, 6).
        assert_eq!(num_params(&a.encoder().params()), 335_104);
        assert_eq!(a.critic().heads(), 2);
        assert_eq!(num_params(&a.critic().params()), 2 * 269_057);
        assert_eq!(num_params(&a.actor().params()), 203_270);
        assert_eq!(a.policy_weights().len(), a.policy_layout().num_params());
        let five = agent(
            &RunConfig {
                algo: Algo::SqtTd7,
                ensemble: 5,
                ..RunConfig::default()
            },
            17,
            6,
        );
        assert_eq!(num_params(&five.critic().params()), 5 * 269_057);
    }

    /// `PolicyNet` on the exported weights against actor(s, fixed_encoder.f(s)) in tch, at
    /// TD7's widths, and after training with a short target interval (so the fixed encoder has
    /// been refreshed from the trained encoder).
    #[test]
    fn exported_weights_drive_policy_net_like_the_tch_actor_and_fixed_encoder() {
        let trained = {
            let config = RunConfig {
                target_interval: 2,
                hidden_dim: 64,
                zs_dim: 32,
                batch_size: 32,
                ..small_config(3, Algo::SqtTd7)
            };
            let mut a = agent(&config, 17, 6);
            let mut rb = synthetic_replay(17, 6, 200, 1);
            let before = snapshot(&a.fixed_encoder().params());
            for _ in 0..4 {
                a.train(&mut rb);
            }
            assert_ne!(snapshot(&a.fixed_encoder().params()), before);
            a
        };
        for a in [agent(&RunConfig::default(), 17, 6), trained] {
            let (obs, act) = (17, 6);
            let mut net = PolicyNet::new(a.policy_layout(), a.policy_weights()).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let n = 64;
            let inputs: Vec<f32> = (0..n * obs).map(|_| rng.random_range(-3.0..3.0)).collect();
            let want = tch::no_grad(|| {
                let s = Tensor::from_slice(&inputs).view([n as i64, obs as i64]);
                a.actor().forward(&s, &a.fixed_encoder().zs(&s))
            });
            let want = values(&want);
            let mut action = vec![0.0; act];
            let mut max_diff = 0.0f32;
            for k in 0..n {
                net.act(&inputs[k * obs..(k + 1) * obs], &mut action);
                for j in 0..act {
                    max_diff = max_diff.max((action[j] - want[k * act + j]).abs());
                }
            }
            assert!(max_diff <= 1e-5, "max abs diff {max_diff}");
            assert!(want.iter().any(|v| v.abs() > 0.01));
        }
    }

    /// Target copies, the max-priority reset and the clip refresh happen exactly at update
    /// 250 (the default `target_interval`), in §4.3's order.
    #[test]
    fn targets_are_copied_exactly_every_interval() {
        let config = small_config(1, Algo::Td7);
        assert_eq!(config.target_interval, 250);
        let mut a = agent(&config, 3, 2);
        let mut rb = synthetic_replay(3, 2, 400, 2);
        let encoder0 = snapshot(&a.encoder().params());
        for _ in 0..249 {
            let m = a.train(&mut rb);
            assert_eq!(m.clip_bounds, Some((0.0, 0.0)));
        }
        assert_eq!(a.updates(), 249);
        // At 249 nothing was copied: targets and fixed encoders are still the initial weights.
        assert_ne!(
            snapshot(&a.actor_target().params()),
            snapshot(&a.actor().params())
        );
        assert_ne!(
            snapshot(&a.critic_target().params()),
            snapshot(&a.critic().params())
        );
        assert_eq!(snapshot(&a.fixed_encoder().params()), encoder0);
        assert_eq!(snapshot(&a.fixed_encoder_target().params()), encoder0);
        assert_ne!(snapshot(&a.encoder().params()), encoder0);
        assert!(a.lap().max_priority() >= a.lap().max_stored_priority());
        let running = a.value_clip();
        assert_eq!(running.bounds(), (0.0, 0.0));

        let m = a.train(&mut rb); // update 250
        assert_eq!(m.clip_bounds, Some((0.0, 0.0)), "250 still used [0, 0]");
        assert_eq!(
            snapshot(&a.actor_target().params()),
            snapshot(&a.actor().params())
        );
        assert_eq!(
            snapshot(&a.critic_target().params()),
            snapshot(&a.critic().params())
        );
        // fixed_encoder_target took the *old* fixed encoder, then fixed_encoder the encoder.
        assert_eq!(snapshot(&a.fixed_encoder_target().params()), encoder0);
        assert_eq!(
            snapshot(&a.fixed_encoder().params()),
            snapshot(&a.encoder().params())
        );
        assert_eq!(a.lap().max_priority(), a.lap().max_stored_priority());
        assert_eq!(m.max_priority, Some(a.lap().max_priority()));
        let clip = a.value_clip();
        assert_eq!(clip.bounds(), (clip.running_min, clip.running_max));
        assert!(clip.running_min <= running.running_min && clip.running_max >= running.running_max);
        assert!(clip.running_min < clip.running_max);

        let m = a.train(&mut rb); // update 251: the new bounds apply, only the critic moves
        assert_eq!(m.clip_bounds, Some(clip.bounds()));
        assert!(m.actor_loss.is_none());
        assert_eq!(
            snapshot(&a.actor_target().params()),
            snapshot(&a.actor().params())
        );
        assert_ne!(
            snapshot(&a.critic_target().params()),
            snapshot(&a.critic().params())
        );
    }

    /// With bounds [0, 0] the bootstrap term is 0, so TD7's first target is y = r and the
    /// running range after one update is the batch's reward range; SQT-TD7 (outside
    /// placement, the default) subtracts its penalty from every y: y = r − pen.
    #[test]
    fn clip_statistics_follow_the_full_target_including_the_penalty() {
        for algo in [Algo::Td7, Algo::SqtTd7] {
            let mut a = agent(&small_config(4, algo), 3, 2);
            let mut rb = synthetic_replay(3, 2, 300, 5);
            let m = a.train(&mut rb);
            let r = values(&a.last_batch().reward);
            let (r_min, r_max) = r.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &v| {
                (lo.min(f64::from(v)), hi.max(f64::from(v)))
            });
            let clip = a.value_clip();
            let pen = m.penalty.unwrap_or(0.0);
            match algo {
                Algo::Td7 => assert_eq!(m.penalty, None),
                _ => assert!(pen > 0.0, "SQT-TD7 applied no penalty: {m:?}"),
            }
            assert!(
                (clip.running_min - (r_min - pen)).abs() < 1e-5,
                "{algo}: {clip:?}"
            );
            assert!(
                (clip.running_max - (r_max - pen)).abs() < 1e-5,
                "{algo}: {clip:?}"
            );
            assert!(m.target_std.unwrap() > 0.0);
            assert_eq!(m.clip_bounds, Some((0.0, 0.0)));
        }
    }

    #[test]
    fn priorities_of_the_sampled_slots_are_written_and_raise_the_max() {
        // Min priority 100 exceeds every |δ| here (rewards lie in [−4, 0], Q near 0), so each
        // sampled slot gets exactly 100^0.4 and the max priority rises from 1 to it.
        let mut a = agent(
            &RunConfig {
                lap_min_priority: 100.0,
                ..small_config(2, Algo::Td7)
            },
            3,
            2,
        );
        let mut rb = synthetic_replay(3, 2, 100, 3);
        let m = a.train(&mut rb);
        let p = 100f64.powf(0.4);
        for &i in a.last_batch().indices() {
            assert_eq!(a.lap().slot_priority(i), p, "slot {i}");
        }
        assert_eq!(m.max_priority, Some(p));
        let unsampled = (0..100)
            .find(|i| !a.last_batch().indices().contains(i))
            .unwrap();
        assert_eq!(a.lap().slot_priority(unsampled), 1.0);
        // New rows come in at the raised max priority.
        let mut row = Vec::new();
        let (s, act) = (vec![0.0; 3], vec![0.0; 2]);
        rb.layout().push(&mut row, &s, &act, 0.0, &s, false, false);
        rb.push_row(&row);
        a.train(&mut rb);
        assert_eq!(a.lap().slot_priority(0), p, "the row pushed onto slot 0");
    }

    #[test]
    fn actor_loss_averages_all_heads_and_leaves_critic_and_encoders_alone() {
        let config = RunConfig {
            ensemble: 3,
            ..small_config(5, Algo::SqtTd7)
        };
        let mut a = agent(&config, 3, 2);
        let mut rb = synthetic_replay(3, 2, 200, 6);
        let m1 = a.train(&mut rb);
        assert!(m1.actor_loss.is_none());
        assert!(a.train(&mut rb).actor_loss.is_some());
        assert!(a.train(&mut rb).actor_loss.is_none());
        let critic = snapshot(&a.critic().params());
        let actor = snapshot(&a.actor().params());
        let fixed = snapshot(&a.fixed_encoder().params());
        let zs = tch::no_grad(|| a.fixed_encoder().zs(&a.last_batch().state));
        let want = tch::no_grad(|| {
            let b = a.last_batch();
            let pi = a.actor().forward(&b.state, &zs);
            let q = a
                .critic()
                .forward(&b.state, &pi, &a.fixed_encoder().zsa(&zs, &pi), &zs);
            assert_eq!(q.size(), vec![16, 3]);
            -q.mean(Kind::Float).double_value(&[])
        });
        let got = a.actor_step(&zs).double_value(&[]);
        assert!(
            (got - want).abs() < 1e-6,
            "actor loss {got} vs −mean over all heads {want}"
        );
        assert_eq!(snapshot(&a.critic().params()), critic);
        assert_ne!(snapshot(&a.actor().params()), actor);
        // Gradients are asked of autograd for the stepped parameters only: nothing
        // accumulates in any `.grad`, and the critic tracks gradients again.
        assert!(a
            .critic()
            .params()
            .iter()
            .all(|p| p.requires_grad() && !p.grad().defined()));
        assert!(a.actor().params().iter().all(|p| !p.grad().defined()));
        assert_eq!(snapshot(&a.fixed_encoder().params()), fixed);
        for e in [a.fixed_encoder(), a.fixed_encoder_target()] {
            assert!(e
                .params()
                .iter()
                .all(|p| !p.requires_grad() && !p.grad().defined()));
        }
    }

    #[test]
    fn f32_pairs_the_stages_up_to_three_heads_bf16_always() {
        let at = |ensemble, precision| {
            let config = RunConfig {
                algo: Algo::SqtTd7,
                ensemble,
                precision,
                ..RunConfig::default()
            };
            pairing_pays(&config, 17, 6)
        };
        assert!(at(2, Precision::F32) && at(3, Precision::F32));
        assert!(!at(4, Precision::F32) && !at(5, Precision::F32));
        assert!(at(5, Precision::Bf16));
    }

    /// With two torch threads the encoder step and the critic's target run side by side
    /// (`pair_stages`); the update is the one the stages compute one after the other (up to
    /// the rounding of single- against two-threaded kernels), and it is reproducible.
    #[test]
    fn paired_stages_compute_the_sequential_update() {
        let config = RunConfig {
            torch_threads: 2,
            hidden_dim: 64,
            zs_dim: 32,
            batch_size: 64,
            target_interval: 3,
            ..small_config(9, Algo::SqtTd7)
        };
        let run = |paired: bool| {
            let mut a = agent(&config, 5, 2);
            assert!(a.pair_stages);
            a.pair_stages = paired;
            let mut rb = synthetic_replay(5, 2, 500, 3);
            let metrics: Vec<UpdateMetrics> = (0..7).map(|_| a.train(&mut rb)).collect();
            let mut params = a.encoder().params();
            params.extend(a.critic().params());
            params.extend(a.actor().params());
            params.extend(a.fixed_encoder().params());
            (snapshot(&params), metrics)
        };
        let (paired, paired_metrics) = run(true);
        let (sequential, sequential_metrics) = run(false);
        assert!(run(true).0 == paired, "paired updates are not reproducible");
        let diff = paired
            .iter()
            .flatten()
            .zip(sequential.iter().flatten())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(
            diff < 1e-5,
            "paired and sequential weights differ by {diff}"
        );
        for (p, q) in paired_metrics.iter().zip(&sequential_metrics) {
            let (ep, eq) = (p.encoder_loss.unwrap(), q.encoder_loss.unwrap());
            assert!(
                (ep - eq).abs() <= 1e-5 * eq.abs().max(1.0),
                "{p:?} vs {q:?}"
            );
            assert!((p.critic_loss - q.critic_loss).abs() <= 1e-5 * q.critic_loss.max(1.0));
        }
    }

    #[test]
    fn same_seed_same_weights_other_seed_other_weights() {
        let run = |seed: u64| {
            let mut a = agent(
                &RunConfig {
                    target_interval: 3,
                    ..small_config(seed, Algo::SqtTd7)
                },
                4,
                2,
            );
            let mut rb = synthetic_replay(4, 2, 300, 8);
            let metrics: Vec<UpdateMetrics> = (0..8).map(|_| a.train(&mut rb)).collect();
            (
                a.policy_weights(),
                snapshot(&a.critic().params()),
                snapshot(&a.critic_target().params()),
                snapshot(&a.encoder().params()),
                metrics,
            )
        };
        let a = run(7);
        let b = run(7);
        assert!(a == b, "same seed, same data gave different weights");
        let c = run(8);
        assert_ne!(a.0, c.0);
        assert_ne!(a.1, c.1);
        assert_ne!(a.3, c.3);
    }

    /// bf16 runs the products in bfloat16 (the outputs differ from f32 by bf16 rounding, not
    /// more) while weights, gradients, Adam moments, losses and outputs stay f32, and it
    /// learns the synthetic problem about as well as f32.
    #[test]
    fn bf16_computes_in_bf16_and_keeps_f32_state() {
        let f32_config = RunConfig {
            critic_lr: 1e-3,
            encoder_lr: 1e-3,
            hidden_dim: 32,
            zs_dim: 16,
            batch_size: 64,
            ..small_config(0, Algo::SqtTd7)
        };
        let bf16_config = RunConfig {
            precision: Precision::Bf16,
            ..f32_config.clone()
        };
        let mut full = agent(&f32_config, 3, 1);
        let mut half = agent(&bf16_config, 3, 1);
        assert_eq!(full.policy_weights(), half.policy_weights(), "same init");
        let mut rb = synthetic_replay(3, 1, 2000, 1);
        let q_of = |a: &Td7| {
            tch::no_grad(|| {
                let s = Tensor::from_slice(&[0.3f32, -0.7, 0.1, 0.9, 0.0, -0.4]).view([2, 3]);
                let zs = a.fixed_encoder().zs(&s);
                let act = a.actor().forward(&s, &zs);
                let zsa = a.fixed_encoder().zsa(&zs, &act);
                (a.critic().forward(&s, &act, &zsa, &zs), act)
            })
        };
        let ((q32, a32), (q16, a16)) = (q_of(&full), q_of(&half));
        for (x32, x16) in [(&q32, &q16), (&a32, &a16)] {
            assert_eq!(x16.kind(), Kind::Float);
            let diff = (x32 - x16).abs().max().double_value(&[]);
            let scale = x32.abs().max().double_value(&[]);
            assert!(
                diff > 0.0,
                "bf16 gave exactly the f32 result: not computed in bf16"
            );
            assert!(diff <= 0.05 * scale, "bf16 off by {diff} at scale {scale}");
        }
        let losses = |a: &mut Td7, rb: &mut ReplayBuffer| -> Vec<f64> {
            (0..200).map(|_| a.train(rb).critic_loss).collect()
        };
        let (l32, l16) = (losses(&mut full, &mut rb), losses(&mut half, &mut rb));
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let (first, last) = (mean(&l16[..20]), mean(&l16[180..]));
        assert!(
            last < 0.5 * first,
            "bf16 critic loss {first:.4} → {last:.4}"
        );
        assert!(
            (last - mean(&l32[180..])).abs() <= 0.5 * mean(&l32[180..]),
            "bf16 ends at {last:.4}, f32 at {:.4}",
            mean(&l32[180..])
        );
        let all_params = [
            half.encoder().params(),
            half.critic().params(),
            half.actor().params(),
            half.critic_target().params(),
            half.fixed_encoder().params(),
        ];
        assert!(all_params.iter().flatten().all(|p| p.kind() == Kind::Float));
        let (m, v) = half.critic_opt.moments();
        assert!(m.iter().chain(v).all(|t| t.kind() == Kind::Float));
    }

    /// The never-trained copies keep bf16 weights for their forward passes; each target copy
    /// renews them, so right after one a copy computes exactly what its source computes.
    #[test]
    fn bf16_copies_follow_their_f32_weights_at_every_target_copy() {
        let config = RunConfig {
            precision: Precision::Bf16,
            target_interval: 2,
            ..small_config(6, Algo::SqtTd7)
        };
        let mut a = agent(&config, 3, 2);
        let mut rb = synthetic_replay(3, 2, 200, 4);
        let s = Tensor::from_slice(&[0.3f32, -0.7, 0.1, 0.9, 0.0, -0.4]).view([2, 3]);
        let outputs = |a: &Td7| {
            tch::no_grad(|| {
                let zs = a.encoder().zs(&s);
                let act = a.actor().forward(&s, &zs);
                let zsa = a.encoder().zsa(&zs, &act);
                [
                    zs.shallow_clone(),
                    a.fixed_encoder().zs(&s),
                    act.shallow_clone(),
                    a.actor_target().forward(&s, &zs),
                    a.critic().forward(&s, &act, &zsa, &zs),
                    a.critic_target().forward(&s, &act, &zsa, &zs),
                ]
                .map(|t| values(&t))
            })
        };
        for _ in 0..3 {
            a.train(&mut rb);
            a.train(&mut rb); // a target copy
            let [zs, fixed_zs, act, target_act, q, target_q] = outputs(&a);
            assert_eq!(fixed_zs, zs);
            assert_eq!(target_act, act);
            assert_eq!(target_q, q);
        }
        a.train(&mut rb);
        let [zs, fixed_zs, _, _, q, target_q] = outputs(&a);
        assert_ne!(fixed_zs, zs, "one update after the copy they differ");
        assert_ne!(target_q, q);
    }

    #[test]
    fn updates_reduce_the_critic_and_encoder_losses_on_a_synthetic_problem() {
        let config = RunConfig {
            critic_lr: 1e-3,
            encoder_lr: 1e-3,
            hidden_dim: 32,
            zs_dim: 16,
            batch_size: 64,
            ..small_config(0, Algo::Td7)
        };
        let mut a = agent(&config, 3, 1);
        let mut rb = synthetic_replay(3, 1, 2000, 1);
        let m: Vec<UpdateMetrics> = (0..200).map(|_| a.train(&mut rb)).collect();
        let mean = |r: std::ops::Range<usize>, f: fn(&UpdateMetrics) -> f64| {
            m[r.clone()].iter().map(f).sum::<f64>() / r.len() as f64
        };
        let (c0, c1) = (
            mean(0..20, |m| m.critic_loss),
            mean(180..200, |m| m.critic_loss),
        );
        let enc = |m: &UpdateMetrics| m.encoder_loss.unwrap();
        let (e0, e1) = (mean(0..20, enc), mean(180..200, enc));
        assert!(c1 < 0.5 * c0, "critic loss {c0:.4} → {c1:.4} did not halve");
        assert!(e1 < e0, "encoder loss {e0:.4} → {e1:.4} did not fall");
        assert!(m
            .iter()
            .all(|m| m.critic_loss.is_finite() && m.mean_q.is_finite()));
    }

    #[test]
    fn checkpoints_follow_td7s_assessment_rule() {
        let config = small_config(3, Algo::Td7);
        let mut a = agent(&config, 3, 1);
        assert!(a.trains_at_episode_ends());
        let initial = a.policy_weights();
        // TD7.py starts from a checkpoint of the initial networks.
        assert_eq!(a.eval_policy_weights().unwrap(), initial);
        // First assessment (1 episode before the switch) always becomes the checkpoint
        // (best_min_return starts at −1e8); the burst owes one update per collected step.
        assert_eq!(a.end_episode(10, -5.0), 10);
        let mut rb = synthetic_replay(3, 1, 300, 1);
        for _ in 0..10 {
            a.train(&mut rb);
        }
        let trained = a.policy_weights();
        assert_ne!(trained, initial);
        // Worse than the best minimum (−6 < −5): no new checkpoint, still a burst of 7.
        assert_eq!(a.end_episode(7, -6.0), 7);
        assert_eq!(a.eval_policy_weights().unwrap(), initial);
        // At least as good (−4 ≥ −5): the current policy becomes the checkpoint.
        assert_eq!(a.end_episode(3, -4.0), 3);
        assert_eq!(a.eval_policy_weights().unwrap(), trained);
        // Without checkpoints: per-step training, the current policy is evaluated.
        let off = RunConfig {
            use_checkpoints: false,
            ..config
        };
        let mut b = agent(&off, 3, 1);
        assert!(!b.trains_at_episode_ends());
        assert_eq!(b.end_episode(10, 0.0), 0);
        assert_eq!(b.eval_policy_weights(), None);
    }

    #[test]
    fn checkpoint_switch_lengthens_assessments_and_scales_the_best() {
        let config = RunConfig {
            checkpoint_switch_updates: 2,
            checkpoint_max_episodes: 3,
            ..small_config(4, Algo::Td7)
        };
        let mut a = agent(&config, 3, 1);
        let mut rb = synthetic_replay(3, 1, 300, 2);
        assert_eq!(a.end_episode(5, -10.0), 5); // checkpoint, best −10
        for _ in 0..3 {
            a.train(&mut rb); // the switch happens entering update 3: best −10 · 0.9 = −9
        }
        // −9.5 < −9: judged worse at once.
        assert_eq!(a.end_episode(4, -9.5), 4);
        // Now candidates need 3 episodes at ≥ −9 each.
        assert_eq!(a.end_episode(4, -8.0), 0);
        assert_eq!(a.end_episode(4, -8.5), 0);
        let before = a.eval_policy_weights().unwrap();
        assert_eq!(a.end_episode(4, -7.0), 12);
        assert_eq!(a.eval_policy_weights().unwrap(), a.policy_weights());
        assert_ne!(before, a.policy_weights());
    }
}
