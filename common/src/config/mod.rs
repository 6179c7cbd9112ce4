//! [`RunConfig`]: every setting of a run in one place, grouped like TD7's `Hyperparameters`
//! dataclass. Loaded from TOML (`--config`), every field overridable from the command line
//! ([`RunConfigOverrides`]), written back fully resolved into the run directory.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::options::{
    Algo, ClipOrder, DeviceChoice, Penalty, PenaltyPlacement, PhysicsEngine, Precision,
};
use crate::PolicyLayout;
use checks::{check, TomlRange, AT_LEAST_ONE, BEYOND_TOML, NOT_NEGATIVE, POSITIVE};
#[cfg(feature = "cli")]
use checks::{parse_positive_u32, parse_positive_u64, parse_positive_usize};
pub use error::ConfigError;

mod checks;
mod error;
#[cfg(test)]
mod tests;

/// Declares [`RunConfig`] and its all-`Option` command-line twin [`RunConfigOverrides`] from one
/// field list, so the two cannot drift apart. `#[arg(..)]` attributes go to the CLI field only,
/// `#[serde(..)]` ones to the config's (a renamed field keeps its old name as an alias there and
/// on the command line, so saved `config.toml`s and scripts still work).
///
/// `#[check(ok, why)]` declares a range check of the field: `ok` is a condition on the
/// field's value, under the field's own name, and `why` says what the value must be. A field
/// may have several, checked in order; [`RunConfig::validate`] runs every field's checks in
/// the list's order and refuses the first that fails with [`ConfigError::Invalid`] (an
/// optional field's value shown without `Some`).
macro_rules! run_config {
    ($(
        $(#[doc = $doc:literal])*
        $(#[arg($($arg:tt)*)])?
        $(#[serde($($serde:tt)*)])?
        $(#[check($ok:expr, $why:expr)])*
        $field:ident : $ty:ty = $default:expr;
    )*) => {
        /// Every setting of a run. Field docs give the meaning, default and source.
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        #[serde(default, deny_unknown_fields)]
        pub struct RunConfig {
            $( $(#[doc = $doc])* $(#[serde($($serde)*)])? pub $field: $ty, )*
        }

        impl Default for RunConfig {
            fn default() -> Self {
                RunConfig { $( $field: $default, )* }
            }
        }

        impl RunConfig {
            /// Every field's own `#[check]`s, in the field list's order, after every integer
            /// field's bound: `config.toml` must hold the config, and TOML integers are i64.
            fn check_fields(&self) -> Result<(), ConfigError> {
                $( if let Some(value) = self.$field.beyond_toml() {
                    return Err(ConfigError::Invalid {
                        field: stringify!($field),
                        value,
                        why: BEYOND_TOML,
                    });
                } )*
                $( $(
                    let $field = self.$field;
                    check($ok, stringify!($field), &$field, $why)?;
                )* )*
                Ok(())
            }
        }

        /// Command-line overrides of [`RunConfig`]: each flag replaces the field of its name.
        #[cfg(feature = "cli")]
        #[derive(Clone, Debug, Default, clap::Args)]
        pub struct RunConfigOverrides {
            $( $(#[doc = $doc])* #[arg(long, allow_negative_numbers = true, $($($arg)*)?)] pub $field: Option<$ty>, )*
        }

        #[cfg(feature = "cli")]
        impl RunConfigOverrides {
            /// Writes every flag that was given into `config`.
            pub fn apply(&self, config: &mut RunConfig) {
                $( if let Some(value) = &self.$field { config.$field = value.clone(); } )*
            }
        }
    };
}

run_config! {
    // ---- run ----
    /// Task name from the env registry (default `pendulum`).
    env: String = "pendulum".to_owned();
    /// Physics engine of the locomotion tasks: `rapier` or `mujoco` (default `rapier`).
    physics: PhysicsEngine = PhysicsEngine::Rapier;
    /// The Python that runs a `gym:ENV_ID` env, with Gymnasium and the env's own package
    /// installed (default: `$VIRTUAL_ENV`'s, else the `.venv` that `make` builds, else
    /// `python3`).
    python: Option<String> = None;
    /// `gymnasium.make` keyword arguments of a `gym:ENV_ID` env as a JSON object, e.g.
    /// `{"max_episode_steps": 500}` (default none).
    gym_kwargs: Option<String> = None;
    /// Learning algorithm: `ddpg`, `td3`, `td7`, `sqt-td3` or `sqt-td7` (default `td3`).
    algo: Algo = Algo::Td3;
    /// Total env steps of the run (default 20,000: enough for TD3 on `pendulum`).
    #[arg(value_parser = parse_positive_u64)]
    #[check(steps > 0, AT_LEAST_ONE)]
    steps: u64 = 20_000;
    /// Run seed: every env, network and sampler seed derives from it (default 0).
    seed: u64 = 0;
    /// Actor and learner threads in one process joined by channels instead of `actors` actor
    /// processes and a learner process joined by iceoryx2 shared memory (default false).
    #[arg(num_args = 0..=1, default_missing_value = "true")]
    single_process: bool = false;
    /// Actor processes of a multi-process run (default 1; `single_process` runs one actor).
    #[arg(value_parser = parse_positive_usize)]
    #[check(actors > 0, AT_LEAST_ONE)]
    actors: usize = 1;
    /// Envs each actor steps together, each with its own seed, episodes and exploration noise
    /// (default 1). Not with `sync`, nor with TD7's episodic training (`use_checkpoints`).
    #[arg(value_parser = parse_positive_usize)]
    #[check(envs_per_actor > 0, AT_LEAST_ONE)]
    envs_per_actor: usize = 1;
    /// Times `sqt train` restarts a crashed actor process before giving up on it (default 3).
    max_actor_restarts: u64 = 3;
    /// Step-locked run: exactly one update per env step after start-up and fixed thread counts,
    /// so a seed reproduces the run bit for bit (default false).
    #[arg(num_args = 0..=1, default_missing_value = "true")]
    sync: bool = false;

    // ---- evaluation ----
    /// Env steps between evaluations (default 5,000, as TD3/TD7's `eval_freq`).
    #[arg(value_parser = parse_positive_u64)]
    #[check(eval_every > 0, AT_LEAST_ONE)]
    eval_every: u64 = 5_000;
    /// Deterministic episodes per evaluation, on eval envs with their own seeds (default 10).
    #[arg(value_parser = parse_positive_u32)]
    #[check(eval_episodes > 0, AT_LEAST_ONE)]
    eval_episodes: u32 = 10;
    /// Stop as soon as an evaluation mean reaches this return (default: never).
    #[check(stop_at_return.is_none_or(f64::is_finite), "must be a finite number")]
    stop_at_return: Option<f64> = None;

    // ---- checkpoints (run directories, `sqt train --run DIR` resumes) ----
    /// Updates between checkpoints; each is written at the first episode end at or after the
    /// multiple (so a resumed actor starts a fresh episode), and one more at the end of the run
    /// (default 10,000).
    #[arg(value_parser = parse_positive_u64)]
    #[check(checkpoint_every > 0, AT_LEAST_ONE)]
    checkpoint_every: u64 = 10_000;
    /// Store the replay buffer in every checkpoint, so a resumed run continues exactly where it
    /// stopped (default false: a resumed run refills the replay from new experience).
    #[arg(num_args = 0..=1, default_missing_value = "true")]
    save_replay: bool = false;
    /// Record metrics, episodes, evaluations and one evaluation rollout per evaluation (every
    /// body's pose per step) into the run directory's `run.mcap` (default true).
    #[arg(num_args = 0..=1, default_missing_value = "true")]
    record: bool = true;
    /// Write TensorBoard event files of the training metrics and the evaluations into the run
    /// directory's `tensorboard/` as the run goes, for `tensorboard --logdir` (default true;
    /// docs/tensorboard.md).
    #[arg(num_args = 0..=1, default_missing_value = "true")]
    tensorboard: bool = true;

    // ---- exploration ----
    /// Uniform-random env steps before learning starts (default: the env's, 1,000 for the
    /// pendulum tasks and 25,000 otherwise, as in `sfujim/TD3/run_experiments.sh`).
    start_steps: Option<u64> = None;
    /// Std of the Gaussian exploration noise as a fraction of the action range's half-width
    /// (default 0.1, TD3/TD7 `expl_noise`).
    #[check(exploration_noise >= 0.0 && exploration_noise.is_finite(), NOT_NEGATIVE)]
    exploration_noise: f64 = 0.1;

    // ---- TD3 / DDPG ----
    /// Minibatch size (default 256).
    #[arg(value_parser = parse_positive_usize)]
    #[check(batch_size > 0, AT_LEAST_ONE)]
    batch_size: usize = 256;
    /// Discount γ (default 0.99).
    #[check((0.0..=1.0).contains(&discount), "must lie in [0, 1]")]
    discount: f64 = 0.99;
    /// Polyak rate of the target networks of `ddpg`, `td3`, `sqt-td3` (default 0.005; TD7
    /// copies its targets every `target_interval` instead).
    #[check(tau > 0.0 && tau <= 1.0, "must lie in (0, 1]")]
    tau: f64 = 0.005;
    /// Std of the target-policy smoothing noise, normalised actions (default 0.2).
    #[check(policy_noise >= 0.0 && policy_noise.is_finite(), NOT_NEGATIVE)]
    policy_noise: f64 = 0.2;
    /// Clip of the target-policy smoothing noise, normalised actions (default 0.5).
    #[check(noise_clip >= 0.0 && noise_clip.is_finite(), NOT_NEGATIVE)]
    noise_clip: f64 = 0.5;
    /// Critic updates per actor update (default 2, TD3 / TD7 `policy_freq`; TD3 also updates
    /// its targets then; DDPG ignores it).
    #[arg(value_parser = parse_positive_u64)]
    #[check(policy_freq > 0, AT_LEAST_ONE)]
    policy_freq: u64 = 2;
    /// Actor Adam learning rate (default 3e-4).
    #[check(actor_lr > 0.0 && actor_lr.is_finite(), POSITIVE)]
    actor_lr: f64 = 3e-4;
    /// Critic Adam learning rate (default 3e-4).
    #[check(critic_lr > 0.0 && critic_lr.is_finite(), POSITIVE)]
    critic_lr: f64 = 3e-4;
    /// Width of every hidden layer of actor, critics and (TD7) encoder (default 256; TD7's
    /// `actor_hdim` = `critic_hdim` = `enc_hdim` = 256).
    #[arg(value_parser = parse_positive_usize)]
    #[check(hidden_dim > 0, AT_LEAST_ONE)]
    hidden_dim: usize = 256;

    // ---- ensemble and SQT (docs/algorithms.md#sqt) ----
    /// Critic heads N (default 2, the SQT authors' `--N`). Used by `td7`, `sqt-td7` and `sqt-td3`;
    /// `td3` (2 heads) and `ddpg` (1 head) ignore it unless a `penalty` is set. A penalty needs
    /// N ≥ 2 (the std of one head is undefined).
    #[arg(value_parser = parse_positive_usize)]
    #[check(ensemble > 0, AT_LEAST_ONE)]
    ensemble: usize = 2;
    /// SQT α, the weight of the std penalty, in [0, 1] (default 1.0, the SQT authors' `--alpha`;
    /// the paper's range). Not the LAP exponent (`lap_alpha`).
    #[check(
        (0.0..=1.0).contains(&alpha),
        "the SQT penalty weight α must lie in [0, 1] (the paper's range; the LAP exponent \
         is `lap_alpha`)"
    )]
    alpha: f64 = 1.0;
    /// Penalty in the critic target: `sqt` (batch-mean std), `sqta` (per-sample std) or `none`
    /// (default: from the algo, `sqt` for `sqt-td3` / `sqt-td7`, `none` otherwise).
    penalty: Option<Penalty> = None;
    /// Where the penalty sits: `outside` γ·not_done (the SQT paper's equation) or `inside`
    /// (the reference code) (default `outside`; docs/algorithms.md#placement).
    penalty_placement: PenaltyPlacement = PenaltyPlacement::Outside;
    /// Order of penalty and TD7 value clip: `clip-then-penalty` (the SQT authors' 2024–2025 code)
    /// or `penalty-then-clip` (their 2023 code) (default `clip-then-penalty`;
    /// docs/algorithms.md#clip-order).
    clip_order: ClipOrder = ClipOrder::ClipThenPenalty;
    /// Training updates without the penalty before it applies (default 0, as the SQT authors'
    /// current code; their 2023 code waited 100,000).
    penalty_start: u64 = 0;

    // ---- TD7 (docs/algorithms.md#td7) ----
    /// Training updates between TD7's hard target copies, max-priority resets and value-clip
    /// refreshes (default 250, TD7 `target_update_rate`). `sqt-td3` keeps TD3's Polyak `tau`.
    #[arg(value_parser = parse_positive_u64)]
    #[check(target_interval > 0, AT_LEAST_ONE)]
    target_interval: u64 = 250;
    /// LAP exponent: priority = max(|δ|, `lap_min_priority`)^`lap_alpha` (default 0.4, TD7's
    /// dataclass `alpha`; not the SQT α).
    #[check(lap_alpha >= 0.0 && lap_alpha.is_finite(), NOT_NEGATIVE)]
    lap_alpha: f64 = 0.4;
    /// LAP minimum priority, also the threshold of the LAP-Huber loss (default 1, TD7
    /// `min_priority`).
    #[check(lap_min_priority > 0.0 && lap_min_priority.is_finite(), POSITIVE)]
    lap_min_priority: f64 = 1.0;
    /// Width of the SALE embeddings z_s and z_sa (default 256, TD7 `zs_dim`).
    #[arg(value_parser = parse_positive_usize)]
    #[check(zs_dim > 0, AT_LEAST_ONE)]
    zs_dim: usize = 256;
    /// Adam learning rate of the SALE encoder (default 3e-4, TD7 `encoder_lr`).
    #[check(encoder_lr > 0.0 && encoder_lr.is_finite(), POSITIVE)]
    encoder_lr: f64 = 3e-4;
    /// TD7 policy checkpoints (docs/algorithms.md#policy-checkpoints): train in bursts at episode ends, keep the policy whose
    /// assessment episodes scored best, and evaluate that one (default true, TD7
    /// `use_checkpoints`). Off: one update per env step and the current policy is evaluated.
    #[arg(num_args = 0..=1, default_missing_value = "true")]
    use_checkpoints: bool = true;
    /// Assessment episodes of a checkpoint candidate after the switch (default 20, TD7
    /// `max_eps_when_checkpointing`; 1 before it).
    #[arg(value_parser = parse_positive_u64)]
    #[check(checkpoint_max_episodes > 0, AT_LEAST_ONE)]
    checkpoint_max_episodes: u64 = 20;
    /// Training updates after which candidates are assessed on `checkpoint_max_episodes`
    /// episodes and the best minimum is scaled by `checkpoint_reset_weight` (default 750,000,
    /// TD7 `steps_before_checkpointing`).
    checkpoint_switch_updates: u64 = 750_000;
    /// Factor on the best minimum return at the switch (default 0.9, TD7 `reset_weight`).
    #[check(
        checkpoint_reset_weight > 0.0 && checkpoint_reset_weight <= 1.0,
        "must lie in (0, 1]"
    )]
    checkpoint_reset_weight: f64 = 0.9;

    // ---- replay and rate limiting ----
    /// Replay capacity in transitions, oldest overwritten first (default 1,000,000).
    #[arg(value_parser = parse_positive_usize)]
    #[check(replay_capacity > 0, AT_LEAST_ONE)]
    replay_capacity: usize = 1_000_000;
    /// Samples drawn per inserted transition (default 256: one update of batch 256 per env
    /// step, as in TD3/TD7). Ignored by `sync`, which is exactly one update per step.
    #[check(samples_per_insert > 0.0 && samples_per_insert.is_finite(), POSITIVE)]
    samples_per_insert: f64 = 256.0;
    /// Relative slack of the rate limiter around `samples_per_insert` (default 0.1 = ±10%).
    #[check((0.0..1.0).contains(&rate_tolerance), "must lie in [0, 1)")]
    rate_tolerance: f64 = 0.1;
    /// Transitions an actor sends per message (default 32; `sync` sends one).
    #[arg(value_parser = parse_positive_usize)]
    #[check(transitions_per_batch > 0, AT_LEAST_ONE)]
    transitions_per_batch: usize = 32;
    /// Updates between policy-weight broadcasts to the actors (default 1); not `policy_freq`,
    /// the critic updates per actor update.
    #[arg(value_parser = parse_positive_u64, alias = "policy-every")]
    #[serde(alias = "policy_every")]
    #[check(publish_every > 0, AT_LEAST_ONE)]
    publish_every: u64 = 1;

    // ---- runtime ----
    /// libtorch intra-op threads of the learner (default 2).
    #[arg(value_parser = parse_positive_usize)]
    #[check(torch_threads > 0, AT_LEAST_ONE)]
    torch_threads: usize = 2;
    /// libtorch inter-op threads of the learner (default 1).
    #[arg(value_parser = parse_positive_usize)]
    #[check(torch_interop_threads > 0, AT_LEAST_ONE)]
    torch_interop_threads: usize = 1;
    /// Number format of the learner's matrix products: `f32` or `bf16` (f32 master weights,
    /// optimiser state and losses) (default `f32`).
    precision: Precision = Precision::F32;
    /// Device of the learner's networks: `cpu`, `cuda` (an error without a GPU) or `auto`
    /// (CUDA if libtorch sees a GPU) (default `cpu`).
    device: DeviceChoice = DeviceChoice::Cpu;
    /// Seconds any process waits for a peer before giving up with an error (default 60).
    #[check(peer_timeout_s > 0.0 && peer_timeout_s.is_finite(), POSITIVE)]
    peer_timeout_s: f64 = 60.0;
    /// zenoh endpoint where `sqt-learner` also serves remote actors (`sqt-actor --connect`),
    /// e.g. `tcp/0.0.0.0:7447`; empty: local actors only (default empty).
    listen: String = String::new();
}

impl RunConfig {
    /// Reads a TOML file; fields it leaves out keep their defaults.
    ///
    /// # Errors
    /// [`ConfigError::Read`] or [`ConfigError::Parse`] (unknown fields are refused, so a typo
    /// never silently falls back to a default). The result is not yet [`validate`]d.
    ///
    /// [`validate`]: RunConfig::validate
    pub fn from_toml_file(path: &Path) -> Result<RunConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|error| ConfigError::Read {
            path: path.display().to_string(),
            error,
        })?;
        Self::from_toml_str(&text).map_err(|message| ConfigError::Parse {
            path: path.display().to_string(),
            message,
        })
    }

    /// Parses TOML text; on failure returns the parser's message.
    pub fn from_toml_str(text: &str) -> Result<RunConfig, String> {
        toml::from_str(text).map_err(|e| e.to_string().trim_end().to_owned())
    }

    /// The config as TOML, every field written out.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("RunConfig serialises to TOML")
    }

    /// The layout of the actor network this run's learner exports for an env of these widths.
    /// Actors build their nalgebra policy from it and check every broadcast's hash against it.
    pub fn policy_layout(&self, obs_dim: usize, act_dim: usize) -> PolicyLayout {
        match self.algo {
            Algo::Ddpg | Algo::Td3 | Algo::SqtTd3 => {
                PolicyLayout::mlp(obs_dim, &[self.hidden_dim, self.hidden_dim], act_dim)
            }
            Algo::Td7 | Algo::SqtTd7 => PolicyLayout::Td7 {
                obs_dim,
                act_dim,
                hidden: self.hidden_dim,
                zs_dim: self.zs_dim,
            },
        }
    }

    /// The penalty this run applies: `penalty`, or the algo's default ([`Penalty::Sqt`] for
    /// `sqt-td3` / `sqt-td7`, [`Penalty::None`] otherwise).
    pub fn resolved_penalty(&self) -> Penalty {
        self.penalty.unwrap_or(if self.algo.is_sqt() {
            Penalty::Sqt
        } else {
            Penalty::None
        })
    }

    /// Critic heads of this run: `ensemble` for `td7`, `sqt-td7`, `sqt-td3` and for any algo
    /// with a penalty; otherwise 2 for `td3` and 1 for `ddpg`.
    pub fn critic_heads(&self) -> usize {
        match self.algo {
            Algo::Td3 | Algo::Ddpg if self.resolved_penalty() == Penalty::None => {
                if self.algo == Algo::Td3 {
                    2
                } else {
                    1
                }
            }
            _ => self.ensemble,
        }
    }

    /// The uniform-random steps of this run: `start_steps`, or the env's default.
    pub fn resolved_start_steps(&self, env_default: u64) -> u64 {
        self.start_steps.unwrap_or(env_default)
    }
}
