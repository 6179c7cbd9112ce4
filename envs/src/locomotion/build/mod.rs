//! Building a rapier [`Locomotion`] from a task file and its MJCF model, in the stages that
//! [`Locomotion::from_mjcf_str`] runs one after the other:
//!
//! 1. the robot parsed (`model`), each collider given its geom's margin and tagged with its
//!    MJCF body (`colliders`), planar roots and welded bodies merged ([`compact`]);
//! 2. the physics step checked against the task's env step (`integration`);
//! 3. the robot inserted into rapier as one multibody (`model`), then the floor (`floor`);
//! 4. read off the inserted robot: the state indices (`joints`), the motors (`actuators`),
//!    the colliders per MJCF body (`colliders`) and the bodies with mass (`bodies`);
//! 5. MuJoCo's joint damping, armature and limit softness and the switched limits (`joints`),
//!    the fluid bodies (`bodies`) and rapier's integration parameters (`integration`);
//! 6. the observation's layout and the env's spec (here).

mod actuators;
mod bodies;
mod colliders;
mod floor;
mod integration;
mod joints;
mod model;

use std::path::Path;

use rapier3d_mjcf::mjcf_rs::Model;
use rapier3d_mjcf::MjcfRobot;
use sqt_common::EnvSpec;

use super::body_terms::BodyTerms;
use super::compact::{BodyMass, DofAxis};
use super::{builtin_files, compact, Locomotion, TaskFile, TaskFileError};
use crate::physics::{Sets, World};
use actuators::Actuation;
use integration::Timing;
use joints::StateIndex;
use model::{Handles, RobotFacts};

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
        let mismatch = |message: String| task_mismatch(&task, message);
        let Compacted {
            robot,
            model,
            dof_axes,
            body_masses,
        } = Compacted::new(&task, xml, base_dir)?;
        let timing = Timing::new(&task, &model).map_err(mismatch)?;
        let torso_idx = *robot
            .body_name_to_idx
            .get(&task.torso)
            .ok_or_else(|| mismatch(task.missing_torso()))?;
        let facts = RobotFacts::new(&robot, &model, body_masses.len());

        let (mut sets, handles) = into_sets(robot, &task, &model).map_err(mismatch)?;

        // What the env reads of the inserted robot.
        let state = StateIndex::new(&facts.qpos_dofs, &dof_axes, &handles).map_err(mismatch)?;
        let actuation = Actuation::new(&facts, &handles, &sets).map_err(mismatch)?;
        let (shown, mut contact_bodies) =
            colliders::by_mjcf_body(&handles, &sets, &model, body_masses.len());
        if task.physics.self_collisions {
            colliders::filter_parents(&mut sets, &contact_bodies, &facts).map_err(mismatch)?;
        }
        let mass_carriers = bodies::mass_carriers(&body_masses, &facts, &handles);
        let dof_motors = actuators::dof_motors(&facts);
        if !task.contact_forces && task.reward.contact == 0.0 {
            contact_bodies.clear();
        }
        let massive = bodies::massive(&facts, &handles);
        let torso = model::body_handle(&handles, torso_idx)
            .ok_or_else(|| mismatch("torso not inserted".into()))?;

        let limits = joints::prepare(&mut sets, &state.slots, &dof_axes, &task.physics);
        let fluid = bodies::fluid_bodies(&task, &massive, &sets);
        let driven = bodies::driven(&actuation.motors, &fluid);
        let params = integration::parameters(timing.timestep, &task.physics);

        // The checks that need the whole model, then the observation layout.
        check_whole_model(&task, state.nq, actuation.motors.len()).map_err(mismatch)?;
        let body_terms = BodyTerms::new(mass_carriers, dof_motors, &sets.multibody_joints);
        let spec = spec(
            &task,
            &state,
            &body_terms,
            contact_bodies.len(),
            timing,
            &actuation,
        );
        let world = World::new(sets, params, facts.gravity);
        Ok(Self {
            spec,
            world,
            nq: state.nq,
            nv: state.nv,
            slots: state.slots,
            physics_steps: timing.physics_steps,
            limits,
            massive,
            driven,
            fluid,
            torso,
            shown,
            contact_forces: vec![0.0; 6 * contact_bodies.len()],
            contact_bodies,
            body_terms,
            ctrl: vec![0.0; actuation.motors.len()],
            motors: actuation.motors,
            qpos: vec![0.0; state.nq],
            qvel: vec![0.0; state.nv],
            steps: 0,
            live: false,
            task,
        })
    }
}

/// Rapier's sets with the robot as one multibody, then the floor (if the model has one).
fn into_sets(robot: MjcfRobot, task: &TaskFile, mjcf: &Model) -> Result<(Sets, Handles), String> {
    let mut sets = Sets::new();
    let handles = model::insert(robot, &mut sets, task.physics.self_collisions);
    if let Some((friction, margin)) = floor::properties(task, mjcf)? {
        floor::insert(&mut sets, friction, margin);
    }
    Ok((sets, handles))
}

/// The checks that need the whole model: the task's qpos indices within its `nq`, and at
/// least one of its `motors`.
fn check_whole_model(task: &TaskFile, nq: usize, motors: usize) -> Result<(), String> {
    task.check_qpos_indices(nq)?;
    if motors == 0 {
        return Err(format!(
            "the model {} has no actuators, so there is nothing to act on: add <motor> \
             actuators on its hinge joints in an <actuator> section",
            task.model.display()
        ));
    }
    Ok(())
}

/// The robot as it goes into rapier, and what compacting it left to know.
struct Compacted {
    robot: MjcfRobot,
    model: Model,
    /// Per entry of the robot's `qpos_dofs`, where its DoF lives.
    dof_axes: Vec<DofAxis>,
    /// Per MJCF body, where its mass is.
    body_masses: Vec<Option<BodyMass>>,
}

impl Compacted {
    /// The task's robot parsed, each collider with its geom's margin and tagged with its MJCF
    /// body, planar roots and welded bodies merged where the task allows ([`compact`]).
    fn new(task: &TaskFile, xml: &str, base_dir: &Path) -> Result<Self, TaskFileError> {
        let (mut robot, model) = model::parse(task, xml, base_dir)?;
        colliders::apply_geom_margins(&mut robot, &model).map_err(|m| task_mismatch(task, m))?;
        colliders::tag_mjcf_bodies(&mut robot);
        let dof_axes = compact::dof_axes(&mut robot, task.physics.merge_planar_root);
        // Swimmer's fluid forces are per body, from its inertia box: a merged body would
        // change them.
        let body_masses = compact::merge_welded_bodies(
            &mut robot,
            task.physics.merge_welded_bodies && task.fluid.is_none(),
            &task.torso,
        );
        Ok(Self {
            robot,
            model,
            dof_axes,
            body_masses,
        })
    }
}

/// The error of a task file that does not fit its model.
fn task_mismatch(task: &TaskFile, message: String) -> TaskFileError {
    TaskFileError::Mismatch {
        task: task.name.clone(),
        message,
    }
}

/// The env's spec: the observation's length from the task's terms (qpos but the skipped, qvel,
/// Humanoid's body terms, the contact forces of `n_contact_bodies`), one action per motor.
fn spec(
    task: &TaskFile,
    state: &StateIndex,
    body_terms: &BodyTerms,
    n_contact_bodies: usize,
    timing: Timing,
    actuation: &Actuation,
) -> EnvSpec {
    let per_body = 10 * usize::from(task.include_cinert) + 6 * usize::from(task.include_cvel);
    let obs_dim = state.nq - task.obs_skip_qpos
        + state.nv
        + per_body * body_terms.n_bodies()
        + usize::from(task.include_qfrc_actuator) * body_terms.n_dofs()
        + if task.contact_forces {
            6 * n_contact_bodies
        } else {
            0
        };
    EnvSpec {
        name: task.name.clone(),
        obs_dim,
        act_dim: actuation.motors.len(),
        action_low: actuation.action_low.clone(),
        action_high: actuation.action_high.clone(),
        max_episode_steps: task.max_episode_steps,
        dt: timing.timestep * timing.physics_steps as f32,
        default_start_steps: task.start_steps,
    }
}
