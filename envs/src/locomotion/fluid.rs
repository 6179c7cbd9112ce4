//! MuJoCo's legacy inertia-box fluid model (the one Swimmer uses; brax ports it as
//! `brax/fluid.py`), applied as a body force and torque at the centre of mass.
//!
//! Each body is replaced by the box with its mass and principal inertia, of sides
//! `b_i = sqrt(6·(I_j + I_k − I_i)/m)`. In the principal frame, with `v` and `ω` the body's
//! velocity at its centre of mass (the medium is at rest), `d` the mean side, `μ` the
//! viscosity and `ρ` the medium's density:
//!
//! - viscous: `F = −3π·d·μ·v`, `T = −π·d³·μ·ω`;
//! - quadratic: `F_i = −½·ρ·b_j·b_k·|v_i|·v_i`, `T_i = −ρ·b_i·(b_j⁴ + b_k⁴)·|ω_i|·ω_i / 64`.

use rapier3d::prelude::*;

use super::Fluid;

/// One body's box.
#[derive(Clone, Copy, Debug)]
pub(super) struct FluidBody {
    pub body: RigidBodyHandle,
    /// Box sides along the principal axes.
    sides: [f32; 3],
    /// The principal frame in the body frame.
    principal: Rotation,
}

impl FluidBody {
    pub fn new(body: RigidBodyHandle, rb: &RigidBody) -> Self {
        let mp = rb.mass_properties().local_mprops;
        let i = mp.principal_inertia();
        let m = mp.mass();
        let side = |a: f32, b: f32, c: f32| (6.0 * (b + c - a) / m).max(0.0).sqrt();
        Self {
            body,
            sides: [
                side(i.x, i.y, i.z),
                side(i.y, i.z, i.x),
                side(i.z, i.x, i.y),
            ],
            principal: mp.principal_inertia_local_frame,
        }
    }

    /// The fluid force and torque (world frame) on a body in this state.
    pub fn wrench(&self, rb: &RigidBody, f: &Fluid) -> (Vector, Vector) {
        let frame = *rb.rotation() * self.principal;
        let v = frame.inverse() * rb.linvel();
        let w = frame.inverse() * rb.angvel();
        let b = self.sides;
        let d = (b[0] + b[1] + b[2]) / 3.0;
        let pi = std::f32::consts::PI;
        let mut force = v * (-3.0 * pi * d * f.viscosity);
        let mut torque = w * (-pi * d * d * d * f.viscosity);
        for i in 0..3 {
            let (j, k) = ((i + 1) % 3, (i + 2) % 3);
            force[i] -= 0.5 * f.density * b[j] * b[k] * v[i].abs() * v[i];
            torque[i] -=
                f.density * b[i] * (b[j].powi(4) + b[k].powi(4)) * w[i].abs() * w[i] / 64.0;
        }
        (frame * force, frame * torque)
    }

    /// Adds the fluid wrench to the body (forces persist until reset; the caller resets them
    /// every physics step).
    pub fn apply(&self, rb: &mut RigidBody, f: &Fluid) {
        let (force, torque) = self.wrench(rb, f);
        rb.add_force(force, true);
        rb.add_torque(torque, true);
    }
}
