//! The task file: what turns an MJCF robot into a Gymnasium-style locomotion task (which
//! coordinates are observed, how forward progress is measured, when the robot is healthy,
//! the reward weights and the reset noise). The built-in tasks are task files too
//! (`envs/models/*.toml`), so a user's own robot runs through the same code.

use std::path::{Path, PathBuf};

use serde::Deserialize;

/// How forward progress (the `vx` of the reward) is measured.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum Forward {
    /// Finite difference of generalized coordinate `qpos[0]` (a root x slide, or the x of a
    /// free root, which is the torso frame's x).
    Qpos0,
    /// Finite difference of the x of the mass-weighted centre of mass of all bodies
    /// (Humanoid).
    Com,
    /// Finite difference of the x of the torso body's frame (Ant-v5, which reads
    /// `data.body(main_body).xpos`). On rapier that is the free root's `qpos[0]`; on MuJoCo it
    /// is `xpos` as the last physics step's kinematics left it, one physics step behind
    /// `qpos`, which is what Gymnasium reads.
    Torso,
}

/// Noise distribution for the initial generalized velocities.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum Noise {
    /// U(−s, s).
    Uniform,
    /// s·N(0, 1).
    Normal,
}

/// Reward weights: `forward·vx + healthy·[healthy] − ctrl·‖a‖² − min(contact·Σclip(f)², cap)`.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RewardWeights {
    /// Weight of the forward velocity.
    pub forward: f32,
    /// Paid each step while healthy (Gymnasium v5: only while healthy).
    #[serde(default)]
    pub healthy: f32,
    /// Weight of the squared action norm.
    pub ctrl: f32,
    /// Weight of the squared external contact forces ([`TaskFile::contact_forces`]).
    #[serde(default)]
    pub contact: f32,
    /// Upper bound of the contact cost (Humanoid: 10); none if absent.
    #[serde(default)]
    pub contact_cost_max: Option<f32>,
}

/// When the robot is healthy; an unhealthy state terminates the episode.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Healthy {
    /// `(qpos index, low, high)`: healthy while low < qpos[index] < high (Hopper: the root z
    /// at index 1 above 0.7, the pitch at index 2 within ±0.2).
    #[serde(default)]
    pub qpos_ranges: Vec<(usize, f32, f32)>,
    /// Healthy only while every element of `qpos[state_from..]` and all of `qvel` lies
    /// strictly inside ±`state_abs_max` (Hopper: from index 2, 100).
    #[serde(default)]
    pub state_abs_max: Option<f32>,
    /// First qpos index checked against `state_abs_max`.
    #[serde(default)]
    pub state_from: usize,
}

/// Inertia-box fluid model of MuJoCo (Swimmer), applied as body forces.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Fluid {
    /// Medium density ρ (kg/m³).
    pub density: f32,
    /// Medium viscosity μ (Pa·s).
    pub viscosity: f32,
}

/// Rapier settings that stand in for MuJoCo's solver; the MuJoCo backend
/// (`--physics mujoco`) ignores them and runs the model as its file says. Every one has a
/// default, so `[physics]` may be left out.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Physics {
    /// Rapier substeps per physics step (`num_solver_iterations`); default 4.
    #[serde(default = "default_substeps")]
    pub substeps: usize,
    /// Physics timestep (s); default: the model's `<option timestep>`. With it, `frame_skip`
    /// below must keep the env step's length (timestep × frame_skip = the model's timestep
    /// × the task's `frame_skip`).
    #[serde(default)]
    pub timestep: Option<f32>,
    /// Rapier physics steps per env step; default: the task's `frame_skip`. Only with
    /// `timestep`: fewer, longer rapier steps for the same env step (Humanoid).
    #[serde(default)]
    pub frame_skip: Option<usize>,
    /// For a model without a floor plane: friction of a floor added at z = 0 (MuJoCo
    /// combines frictions by max); no floor if absent. A model's own `<geom type="plane">` on
    /// the world body is the floor, with its friction and margin (the built-in models), and
    /// then this is refused.
    #[serde(default)]
    pub floor_friction: Option<f32>,
    /// For a model without a floor plane: MuJoCo `margin` of that floor (m): contacts with it
    /// act from the sum of its and the robot geom's margins on (rapier's contact skin);
    /// default 0.
    #[serde(default)]
    pub floor_margin: f32,
    /// Rapier contact softness (robot-robot and robot-floor): natural frequency (Hz) of the
    /// contact spring; rapier's defaults (30, and 60 against fixed bodies) if absent.
    #[serde(default)]
    pub contact_natural_frequency: Option<f32>,
    /// Rapier contact softness: damping ratio; rapier's default (10) if absent.
    #[serde(default)]
    pub contact_damping_ratio: Option<f32>,
    /// Joint-limit softness: natural frequency (Hz); rapier's default (1e6, a hard limit)
    /// if absent. MuJoCo's limits are soft (`solreflimit` 0.02 s, damping ratio 1).
    #[serde(default)]
    pub limit_natural_frequency: Option<f32>,
    /// Joint-limit softness: damping ratio; rapier's default (1) if absent.
    #[serde(default)]
    pub limit_damping_ratio: Option<f32>,
    /// Whether links of the robot collide with each other (MuJoCo: yes for Hopper and
    /// Humanoid, whose geoms have conaffinity 1; no for Walker2d, HalfCheetah and Ant),
    /// except a body with its parent, as in MuJoCo; at most 32 bodies.
    #[serde(default)]
    pub self_collisions: bool,
    /// Whether a planar root (slide, slide, hinge) is built as one rapier joint rather than
    /// the loader's chain of three through two massless links (faster; see
    /// `locomotion/compact.rs`); default true.
    #[serde(default = "default_true")]
    pub merge_planar_root: bool,
    /// Whether a body without joints (welded to its parent) is merged into its parent's
    /// link rather than kept as a link on a fixed joint (faster; see
    /// `locomotion/compact.rs`); default true. Never with a `[fluid]`, whose forces are per
    /// body.
    #[serde(default = "default_true")]
    pub merge_welded_bodies: bool,
}

impl Default for Physics {
    fn default() -> Self {
        Physics {
            substeps: default_substeps(),
            timestep: None,
            frame_skip: None,
            floor_friction: None,
            floor_margin: 0.0,
            contact_natural_frequency: None,
            contact_damping_ratio: None,
            limit_natural_frequency: None,
            limit_damping_ratio: None,
            self_collisions: false,
            merge_planar_root: true,
            merge_welded_bodies: true,
        }
    }
}

fn default_true() -> bool {
    true
}

fn default_substeps() -> usize {
    4
}

fn default_contact_force_clip() -> f32 {
    1.0
}

fn default_max_steps() -> u32 {
    1000
}

fn default_start_steps() -> u64 {
    25_000
}

/// A locomotion task, as read from a TOML task file.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TaskFile {
    /// Task name (the env's `spec().name`).
    pub name: String,
    /// The MJCF model, relative to the task file's folder.
    pub model: PathBuf,
    /// Name of the torso body.
    pub torso: String,
    /// Physics steps of the model's timestep per env step (Gymnasium's `frame_skip`; rapier
    /// may take other steps of the same total length, see [`Physics::frame_skip`]).
    pub frame_skip: usize,
    /// Episode length (truncation); default 1000.
    #[serde(default = "default_max_steps")]
    pub max_episode_steps: u32,
    /// Random steps before learning; default 25,000.
    #[serde(default = "default_start_steps")]
    pub start_steps: u64,
    /// Leading qpos entries left out of the observation (Gymnasium's
    /// `exclude_current_positions_from_observation`: 1 for planar, 2 for 3D robots).
    pub obs_skip_qpos: usize,
    /// Clip the observed qvel to ±this (Hopper, Walker2d: 10).
    #[serde(default)]
    pub obs_clip_qvel: Option<f32>,
    /// Append the external contact force of every body except the world (6 per body:
    /// torque then force, clipped to ±`contact_force_clip`), as Ant-v5 and Humanoid-v5 do;
    /// last in the observation.
    #[serde(default)]
    pub contact_forces: bool,
    /// Bound of the contact-force rows, in the observation and the contact cost: Ant-v5
    /// clips them to ±1 (the default); Humanoid-v5 does not (`inf`).
    #[serde(default = "default_contact_force_clip")]
    pub contact_force_clip: f32,
    /// Append MuJoCo's `cinert` of every body but the world (10 per body), as Humanoid-v5
    /// does. `cinert`, `cvel` and `qfrc_actuator` follow qvel, in that order.
    #[serde(default)]
    pub include_cinert: bool,
    /// Append MuJoCo's `cvel` of every body but the world (6 per body).
    #[serde(default)]
    pub include_cvel: bool,
    /// Append MuJoCo's `qfrc_actuator` of every DoF but a free root's.
    #[serde(default)]
    pub include_qfrc_actuator: bool,
    /// How forward progress is measured.
    pub forward: Forward,
    /// Reward weights.
    pub reward: RewardWeights,
    /// Health rule; absent: never terminates.
    #[serde(default)]
    pub healthy: Option<Healthy>,
    /// Half-width (uniform) of the noise added to every qpos at reset.
    pub reset_qpos_noise: f32,
    /// Scale of the noise added to every qvel at reset.
    pub reset_qvel_noise: f32,
    /// Distribution of the qvel noise.
    pub reset_qvel_noise_kind: Noise,
    /// Inertia-box fluid; absent: none. On MuJoCo it sets the model's `<option density
    /// viscosity>`, whose inertia-box model it is.
    #[serde(default)]
    pub fluid: Option<Fluid>,
    /// Rapier settings (defaults where absent).
    #[serde(default)]
    pub physics: Physics,
}

/// The task file's keys that have no default, in [`TaskFile`]'s order (a test checks the
/// list against the struct).
pub const REQUIRED_TASK_KEYS: &[&str] = &[
    "name",
    "model",
    "torso",
    "frame_skip",
    "obs_skip_qpos",
    "forward",
    "reward",
    "reset_qpos_noise",
    "reset_qvel_noise",
    "reset_qvel_noise_kind",
];

/// A task file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TaskFileError {
    /// The task or model file could not be read.
    #[error("cannot read {path}: {error}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why (in the message, so not also a `source`, which would print it twice).
        error: std::io::Error,
    },
    /// `mjcf:` was given the MJCF model itself instead of a task file naming it.
    #[error("{} is an MJCF model, not a task file: `mjcf:PATH` takes a task file (TOML) that names its model, so write one beside it with `model = \"{model}\"` and the task's fields (start from a copy of one in envs/models/, e.g. envs/models/swimmer.toml) and pass `--env mjcf:` with its path", path.display())]
    ModelNotTask {
        /// The file given.
        path: PathBuf,
        /// Its file name, as the task file's `model` would name it.
        model: String,
    },
    /// The task file is not valid TOML for a [`TaskFile`].
    #[error("{path} is not a valid task file: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The TOML error (names the field).
        message: String,
    },
    /// The MJCF model could not be loaded.
    #[error("cannot load the MJCF model {path}: {message}")]
    Model {
        /// The model file.
        path: PathBuf,
        /// The loader's error.
        message: String,
    },
    /// The model and the task file do not fit together.
    #[error("{task}: {message}")]
    Mismatch {
        /// The task name.
        task: String,
        /// What does not fit and how to fix it.
        message: String,
    },
}

impl TaskFile {
    /// Parses a task file's text; `path` only names it in errors.
    ///
    /// # Errors
    /// [`TaskFileError::Parse`] naming the offending field.
    pub fn parse(text: &str, path: &Path) -> Result<Self, TaskFileError> {
        let parse_error = |message: String| TaskFileError::Parse {
            path: path.to_owned(),
            message,
        };
        let e = match toml::from_str(text) {
            Ok(task) => return Ok(task),
            Err(e) => e,
        };
        // A missing key: every one at once (serde names only the first). Other errors (an
        // unknown key, a wrong type) come first and as serde says them.
        let missing: Vec<&str> = match text.parse::<toml::Table>() {
            Ok(table) if e.message().starts_with("missing field") => REQUIRED_TASK_KEYS
                .iter()
                .copied()
                .filter(|k| !table.contains_key(*k))
                .collect(),
            _ => Vec::new(),
        };
        if missing.is_empty() {
            return Err(parse_error(e.to_string()));
        }
        Err(parse_error(format!(
            "missing {}: {} (envs/models/*.toml are complete examples)",
            if missing.len() == 1 { "key" } else { "keys" },
            missing.join(", ")
        )))
    }

    /// What is wrong with a model that has no body named `torso`.
    pub(crate) fn missing_torso(&self) -> String {
        format!(
            "the model has no body `{}` (the task file's `torso`)",
            self.torso
        )
    }

    /// Checks the task's qpos indices against a model with `nq` generalized coordinates (the
    /// same for either engine).
    ///
    /// # Errors
    /// What does not fit, as [`TaskFileError::Mismatch`]'s message.
    pub(crate) fn check_qpos_indices(&self, nq: usize) -> Result<(), String> {
        if self.obs_skip_qpos > nq {
            return Err(format!(
                "obs_skip_qpos is {} but the model has {nq} qpos",
                self.obs_skip_qpos
            ));
        }
        if let Some(rule) = &self.healthy {
            if let Some(&(i, ..)) = rule.qpos_ranges.iter().find(|r| r.0 >= nq) {
                return Err(format!(
                    "healthy.qpos_ranges names qpos[{i}] but the model has {nq} qpos"
                ));
            }
            if rule.state_from > nq {
                return Err(format!(
                    "healthy.state_from is {} but the model has {nq} qpos",
                    rule.state_from
                ));
            }
        }
        Ok(())
    }

    /// Reads and parses the task file at `path`.
    ///
    /// # Errors
    /// [`TaskFileError::Read`] or [`TaskFileError::Parse`].
    pub fn read(path: &Path) -> Result<Self, TaskFileError> {
        let text = std::fs::read_to_string(path).map_err(|error| TaskFileError::Read {
            path: path.to_owned(),
            error,
        })?;
        if text.trim_start().starts_with('<') {
            // XML: no TOML starts with `<`.
            return Err(TaskFileError::ModelNotTask {
                path: path.to_owned(),
                model: path
                    .file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
            });
        }
        Self::parse(&text, path)
    }
}
