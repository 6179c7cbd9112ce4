//! What MuJoCo's model gives the env's spec: the task's fluid in the model's options, the
//! actuators' bounds, and the observation's width.

use mujoco_rs::wrappers::MjModel;

use super::decimal;
use crate::locomotion::{TaskFile, TaskFileError};

/// The model with the task file's `[fluid]` as its `<option density viscosity>`.
///
/// # Errors
/// [`TaskFileError::Mismatch`] if the model's own `<option>` sets other values.
pub(super) fn with_fluid(task: &TaskFile, mut model: MjModel) -> Result<MjModel, TaskFileError> {
    let Some(fluid) = &task.fluid else {
        return Ok(model);
    };
    // SAFETY: plain option fields, written before any data exists for the model.
    let opt = unsafe { &mut model.ffi_mut().opt };
    let (density, viscosity) = (decimal(fluid.density), decimal(fluid.viscosity));
    let unset = opt.density == 0.0 && opt.viscosity == 0.0;
    if !unset && (opt.density, opt.viscosity) != (density, viscosity) {
        return Err(TaskFileError::Mismatch {
            task: task.name.clone(),
            message: format!(
                "[fluid] says density {density}, viscosity {viscosity}, but the model's \
                 <option> says {}, {}: make them agree, or drop one",
                opt.density, opt.viscosity
            ),
        });
    }
    opt.density = density;
    opt.viscosity = viscosity;
    Ok(model)
}

/// The action bounds of `model`'s actuators: a limited control's range, else the rapier
/// backend's default of [-1, 1], within which the policy acts.
pub(super) fn action_bounds(model: &MjModel) -> (Vec<f32>, Vec<f32>) {
    let (mut low, mut high) = (Vec::new(), Vec::new());
    for (range, &limited) in model
        .actuator_ctrlrange()
        .iter()
        .zip(model.actuator_ctrllimited())
    {
        // MuJoCo clamps only limited controls; an unlimited one gets the rapier
        // backend's default bounds, within which the policy acts.
        let limited = limited && range[0] < range[1];
        let [lo, hi] = if limited { *range } else { [-1.0, 1.0] };
        low.push(lo as f32);
        high.push(hi as f32);
    }
    (low, high)
}

/// The observation's width: qpos without its first `obs_skip_qpos`, qvel, and what the task
/// adds per body term (the bodies but the world) and per actuated DoF.
pub(super) fn obs_dim(
    task: &TaskFile,
    nq: usize,
    nv: usize,
    body_terms: usize,
    root_dofs: usize,
) -> usize {
    nq - task.obs_skip_qpos
        + nv
        + if task.include_cinert {
            10 * body_terms
        } else {
            0
        }
        + if task.include_cvel { 6 * body_terms } else { 0 }
        + if task.include_qfrc_actuator {
            nv - root_dofs
        } else {
            0
        }
        + if task.contact_forces {
            6 * body_terms
        } else {
            0
        }
}
