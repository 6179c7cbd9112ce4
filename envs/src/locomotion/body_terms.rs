//! MuJoCo's per-body dynamics terms that Humanoid-v5 observes: `cinert` and `cvel` of every
//! body but the world, and `qfrc_actuator` of every DoF but the free root's.
//!
//! MuJoCo writes body quantities in the *c-frame*: world axes, origin at the centre of mass
//! of the root's subtree (for one robot with a free root: the robot's centre of mass, `c`).
//!
//! - `cinert` (10 per body), from `mju_inertCom`: the body's inertia about `c` in world axes
//!   `R·diag(I)·Rᵀ + m·(|d|²·1 − d·dᵀ)` as `(xx, yy, zz, xy, xz, yz)`, then `m·d`, then `m`,
//!   with `d` the body's centre of mass minus `c` and `R` its principal frame;
//! - `cvel` (6 per body): angular velocity, then the linear velocity of the body's material
//!   point at `c`, `v_com + ω × (c − com)`, both in world axes;
//! - `qfrc_actuator` (per DoF): the generalized force of the motors, `gear·ctrl` on the
//!   motor's hinge DoF (a `<motor>` has no force range here).
//!
//! Bodies are read from the multibody: a body's velocity is its link's Jacobian times the
//! generalized velocity, so the terms are those of the state just reached (also right after
//! a reset, before rapier has written velocities to the bodies). A body welded to its parent
//! may share its parent's link (`compact::merge_welded_bodies`): its `cinert` is of its own
//! mass, placed by the link's pose; its `cvel` is the link's twist, which at `c` is the same
//! for every body on the link. **Deviation:** after
//! `mj_step`, MuJoCo's `cinert` and `cvel` are left from the last evaluation inside the step
//! (up to one physics step older than qpos and qvel); ours are of the
//! current state.

use rapier3d::prelude::*;

/// The bodies and DoFs the terms are read from.
#[derive(Clone, Debug)]
pub(super) struct BodyTerms {
    /// Per MJCF body but the world, in MuJoCo's body order: the rapier body that carries its
    /// mass, the multibody link of that body, and the MJCF body's own mass properties in that
    /// rapier body's frame; `None` for a body without mass.
    bodies: Vec<Option<(RigidBodyHandle, MultibodyLinkId, MassProperties)>>,
    /// Per observed DoF (qvel order, a free root's left out): the motors on it as
    /// (index in the action, gear).
    dof_motors: Vec<Vec<(usize, f32)>>,
}

impl BodyTerms {
    /// `bodies`: per MJCF body but the world, the rapier body carrying its mass and the
    /// body's mass properties in that rapier body's frame (`None` without mass);
    /// `dof_motors`: per non-root DoF, the motors driving it as (action index, gear).
    pub fn new(
        bodies: Vec<Option<(RigidBodyHandle, MassProperties)>>,
        dof_motors: Vec<Vec<(usize, f32)>>,
        multibodies: &MultibodyJointSet,
    ) -> Self {
        let bodies = bodies
            .into_iter()
            .map(|b| {
                let (h, mprops) = b?;
                let link = *multibodies.rigid_body_link(h)?;
                Some((h, link, mprops))
            })
            .collect();
        Self { bodies, dof_motors }
    }

    /// Number of bodies (rows of `cinert` and `cvel`).
    pub fn n_bodies(&self) -> usize {
        self.bodies.len()
    }

    /// Number of DoFs of `qfrc_actuator`.
    pub fn n_dofs(&self) -> usize {
        self.dof_motors.len()
    }

    /// Appends `cinert` (10 per body) about `c` to `out`.
    pub fn cinert(&self, bodies: &RigidBodySet, c: Vector, out: &mut Vec<f32>) {
        for b in &self.bodies {
            let Some((h, _, mp)) = *b else {
                out.extend_from_slice(&[0.0; 10]);
                continue;
            };
            let rb = &bodies[h];
            let m = mp.mass();
            let frame = *rb.rotation() * mp.principal_inertia_local_frame;
            let i = mp.principal_inertia();
            // R·diag(I)·Rᵀ from the principal axes (the columns of R).
            let axes = [frame * Vector::X, frame * Vector::Y, frame * Vector::Z];
            let inertia = |r: usize, s: usize| -> f32 {
                (0..3).map(|k| i[k] * axes[k][r] * axes[k][s]).sum::<f32>()
            };
            let d = rb.position() * mp.local_com - c;
            let dd = d.dot(d);
            out.extend_from_slice(&[
                inertia(0, 0) + m * (dd - d.x * d.x),
                inertia(1, 1) + m * (dd - d.y * d.y),
                inertia(2, 2) + m * (dd - d.z * d.z),
                inertia(0, 1) - m * d.x * d.y,
                inertia(0, 2) - m * d.x * d.z,
                inertia(1, 2) - m * d.y * d.z,
                m * d.x,
                m * d.y,
                m * d.z,
                m,
            ]);
        }
    }

    /// Appends `cvel` (angular, then linear at `c`; 6 per body) to `out`.
    pub fn cvel(
        &self,
        bodies: &RigidBodySet,
        multibodies: &MultibodyJointSet,
        c: Vector,
        out: &mut Vec<f32>,
    ) {
        for b in &self.bodies {
            let Some((h, link, _)) = *b else {
                out.extend_from_slice(&[0.0; 6]);
                continue;
            };
            let mb = multibodies
                .get_multibody(link.multibody)
                .expect("robot multibody");
            // Rows 0..3: velocity of the link's centre of mass; 3..6: angular velocity.
            let j = mb.body_jacobian(link.id);
            let qdot = mb.generalized_velocity();
            let mut twist = [0.0f32; 6];
            for (r, t) in twist.iter_mut().enumerate() {
                *t = (0..qdot.len()).map(|k| j[(r, k)] * qdot[k]).sum();
            }
            let v_com = Vector::new(twist[0], twist[1], twist[2]);
            let w = Vector::new(twist[3], twist[4], twist[5]);
            let v_c = v_com + w.cross(c - bodies[h].center_of_mass());
            out.extend_from_slice(&[w.x, w.y, w.z, v_c.x, v_c.y, v_c.z]);
        }
    }

    /// Appends `qfrc_actuator` of the non-root DoFs under the (clipped) control `ctrl`.
    pub fn qfrc_actuator(&self, ctrl: &[f32], out: &mut Vec<f32>) {
        out.extend(
            self.dof_motors
                .iter()
                .map(|motors| motors.iter().map(|&(a, gear)| gear * ctrl[a]).sum::<f32>()),
        );
    }
}
