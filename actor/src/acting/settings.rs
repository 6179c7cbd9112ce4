//! [`ActorSettings`]: what one actor needs to know, and how a run's config gives it.

use std::time::Duration;

use sqt_common::{EnvSpec, PhysicsEngine, PolicyLayout, RunConfig};
use sqt_envs::gym::GymOptions;

/// What one actor needs to know.
#[derive(Clone, Debug)]
pub struct ActorSettings {
    /// This actor's id, from 0.
    pub actor_id: u32,
    /// Which process of this actor id this is, from 0: the times it was restarted (part of
    /// every seed it derives).
    pub incarnation: u64,
    /// Task name.
    pub env: String,
    /// Physics engine of the task.
    pub physics: PhysicsEngine,
    /// A `gym:` task's Python and `gymnasium.make` arguments.
    pub gym: GymOptions,
    /// Envs stepped together, each with its own seed stream (`envs_per_actor`, default 1).
    pub envs_per_actor: usize,
    /// Run seed.
    pub seed: u64,
    /// Gaussian exploration std, normalised action units.
    pub exploration_noise: f64,
    /// Episodes per evaluation.
    pub eval_episodes: u32,
    /// The run's discount γ, for the overestimation probe's returns.
    pub discount: f64,
    /// Rows per transition message.
    pub transitions_per_batch: usize,
    /// Longest wait for the learner.
    pub peer_timeout: Duration,
    /// The layout of the weights the learner broadcasts (checked by hash on every message).
    pub policy_layout: PolicyLayout,
    /// Training episodes already done (a resumed run: the learner's `ResumePoint`); the
    /// actor starts with episode number `first_episode` (default 0).
    pub first_episode: u64,
    /// Env steps already taken by this actor (a resumed run; default 0): where its step count
    /// continues.
    pub first_env_step: u64,
}

impl ActorSettings {
    /// The settings of actor `actor_id` for a run configured by `config`.
    pub fn from_config(
        config: &RunConfig,
        spec: &EnvSpec,
        actor_id: u32,
        incarnation: u64,
    ) -> Self {
        ActorSettings {
            policy_layout: config.policy_layout(spec.obs_dim, spec.act_dim),
            actor_id,
            incarnation,
            env: config.env.clone(),
            physics: config.physics,
            gym: GymOptions::of(config),
            envs_per_actor: config.envs_per_actor,
            seed: config.seed,
            exploration_noise: config.exploration_noise,
            eval_episodes: config.eval_episodes,
            discount: config.discount,
            transitions_per_batch: if config.sync {
                1
            } else {
                config.transitions_per_batch
            },
            peer_timeout: Duration::from_secs_f64(config.peer_timeout_s),
            first_episode: 0,
            first_env_step: 0,
        }
    }
}
