//! Gymnasium-v5 locomotion tasks (Hopper, Walker2d, HalfCheetah, Swimmer, Ant, Humanoid) on
//! rapier3d: an MJCF robot loaded with `rapier3d-mjcf` as one multibody, driven by a
//! [`TaskFile`].
//!
//! Why MJCF files and not robots built in Rust: the loader turns an MJCF body tree into a
//! rapier multibody with the geoms' masses and inertias, the joints' damping, armature,
//! springs and limits, and the actuators' gears and control ranges, and it reports
//! MuJoCo's generalized-coordinate order (`qpos_dofs`). So one code path serves every
//! built-in task and any robot a user brings (`mjcf:PATH`), and the cross-check against
//! Gymnasium's own files is a comparison of two loads (see the tests). The project's model
//! files are `envs/models/*.xml`, written from the numbers in `reference/environments.md`.
//!
//! Semantics, per env step (Gymnasium's `MujocoEnv.step` with `frame_skip`):
//!
//! - the action is clipped to the actuators' control ranges; each hinge actuator applies
//!   `gear·ctrl` as an equal and opposite torque pair on the joint's two bodies, which rapier
//!   maps through Jᵀ to exactly that generalized force (environments.md §4.4 A);
//!   re-applied every physics step, because the joint axis moves with the parent;
//! - `frame_skip` physics steps of the model's timestep, each with the task's rapier
//!   substeps; Swimmer's inertia-box fluid forces are recomputed every physics step;
//! - `vx` is the finite difference of `qpos[0]` (or of the centre of mass) over the env dt;
//!   reward `forward·vx + healthy·[healthy] − ctrl·‖a‖² − contact cost`;
//! - terminated when the health rule fails; truncated after `max_episode_steps`;
//! - obs `qpos[skip..]` then `qvel` (optionally clipped), then Humanoid's `cinert`, `cvel`
//!   and `qfrc_actuator` if asked (`body_terms`), then the contact forces if asked.
//!
//! Ant's contact forces (`contact_forces = true`): MuJoCo's `cfrc_ext` of every body but the
//! world, 6 per body (torque, then force; world axes; torque about the robot's centre of
//! mass, MuJoCo's c-frame), clipped to ±1, from the contact impulses of the last physics
//! step divided by its dt. **Deviation:** rapier exposes each contact point's normal impulse
//! but not its friction impulse in world axes, so the friction part of the contact force is
//! left out; the normal part (what carries the robot's weight) is there.
//!
//! Generalized coordinates follow MuJoCo: a hinge's qpos is its angle plus its `ref`, a
//! slide's its displacement plus `ref`; a free root has position, quaternion (w, x, y, z),
//! the world-frame velocity of the body origin and the body-frame angular velocity.

mod body_terms;
mod compact;
mod fluid;
pub mod mujoco;
mod parent_filter;
mod task;

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rapier3d::prelude::*;
use rapier3d_mjcf::{MjcfDofKind, MjcfLoaderOptions, MjcfMultibodyOptions, MjcfRobot};
use sqt_common::EnvSpec;

use crate::physics::{Sets, ShownBody, World};
use crate::{check_action, BodyPose, BodyShape, Env, Step, StepError};
pub use task::{Fluid, Forward, Healthy, Noise, Physics, RewardWeights, TaskFile, TaskFileError};

/// One MuJoCo joint's slot in qpos/qvel.
#[derive(Clone, Copy, Debug)]
enum Slot {
    /// A free root: 7 qpos, 6 qvel.
    Free { body: RigidBodyHandle },
    /// A hinge or slide with its MuJoCo `ref`: coordinate `coord` and free DoF `dof` of
    /// its rapier joint (a 1-DoF joint's, or one of a merged planar root's three).
    Scalar {
        joint: MultibodyJointHandle,
        dof: usize,
        coord: usize,
        reference: f32,
    },
}

/// A joint limit that is switched on only while its coordinate is out of range.
///
/// rapier turns every enabled limit into a constraint row each substep, also inside the
/// range, where the row's impulse bounds are both zero and it does nothing but cost a
/// mass-matrix solve and its solver sweeps. It decides a row's bounds from the coordinate at
/// the start of the substep; with one substep per physics step that is the coordinate seen
/// here before the step, so the rows that can act are the same, and the others are not built.
#[derive(Clone, Copy, Debug)]
struct Limit {
    joint: MultibodyJointHandle,
    coord: usize,
    range: [f32; 2],
}

/// An MJCF body with colliders, as recordings show it.
#[derive(Clone, Debug)]
struct ShownMjcfBody {
    /// Its MJCF name (`body{id}` when unnamed).
    name: String,
    /// The rigid body that carries it (its parent's, when welded and merged).
    body: RigidBodyHandle,
    colliders: Vec<ColliderHandle>,
}

/// A hinge motor: `gear·ctrl` about the joint axis.
#[derive(Clone, Copy, Debug)]
struct Motor {
    parent: RigidBodyHandle,
    child: RigidBodyHandle,
    /// The hinge axis in the parent body's frame.
    local_axis: Vector,
    gear: f32,
}

/// A built-in task's embedded files.
struct Builtin {
    name: &'static str,
    task: &'static str,
    model: &'static str,
}

const BUILTINS: &[Builtin] = &[
    Builtin {
        name: "hopper",
        task: include_str!("../../models/hopper.toml"),
        model: include_str!("../../models/hopper.xml"),
    },
    Builtin {
        name: "walker2d",
        task: include_str!("../../models/walker2d.toml"),
        model: include_str!("../../models/walker2d.xml"),
    },
    Builtin {
        name: "half-cheetah",
        task: include_str!("../../models/half_cheetah.toml"),
        model: include_str!("../../models/half_cheetah.xml"),
    },
    Builtin {
        name: "ant",
        task: include_str!("../../models/ant.toml"),
        model: include_str!("../../models/ant.xml"),
    },
    Builtin {
        name: "swimmer",
        task: include_str!("../../models/swimmer.toml"),
        model: include_str!("../../models/swimmer.xml"),
    },
    Builtin {
        name: "humanoid",
        task: include_str!("../../models/humanoid.toml"),
        model: include_str!("../../models/humanoid.xml"),
    },
];

/// Names of the built-in locomotion tasks.
pub fn builtin_names() -> impl Iterator<Item = &'static str> {
    BUILTINS.iter().map(|b| b.name)
}

/// The built-in task `name`'s parsed task file and model text, or `None` if there is none.
///
/// # Panics
/// If the embedded task file does not parse (a test loads every one).
fn builtin_files(name: &str) -> Option<(TaskFile, &'static str)> {
    let b = BUILTINS.iter().find(|b| b.name == name)?;
    let path = PathBuf::from(format!("envs/models/{}.toml", b.name.replace('-', "_")));
    let task = TaskFile::parse(b.task, &path).expect("embedded task file parses");
    Some((task, b.model))
}

/// The reset noise of an episode drawn from `seed` alone: `nq` offsets of qpos and `nv`
/// velocities, by the task's rule (both backends draw the same numbers).
fn reset_noise(task: &TaskFile, nq: usize, nv: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = task.reset_qpos_noise;
    let dq: Vec<f32> = (0..nq)
        .map(|_| {
            if s > 0.0 {
                rng.random_range(-s..s)
            } else {
                0.0
            }
        })
        .collect();
    let s = task.reset_qvel_noise;
    let v: Vec<f32> = (0..nv)
        .map(|_| match task.reset_qvel_noise_kind {
            _ if s == 0.0 => 0.0,
            Noise::Uniform => rng.random_range(-s..s),
            Noise::Normal => s * rng.sample::<f32, _>(StandardNormal),
        })
        .collect();
    (dq, v)
}

/// A locomotion task on a rapier multibody loaded from MJCF.
pub struct Locomotion {
    spec: EnvSpec,
    task: TaskFile,
    world: World,
    slots: Vec<Slot>,
    nq: usize,
    nv: usize,
    motors: Vec<Motor>,
    /// Rapier physics steps per env step ([`Physics::frame_skip`], default the task's).
    physics_steps: usize,
    /// The joint limits switched per physics step (empty with several substeps).
    limits: Vec<Limit>,
    /// Every body of the robot with mass, and its mass (centre of mass, fluid).
    massive: Vec<(RigidBodyHandle, f32)>,
    /// Bodies whose forces and torques are written each physics step.
    driven: Vec<RigidBodyHandle>,
    fluid: Vec<fluid::FluidBody>,
    torso: RigidBodyHandle,
    /// Every MJCF body with colliders, for recordings.
    shown: Vec<ShownMjcfBody>,
    /// The colliders of every MJCF body but the world, in MuJoCo's body order (the rows of
    /// `cfrc_ext[1:]`).
    contact_bodies: Vec<Vec<ColliderHandle>>,
    /// `cfrc_ext[1:]` of the last physics step, clipped to ±`contact_force_clip`: per body
    /// torque then force.
    contact_forces: Vec<f32>,
    /// Humanoid's `cinert`, `cvel` and `qfrc_actuator` terms.
    body_terms: body_terms::BodyTerms,
    /// The clipped control of the last env step (zero after a reset, as MuJoCo's `ctrl`).
    ctrl: Vec<f32>,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    steps: u32,
    live: bool,
}

impl Locomotion {
    /// Builds the built-in task `name`, or `None` if there is none of that name.
    ///
    /// # Panics
    /// If an embedded model or task file is broken (a test loads every one).
    pub fn builtin(name: &str) -> Option<Self> {
        let (task, model) = builtin_files(name)?;
        Some(Self::from_mjcf_str(task, model, Path::new(".")).expect("embedded model loads"))
    }

    /// Builds the task of the task file at `path` (`--env mjcf:PATH`); its `model` is read
    /// relative to the task file's folder.
    ///
    /// # Errors
    /// [`TaskFileError`] if either file cannot be read or parsed, or they do not fit.
    pub fn from_task_file(path: &Path) -> Result<Self, TaskFileError> {
        let task = TaskFile::read(path)?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let model_path = dir.join(&task.model);
        let xml = std::fs::read_to_string(&model_path).map_err(|error| TaskFileError::Read {
            path: model_path.clone(),
            error,
        })?;
        Self::from_mjcf_str(task, &xml, dir).map_err(|e| match e {
            TaskFileError::Model { message, .. } => TaskFileError::Model {
                path: model_path,
                message,
            },
            e => e,
        })
    }

    /// Builds a task from a parsed task file and the MJCF text of its model.
    ///
    /// # Errors
    /// [`TaskFileError::Model`] if the MJCF does not load, [`TaskFileError::Mismatch`] if the
    /// task names a torso or qpos index the model lacks, or the model has an actuator other
    /// than a motor on a hinge.
    pub fn from_mjcf_str(
        task: TaskFile,
        xml: &str,
        base_dir: &Path,
    ) -> Result<Self, TaskFileError> {
        let mismatch = |message: String| TaskFileError::Mismatch {
            task: task.name.clone(),
            message,
        };
        let (mut robot, model) = MjcfRobot::from_str(xml, MjcfLoaderOptions::default(), base_dir)
            .map_err(|e| TaskFileError::Model {
            path: task.model.clone(),
            message: format!("{e:#}"),
        })?;
        apply_geom_margins(&mut robot, &model).map_err(mismatch)?;
        // Each collider carries its MJCF body's id, which merging welded bodies keeps: the
        // contact-force rows are per MJCF body, not per link.
        for b in &mut robot.bodies {
            for c in &mut b.colliders {
                c.user_data = b.mjcf_body_id as u128;
            }
        }
        let dof_axes = compact::dof_axes(&mut robot, task.physics.merge_planar_root);
        // Swimmer's fluid forces are per body, from its inertia box: a merged body would
        // change them.
        let body_masses = compact::merge_welded_bodies(
            &mut robot,
            task.physics.merge_welded_bodies && task.fluid.is_none(),
            &task.torso,
        );
        let model_timestep = model.option.timestep as f32;
        let timestep = task.physics.timestep.unwrap_or(model_timestep);
        let physics_steps = task.physics.frame_skip.unwrap_or(task.frame_skip);
        let (env_dt, model_env_dt) = (
            f64::from(timestep) * physics_steps as f64,
            f64::from(model_timestep) * task.frame_skip as f64,
        );
        if physics_steps == 0 || (env_dt - model_env_dt).abs() > 1e-6 * model_env_dt {
            return Err(mismatch(format!(
                "[physics] timestep {timestep} × frame_skip {physics_steps} = {env_dt:.6} s per env \
                 step, but the task's env step is {model_env_dt:.6} s (the model's timestep \
                 {model_timestep} × frame_skip {}): set [physics] frame_skip so that both agree",
                task.frame_skip
            )));
        }
        let torso_idx = *robot.body_name_to_idx.get(&task.torso).ok_or_else(|| {
            mismatch(format!(
                "the model has no body `{}` (the task file's `torso`)",
                task.torso
            ))
        })?;
        let gravity = robot.gravity;
        let qpos_dofs = robot.qpos_dofs.clone();
        let joints_meta: Vec<_> = robot.joints.iter().map(|j| (j.link1, j.link2)).collect();
        let actuators = robot.actuators.clone();
        let mjcf_body_ids: Vec<usize> = robot.bodies.iter().map(|b| b.mjcf_body_id).collect();
        let n_mjcf_bodies = body_masses.len();
        let mjcf_parents: Vec<usize> = (1..n_mjcf_bodies)
            .map(|id| model.bodies.get(id).and_then(|b| b.parent).unwrap_or(0))
            .collect();
        let mjcf_has_joints: Vec<bool> = (1..n_mjcf_bodies)
            .map(|id| {
                model
                    .bodies
                    .get(id)
                    .is_some_and(|b| !b.body.joints.is_empty())
            })
            .collect();
        let body_meta: Vec<_> = robot
            .bodies
            .iter()
            .map(|b| (b.is_intermediate, b.mass))
            .collect();

        let mut sets = Sets::new();
        let options = if task.physics.self_collisions {
            MjcfMultibodyOptions::empty()
        } else {
            MjcfMultibodyOptions::DISABLE_SELF_CONTACTS
        };
        let handles = robot.insert_using_multibody_joints(
            &mut sets.bodies,
            &mut sets.colliders,
            &mut sets.multibody_joints,
            &mut sets.impulse_joints,
            options,
        );
        // MuJoCo combines frictions by max; rapier's default is the average.
        for bh in handles.bodies.iter().flatten() {
            for c in &bh.colliders {
                sets.colliders[c.handle].set_friction_combine_rule(CoefficientCombineRule::Max);
            }
            sets.bodies[bh.body].enable_ccd(false);
        }
        if let Some((friction, margin)) = floor(&task, &model).map_err(mismatch)? {
            // A separate fixed body: a floor collider on the world body, which anchors the
            // root joints, would lose its contacts with the torso (environments.md §1.7).
            let floor = sets.bodies.insert(RigidBodyBuilder::fixed());
            sets.colliders.insert_with_parent(
                ColliderBuilder::cuboid(500.0, 500.0, 0.5)
                    .translation(Vector::new(0.0, 0.0, -0.5))
                    .collision_groups(InteractionGroups::all())
                    .friction(friction)
                    .friction_combine_rule(CoefficientCombineRule::Max)
                    .contact_skin(margin),
                floor,
                &mut sets.bodies,
            );
        }

        let body_handle = |i: usize| {
            handles
                .bodies
                .get(i)
                .and_then(|b| b.as_ref())
                .map(|b| b.body)
        };
        let mut slots = Vec::new();
        let (mut nq, mut nv) = (0, 0);
        for (dof, axis) in qpos_dofs.iter().zip(&dof_axes) {
            nq += dof.kind.qpos_width();
            nv += dof.kind.qvel_width();
            let slot = match dof.kind {
                MjcfDofKind::Free => Slot::Free {
                    body: body_handle(dof.body)
                        .ok_or_else(|| mismatch("the free root has no body".into()))?,
                },
                MjcfDofKind::Hinge | MjcfDofKind::Slide => {
                    let joint = dof
                        .joint
                        .and_then(|j| handles.joints.get(j))
                        .and_then(|j| j.joint)
                        .ok_or_else(|| mismatch("a joint of the model was dropped".into()))?;
                    Slot::Scalar {
                        joint,
                        dof: axis.dof,
                        coord: axis.coord,
                        reference: dof.reference,
                    }
                }
                MjcfDofKind::Ball => {
                    return Err(mismatch(
                        "ball joints are not supported; use three hinges".into(),
                    ))
                }
            };
            slots.push(slot);
        }

        let mut motors = Vec::new();
        let mut action_low = Vec::new();
        let mut action_high = Vec::new();
        for (i, a) in actuators.iter().enumerate() {
            let what = a.actuator.name.clone().unwrap_or_else(|| format!("#{i}"));
            let j = a.joint_index.ok_or_else(|| {
                mismatch(format!(
                    "actuator {what} does not drive a joint of the model"
                ))
            })?;
            let jh = handles.joints[j]
                .joint
                .ok_or_else(|| mismatch(format!("actuator {what}: its joint was dropped")))?;
            let (mb, link) = sets.multibody_joints.get(jh).expect("inserted joint");
            let data = &mb.link(link).expect("link of a live joint").joint().data;
            let hinge = data.locked_axes == JointAxesMask::LOCKED_REVOLUTE_AXES;
            let gainprm = a.actuator.gainprm.first().copied().unwrap_or(1.0);
            let is_motor = a.actuator.biasprm.iter().all(|b| *b == 0.0) && gainprm == 1.0;
            if !hinge || !is_motor {
                return Err(mismatch(format!(
                    "actuator {what}: only <motor> actuators on hinge joints are supported"
                )));
            }
            let (link1, link2) = joints_meta[j];
            motors.push(Motor {
                parent: body_handle(link1).expect("joint parent inserted"),
                child: body_handle(link2).expect("joint child inserted"),
                local_axis: data.local_frame1.rotation * Vector::X,
                gear: a.actuator.gear[0] as f32,
            });
            let range = a.actuator.ctrl_range.unwrap_or([-1.0, 1.0]);
            action_low.push(range[0] as f32);
            action_high.push(range[1] as f32);
        }

        // Colliders per MJCF body (the world's first), by their tag: a merged body's sit on
        // its parent's rigid body.
        let mut colliders_of = vec![Vec::new(); n_mjcf_bodies];
        for (bh, c) in handles
            .bodies
            .iter()
            .flatten()
            .flat_map(|bh| bh.colliders.iter().map(move |c| (bh.body, c.handle)))
        {
            colliders_of[sets.colliders[c].user_data as usize].push((bh, c));
        }
        let shown: Vec<ShownMjcfBody> = colliders_of
            .iter()
            .enumerate()
            .filter_map(|(id, cs)| {
                let &(body, _) = cs.first()?;
                let name = model.bodies.get(id).and_then(|b| b.body.name.clone());
                Some(ShownMjcfBody {
                    name: name.unwrap_or_else(|| format!("body{id}")),
                    body,
                    colliders: cs.iter().map(|&(_, c)| c).collect(),
                })
            })
            .collect();
        let mut contact_bodies: Vec<Vec<ColliderHandle>> = colliders_of[1..]
            .iter()
            .map(|cs| cs.iter().map(|&(_, c)| c).collect())
            .collect();
        if task.physics.self_collisions {
            parent_filter::apply(
                &mut sets.colliders,
                &contact_bodies,
                &mjcf_parents,
                &mjcf_has_joints,
            )
            .map_err(|parent_filter::TooManyBodies(n)| {
                mismatch(format!(
                    "self_collisions supports at most 32 bodies; the model has {n}"
                ))
            })?;
        }
        // The robot body that is MJCF body `id` itself (not a joint chain's spacer).
        let leaf_of =
            |id: usize| (0..body_meta.len()).find(|&i| mjcf_body_ids[i] == id && !body_meta[i].0);
        let mass_carriers: Vec<_> = body_masses[1..]
            .iter()
            .map(|m| {
                let m = (*m)?;
                Some((body_handle(leaf_of(m.carrier)?)?, m.mprops))
            })
            .collect();
        let dof_motors: Vec<Vec<(usize, f32)>> = qpos_dofs
            .iter()
            .filter(|d| d.kind != MjcfDofKind::Free)
            .map(|d| {
                actuators
                    .iter()
                    .enumerate()
                    .filter(|(_, a)| a.joint_index.is_some() && a.joint_index == d.joint)
                    .map(|(i, a)| (i, a.actuator.gear[0] as f32))
                    .collect()
            })
            .collect();
        if !task.contact_forces && task.reward.contact == 0.0 {
            contact_bodies.clear();
        }
        let mut massive = Vec::new();
        for (i, &(intermediate, mass)) in body_meta.iter().enumerate() {
            if let (false, Some(h)) = (intermediate, body_handle(i)) {
                if mass > 0.0 {
                    massive.push((h, mass));
                }
            }
        }
        let torso = body_handle(torso_idx).ok_or_else(|| mismatch("torso not inserted".into()))?;
        let mut driven: Vec<RigidBodyHandle> =
            motors.iter().flat_map(|m| [m.parent, m.child]).collect();

        // Mass properties now, forward kinematics so roots count their DoFs right.
        for (_, rb) in sets.bodies.iter_mut() {
            rb.recompute_mass_properties_from_colliders(&sets.colliders);
        }
        let mut mb_ids = Vec::new();
        for (h, _) in sets.bodies.iter() {
            if let Some(l) = sets.multibody_joints.rigid_body_link(h) {
                if !mb_ids.contains(&l.multibody) {
                    mb_ids.push(l.multibody);
                }
            }
        }
        for id in mb_ids {
            let mb = sets.multibody_joints.get_multibody_mut(id).expect("live");
            mb.forward_kinematics(&sets.bodies, true);
            mb.update_rigid_bodies(&mut sets.bodies, true);
        }
        // The loader leaves rapier's default angular damping of 0.1 on hinges declared with
        // damping 0 (environments.md §4.10); put MuJoCo's values back on every scalar DoF,
        // and the armature (a merged planar root's three DoFs have their own).
        for (slot, axis) in slots.iter().zip(&dof_axes) {
            if let Slot::Scalar { joint, dof, .. } = *slot {
                let (mb, link) = sets.multibody_joints.get_mut(joint).expect("live");
                let a = mb.link(link).expect("live").assembly_id() + dof;
                mb.damping_mut()[a] = axis.damping;
                mb.armature_mut()[a] = axis.armature;
            }
        }
        for slot in &slots {
            if let Slot::Scalar { joint, .. } = *slot {
                let (mb, link) = sets.multibody_joints.get_mut(joint).expect("live");
                let softness = &mut mb.link_mut(link).expect("live").joint.data.softness;
                if let Some(f) = task.physics.limit_natural_frequency {
                    softness.natural_frequency = f;
                }
                if let Some(z) = task.physics.limit_damping_ratio {
                    softness.damping_ratio = z;
                }
            }
        }
        for slot in &slots {
            if let Slot::Free { body } = *slot {
                let (mb, _) = multibody_of(&mut sets, body);
                for k in 0..6 {
                    mb.damping_mut()[k] = 0.0;
                }
            }
        }

        let mut limits = Vec::new();
        if task.physics.substeps == 1 {
            for slot in &slots {
                if let Slot::Scalar { joint, coord, .. } = *slot {
                    let (mb, link) = sets.multibody_joints.get(joint).expect("live");
                    let data = &mb.link(link).expect("live").joint().data;
                    if data.limit_axes.contains(axis_mask(coord)) {
                        let l = data.limits[coord];
                        limits.push(Limit {
                            joint,
                            coord,
                            range: [l.min, l.max],
                        });
                    }
                }
            }
        }

        let fluid = match &task.fluid {
            Some(_) => massive
                .iter()
                .map(|&(h, _)| fluid::FluidBody::new(h, &sets.bodies[h]))
                .collect(),
            None => Vec::new(),
        };
        if !fluid.is_empty() {
            driven.extend(fluid.iter().map(|f| f.body));
        }
        driven.sort_by_key(|h| h.0.into_raw_parts());
        driven.dedup();

        let mut params = IntegrationParameters {
            dt: timestep,
            num_solver_iterations: task.physics.substeps,
            ..IntegrationParameters::default()
        };
        // Robot-floor contacts use the static softness (the floor is a fixed body).
        if let Some(f) = task.physics.contact_natural_frequency {
            params.contact_softness.natural_frequency = f;
            params.static_contact_softness.natural_frequency = f;
        }
        if let Some(z) = task.physics.contact_damping_ratio {
            params.contact_softness.damping_ratio = z;
            params.static_contact_softness.damping_ratio = z;
        }
        task.check_qpos_indices(nq).map_err(mismatch)?;
        if motors.is_empty() {
            return Err(mismatch(format!(
                "the model {} has no actuators, so there is nothing to act on: add <motor> \
                 actuators on its hinge joints in an <actuator> section",
                task.model.display()
            )));
        }
        let body_terms =
            body_terms::BodyTerms::new(mass_carriers, dof_motors, &sets.multibody_joints);
        let per_body = 10 * usize::from(task.include_cinert) + 6 * usize::from(task.include_cvel);
        let obs_dim = nq - task.obs_skip_qpos
            + nv
            + per_body * body_terms.n_bodies()
            + usize::from(task.include_qfrc_actuator) * body_terms.n_dofs()
            + if task.contact_forces {
                6 * contact_bodies.len()
            } else {
                0
            };
        let spec = EnvSpec {
            name: task.name.clone(),
            obs_dim,
            act_dim: motors.len(),
            action_low,
            action_high,
            max_episode_steps: task.max_episode_steps,
            dt: timestep * physics_steps as f32,
            default_start_steps: task.start_steps,
        };
        let motors_len = motors.len();
        let world = World::new(sets, params, gravity);
        Ok(Self {
            spec,
            task,
            world,
            slots,
            nq,
            nv,
            motors,
            physics_steps,
            limits,
            massive,
            driven,
            fluid,
            torso,
            shown,
            contact_forces: vec![0.0; 6 * contact_bodies.len()],
            contact_bodies,
            body_terms,
            ctrl: vec![0.0; motors_len],
            qpos: vec![0.0; nq],
            qvel: vec![0.0; nv],
            steps: 0,
            live: false,
        })
    }

    /// The task file this env runs.
    pub fn task(&self) -> &TaskFile {
        &self.task
    }

    /// Generalized coordinates in MuJoCo's order.
    pub fn qpos(&self) -> &[f32] {
        &self.qpos
    }

    /// Generalized velocities in MuJoCo's order.
    pub fn qvel(&self) -> &[f32] {
        &self.qvel
    }

    /// Number of generalized velocities (MuJoCo's `nv`).
    pub fn nv(&self) -> usize {
        self.nv
    }

    /// Total mass of the robot (kg).
    pub fn total_mass(&self) -> f32 {
        self.massive.iter().map(|&(_, m)| m).sum()
    }

    /// The world z component of the torso's z axis: 1 upright, below 0 flipped (HalfCheetah's
    /// "lying on its back", |pitch| > 90°).
    pub fn torso_up_z(&self) -> f32 {
        (*self.world.sets.bodies[self.torso].rotation() * Vector::Z).z
    }

    /// Reads qpos and qvel from the multibody.
    fn read_state(&mut self) {
        let s = &self.world.sets;
        let (mut iq, mut iv) = (0, 0);
        for slot in &self.slots {
            match *slot {
                Slot::Free { body } => {
                    let rb = &s.bodies[body];
                    let (mb, link) = multibody_of_ref(s, body);
                    let a = mb.link(link).expect("live").assembly_id();
                    let v = mb.generalized_velocity();
                    let com_vel = Vector::new(v[a], v[a + 1], v[a + 2]);
                    let angvel = Vector::new(v[a + 3], v[a + 4], v[a + 5]);
                    let origin = rb.translation();
                    let rot = *rb.rotation();
                    let origin_vel = com_vel + angvel.cross(origin - rb.center_of_mass());
                    let local_angvel = rot.inverse() * angvel;
                    self.qpos[iq..iq + 7].copy_from_slice(&[
                        origin.x, origin.y, origin.z, rot.w, rot.x, rot.y, rot.z,
                    ]);
                    self.qvel[iv..iv + 3].copy_from_slice(&origin_vel.to_array());
                    self.qvel[iv + 3..iv + 6].copy_from_slice(&local_angvel.to_array());
                    iq += 7;
                    iv += 6;
                }
                Slot::Scalar {
                    joint,
                    dof,
                    coord,
                    reference,
                } => {
                    let (mb, link) = s.multibody_joints.get(joint).expect("live");
                    let l = mb.link(link).expect("live");
                    self.qpos[iq] = l.joint().coords()[coord] + reference;
                    self.qvel[iv] = mb.generalized_velocity()[l.assembly_id() + dof];
                    iq += 1;
                    iv += 1;
                }
            }
        }
    }

    /// Starts an episode from the post-construction state (MuJoCo's `qpos0`, zero velocity)
    /// moved by `dqpos` (added to qpos; a free root's quaternion is renormalized) with
    /// velocities `qvel`.
    ///
    /// # Panics
    /// If the lengths are not `nq` and `nv`.
    pub fn reset_to(&mut self, dqpos: &[f32], qvel: &[f32]) -> Vec<f32> {
        assert_eq!((dqpos.len(), qvel.len()), (self.nq, self.nv));
        self.world.restore();
        let sets = &mut self.world.sets;
        let (mut iq, mut iv) = (0, 0);
        let mut roots = Vec::new();
        for slot in &self.slots {
            match *slot {
                Slot::Free { body } => {
                    let rot = *sets.bodies[body].rotation();
                    let d = &dqpos[iq..iq + 7];
                    let q =
                        Rotation::from_xyzw(rot.x + d[4], rot.y + d[5], rot.z + d[6], rot.w + d[3])
                            .normalize();
                    let turn = (q * rot.inverse()).to_scaled_axis();
                    let (mb, link) = multibody_of(sets, body);
                    mb.link_mut(link)
                        .expect("live")
                        .joint
                        .apply_displacement(&[d[0], d[1], d[2], turn.x, turn.y, turn.z]);
                    roots.push((body, iv));
                    iq += 7;
                    iv += 6;
                }
                Slot::Scalar { joint, dof, .. } => {
                    let (mb, link) = sets.multibody_joints.get_mut(joint).expect("live");
                    let l = mb.link_mut(link).expect("live");
                    let a = l.assembly_id() + dof;
                    let mut disp = [0.0; 6];
                    disp[dof] = dqpos[iq];
                    l.joint.apply_displacement(&disp[..l.joint.ndofs()]);
                    mb.generalized_velocity_mut()[a] = qvel[iv];
                    iq += 1;
                    iv += 1;
                }
            }
        }
        let mut synced = Vec::new();
        for (h, _) in sets.bodies.iter() {
            if let Some(l) = sets.multibody_joints.rigid_body_link(h) {
                if !synced.contains(&l.multibody) {
                    synced.push(l.multibody);
                }
            }
        }
        for id in synced {
            let mb = sets.multibody_joints.get_multibody_mut(id).expect("live");
            // From the joint coordinates: reading the root pose from its body would undo the
            // free root's displacement.
            mb.forward_kinematics(&sets.bodies, false);
            mb.update_rigid_bodies(&mut sets.bodies, true);
        }
        // A free root's qvel is the body origin's world velocity and the body-frame angular
        // velocity; rapier's root DoFs are the centre of mass's velocity and the world-frame
        // angular velocity.
        for (body, iv) in roots {
            let rb = &sets.bodies[body];
            let rot = *rb.rotation();
            let offset = rb.center_of_mass() - rb.translation();
            let angvel = rot * Vector::from_slice(&qvel[iv + 3..iv + 6]);
            let com_vel = Vector::from_slice(&qvel[iv..iv + 3]) + angvel.cross(offset);
            let (mb, link) = multibody_of(sets, body);
            let a = mb.link(link).expect("live").assembly_id();
            let mut v = mb.generalized_velocity_mut();
            for k in 0..3 {
                v[a + k] = com_vel[k];
                v[a + 3 + k] = angvel[k];
            }
        }
        self.steps = 0;
        self.live = true;
        self.contact_forces.iter_mut().for_each(|f| *f = 0.0);
        self.ctrl.iter_mut().for_each(|c| *c = 0.0);
        self.read_state();
        self.observation()
    }

    fn observation(&self) -> Vec<f32> {
        let mut obs = Vec::with_capacity(self.spec.obs_dim);
        obs.extend_from_slice(&self.qpos[self.task.obs_skip_qpos..]);
        match self.task.obs_clip_qvel {
            Some(c) => obs.extend(self.qvel.iter().map(|v| v.clamp(-c, c))),
            None => obs.extend_from_slice(&self.qvel),
        }
        if self.task.include_cinert || self.task.include_cvel {
            let c = self.com();
            let s = &self.world.sets;
            if self.task.include_cinert {
                self.body_terms.cinert(&s.bodies, c, &mut obs);
            }
            if self.task.include_cvel {
                self.body_terms
                    .cvel(&s.bodies, &s.multibody_joints, c, &mut obs);
            }
        }
        if self.task.include_qfrc_actuator {
            self.body_terms.qfrc_actuator(&self.ctrl, &mut obs);
        }
        if self.task.contact_forces {
            obs.extend_from_slice(&self.contact_forces);
        }
        obs
    }

    /// The robot's centre of mass.
    fn com(&self) -> Vector {
        let (mut mx, mut m) = (Vector::ZERO, 0.0);
        for &(h, mass) in &self.massive {
            mx += mass * self.world.sets.bodies[h].center_of_mass();
            m += mass;
        }
        mx / m
    }

    /// MuJoCo's `cfrc_ext` of every body but the world, from the contact impulses of the last
    /// physics step, clipped to ±1: the contact force on the body, and its torque about the
    /// robot's centre of mass (MuJoCo's c-frame: world axes at the root's subtree centre of
    /// mass), torque first. Deviation: rapier reports per-point normal impulses only, so the
    /// friction part of the force is left out (see the module docs).
    fn update_contact_forces(&mut self) {
        if self.contact_bodies.is_empty() {
            return;
        }
        let c = self.com();
        let s = &self.world.sets;
        let dt = self.world.params.dt;
        for (i, colliders) in self.contact_bodies.iter().enumerate() {
            let (mut force, mut torque) = (Vector::ZERO, Vector::ZERO);
            for &ch in colliders {
                for pair in s.narrow_phase.contact_pairs_with(ch) {
                    // The normal points from collider 1 to collider 2: collider 2 is pushed
                    // along it, collider 1 against it.
                    let sign = if pair.collider1 == ch { -1.0 } else { 1.0 };
                    let pose1 = *s.colliders[pair.collider1].position();
                    for m in pair.solver_manifolds() {
                        for pt in &m.points {
                            if pt.data.impulse == 0.0 {
                                continue;
                            }
                            let f = m.data.normal * (sign * pt.data.impulse / dt);
                            let p = pose1 * pt.local_p1;
                            force += f;
                            torque += (p - c).cross(f);
                        }
                    }
                }
            }
            let clip = self.task.contact_force_clip;
            let row = &mut self.contact_forces[6 * i..6 * i + 6];
            for k in 0..3 {
                row[k] = torque[k].clamp(-clip, clip);
                row[3 + k] = force[k].clamp(-clip, clip);
            }
        }
    }

    /// The x that forward progress is measured on.
    fn forward_x(&self) -> f32 {
        match self.task.forward {
            Forward::Qpos0 => self.qpos[0],
            Forward::Com => self.com().x,
            Forward::Torso => self.world.sets.bodies[self.torso].translation().x,
        }
    }

    pub(crate) fn is_healthy(&self) -> bool {
        let Some(rule) = &self.task.healthy else {
            return true;
        };
        let finite = self.qpos.iter().chain(&self.qvel).all(|v| v.is_finite());
        let in_ranges = rule
            .qpos_ranges
            .iter()
            .all(|&(i, lo, hi)| lo < self.qpos[i] && self.qpos[i] < hi);
        let in_state = rule.state_abs_max.is_none_or(|m| {
            self.qpos[rule.state_from..]
                .iter()
                .chain(&self.qvel)
                .all(|v| v.abs() < m)
        });
        finite && in_ranges && in_state
    }

    /// Switches each of `limits` on while its coordinate is out of range, off inside it.
    fn arm_limits(&mut self) {
        let multibodies = &mut self.world.sets.multibody_joints;
        for l in &self.limits {
            let (mb, link) = multibodies.get_mut(l.joint).expect("live");
            let joint = &mut mb.link_mut(link).expect("live").joint;
            let q = joint.coords()[l.coord];
            let inside = l.range[0] <= q && q <= l.range[1];
            joint.data.limit_axes.set(axis_mask(l.coord), !inside);
        }
    }

    /// Writes this physics step's actuator torques and fluid forces.
    fn apply_forces(&mut self, ctrl: &[f32]) {
        let bodies = &mut self.world.sets.bodies;
        for &h in &self.driven {
            let rb = &mut bodies[h];
            rb.reset_torques(false);
            rb.reset_forces(false);
        }
        for (m, &c) in self.motors.iter().zip(ctrl) {
            let axis = *bodies[m.parent].rotation() * m.local_axis;
            let torque = axis * (m.gear * c);
            bodies[m.child].add_torque(torque, true);
            bodies[m.parent].add_torque(-torque, true);
        }
        if let Some(f) = &self.task.fluid {
            for fb in &self.fluid {
                fb.apply(&mut bodies[fb.body], f);
            }
        }
    }
}

/// The floor's friction and margin: the model's floor plane's (a `type="plane"` geom of the
/// world body, at z = 0), which rapier's loader makes no collider for; or, for a model
/// without one, the task file's `[physics] floor_friction` and `floor_margin`; `None`: no
/// floor. Both at once would be two sources for one floor, and are refused.
fn floor(
    task: &TaskFile,
    model: &rapier3d_mjcf::mjcf_rs::Model,
) -> Result<Option<(f32, f32)>, String> {
    use rapier3d_mjcf::mjcf_rs::body::GeomType;
    let plane = model
        .bodies
        .first()
        .and_then(|world| world.body.geoms.iter().find(|g| g.type_ == GeomType::Plane));
    let from_task = task.physics.floor_friction.is_some() || task.physics.floor_margin != 0.0;
    match plane {
        Some(_) if from_task => Err(
            "the model has a floor plane, whose friction and margin are the floor's: drop \
             floor_friction and floor_margin from the task file's [physics]"
                .into(),
        ),
        Some(p) if p.pose.translation.z != 0.0 => Err(format!(
            "the model's floor plane is at z = {}; rapier's floor lies at z = 0",
            p.pose.translation.z
        )),
        Some(p) => Ok(Some((p.friction[0] as f32, p.margin as f32))),
        None => Ok(task
            .physics
            .floor_friction
            .map(|f| (f, task.physics.floor_margin))),
    }
}

/// MuJoCo's geom `margin` as rapier's contact skin. In MuJoCo a contact acts from the
/// distance `margin` on, a pair's margin being the sum of its two geoms' (a resting Ant, every
/// margin 0.01, stands on its feet 0.02 m above the floor); rapier's contact skin is the same
/// (a pair's skins add, and bodies rest that far apart). rapier3d-mjcf drops margins below its
/// speculative distance, so they are put back here, each collider its geom's.
///
/// The loader makes one collider per geom that collides (not a visual-only geom, not a
/// plane), in the body's geom order.
fn apply_geom_margins(
    robot: &mut MjcfRobot,
    model: &rapier3d_mjcf::mjcf_rs::Model,
) -> Result<(), String> {
    use rapier3d_mjcf::mjcf_rs::body::GeomType;
    for body in &mut robot.bodies {
        if body.colliders.is_empty() {
            continue;
        }
        let Some(entry) = model.bodies.get(body.mjcf_body_id) else {
            continue;
        };
        let margins: Vec<f32> = entry
            .body
            .geoms
            .iter()
            .filter(|g| {
                (g.contype != 0 || g.conaffinity != 0)
                    && !matches!(g.type_, GeomType::Plane | GeomType::Sdf)
            })
            .map(|g| g.margin as f32)
            .collect();
        if margins.len() != body.colliders.len() {
            return Err(format!(
                "body `{}`: {} colliders for {} colliding geoms; cannot map the geoms' margins",
                body.name.as_deref().unwrap_or("?"),
                body.colliders.len(),
                margins.len()
            ));
        }
        for (c, m) in body.colliders.iter_mut().zip(margins) {
            c.set_contact_skin(m);
        }
    }
    Ok(())
}

/// The mask bit of spatial coordinate `coord` (0..3 linear, 3..6 angular).
fn axis_mask(coord: usize) -> JointAxesMask {
    JointAxesMask::from_bits_truncate(1 << coord)
}

fn multibody_of(sets: &mut Sets, body: RigidBodyHandle) -> (&mut Multibody, usize) {
    let l = *sets
        .multibody_joints
        .rigid_body_link(body)
        .expect("robot body is a multibody link");
    (
        sets.multibody_joints
            .get_multibody_mut(l.multibody)
            .expect("live"),
        l.id,
    )
}

fn multibody_of_ref(sets: &Sets, body: RigidBodyHandle) -> (&Multibody, usize) {
    let l = sets
        .multibody_joints
        .rigid_body_link(body)
        .expect("robot body is a multibody link");
    (
        sets.multibody_joints
            .get_multibody(l.multibody)
            .expect("live"),
        l.id,
    )
}

impl Env for Locomotion {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let (dq, v) = reset_noise(&self.task, self.nq, self.nv, seed);
        self.reset_to(&dq, &v)
    }

    fn body_poses(&self) -> Vec<BodyPose> {
        let shown: Vec<ShownBody<'_>> = self
            .shown
            .iter()
            .map(|b| ShownBody {
                name: &b.name,
                handle: b.body,
                // Only for a body whose colliders are all meshes: a marker at its frame.
                shape: BodyShape::Sphere { radius: 0.02 },
                colliders: Some(&b.colliders),
            })
            .collect();
        self.world.body_poses(&shown)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, StepError> {
        check_action(&self.spec, action)?;
        if !self.live {
            return Err(StepError::NeedsReset {
                env: self.spec.name.clone(),
            });
        }
        let ctrl: Vec<f32> = action
            .iter()
            .enumerate()
            .map(|(i, a)| a.clamp(self.spec.action_low[i], self.spec.action_high[i]))
            .collect();
        let x_before = self.forward_x();
        self.ctrl.copy_from_slice(&ctrl);
        for _ in 0..self.physics_steps {
            self.apply_forces(&ctrl);
            self.arm_limits();
            self.world.step();
        }
        self.read_state();
        self.update_contact_forces();
        let vx = (self.forward_x() - x_before) / self.spec.dt;
        let healthy = self.is_healthy();
        let w = &self.task.reward;
        let ctrl_cost = w.ctrl * ctrl.iter().map(|a| a * a).sum::<f32>();
        let mut contact_cost = w.contact * self.contact_forces.iter().map(|f| f * f).sum::<f32>();
        if let Some(max) = w.contact_cost_max {
            contact_cost = contact_cost.min(max);
        }
        let mut reward = w.forward * vx - ctrl_cost - contact_cost;
        if healthy {
            reward += w.healthy;
        }
        // A non-finite state ends the episode even for tasks without a health rule, and its
        // observation is zeroed, so a blown-up simulation never feeds NaN to a learner.
        let finite = self.qpos.iter().chain(&self.qvel).all(|v| v.is_finite());
        let terminated = !healthy || !finite;
        self.steps += 1;
        let truncated = self.steps >= self.spec.max_episode_steps;
        self.live = !(terminated || truncated);
        let mut obs = self.observation();
        if !obs.iter().all(|v| v.is_finite()) {
            obs.iter_mut().for_each(|v| {
                if !v.is_finite() {
                    *v = 0.0;
                }
            });
        }
        Ok(Step {
            obs,
            reward: if reward.is_finite() { reward } else { 0.0 },
            terminated,
            truncated,
        })
    }
}

#[cfg(test)]
mod humanoid_tests;
#[cfg(test)]
mod mujoco_tests;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod weld_tests;
