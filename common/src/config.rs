//! [`RunConfig`]: every setting of a run in one place, grouped like TD7's `Hyperparameters`
//! dataclass. Loaded from TOML (`--config`), every field overridable from the command line
//! ([`RunConfigOverrides`]), written back fully resolved into the run directory.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::PolicyLayout;

/// The learning algorithm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// "Our DDPG" of the TD3 paper (`sfujim/TD3/OurDDPG.py`): one critic, no target noise, no
    /// delay.
    Ddpg,
    /// Fujimoto's TD3 (`sfujim/TD3/TD3.py`): twin critics, clipped target noise, delayed actor.
    Td3,
}

impl Algo {
    /// The name used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Algo::Ddpg => "ddpg",
            Algo::Td3 => "td3",
        }
    }
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Declares [`RunConfig`] and its all-`Option` command-line twin [`RunConfigOverrides`] from one
/// field list, so the two cannot drift apart. `#[arg(..)]` attributes go to the CLI field only.
macro_rules! run_config {
    ($( $(#[doc = $doc:literal])* $(#[arg($($arg:tt)*)])? $field:ident : $ty:ty = $default:expr; )*) => {
        /// Every setting of a run. Field docs give the meaning, default and source.
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        #[serde(default, deny_unknown_fields)]
        pub struct RunConfig {
            $( $(#[doc = $doc])* pub $field: $ty, )*
        }

        impl Default for RunConfig {
            fn default() -> Self {
                RunConfig { $( $field: $default, )* }
            }
        }

        /// Command-line overrides of [`RunConfig`]: each flag replaces the field of its name.
        #[derive(Clone, Debug, Default, clap::Args)]
        pub struct RunConfigOverrides {
            $( $(#[doc = $doc])* #[arg(long, allow_negative_numbers = true, $($($arg)*)?)] pub $field: Option<$ty>, )*
        }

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
    /// Learning algorithm (default `td3`).
    algo: Algo = Algo::Td3;
    /// Total env steps of the run (default 20,000: enough for TD3 on `pendulum`).
    #[arg(value_parser = parse_positive_u64)]
    steps: u64 = 20_000;
    /// Run seed: every env, network and sampler seed derives from it (default 0).
    seed: u64 = 0;
    /// Actor and learner threads in one process joined by channels (the only mode until the
    /// iceoryx2 transport lands; default true).
    #[arg(num_args = 0..=1, default_missing_value = "true")]
    single_process: bool = true;
    /// Step-locked run: exactly one update per env step after start-up and fixed thread counts,
    /// so a seed reproduces the run bit for bit (default false).
    #[arg(num_args = 0..=1, default_missing_value = "true")]
    sync: bool = false;

    // ---- evaluation ----
    /// Env steps between evaluations (default 5,000, as TD3/TD7's `eval_freq`).
    #[arg(value_parser = parse_positive_u64)]
    eval_every: u64 = 5_000;
    /// Deterministic episodes per evaluation, on eval envs with their own seeds (default 10).
    #[arg(value_parser = parse_positive_u32)]
    eval_episodes: u32 = 10;
    /// Stop as soon as an evaluation mean reaches this return (default: never).
    stop_at_return: Option<f64> = None;

    // ---- exploration ----
    /// Uniform-random env steps before learning starts (default: the env's, 1,000 for the
    /// pendulum tasks and 25,000 otherwise, as in `sfujim/TD3/run_experiments.sh`).
    start_steps: Option<u64> = None;
    /// Std of the Gaussian exploration noise as a fraction of the action range's half-width
    /// (default 0.1, TD3/TD7 `expl_noise`).
    exploration_noise: f64 = 0.1;

    // ---- TD3 / DDPG ----
    /// Minibatch size (default 256).
    #[arg(value_parser = parse_positive_usize)]
    batch_size: usize = 256;
    /// Discount γ (default 0.99).
    discount: f64 = 0.99;
    /// Polyak rate of the target networks (default 0.005).
    tau: f64 = 0.005;
    /// Std of the target-policy smoothing noise, normalised actions (default 0.2).
    policy_noise: f64 = 0.2;
    /// Clip of the target-policy smoothing noise, normalised actions (default 0.5).
    noise_clip: f64 = 0.5;
    /// Critic updates per actor and target update (TD3 default 2; DDPG ignores it).
    #[arg(value_parser = parse_positive_u64)]
    policy_freq: u64 = 2;
    /// Actor Adam learning rate (default 3e-4).
    actor_lr: f64 = 3e-4;
    /// Critic Adam learning rate (default 3e-4).
    critic_lr: f64 = 3e-4;
    /// Width of every hidden layer of actor and critics (default 256).
    #[arg(value_parser = parse_positive_usize)]
    hidden_dim: usize = 256;

    // ---- replay and rate limiting ----
    /// Replay capacity in transitions, oldest overwritten first (default 1,000,000).
    #[arg(value_parser = parse_positive_usize)]
    replay_capacity: usize = 1_000_000;
    /// Samples drawn per inserted transition (default 256: one update of batch 256 per env
    /// step, as in TD3/TD7). Ignored by `sync`, which is exactly one update per step.
    samples_per_insert: f64 = 256.0;
    /// Relative slack of the rate limiter around `samples_per_insert` (default 0.1 = ±10%).
    rate_tolerance: f64 = 0.1;
    /// Transitions an actor sends per message (default 32; `sync` sends one).
    #[arg(value_parser = parse_positive_usize)]
    transitions_per_batch: usize = 32;
    /// Updates between policy-weight broadcasts to the actors (default 1).
    #[arg(value_parser = parse_positive_u64)]
    policy_every: u64 = 1;

    // ---- runtime ----
    /// libtorch intra-op threads of the learner (default 2).
    #[arg(value_parser = parse_positive_usize)]
    torch_threads: usize = 2;
    /// libtorch inter-op threads of the learner (default 1).
    #[arg(value_parser = parse_positive_usize)]
    torch_interop_threads: usize = 1;
    /// Seconds any process waits for a peer before giving up with an error (default 60).
    peer_timeout_s: f64 = 60.0;
}

/// A configuration that cannot run.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not valid TOML for a [`RunConfig`] (syntax, wrong type, unknown field).
    #[error("config file {path} is not a valid sqt config: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message, with line and column.
        message: String,
    },
    /// A field has a value outside its range.
    #[error("config field `{field}` = {value} is invalid: {why}")]
    Invalid {
        /// The field.
        field: &'static str,
        /// Its value, as text.
        value: String,
        /// What it must be.
        why: &'static str,
    },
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
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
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

    /// Checks every numeric range.
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first bad field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn check(
            ok: bool,
            field: &'static str,
            value: impl ToString,
            why: &'static str,
        ) -> Result<(), ConfigError> {
            if ok {
                Ok(())
            } else {
                Err(ConfigError::Invalid {
                    field,
                    value: value.to_string(),
                    why,
                })
            }
        }
        let pos = "must be a positive number";
        check(self.steps > 0, "steps", self.steps, "must be at least 1")?;
        check(
            self.batch_size > 0,
            "batch_size",
            self.batch_size,
            "must be at least 1",
        )?;
        check(
            self.eval_every > 0,
            "eval_every",
            self.eval_every,
            "must be at least 1",
        )?;
        check(
            self.eval_episodes > 0,
            "eval_episodes",
            self.eval_episodes,
            "must be at least 1",
        )?;
        check(
            self.policy_freq > 0,
            "policy_freq",
            self.policy_freq,
            "must be at least 1",
        )?;
        check(
            self.policy_every > 0,
            "policy_every",
            self.policy_every,
            "must be at least 1",
        )?;
        check(
            self.hidden_dim > 0,
            "hidden_dim",
            self.hidden_dim,
            "must be at least 1",
        )?;
        check(
            self.replay_capacity > 0,
            "replay_capacity",
            self.replay_capacity,
            "must be at least 1",
        )?;
        check(
            self.transitions_per_batch > 0,
            "transitions_per_batch",
            self.transitions_per_batch,
            "must be at least 1",
        )?;
        check(
            self.torch_threads > 0,
            "torch_threads",
            self.torch_threads,
            "must be at least 1",
        )?;
        check(
            self.torch_interop_threads > 0,
            "torch_interop_threads",
            self.torch_interop_threads,
            "must be at least 1",
        )?;
        check(
            (0.0..=1.0).contains(&self.discount),
            "discount",
            self.discount,
            "must lie in [0, 1]",
        )?;
        check(
            self.tau > 0.0 && self.tau <= 1.0,
            "tau",
            self.tau,
            "must lie in (0, 1]",
        )?;
        check(
            self.actor_lr > 0.0 && self.actor_lr.is_finite(),
            "actor_lr",
            self.actor_lr,
            pos,
        )?;
        check(
            self.critic_lr > 0.0 && self.critic_lr.is_finite(),
            "critic_lr",
            self.critic_lr,
            pos,
        )?;
        check(
            self.policy_noise >= 0.0 && self.policy_noise.is_finite(),
            "policy_noise",
            self.policy_noise,
            "must be zero or positive",
        )?;
        check(
            self.noise_clip >= 0.0 && self.noise_clip.is_finite(),
            "noise_clip",
            self.noise_clip,
            "must be zero or positive",
        )?;
        check(
            self.exploration_noise >= 0.0 && self.exploration_noise.is_finite(),
            "exploration_noise",
            self.exploration_noise,
            "must be zero or positive",
        )?;
        check(
            self.samples_per_insert > 0.0 && self.samples_per_insert.is_finite(),
            "samples_per_insert",
            self.samples_per_insert,
            pos,
        )?;
        check(
            (0.0..1.0).contains(&self.rate_tolerance),
            "rate_tolerance",
            self.rate_tolerance,
            "must lie in [0, 1)",
        )?;
        check(
            self.peer_timeout_s > 0.0 && self.peer_timeout_s.is_finite(),
            "peer_timeout_s",
            self.peer_timeout_s,
            pos,
        )?;
        if let Some(r) = self.stop_at_return {
            check(
                r.is_finite(),
                "stop_at_return",
                r,
                "must be a finite number",
            )?;
        }
        Ok(())
    }

    /// The layout of the actor network this run's learner exports for an env of these widths.
    /// Actors build their nalgebra policy from it and check every broadcast's hash against it.
    pub fn policy_layout(&self, obs_dim: usize, act_dim: usize) -> PolicyLayout {
        match self.algo {
            Algo::Ddpg | Algo::Td3 => {
                PolicyLayout::mlp(obs_dim, &[self.hidden_dim, self.hidden_dim], act_dim)
            }
        }
    }

    /// The uniform-random steps of this run: `start_steps`, or the env's default.
    pub fn resolved_start_steps(&self, env_default: u64) -> u64 {
        self.start_steps.unwrap_or(env_default)
    }
}

fn parse_positive_u64(s: &str) -> Result<u64, String> {
    match s.parse::<i128>() {
        Ok(v) if v >= 1 && v <= i128::from(u64::MAX) => Ok(v as u64),
        Ok(v) => Err(format!(
            "{v} is not allowed: must be a positive integer (at least 1)"
        )),
        Err(_) => Err(format!(
            "`{s}` is not an integer: must be a positive integer (at least 1)"
        )),
    }
}

fn parse_positive_u32(s: &str) -> Result<u32, String> {
    let v = parse_positive_u64(s)?;
    u32::try_from(v).map_err(|_| format!("{v} is too large (at most {})", u32::MAX))
}

fn parse_positive_usize(s: &str) -> Result<usize, String> {
    let v = parse_positive_u64(s)?;
    usize::try_from(v).map_err(|_| format!("{v} is too large"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn toml_round_trip_keeps_every_field() {
        let mut c = RunConfig::default();
        c.stop_at_return = Some(-250.0);
        c.start_steps = Some(7);
        c.algo = Algo::Ddpg;
        let back = RunConfig::from_toml_str(&c.to_toml()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn unknown_and_mistyped_fields_are_refused_with_their_name() {
        let err = RunConfig::from_toml_str("stepz = 10").unwrap_err();
        assert!(err.contains("unknown field `stepz`"), "{err}");
        let err = RunConfig::from_toml_str("steps = \"many\"").unwrap_err();
        assert!(err.contains("steps"), "{err}");
        let err = RunConfig::from_toml_str("steps = -5").unwrap_err();
        assert!(err.contains("steps"), "{err}");
        let err = RunConfig::from_toml_str("algo = \"sac\"").unwrap_err();
        assert!(err.contains("sac"), "{err}");
        let err = RunConfig::from_toml_str("steps = = 3").unwrap_err();
        assert!(err.contains("line 1"), "{err}");
    }

    #[test]
    fn validate_names_the_bad_field() {
        let c = RunConfig {
            batch_size: 0,
            ..RunConfig::default()
        };
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains("batch_size") && err.contains("at least 1"),
            "{err}"
        );
        let c = RunConfig {
            steps: 0,
            ..RunConfig::default()
        };
        assert!(c.validate().unwrap_err().to_string().contains("`steps`"));
        let c = RunConfig {
            discount: 1.5,
            ..RunConfig::default()
        };
        assert!(c.validate().unwrap_err().to_string().contains("discount"));
        assert!(RunConfig::default().validate().is_ok());
    }

    #[test]
    fn positive_parsers_explain_themselves() {
        assert_eq!(parse_positive_u64("12"), Ok(12));
        assert!(parse_positive_u64("0").unwrap_err().contains("positive"));
        assert!(parse_positive_u64("-3").unwrap_err().contains("positive"));
        assert!(parse_positive_u64("x")
            .unwrap_err()
            .contains("not an integer"));
    }
}
