//! The robot's bodies as the env reads them: where each MJCF body's mass sits, the bodies with
//! mass (centre of mass, fluid forces), and the bodies whose forces are written each step.

use rapier3d::prelude::*;

use super::model::{body_handle, Handles, RobotFacts};
use crate::locomotion::compact::BodyMass;
use crate::locomotion::fluid::FluidBody;
use crate::locomotion::rapier_env::Motor;
use crate::locomotion::TaskFile;
use crate::physics::Sets;

/// Per MJCF body but the world, the rapier body that carries its mass and its mass properties
/// in that body's frame (`None` without mass), from `body_masses` (per MJCF body).
pub(super) fn mass_carriers(
    body_masses: &[Option<BodyMass>],
    facts: &RobotFacts,
    handles: &Handles,
) -> Vec<Option<(RigidBodyHandle, MassProperties)>> {
    body_masses[1..]
        .iter()
        .map(|m| {
            let m = (*m)?;
            Some((body_handle(handles, facts.leaf_of(m.carrier)?)?, m.mprops))
        })
        .collect()
}

/// Every body of the robot with mass (a joint chain's spacers left out), and its mass.
pub(super) fn massive(facts: &RobotFacts, handles: &Handles) -> Vec<(RigidBodyHandle, f32)> {
    let mut massive = Vec::new();
    for (i, &(intermediate, mass)) in facts.bodies.iter().enumerate() {
        if let (false, Some(h)) = (intermediate, body_handle(handles, i)) {
            if mass > 0.0 {
                massive.push((h, mass));
            }
        }
    }
    massive
}

/// The inertia boxes of the `massive` bodies for the task's fluid forces (none without
/// `[fluid]`), from the bodies' settled mass properties.
pub(super) fn fluid_bodies(
    task: &TaskFile,
    massive: &[(RigidBodyHandle, f32)],
    sets: &Sets,
) -> Vec<FluidBody> {
    match &task.fluid {
        Some(_) => massive
            .iter()
            .map(|&(h, _)| FluidBody::new(h, &sets.bodies[h]))
            .collect(),
        None => Vec::new(),
    }
}

/// The bodies whose forces and torques are written each physics step: both bodies of every
/// motor and every body under fluid forces, once each, in handle order.
pub(super) fn driven(motors: &[Motor], fluid: &[FluidBody]) -> Vec<RigidBodyHandle> {
    let mut driven: Vec<RigidBodyHandle> =
        motors.iter().flat_map(|m| [m.parent, m.child]).collect();
    if !fluid.is_empty() {
        driven.extend(fluid.iter().map(|f| f.body));
    }
    driven.sort_by_key(|h| h.0.into_raw_parts());
    driven.dedup();
    driven
}
