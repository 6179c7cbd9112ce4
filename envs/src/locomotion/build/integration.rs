//! The physics step: its timestep and count per env step, checked against the task's env
//! step, and rapier's integration parameters with the task's solver and contact settings.

use rapier3d::prelude::*;
use rapier3d_mjcf::mjcf_rs::Model;

use crate::locomotion::{Physics, TaskFile};

/// The physics step's length and how many make an env step.
#[derive(Clone, Copy, Debug)]
pub(super) struct Timing {
    /// The physics timestep ([`Physics::timestep`], default the model's).
    pub timestep: f32,
    /// Physics steps per env step ([`Physics::frame_skip`], default the task's).
    pub physics_steps: usize,
}

impl Timing {
    /// The task's physics step on `model`.
    ///
    /// # Errors
    /// The mismatch message if no physics step is taken, or the env step they make is not
    /// the task's (the model's timestep × the task's `frame_skip`).
    pub fn new(task: &TaskFile, model: &Model) -> Result<Self, String> {
        let model_timestep = model.option.timestep as f32;
        let timestep = task.physics.timestep.unwrap_or(model_timestep);
        let physics_steps = task.physics.frame_skip.unwrap_or(task.frame_skip);
        let (env_dt, model_env_dt) = (
            f64::from(timestep) * physics_steps as f64,
            f64::from(model_timestep) * task.frame_skip as f64,
        );
        if physics_steps == 0 || (env_dt - model_env_dt).abs() > 1e-6 * model_env_dt {
            return Err(format!(
                "[physics] timestep {timestep} × frame_skip {physics_steps} = {env_dt:.6} s per env \
                 step, but the task's env step is {model_env_dt:.6} s (the model's timestep \
                 {model_timestep} × frame_skip {}): set [physics] frame_skip so that both agree",
                task.frame_skip
            ));
        }
        Ok(Self {
            timestep,
            physics_steps,
        })
    }
}

/// rapier's parameters for a physics step of `timestep`: the task's substeps as solver
/// iterations, and its contact softness if it sets one.
pub(super) fn parameters(timestep: f32, physics: &Physics) -> IntegrationParameters {
    let mut params = IntegrationParameters {
        dt: timestep,
        num_solver_iterations: physics.substeps,
        ..IntegrationParameters::default()
    };
    // Robot-floor contacts use the static softness (the floor is a fixed body).
    if let Some(f) = physics.contact_natural_frequency {
        params.contact_softness.natural_frequency = f;
        params.static_contact_softness.natural_frequency = f;
    }
    if let Some(z) = physics.contact_damping_ratio {
        params.contact_softness.damping_ratio = z;
        params.static_contact_softness.damping_ratio = z;
    }
    params
}
