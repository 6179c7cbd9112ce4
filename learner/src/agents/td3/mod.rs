//! TD3 exactly as `sfujim/TD3/TD3.py` does it, "OurDDPG" (`sfujim/TD3/OurDDPG.py`) as a mode
//! of the same agent, since OurDDPG is TD3 with one critic, no target smoothing and no delay,
//! and SQT on TD3 (`docs/algorithms.md#sqt-on-td3-and-on-td7`: the SQT penalty added to
//! TD3's min-of-heads target), with `ensemble` heads and the actor loss over all of them.
//!
//! Networks (hidden width `hidden_dim`, 256 by default): actor `S → 256 → 256 → A` (ReLU,
//! tanh; actions normalised to [-1, 1], so max_action = 1); critic heads
//! `concat(s, a) → 256 → 256 → 1` (ReLU), evaluated as one [`EnsembleCritic`] (2 heads for TD3,
//! 1 for OurDDPG). Adam with default betas, `actor_lr` / `critic_lr` (3e-4).
//!
//! One iteration ([`Agent::train`]):
//! 1. sample a uniform batch of `batch_size`;
//! 2. target, no grad: ε ~ N(0, policy_noise²) clipped to ±noise_clip,
//!    a' = clip(π'(s') + ε, −1, 1), y = r + not_done·γ·min_i Q'_i(s', a')
//!    ([`smoothed_target_action`], [`sqt_target`] without a penalty); OurDDPG: a' = π'(s'),
//!    y = r + not_done·γ·Q'(s', a');
//! 3. critic loss Σ_i MSE(Q_i(s, a), y), one Adam step;
//! 4. the iteration counter is incremented, and when it is a multiple of `policy_freq`
//!    (iterations 2, 4, 6, … for TD3; every iteration for OurDDPG): actor loss
//!    −mean Q_1(s, π(s)), one Adam step, then Polyak τ updates of the critic and actor targets.
//!
//! During the actor step the critic's parameters have gradient tracking switched off, so the
//! backward pass computes only what the actor needs (no critic weight gradients) and the
//! critic's stored gradients are left alone. Only head 1 is evaluated there, as in TD3's `Q1`.
//!
//! SQT-TD3 ([`Td3Mode::SqtTd3`]) is TD3 with N = `ensemble` heads: y is [`sqt_target`] of the
//! N target values (min over all N, minus the penalty; no value clip, so the clip order does
//! not matter), the critic loss Σ_i MSE(Q_i, y), the actor loss −mean over the batch and all
//! N heads; delay, smoothing and Polyak targets stay TD3's. A `penalty` set on `td3` or `ddpg`
//! applies the same target with N = `ensemble` heads but keeps their actor loss (head 1).
//!
//! Beside this file: `state.rs` (the agent's checkpoint state) and `tests.rs`.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sqt_common::{derive_seed, Algo, Penalty, PolicyLayout, RunConfig};
use tch::{nn, Device, Kind, Tensor};

use crate::adam::Adam;

use super::agent::{
    host_values, state_action_rows, Agent, AgentBuildError, HostSync, UpdateMetrics,
    AGENT_SEED_STREAM,
};
use super::sqt::{sqt_target, SqtRule};
use super::td3_steps::{actor_step, smoothed_target_action, target_noise};
use crate::ensemble::EnsembleCritic;
use crate::nets::{compute_kind, polyak_update, MlpActor};
use crate::replay::{Batch, ReplayBuffer};
use crate::torch_runtime::ensure_intra_threads;

mod state;

/// Which algorithm of the TD3 family the agent runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Td3Mode {
    /// TD3: twin critics, clipped target-policy noise, actor and targets every `policy_freq`.
    Td3,
    /// OurDDPG: one critic, no target noise, actor and targets every iteration.
    OurDdpg,
    /// SQT-TD3: TD3 with `ensemble` heads, the SQT penalty (by default) and the actor loss
    /// over the mean of all heads.
    SqtTd3,
}

impl Td3Mode {
    /// The mode that runs `algo`; `None` for the TD7 family ([`crate::Td7`]).
    pub fn of(algo: Algo) -> Option<Td3Mode> {
        match algo {
            Algo::Td3 => Some(Td3Mode::Td3),
            Algo::Ddpg => Some(Td3Mode::OurDdpg),
            Algo::SqtTd3 => Some(Td3Mode::SqtTd3),
            Algo::Td7 | Algo::SqtTd7 => None,
        }
    }
}

/// The TD3 / OurDDPG agent.
pub struct Td3 {
    mode: Td3Mode,
    device: Device,
    obs_dim: usize,
    act_dim: usize,
    tau: f64,
    policy_noise: f64,
    noise_clip: f64,
    policy_freq: u64,
    heads: usize,
    /// What [`Agent::policy_weights`] exports: [`RunConfig::policy_layout`].
    layout: PolicyLayout,
    rule: SqtRule,
    intra_threads: i32,
    actor: MlpActor,
    actor_target: MlpActor,
    actor_opt: Adam,
    critic: EnsembleCritic,
    critic_params: Vec<Tensor>,
    critic_target: EnsembleCritic,
    critic_target_params: Vec<Tensor>,
    critic_opt: Adam,
    // The var stores own the optimisers' variable lists; kept alive with the agent.
    _actor_vs: nn::VarStore,
    _critic_vs: nn::VarStore,
    batch: Batch,
    noise_rng: ChaCha8Rng,
    noise_buf: Vec<f32>,
    /// ε of the last iteration's target (TD3, SQT-TD3), kept for cross-checks.
    last_noise: Option<Tensor>,
    total_it: u64,
}

impl std::fmt::Debug for Td3 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Td3")
            .field("mode", &self.mode)
            .field("obs_dim", &self.obs_dim)
            .field("act_dim", &self.act_dim)
            .field("layout", &self.layout)
            .field("total_it", &self.total_it)
            .finish_non_exhaustive()
    }
}

impl Td3 {
    /// A fresh agent of `config.algo` ([`Td3Mode::of`]) on `device` with the hyperparameters of
    /// `config` (batch size, γ, τ, policy noise and clip, policy_freq (TD3, SQT-TD3), learning
    /// rates, hidden width, torch threads, and the SQT fields: [`RunConfig::resolved_penalty`],
    /// `alpha`, `penalty_placement`, `penalty_start`; [`RunConfig::critic_heads`] heads).
    /// Networks are drawn from `derive_seed(config.seed, [AGENT_SEED_STREAM, 0])`, target noise
    /// from `[AGENT_SEED_STREAM, 1]`. Does not validate `config` ([`crate::build_agent`] does).
    ///
    /// # Errors
    /// [`AgentBuildError::NotThisAgent`] for a TD7-family algo, [`AgentBuildError::Torch`] if
    /// libtorch cannot build an optimiser.
    pub fn new(
        config: &RunConfig,
        obs_dim: usize,
        act_dim: usize,
        device: Device,
    ) -> Result<Self, AgentBuildError> {
        let mode = Td3Mode::of(config.algo).ok_or(AgentBuildError::NotThisAgent {
            algo: config.algo.name(),
            agent: "Td3",
        })?;
        let h = config.hidden_dim;
        let rule = SqtRule::from_config(config);
        let heads = config.critic_heads();
        let mut init_rng =
            ChaCha8Rng::seed_from_u64(derive_seed(config.seed, &[AGENT_SEED_STREAM, 0]));
        let noise_rng =
            ChaCha8Rng::seed_from_u64(derive_seed(config.seed, &[AGENT_SEED_STREAM, 1]));
        let actor_vs = nn::VarStore::new(device);
        let kind = compute_kind(config.precision);
        let actor = MlpActor::new(&actor_vs.root(), &[obs_dim, h, h, act_dim], &mut init_rng)
            .compute_in(kind);
        let critic_vs = nn::VarStore::new(device);
        let critic = EnsembleCritic::new(
            &critic_vs.root(),
            heads,
            obs_dim + act_dim,
            &[h, h],
            &mut init_rng,
        )
        .compute_in(kind);
        // sqt's Adam (PyTorch's defaults) rather than tch's: its moments can be checkpointed.
        let actor_opt = Adam::new(
            actor.params().iter().map(Tensor::shallow_clone).collect(),
            config.actor_lr,
        );
        let critic_opt = Adam::new(critic.params(), config.critic_lr);
        let actor_target = actor.detached_copy();
        let critic_target = critic.detached_copy();
        let policy_freq = match mode {
            Td3Mode::Td3 | Td3Mode::SqtTd3 => config.policy_freq.max(1),
            Td3Mode::OurDdpg => 1,
        };
        Ok(Td3 {
            mode,
            device,
            obs_dim,
            act_dim,
            tau: config.tau,
            policy_noise: config.policy_noise,
            noise_clip: config.noise_clip,
            policy_freq,
            heads,
            layout: config.policy_layout(obs_dim, act_dim),
            rule,
            intra_threads: i32::try_from(config.torch_threads).unwrap_or(i32::MAX),
            critic_params: critic.params(),
            critic_target_params: critic_target.params(),
            actor,
            actor_target,
            actor_opt,
            critic,
            critic_target,
            critic_opt,
            _actor_vs: actor_vs,
            _critic_vs: critic_vs,
            batch: Batch::new(obs_dim, act_dim, config.batch_size, device),
            noise_rng,
            noise_buf: vec![0.0; config.batch_size * act_dim],
            last_noise: None,
            total_it: 0,
        })
    }

    /// The mode.
    pub fn mode(&self) -> Td3Mode {
        self.mode
    }

    /// The target rule ([`Penalty::None`] for TD3 / OurDDPG proper).
    pub fn rule(&self) -> &SqtRule {
        &self.rule
    }

    /// The online actor.
    pub fn actor(&self) -> &MlpActor {
        &self.actor
    }

    /// The target actor.
    pub fn actor_target(&self) -> &MlpActor {
        &self.actor_target
    }

    /// The online critic ensemble.
    pub fn critic(&self) -> &EnsembleCritic {
        &self.critic
    }

    /// The target critic ensemble.
    pub fn critic_target(&self) -> &EnsembleCritic {
        &self.critic_target
    }

    /// The batch of the last iteration.
    pub fn last_batch(&self) -> &Batch {
        &self.batch
    }

    /// The target-policy noise ε `[B, A]` of the last iteration, before its clip (`None` for
    /// OurDDPG and before the first iteration): with [`Td3::last_batch`], what a reference
    /// implementation needs to repeat the iteration (`learner/tests/pytorch_parity.rs`).
    pub fn last_target_noise(&self) -> Option<&Tensor> {
        self.last_noise.as_ref()
    }

    /// ε ~ N(0, policy_noise²) of shape `[B, A]` from the agent's noise RNG (TD3, SQT-TD3).
    fn target_noise(&mut self) -> Option<Tensor> {
        if self.mode == Td3Mode::OurDdpg {
            return None;
        }
        let (b, a) = (self.batch.batch_size() as i64, self.act_dim as i64);
        Some(target_noise(
            &mut self.noise_rng,
            &mut self.noise_buf,
            self.policy_noise,
            [b, a],
            self.device,
        ))
    }

    /// Step 2–3 on the current batch, after `updates_done` earlier updates: returns (critic
    /// loss, mean Q, the target's mean penalty and mean std), all detached scalars.
    fn critic_step(
        &mut self,
        updates_done: u64,
    ) -> (Tensor, Tensor, Option<Tensor>, Option<Tensor>) {
        let noise = self.target_noise();
        let b = &self.batch;
        let target = tch::no_grad(|| {
            let next_action = self.actor_target.forward(&b.next_state);
            let next_action = smoothed_target_action(&next_action, noise.as_ref(), self.noise_clip);
            let target_q = self.critic_target.forward(&b.next_state, &next_action);
            // Without a penalty: y = r + not_done·γ·min_i Q'_i.
            sqt_target(
                &target_q,
                &b.reward,
                &b.not_done,
                &self.rule,
                None,
                updates_done,
            )
        });
        let q = self.critic.forward(&b.state, &b.action);
        // Σ_i mean_b (Q_i − y)² = N · mean over [B, N].
        let loss = (&q - &target.y).square().mean(Kind::Float) * (self.heads as f64);
        self.critic_opt.backward_step(&loss);
        self.last_noise = noise;
        (
            loss.detach(),
            q.detach().mean(Kind::Float),
            target.mean_penalty,
            target.mean_std,
        )
    }

    /// The actor step on the current batch, critic gradients off; returns the detached loss.
    fn actor_step(&mut self) -> Tensor {
        let (b, actor, critic, mode) = (&self.batch, &self.actor, &self.critic, self.mode);
        actor_step(&self.critic_params, &mut self.actor_opt, || {
            let pi = actor.forward(&b.state);
            match mode {
                // SQT: the mean over the batch and all N heads.
                Td3Mode::SqtTd3 => critic.forward(&b.state, &pi),
                // TD3 / OurDDPG: head 1 only.
                Td3Mode::Td3 | Td3Mode::OurDdpg => critic.forward_head(0, &b.state, &pi),
            }
        })
    }

    fn update_targets(&mut self) {
        polyak_update(&self.critic_target_params, &self.critic_params, self.tau);
        self.critic_target.refresh_compute_copies();
        polyak_update(self.actor_target.params(), self.actor.params(), self.tau);
    }
}

impl Agent for Td3 {
    fn train(&mut self, replay: &mut ReplayBuffer) -> UpdateMetrics {
        ensure_intra_threads(self.intra_threads);
        replay.sample(&mut self.batch);
        let (critic_loss, mean_q, mean_penalty, mean_std) = self.critic_step(self.total_it);
        self.total_it += 1;
        let actor_loss = if self.total_it.is_multiple_of(self.policy_freq) {
            let loss = self.actor_step();
            self.update_targets();
            Some(loss)
        } else {
            None
        };
        // One host copy for all the scalars.
        let mut host = HostSync::default();
        let at_loss = host.add(&critic_loss).start;
        let at_q = host.add(&mean_q).start;
        let at_actor = host.add_opt(actor_loss.as_ref());
        let at_penalty = host.add_opt(mean_penalty.as_ref());
        let at_std = host.add_opt(mean_std.as_ref());
        let values = host.fetch();
        let value = |i: usize| f64::from(values[i]);
        UpdateMetrics {
            critic_loss: value(at_loss),
            mean_q: value(at_q),
            actor_loss: at_actor.map(value),
            encoder_loss: None,
            penalty: (self.rule.penalty != Penalty::None).then(|| at_penalty.map_or(0.0, value)),
            target_std: at_std.map(value),
            clip_bounds: None,
            max_priority: None,
        }
    }

    fn policy_layout(&self) -> PolicyLayout {
        self.layout.clone()
    }

    fn critic_values(&self, states: &[f32], actions: &[f32]) -> Vec<f32> {
        let dims = (self.obs_dim, self.act_dim);
        let (s, a) = state_action_rows(states, actions, dims, self.device);
        host_values(&tch::no_grad(|| self.critic.forward(&s, &a)))
    }

    fn policy_weights(&self) -> Vec<f32> {
        self.actor.flat_weights()
    }

    fn updates(&self) -> u64 {
        self.total_it
    }
}

#[cfg(test)]
mod tests;
