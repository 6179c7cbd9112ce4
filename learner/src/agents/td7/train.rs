//! The TD7 agent at work: one update ([`Agent::train`], stages 1–5 of `mod.rs`'s list, in
//! order), with the steps it is made of, and the rest of its [`Agent`] implementation (the
//! critic probe, the acting and evaluation policies, and the episode ends that drive TD7's policy
//! checkpoints).

use sqt_common::{Penalty, PolicyLayout, Precision, RunConfig};
use tch::{Kind, Tensor};

use super::{td7_policy_weights, Td7};
use crate::adam::Adam;
use crate::agents::agent::{
    host_values, state_action_rows, Agent, HostSync, TrainStart, UpdateMetrics,
};
use crate::agents::sqt::{sqt_target, SqtTarget};
use crate::agents::td3_steps::{actor_step, smoothed_target_action, target_noise};
use crate::omp_pair::run_pair;
use crate::replay::{lap_huber, ReplayBuffer};
use crate::sale::SaleEncoder;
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

impl Td7 {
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

    /// Counts the update starting now and returns the updates done before it; TD7's one-time
    /// switch to long assessments falls on its update.
    fn count_update(&mut self) -> u64 {
        let updates_done = self.training_steps;
        if let Some(c) = &mut self.policy_checkpoints {
            c.switch_if_due(updates_done);
        }
        self.training_steps += 1;
        updates_done
    }

    /// Stage 3, the critic step toward `y` on this update's embeddings (the fixed encoder's);
    /// returns Q, the detached LAP-Huber loss and each row's largest TD error.
    fn critic_step(
        &mut self,
        fixed_zsa: &Tensor,
        fixed_zs: &Tensor,
        y: &Tensor,
    ) -> (Tensor, Tensor, Tensor) {
        let b = &self.batch;
        let q = self
            .critic
            .forward(&b.state, &b.action, fixed_zsa, fixed_zs);
        let td = (&q - y).abs();
        let critic_loss = lap_huber(&td, self.min_priority);
        self.critic_opt.backward_step(&critic_loss);
        let td_max = td.detach().amax(1, false);
        (q, critic_loss, td_max)
    }

    /// Stage 4, the actor step on z_s = fixed_encoder.f(s) of this update (f32 or already in
    /// the compute format); returns the detached loss.
    pub(super) fn actor_step(&mut self, fixed_zs: &Tensor) -> Tensor {
        let (b, actor, encoder, critic) =
            (&self.batch, &self.actor, &self.fixed_encoder, &self.critic);
        actor_step(&self.critic_params, &mut self.actor_opt, || {
            let action = actor.forward(&b.state, fixed_zs);
            let zsa = encoder.zsa(fixed_zs, &action);
            critic.forward(&b.state, &action, &zsa, fixed_zs)
        })
    }

    /// Stage 5, every `target_interval` updates: the hard copies of
    /// docs/algorithms.md#td7-copies in TD7's order, then the max priority's reset and the
    /// value clip's refresh.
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
        self.lap.reset_max_priority();
        self.value_clip.refresh();
    }
}

/// What an update reads back from the device, fetched in one copy: its metrics, the target's
/// range (for the value clip) and each row's largest TD error (its new priority).
struct HostValues {
    critic_loss: f64,
    mean_q: f64,
    encoder_loss: f64,
    actor_loss: Option<f64>,
    mean_std: Option<f64>,
    mean_penalty: Option<f64>,
    y_min: f64,
    y_max: f64,
    /// Everything fetched; each row's largest TD error at `td`.
    values: Vec<f32>,
    td: std::ops::Range<usize>,
}

impl HostValues {
    fn fetch(
        critic_loss: &Tensor,
        q: &Tensor,
        encoder_loss: &Tensor,
        actor_loss: Option<&Tensor>,
        target: &SqtTarget,
        td_max: &Tensor,
    ) -> HostValues {
        let mut host = HostSync::default();
        let at_loss = host.add(critic_loss).start;
        let at_q = host.add(&q.detach().mean(Kind::Float)).start;
        let at_encoder = host.add(encoder_loss).start;
        let at_actor = host.add_opt(actor_loss);
        let at_std = host.add_opt(target.mean_std.as_ref());
        let at_penalty = host.add_opt(target.mean_penalty.as_ref());
        let at_y = host
            .add(&Tensor::stack(&[target.y.min(), target.y.max()], 0))
            .start;
        let at_td = host.add(td_max);
        let values = host.fetch();
        let value = |i: usize| f64::from(values[i]);
        HostValues {
            critic_loss: value(at_loss),
            mean_q: value(at_q),
            encoder_loss: value(at_encoder),
            actor_loss: at_actor.map(value),
            mean_std: at_std.map(value),
            mean_penalty: at_penalty.map(value),
            y_min: value(at_y),
            y_max: value(at_y + 1),
            td: at_td,
            values,
        }
    }

    /// Each row's largest TD error: the rows' new priorities.
    fn td_max(&self) -> &[f32] {
        &self.values[self.td.clone()]
    }

    /// The update's metrics: the values fetched, the clip range it used and the max priority.
    fn metrics(&self, penalty: Penalty, clip: (f64, f64), max_priority: f64) -> UpdateMetrics {
        UpdateMetrics {
            critic_loss: self.critic_loss,
            actor_loss: self.actor_loss,
            mean_q: self.mean_q,
            encoder_loss: Some(self.encoder_loss),
            penalty: (penalty != Penalty::None).then(|| self.mean_penalty.unwrap_or(0.0)),
            target_std: self.mean_std,
            clip_bounds: Some(clip),
            max_priority: Some(max_priority),
        }
    }
}

/// Whether running the encoder step and the critic's target side by side, one thread each,
/// beats running each on both threads. It does while neither side dominates: the serial work
/// of both then overlaps. In f32, with many heads, the target's products (one more head per
/// head) outweigh the encoder step's, and that side is faster on two threads: so f32 pairs only
/// while the target has at most 1.5× the encoder step's multiply-adds (N ≤ 3 at TD7's widths).
/// bf16 products are about 3× faster, so the serial work dominates both sides and pairing pays
/// for any N.
pub(super) fn pairing_pays(config: &RunConfig, obs_dim: usize, act_dim: usize) -> bool {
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
        let updates_done = self.count_update();
        self.lap.sample(replay, &mut self.batch);

        // ---- Encoder, and the critic's target and embeddings ----
        // Neither reads what the other computes (the encoder step changes only the encoder,
        // which this update's target and embeddings do not use), so with two threads they run
        // side by side, one thread each ([`run_pair`]).
        let noise = self.target_noise();
        let clip = self.value_clip.bounds();
        let b = &self.batch;
        let [state, action, next_state] =
            [&b.state, &b.action, &b.next_state].map(Tensor::shallow_clone);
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

        // ---- Critic, and the priorities (written after the host copy below) ----
        let (q, critic_loss, td_max) = self.critic_step(&fixed_zsa, &fixed_zs, &target.y);

        // ---- Actor ----
        let actor_loss = self
            .training_steps
            .is_multiple_of(self.policy_freq)
            .then(|| self.actor_step(&fixed_zs));

        // ---- One host copy of everything the host needs ----
        let host = HostValues::fetch(
            &critic_loss,
            &q,
            &encoder_loss,
            actor_loss.as_ref(),
            &target,
            &td_max,
        );
        self.lap
            .update_priorities(self.batch.indices(), host.td_max());
        self.value_clip.observe(host.y_min, host.y_max);

        // ---- Targets ----
        if self.training_steps.is_multiple_of(self.target_interval) {
            self.copy_targets();
        }
        host.metrics(self.rule.penalty, clip, self.lap.max_priority())
    }

    fn policy_layout(&self) -> PolicyLayout {
        self.layout.clone()
    }

    fn critic_values(&self, states: &[f32], actions: &[f32]) -> Vec<f32> {
        let dims = (self.obs_dim, self.act_dim);
        let (s, a) = state_action_rows(states, actions, dims, self.device);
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
        self.policy_checkpoints.is_some()
    }

    /// TD7's `maybe_train_and_checkpoint`.
    fn end_episode(&mut self, length: u64, episode_return: f64) -> u64 {
        let Some(c) = self.policy_checkpoints.as_mut() else {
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
        self.policy_checkpoints.as_ref().map(|c| c.weights.clone())
    }
}
