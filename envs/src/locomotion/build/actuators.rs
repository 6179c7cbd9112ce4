//! The actuators: each a motor on a hinge, applying `gear·ctrl` about the joint axis, with the
//! action range from its control range; and, per DoF, the motors on it (`qfrc_actuator`).

use rapier3d::prelude::*;
use rapier3d_mjcf::MjcfDofKind;

use super::model::{body_handle, Handles, RobotFacts};
use crate::locomotion::rapier_env::Motor;
use crate::physics::Sets;

/// The motors, in the actuators' order, and the action's bounds.
pub(super) struct Actuation {
    pub motors: Vec<Motor>,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
}

impl Actuation {
    /// The motor of each actuator of the robot (`facts`), on the inserted joints.
    ///
    /// # Errors
    /// The mismatch message if an actuator drives no joint, its joint was dropped, or it is
    /// other than a `<motor>` on a hinge.
    pub fn new(facts: &RobotFacts, handles: &Handles, sets: &Sets) -> Result<Self, String> {
        let mut motors = Vec::new();
        let mut action_low = Vec::new();
        let mut action_high = Vec::new();
        for (i, a) in facts.actuators.iter().enumerate() {
            let what = a.actuator.name.clone().unwrap_or_else(|| format!("#{i}"));
            let j = a
                .joint_index
                .ok_or_else(|| format!("actuator {what} does not drive a joint of the model"))?;
            let jh = handles.joints[j]
                .joint
                .ok_or_else(|| format!("actuator {what}: its joint was dropped"))?;
            let (mb, link) = sets.multibody_joints.get(jh).expect("inserted joint");
            let data = &mb.link(link).expect("link of a live joint").joint().data;
            let hinge = data.locked_axes == JointAxesMask::LOCKED_REVOLUTE_AXES;
            let gainprm = a.actuator.gainprm.first().copied().unwrap_or(1.0);
            let is_motor = a.actuator.biasprm.iter().all(|b| *b == 0.0) && gainprm == 1.0;
            if !hinge || !is_motor {
                return Err(format!(
                    "actuator {what}: only <motor> actuators on hinge joints are supported"
                ));
            }
            let (link1, link2) = facts.joint_links[j];
            motors.push(Motor {
                parent: body_handle(handles, link1).expect("joint parent inserted"),
                child: body_handle(handles, link2).expect("joint child inserted"),
                local_axis: data.local_frame1.rotation * Vector::X,
                gear: a.actuator.gear[0] as f32,
            });
            let range = a.actuator.ctrl_range.unwrap_or([-1.0, 1.0]);
            action_low.push(range[0] as f32);
            action_high.push(range[1] as f32);
        }
        Ok(Self {
            motors,
            action_low,
            action_high,
        })
    }
}

/// Per DoF (qvel order, a free root's left out), the actuators driving it as (index in the
/// action, gear).
pub(super) fn dof_motors(facts: &RobotFacts) -> Vec<Vec<(usize, f32)>> {
    facts
        .qpos_dofs
        .iter()
        .filter(|d| d.kind != MjcfDofKind::Free)
        .map(|d| {
            facts
                .actuators
                .iter()
                .enumerate()
                .filter(|(_, a)| a.joint_index.is_some() && a.joint_index == d.joint)
                .map(|(i, a)| (i, a.actuator.gear[0] as f32))
                .collect()
        })
        .collect()
}
