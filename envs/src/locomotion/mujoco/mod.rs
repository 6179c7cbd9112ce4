//! The locomotion tasks on MuJoCo itself (`--physics mujoco`): the same [`TaskFile`] and MJCF
//! model as the rapier backend, simulated by MuJoCo 3.17 through `mujoco-rs`.
//!
//! Each env step does what Gymnasium v5's `MujocoEnv` does, call for call, so that a task
//! file that describes a Gymnasium task gives that task's numbers (the parity tests pin
//! this against Gymnasium itself):
//!
//! - `data.ctrl = action` (clipped to the control ranges, which MuJoCo would do anyway),
//!   `frame_skip` × `mj_step`, then `mj_rnePostConstraint` for `cfrc_ext`;
//! - `vx` is the finite difference over `dt = timestep × frame_skip` of `qpos[0]`, of the
//!   torso's `xpos` (Ant) or of the mass-weighted `xipos` (Humanoid); MuJoCo computes `xpos`
//!   and `xipos` in the position stage at the start of `mj_step`, so after a step they lag
//!   `qpos` by one physics step, and Gymnasium reads them so;
//! - the control cost is taken on the action as given (Gymnasium's `np.square(action)`),
//!   the contact cost on `cfrc_ext` of every body, the world's row included, clipped;
//! - reset: `mj_resetData`, `qpos = qpos0 + noise`, `qvel = noise`, `mj_forward`
//!   (Gymnasium's `set_state`); the noise is drawn from the seed exactly as the rapier
//!   backend draws it;
//! - the observation's `cinert`, `cvel`, `qfrc_actuator` and `cfrc_ext` are MuJoCo's own.
//!
//! The task file's `[physics]` table holds rapier's stand-ins for MuJoCo's solver and is
//! ignored here; `[fluid]` sets the model's `<option density viscosity>`.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};

use mujoco_rs::wrappers::mj_model::{MjtGeomBase, MjtJoint, MjtObjBase};
use mujoco_rs::wrappers::{MjData, MjModel};
use sqt_common::EnvSpec;

use super::{builtin_files, reset_noise, Forward, TaskFile, TaskFileError};
use model::{action_bounds, obs_dim, with_fluid};

mod model;
use crate::{check_action, BodyPose, BodyShape, Env, Step, StepError};

/// A task-file number as the decimal it was written as (`0.1`, not `0.1f32`'s
/// 0.10000000149), so that a task file's weights and thresholds are Gymnasium's to the last
/// bit: f32's `Display` prints the shortest decimal that reads back as the same f32.
fn decimal(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

/// The task file's numbers in MuJoCo's precision ([`decimal`]).
#[derive(Clone, Debug)]
struct Numbers {
    forward: f64,
    healthy: f64,
    ctrl: f64,
    contact: f64,
    contact_cost_max: Option<f64>,
    contact_force_clip: f64,
    obs_clip_qvel: Option<f64>,
    qpos_ranges: Vec<(usize, f64, f64)>,
    state_abs_max: Option<f64>,
}

impl Numbers {
    fn of(task: &TaskFile) -> Self {
        let w = &task.reward;
        let rule = task.healthy.clone().unwrap_or_default();
        Self {
            forward: decimal(w.forward),
            healthy: decimal(w.healthy),
            ctrl: decimal(w.ctrl),
            contact: decimal(w.contact),
            contact_cost_max: w.contact_cost_max.map(decimal),
            contact_force_clip: decimal(task.contact_force_clip),
            obs_clip_qvel: task.obs_clip_qvel.map(decimal),
            qpos_ranges: rule
                .qpos_ranges
                .iter()
                .map(|&(i, lo, hi)| (i, decimal(lo), decimal(hi)))
                .collect(),
            state_abs_max: rule.state_abs_max.map(decimal),
        }
    }
}

/// A locomotion task simulated by MuJoCo.
pub struct MujocoLocomotion {
    spec: EnvSpec,
    task: TaskFile,
    numbers: Numbers,
    data: MjData<Arc<MjModel>>,
    /// `timestep × frame_skip`, in MuJoCo's precision (Gymnasium's `self.dt`).
    dt: f64,
    /// The torso's body id.
    torso: usize,
    /// Leading DoFs left out of the observed `qfrc_actuator`: a free root's 6.
    root_dofs: usize,
    /// Each body's mass over the total (the centre of mass).
    mass_share: Vec<f64>,
    /// Every geom shown in recordings.
    shown: Vec<ShownGeom>,
    steps: u32,
    live: bool,
}

impl MujocoLocomotion {
    /// Builds the built-in task `name` on MuJoCo, or `None` if there is none of that name.
    ///
    /// # Panics
    /// If an embedded model or task file is broken (a test loads every one).
    pub fn builtin(name: &str) -> Option<Self> {
        // Each built-in model is compiled once per process and shared by all its envs (a
        // vectorised actor builds several): MuJoCo's compiler is slower than a reset, and
        // prints its warnings (HalfCheetah's deprecated `settotalmass`) once.
        static COMPILED: OnceLock<Mutex<HashMap<String, Arc<MjModel>>>> = OnceLock::new();
        let (task, xml) = builtin_files(name)?;
        let mut compiled = COMPILED
            .get_or_init(Default::default)
            .lock()
            .expect("not poisoned");
        let model = match compiled.get(name) {
            Some(model) => Arc::clone(model),
            None => {
                let model = MjModel::from_xml_string(xml).expect("embedded model loads in MuJoCo");
                let model = Arc::new(with_fluid(&task, model).expect("embedded fluid fits"));
                compiled.insert(name.to_owned(), Arc::clone(&model));
                model
            }
        };
        Some(Self::new(task, model).expect("embedded task fits its model"))
    }

    /// Builds the task of the task file at `path` (`--env mjcf:PATH --physics mujoco`); its
    /// `model` is loaded by MuJoCo from the task file's folder, so its includes and meshes
    /// resolve as MuJoCo resolves them.
    ///
    /// # Errors
    /// [`TaskFileError`] if the task file cannot be read or parsed, MuJoCo cannot load the
    /// model, or they do not fit.
    pub fn from_task_file(path: &Path) -> Result<Self, TaskFileError> {
        let task = TaskFile::read(path)?;
        let model_path = path.parent().unwrap_or(Path::new(".")).join(&task.model);
        if !model_path.is_file() {
            return Err(TaskFileError::Read {
                path: model_path,
                error: std::io::Error::from(std::io::ErrorKind::NotFound),
            });
        }
        let model = MjModel::from_xml(&model_path).map_err(|e| TaskFileError::Model {
            path: model_path.clone(),
            message: format!("MuJoCo: {e}"),
        })?;
        let model = Arc::new(with_fluid(&task, model)?);
        Self::new(task, model)
    }

    /// Builds a task from a parsed task file and the MJCF text of its model (which must not
    /// include other files).
    ///
    /// # Errors
    /// [`TaskFileError::Model`] if MuJoCo cannot load the MJCF, [`TaskFileError::Mismatch`] if
    /// they do not fit.
    pub fn from_mjcf_str(task: TaskFile, xml: &str) -> Result<Self, TaskFileError> {
        let model = MjModel::from_xml_string(xml).map_err(|e| TaskFileError::Model {
            path: task.model.clone(),
            message: format!("MuJoCo: {e}"),
        })?;
        let model = Arc::new(with_fluid(&task, model)?);
        Self::new(task, model)
    }

    fn new(task: TaskFile, model: Arc<MjModel>) -> Result<Self, TaskFileError> {
        let mismatch = |message: String| TaskFileError::Mismatch {
            task: task.name.clone(),
            message,
        };
        let m = model.ffi();
        let (nq, nv, nu, nbody) = (
            m.nq as usize,
            m.nv as usize,
            m.nu as usize,
            m.nbody as usize,
        );
        let torso = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, &task.torso)
            .ok_or_else(|| mismatch(task.missing_torso()))?;
        task.check_qpos_indices(nq).map_err(mismatch)?;
        if nu == 0 {
            return Err(mismatch(
                "the model has no actuators, so there is nothing to act on".into(),
            ));
        }
        let (action_low, action_high) = action_bounds(&model);
        let root_dofs = match model.jnt_type().first() {
            Some(MjtJoint::mjJNT_FREE) => 6,
            _ => 0,
        };
        let obs_dim = obs_dim(&task, nq, nv, nbody - 1, root_dofs);
        let dt = m.opt.timestep * task.frame_skip as f64;
        let spec = EnvSpec {
            name: task.name.clone(),
            obs_dim,
            act_dim: nu,
            action_low,
            action_high,
            max_episode_steps: task.max_episode_steps,
            dt: dt as f32,
            default_start_steps: task.start_steps,
        };
        let total_mass: f64 = model.body_mass().iter().sum();
        let mass_share = model.body_mass().iter().map(|m| m / total_mass).collect();
        let shown = shown_geoms(&model);
        let data = MjData::new(model);
        Ok(Self {
            spec,
            numbers: Numbers::of(&task),
            task,
            data,
            dt,
            torso,
            root_dofs,
            mass_share,
            shown,
            steps: 0,
            live: false,
        })
    }

    /// The task file this env runs.
    pub fn task(&self) -> &TaskFile {
        &self.task
    }

    /// Generalized coordinates (MuJoCo's `qpos`).
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    /// Generalized velocities (MuJoCo's `qvel`).
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// The world z component of the torso's z axis (as the last physics step's kinematics
    /// left it): 1 upright, below 0 flipped.
    pub fn torso_up_z(&self) -> f64 {
        self.data.xmat()[self.torso][8]
    }

    /// The model's `qpos0` (the initial pose that reset noise is added to).
    pub fn qpos0(&self) -> Vec<f64> {
        self.data.model().qpos0().to_vec()
    }

    /// Starts an episode in exactly this state (Gymnasium's `reset` followed by
    /// `set_state(qpos, qvel)`) and returns its observation.
    ///
    /// # Panics
    /// If the lengths are not the model's `nq` and `nv`.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Vec<f32> {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.steps = 0;
        self.live = true;
        self.observation()
    }

    fn observation(&self) -> Vec<f32> {
        let d = &self.data;
        let t = &self.task;
        let mut obs = Vec::with_capacity(self.spec.obs_dim);
        obs.extend(d.qpos()[t.obs_skip_qpos..].iter().map(|&q| q as f32));
        match self.numbers.obs_clip_qvel {
            Some(c) => obs.extend(d.qvel().iter().map(|v| v.clamp(-c, c) as f32)),
            None => obs.extend(d.qvel().iter().map(|&v| v as f32)),
        }
        if t.include_cinert {
            obs.extend(d.cinert()[1..].iter().flatten().map(|&v| v as f32));
        }
        if t.include_cvel {
            obs.extend(d.cvel()[1..].iter().flatten().map(|&v| v as f32));
        }
        if t.include_qfrc_actuator {
            obs.extend(
                d.qfrc_actuator()[self.root_dofs..]
                    .iter()
                    .map(|&v| v as f32),
            );
        }
        if t.contact_forces {
            let clip = self.numbers.contact_force_clip;
            obs.extend(
                d.cfrc_ext()[1..]
                    .iter()
                    .flatten()
                    .map(|f| f.clamp(-clip, clip) as f32),
            );
        }
        obs
    }

    /// The x that forward progress is measured on.
    fn forward_x(&self) -> f64 {
        match self.task.forward {
            Forward::Qpos0 => self.data.qpos()[0],
            Forward::Torso => self.data.xpos()[self.torso][0],
            Forward::Com => self
                .data
                .xipos()
                .iter()
                .zip(&self.mass_share)
                .map(|(x, share)| share * x[0])
                .sum(),
        }
    }

    /// The task's health rule on the current state, and whether the state is finite.
    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let Some(rule) = &self.task.healthy else {
            return true;
        };
        let finite = qpos.iter().chain(qvel).all(|v| v.is_finite());
        let n = &self.numbers;
        let in_ranges = n
            .qpos_ranges
            .iter()
            .all(|&(i, lo, hi)| lo < qpos[i] && qpos[i] < hi);
        let in_state = n.state_abs_max.is_none_or(|m| {
            qpos[rule.state_from..]
                .iter()
                .chain(qvel)
                .all(|v| v.abs() < m)
        });
        finite && in_ranges && in_state
    }

    /// The contact cost: the weight times the squared clipped `cfrc_ext` of every body (the
    /// world's row too, as Gymnasium sums it), capped.
    fn contact_cost(&self) -> f64 {
        let n = &self.numbers;
        if n.contact == 0.0 {
            return 0.0;
        }
        let clip = n.contact_force_clip;
        let squares: f64 = self
            .data
            .cfrc_ext()
            .iter()
            .flatten()
            .map(|f| f.clamp(-clip, clip).powi(2))
            .sum();
        let cost = n.contact * squares;
        n.contact_cost_max.map_or(cost, |max| cost.min(max))
    }
}

/// A geom as recordings show it.
struct ShownGeom {
    geom: usize,
    /// Its body's name (`body{id}` when unnamed), with `/k` for the body's k-th geom after
    /// the first, as the rapier backend names colliders.
    name: String,
    shape: BodyShape,
    /// From the geom frame to the shape's frame: a cylinder's axis is z in MuJoCo, y in a
    /// [`BodyShape::Cylinder`].
    turn: [f64; 4],
}

/// The geoms of every body but the world, with the shapes recordings can draw (MuJoCo's
/// capsules and cylinders lie along the geom's z axis).
fn shown_geoms(model: &MjModel) -> Vec<ShownGeom> {
    let mut shown = Vec::new();
    let mut per_body = vec![0usize; model.ffi().nbody as usize];
    for (g, (&body, (kind, size))) in model
        .geom_bodyid()
        .iter()
        .zip(model.geom_type().iter().zip(model.geom_size()))
        .enumerate()
    {
        let body = body as usize;
        if body == 0 {
            continue;
        }
        let [s0, s1, s2] = size.map(|s| s as f32);
        let mut turn = [1.0, 0.0, 0.0, 0.0];
        let shape = match *kind {
            MjtGeomBase::mjGEOM_SPHERE => BodyShape::Sphere { radius: s0 },
            MjtGeomBase::mjGEOM_ELLIPSOID => BodyShape::Sphere {
                radius: s0.max(s1).max(s2),
            },
            MjtGeomBase::mjGEOM_CAPSULE => BodyShape::Capsule {
                a: [0.0, 0.0, -s1],
                b: [0.0, 0.0, s1],
                radius: s0,
            },
            MjtGeomBase::mjGEOM_BOX => BodyShape::Box {
                half_extents: [s0, s1, s2],
            },
            MjtGeomBase::mjGEOM_CYLINDER => {
                // A quarter turn about x takes the shape's y axis onto the geom's z.
                let h = std::f64::consts::FRAC_1_SQRT_2;
                turn = [h, h, 0.0, 0.0];
                BodyShape::Cylinder {
                    half_height: s1,
                    radius: s0,
                }
            }
            _ => continue,
        };
        let base = model
            .id_to_name(MjtObjBase::mjOBJ_BODY, body)
            .map_or_else(|| format!("body{body}"), str::to_owned);
        let name = match per_body[body] {
            0 => base,
            k => format!("{base}/{k}"),
        };
        per_body[body] += 1;
        shown.push(ShownGeom {
            geom: g,
            name,
            shape,
            turn,
        });
    }
    shown
}

impl Env for MujocoLocomotion {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let (nq, nv) = (self.data.qpos().len(), self.data.qvel().len());
        let (dq, v) = reset_noise(&self.task, nq, nv, seed);
        let qpos: Vec<f64> = self
            .data
            .model()
            .qpos0()
            .iter()
            .zip(&dq)
            .map(|(q, d)| q + f64::from(*d))
            .collect();
        let qvel: Vec<f64> = v.iter().map(|&v| f64::from(v)).collect();
        self.set_state(&qpos, &qvel)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, StepError> {
        check_action(&self.spec, action)?;
        if !self.live {
            return Err(StepError::NeedsReset {
                env: self.spec.name.clone(),
            });
        }
        for (i, (c, &a)) in self.data.ctrl_mut().iter_mut().zip(action).enumerate() {
            *c = f64::from(a.clamp(self.spec.action_low[i], self.spec.action_high[i]));
        }
        let x_before = self.forward_x();
        for _ in 0..self.task.frame_skip {
            self.data.step();
        }
        self.data.rne_post_constraint();
        let vx = (self.forward_x() - x_before) / self.dt;
        let healthy = self.is_healthy();
        let n = &self.numbers;
        let ctrl_cost = n.ctrl * action.iter().map(|&a| f64::from(a).powi(2)).sum::<f64>();
        let mut reward = n.forward * vx - ctrl_cost - self.contact_cost();
        if healthy {
            reward += n.healthy;
        }
        // As on rapier: a non-finite state ends the episode even without a health rule, and
        // its observation is zeroed, so a blown-up simulation never feeds NaN to a learner.
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let finite = qpos.iter().chain(qvel).all(|v| v.is_finite());
        let terminated = !healthy || !finite;
        self.steps += 1;
        let truncated = self.steps >= self.spec.max_episode_steps;
        self.live = !(terminated || truncated);
        let mut obs = self.observation();
        obs.iter_mut()
            .filter(|v| !v.is_finite())
            .for_each(|v| *v = 0.0);
        Ok(Step {
            obs,
            reward: if reward.is_finite() {
                reward as f32
            } else {
                0.0
            },
            terminated,
            truncated,
        })
    }

    fn body_poses(&self) -> Vec<BodyPose> {
        let (xpos, xquat) = (self.data.xpos(), self.data.xquat());
        let model = self.data.model();
        let (geom_pos, geom_quat, geom_body) =
            (model.geom_pos(), model.geom_quat(), model.geom_bodyid());
        self.shown
            .iter()
            .map(|s| {
                let b = geom_body[s.geom] as usize;
                let q = quat_mul(quat_mul(xquat[b], geom_quat[s.geom]), s.turn);
                let p = add(xpos[b], rotate(xquat[b], geom_pos[s.geom]));
                BodyPose {
                    name: s.name.clone(),
                    position: p.map(|v| v as f32),
                    // MuJoCo's (w, x, y, z) as (x, y, z, w).
                    orientation: [q[1], q[2], q[3], q[0]].map(|v| v as f32),
                    shape: s.shape.clone(),
                }
            })
            .collect()
    }
}

/// Hamilton product of two (w, x, y, z) quaternions.
fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// `v` rotated by the unit (w, x, y, z) quaternion `q`.
fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let p = quat_mul(
        quat_mul(q, [0.0, v[0], v[1], v[2]]),
        [q[0], -q[1], -q[2], -q[3]],
    );
    [p[1], p[2], p[3]]
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
