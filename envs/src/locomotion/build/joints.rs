//! The joints: MuJoCo's generalized coordinates as slots in the multibody's joints (the state
//! indices), the bodies' mass properties and poses once inserted, MuJoCo's per-DoF damping,
//! armature and limit softness, and the limits that are switched per physics step.

use rapier3d_mjcf::{MjcfDofKind, MjcfQposDof};

use super::model::{body_handle, Handles};
use crate::locomotion::compact::DofAxis;
use crate::locomotion::rapier_env::{axis_mask, multibody_of, Limit, Slot};
use crate::locomotion::Physics;
use crate::physics::Sets;

/// The robot's state layout: a slot per MuJoCo joint, and the widths of qpos and qvel.
pub(super) struct StateIndex {
    pub slots: Vec<Slot>,
    pub nq: usize,
    pub nv: usize,
}

impl StateIndex {
    /// The slot of each of `qpos_dofs`, where `dof_axes` says its DoF lives.
    ///
    /// # Errors
    /// The mismatch message if a root or joint went missing in the insertion, or the model
    /// has a ball joint.
    pub fn new(
        qpos_dofs: &[MjcfQposDof],
        dof_axes: &[DofAxis],
        handles: &Handles,
    ) -> Result<Self, String> {
        let mut slots = Vec::new();
        let (mut nq, mut nv) = (0, 0);
        for (dof, axis) in qpos_dofs.iter().zip(dof_axes) {
            nq += dof.kind.qpos_width();
            nv += dof.kind.qvel_width();
            let slot = match dof.kind {
                MjcfDofKind::Free => Slot::Free {
                    body: body_handle(handles, dof.body)
                        .ok_or_else(|| "the free root has no body".to_string())?,
                },
                MjcfDofKind::Hinge | MjcfDofKind::Slide => {
                    let joint = dof
                        .joint
                        .and_then(|j| handles.joints.get(j))
                        .and_then(|j| j.joint)
                        .ok_or_else(|| "a joint of the model was dropped".to_string())?;
                    Slot::Scalar {
                        joint,
                        dof: axis.dof,
                        coord: axis.coord,
                        reference: dof.reference,
                    }
                }
                MjcfDofKind::Ball => {
                    return Err("ball joints are not supported; use three hinges".into())
                }
            };
            slots.push(slot);
        }
        Ok(Self { slots, nq, nv })
    }
}

/// The joints' dynamics, on the settled bodies ([`settle`], then [`set_dynamics`]); returns
/// the limits to switch per physics step ([`switched_limits`]; none with more than one
/// substep).
pub(super) fn prepare(
    sets: &mut Sets,
    slots: &[Slot],
    dof_axes: &[DofAxis],
    physics: &Physics,
) -> Vec<Limit> {
    settle(sets);
    set_dynamics(sets, slots, dof_axes, physics);
    if physics.substeps == 1 {
        switched_limits(sets, slots)
    } else {
        Vec::new()
    }
}

/// Mass properties from the colliders, then forward kinematics, so that the roots count
/// their DoFs right.
fn settle(sets: &mut Sets) {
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
}

/// MuJoCo's damping and armature on every scalar DoF, the task's limit softness on every
/// scalar joint, and no damping on a free root's DoFs.
fn set_dynamics(sets: &mut Sets, slots: &[Slot], dof_axes: &[DofAxis], physics: &Physics) {
    // The loader leaves rapier's default angular damping of 0.1 on hinges declared with
    // damping 0 (MuJoCo's is 0); put MuJoCo's values back on every scalar DoF,
    // and the armature (a merged planar root's three DoFs have their own).
    for (slot, axis) in slots.iter().zip(dof_axes) {
        if let Slot::Scalar { joint, dof, .. } = *slot {
            let (mb, link) = sets.multibody_joints.get_mut(joint).expect("live");
            let a = mb.link(link).expect("live").assembly_id() + dof;
            mb.damping_mut()[a] = axis.damping;
            mb.armature_mut()[a] = axis.armature;
        }
    }
    for slot in slots {
        if let Slot::Scalar { joint, .. } = *slot {
            let (mb, link) = sets.multibody_joints.get_mut(joint).expect("live");
            let softness = &mut mb.link_mut(link).expect("live").joint.data.softness;
            if let Some(f) = physics.limit_natural_frequency {
                softness.natural_frequency = f;
            }
            if let Some(z) = physics.limit_damping_ratio {
                softness.damping_ratio = z;
            }
        }
    }
    for slot in slots {
        if let Slot::Free { body } = *slot {
            let (mb, _) = multibody_of(sets, body);
            for k in 0..6 {
                mb.damping_mut()[k] = 0.0;
            }
        }
    }
}

/// The limits of the scalar joints in `slots`, to be switched per physics step (see
/// [`Limit`]; only right with one substep per physics step).
fn switched_limits(sets: &Sets, slots: &[Slot]) -> Vec<Limit> {
    let mut limits = Vec::new();
    for slot in slots {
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
    limits
}
