//! Fewer multibody links for the same mechanism, before the loaded robot is inserted.
//!
//! rapier rebuilds a multibody's mass matrix and its Jacobians every substep at a cost that
//! grows with its number of links, massless ones included (the profile of the planar tasks
//! put it at 40 % of a step). rapier3d-mjcf builds a body with several joints as a chain of
//! 1-DoF joints through massless spacer bodies; a planar root (slide, slide, hinge: Hopper,
//! Walker2d, HalfCheetah, Swimmer) is such a chain of three links. It is the same mechanism
//! as one rapier joint with two free translations and one free rotation about the axis
//! normal to them, so the chain is replaced by that joint: two links fewer, the same
//! generalized coordinates (the slides move the hinge's anchor, as MuJoCo's do), the same
//! qpos/qvel layout. (HalfCheetah opts out with `merge_planar_root = false`: its random-policy
//! return moved beyond the calibration band with the merge. Not through the joint, which
//! moves as the chain to rounding, but through the floor box's noisy contacts, which any
//! change of rounding re-rolls; see its task file.)
//!
//! A body without joints is welded to its parent (Ant's four leg roots, Humanoid's feet);
//! the loader makes it a link of its own on a fixed joint. [`merge_welded_bodies`] moves its
//! colliders and mass onto the parent's link instead and hangs its children's joints there:
//! the same rigid assembly, one link fewer.

use std::collections::HashMap;

use rapier3d::dynamics::RigidBodyAdditionalMassProps;
use rapier3d::prelude::*;
use rapier3d_mjcf::{MjcfDofKind, MjcfRobot, SensorObjectRef};

/// Where one of MuJoCo's scalar DoFs lives in its rapier joint, and the per-DoF terms that
/// the loader would have set on a 1-DoF joint.
#[derive(Clone, Copy, Debug)]
pub(super) struct DofAxis {
    /// Index among the joint's free DoFs (offset from the link's `assembly_id`).
    pub dof: usize,
    /// Index in the joint's 6 spatial coordinates (`coords()`).
    pub coord: usize,
    pub damping: f32,
    pub armature: f32,
}

/// Replaces every planar root chain of `robot` (see the module docs) by one joint if
/// `merge`, and returns, per entry of `robot.qpos_dofs` (a free root's entry unused), where
/// its DoF lives.
///
/// A chain is merged only when nothing but its DoFs refers to its joints: no limits, springs,
/// friction loss, motors, actuators or couplings on the three joints, and no constraint or
/// sensor on the spacers. Any other model keeps the loader's chain.
pub(super) fn dof_axes(robot: &mut MjcfRobot, merge: bool) -> Vec<DofAxis> {
    let mut axes: Vec<DofAxis> = robot
        .qpos_dofs
        .iter()
        .map(|d| {
            let (damping, armature) = d.joint.map_or((0.0, 0.0), |j| {
                let j = &robot.joints[j];
                (j.damping_per_dof, j.armature_per_dof)
            });
            DofAxis {
                dof: 0,
                coord: if d.kind == MjcfDofKind::Hinge { 3 } else { 0 },
                damping,
                armature,
            }
        })
        .collect();
    while let Some(chain) = merge.then(|| find_planar_chain(robot)).flatten() {
        let [j1, j2, j3] = chain.joints;
        let swapped = planar_frame(chain.axes).1;
        // (free DoF, coordinate): translation along x is DoF 0, along y DoF 1, the
        // rotation about z DoF 2 (coordinate 5).
        let (along_x, along_y) = ((0, 0), (1, 1));
        for (d, axis) in robot.qpos_dofs.iter().zip(&mut axes) {
            let (dof, coord) = match d.joint {
                Some(j) if j == j1 => {
                    if swapped {
                        along_y
                    } else {
                        along_x
                    }
                }
                Some(j) if j == j2 => {
                    if swapped {
                        along_x
                    } else {
                        along_y
                    }
                }
                Some(j) if j == j3 => (2, 5),
                _ => continue,
            };
            axis.dof = dof;
            axis.coord = coord;
        }
        merge_chain(robot, &chain);
    }
    axes
}

/// The merged joint's free axes: translations along its frame's x and y, rotation about z.
const PLANAR_LOCKED: JointAxesMask = JointAxesMask::LIN_Z
    .union(JointAxesMask::ANG_X)
    .union(JointAxesMask::ANG_Y);

/// A planar root chain: `joints[i]` connects `bodies[i]` to `bodies[i + 1]`.
struct Chain {
    joints: [usize; 3],
    bodies: [usize; 4],
    /// The two slide axes and the hinge axis (body frame), and the hinge's anchor.
    axes: [Vector; 3],
    anchor: Vector,
}

fn find_planar_chain(robot: &MjcfRobot) -> Option<Chain> {
    let joint_into = |body: usize| robot.joints.iter().position(|j| j.link2 == body);
    for (last, b) in robot.bodies.iter().enumerate() {
        if b.is_intermediate {
            continue;
        }
        let Some(j3) = joint_into(last) else { continue };
        let s2 = robot.joints[j3].link1;
        let Some(j2) = joint_into(s2) else { continue };
        let s1 = robot.joints[j2].link1;
        let Some(j1) = joint_into(s1) else { continue };
        let parent = robot.joints[j1].link1;
        let spacers_of_b = |s: usize| {
            let sb = &robot.bodies[s];
            sb.is_intermediate && sb.mjcf_body_id == b.mjcf_body_id && sb.colliders.is_empty()
        };
        if !spacers_of_b(s1) || !spacers_of_b(s2) {
            continue;
        }
        let joints = [j1, j2, j3];
        let kinds = joints.map(|j| robot.joints[j].joint.locked_axes);
        if kinds
            != [
                JointAxesMask::LOCKED_PRISMATIC_AXES,
                JointAxesMask::LOCKED_PRISMATIC_AXES,
                JointAxesMask::LOCKED_REVOLUTE_AXES,
            ]
        {
            continue;
        }
        let plain = joints.iter().all(|&j| {
            let mj = &robot.joints[j];
            mj.joint.limit_axes.is_empty()
                && mj.joint.motor_axes.is_empty()
                && mj.joint.coupled_axes.is_empty()
                && mj.spring_stiffness_per_dof == 0.0
                && mj.springdamper.is_none()
                && mj.frictionloss_per_dof == 0.0
        });
        let referenced = robot
            .actuators
            .iter()
            .any(|a| a.joint_index.is_some_and(|j| joints.contains(&j)))
            || robot
                .joint_couplings
                .iter()
                .any(|c| joints.contains(&c.joint1) || joints.contains(&c.joint2))
            || robot
                .equality_joints
                .iter()
                .any(|e| [s1, s2].iter().any(|s| *s == e.link1 || *s == e.link2))
            || robot.sensors.iter().any(|s| match s.object {
                SensorObjectRef::Body(x) | SensorObjectRef::Site { body: x, .. } => {
                    x == s1 || x == s2
                }
                _ => false,
            });
        if !plain || referenced {
            continue;
        }
        let axis = |j: usize| robot.joints[j].joint.local_frame2.rotation * Vector::X;
        let (a, b_axis, c) = (axis(j1), axis(j2), axis(j3));
        let n = a.cross(b_axis);
        let normal =
            a.dot(b_axis).abs() < 1e-5 && (n.abs_diff_eq(c, 1e-5) || n.abs_diff_eq(-c, 1e-5));
        if !normal {
            continue;
        }
        return Some(Chain {
            joints,
            bodies: [parent, s1, s2, last],
            axes: [a, b_axis, c],
            anchor: robot.joints[j3].joint.local_frame2.translation,
        });
    }
    None
}

/// The joint frame's axes, as (first slide, second slide, hinge) → (x, y, z) or (y, x, z):
/// whichever order makes the frame right-handed with the hinge along +z.
fn planar_frame(axes: [Vector; 3]) -> (Rotation, bool) {
    let [a, b, c] = axes;
    let swapped = !a.cross(b).abs_diff_eq(c, 1e-5);
    let (x, y) = if swapped { (b, a) } else { (a, b) };
    (Rotation::from_mat3(&Matrix::from_cols(x, y, c)), swapped)
}

fn merge_chain(robot: &mut MjcfRobot, chain: &Chain) {
    let [j1, j2, j3] = chain.joints;
    let rest_pose = |j: usize| {
        let g = &robot.joints[j].joint;
        g.local_frame1 * g.local_frame2.inverse()
    };
    // The body's pose in its parent's frame at zero coordinates.
    let parent_to_body = rest_pose(j1) * rest_pose(j2) * rest_pose(j3);
    let frame2 = Pose::from_parts(chain.anchor, planar_frame(chain.axes).0);
    let merged = &mut robot.joints[j3];
    merged.joint.locked_axes = PLANAR_LOCKED;
    merged.joint.local_frame1 = parent_to_body * frame2;
    merged.joint.local_frame2 = frame2;
    merged.link1 = chain.bodies[0];
    // The three joints' damping and armature may differ; the caller sets them per DoF after
    // insertion (the loader would put one value on all three).
    merged.damping_per_dof = 0.0;
    merged.armature_per_dof = 0.0;
    drop_items(
        robot,
        &[chain.bodies[1], chain.bodies[2]],
        &[(j1, Some(j3)), (j2, Some(j3))],
    );
}

/// The mass of one MJCF body, wherever it ended up: the robot body that carries it (by its
/// MJCF id, which merging does not renumber) and its mass properties in that body's frame.
#[derive(Clone, Copy, Debug)]
pub(super) struct BodyMass {
    pub carrier: usize,
    pub mprops: MassProperties,
}

/// Merges every body welded to its parent (see the module docs) into the parent, unless
/// `merge` is false, and returns, per MJCF body id (0: the world), where its mass is (`None`
/// for a body without mass): MuJoCo's per-body terms (`cinert`) are of the MJCF body, not
/// of the merged link. Call it after [`dof_axes`], which renumbers bodies.
///
/// A welded body is merged only when nothing refers to it as a body of its own: it is not
/// `keep` (the task's torso, whose frame the task reads), no sensor, equality constraint or
/// contact exclusion names it, it has no DoF, and it is a plain dynamic body like its
/// parent (same gravity compensation, mass given as mass properties). The colliders keep
/// their `user_data` (the caller's tag of their MJCF body), so contact forces can still be
/// told apart per MJCF body.
pub(super) fn merge_welded_bodies(
    robot: &mut MjcfRobot,
    merge: bool,
    keep: &str,
) -> Vec<Option<BodyMass>> {
    let n_mjcf = robot
        .bodies
        .iter()
        .map(|b| b.mjcf_body_id + 1)
        .max()
        .unwrap_or(1);
    let mut masses = vec![None; n_mjcf];
    for b in robot.bodies.iter().filter(|b| !b.is_intermediate) {
        if let Some(mprops) = additional_mprops(&b.body).filter(|m| m.mass() > 0.0) {
            masses[b.mjcf_body_id] = Some(BodyMass {
                carrier: b.mjcf_body_id,
                mprops,
            });
        }
    }
    while let Some(weld) = merge.then(|| find_weld(robot, keep)).flatten() {
        let (parent, child) = (robot.joints[weld].link1, robot.joints[weld].link2);
        let g = &robot.joints[weld].joint;
        // The child's pose in the parent's frame (the joint holds it there).
        let to_parent = g.local_frame1 * g.local_frame2.inverse();
        let (parent_id, child_id) = (
            robot.bodies[parent].mjcf_body_id,
            robot.bodies[child].mjcf_body_id,
        );
        for m in masses.iter_mut().flatten() {
            if m.carrier == child_id {
                m.carrier = parent_id;
                m.mprops = m.mprops.transform_by(&to_parent);
            }
        }
        let moved = &mut robot.bodies[child];
        let colliders = std::mem::take(&mut moved.colliders);
        let visual_meshes = std::mem::take(&mut moved.visual_meshes);
        let (child_mprops, child_mass, child_ccd) = (
            additional_mprops(&moved.body),
            moved.mass,
            moved.body.soft_ccd_prediction(),
        );
        let n_parent_colliders = robot.bodies[parent].colliders.len();
        let p = &mut robot.bodies[parent];
        if let Some(child_mprops) = child_mprops {
            let sum = additional_mprops(&p.body).unwrap_or_default()
                + child_mprops.transform_by(&to_parent);
            p.body.set_additional_mass_properties(sum, false);
        }
        p.mass += child_mass;
        p.body
            .set_soft_ccd_prediction(p.body.soft_ccd_prediction().max(child_ccd));
        for mut c in colliders {
            c.set_position(to_parent * *c.position());
            p.colliders.push(c);
        }
        for mut v in visual_meshes {
            v.local_pose = to_parent * v.local_pose;
            p.visual_meshes.push(v);
        }
        for j in robot.joints.iter_mut().filter(|j| j.link1 == child) {
            j.link1 = parent;
            j.joint.local_frame1 = to_parent * j.joint.local_frame1;
        }
        for (b, k) in robot.geom_name_to_collider.values_mut() {
            if *b == child {
                *b = parent;
                *k += n_parent_colliders;
            }
        }
        for b in robot.body_name_to_idx.values_mut() {
            if *b == child {
                *b = parent;
            }
        }
        drop_items(robot, &[child], &[(weld, None)]);
    }
    masses
}

/// A body's mass properties as the loader gave them (its colliders have density 0).
fn additional_mprops(body: &RigidBody) -> Option<MassProperties> {
    match body.mass_properties().additional_local_mprops.as_deref() {
        Some(RigidBodyAdditionalMassProps::MassProps(m)) => Some(*m),
        _ => None,
    }
}

/// The first fixed joint whose child can be merged into its parent (see
/// [`merge_welded_bodies`]).
fn find_weld(robot: &MjcfRobot, keep: &str) -> Option<usize> {
    robot.joints.iter().enumerate().find_map(|(j, mj)| {
        let (parent, child) = (mj.link1, mj.link2);
        let (p, c) = (&robot.bodies[parent], &robot.bodies[child]);
        let g = &mj.joint;
        let fixed = g.locked_axes == JointAxesMask::LOCKED_FIXED_AXES
            && g.limit_axes.is_empty()
            && g.motor_axes.is_empty()
            && g.coupled_axes.is_empty()
            && parent != 0
            && !p.is_intermediate
            && !c.is_intermediate;
        let plain = |b: &rapier3d_mjcf::MjcfBody| {
            b.body.body_type() == RigidBodyType::Dynamic
                && !matches!(
                    b.body.mass_properties().additional_local_mprops.as_deref(),
                    Some(RigidBodyAdditionalMassProps::Mass(_))
                )
        };
        let named = |name: &str| c.name.as_deref() == Some(name);
        let referenced = named(keep)
            || robot.qpos_dofs.iter().any(|d| d.body == child)
            || robot.actuators.iter().any(|a| a.joint_index == Some(j))
            || robot
                .joint_couplings
                .iter()
                .any(|k| k.joint1 == j || k.joint2 == j)
            || robot
                .equality_joints
                .iter()
                .any(|e| e.link1 == child || e.link2 == child)
            || robot.sensors.iter().any(|s| match s.object {
                SensorObjectRef::Body(x) | SensorObjectRef::Site { body: x, .. } => x == child,
                SensorObjectRef::Joint(x) => x == j,
                SensorObjectRef::None => false,
            })
            || robot
                .contact_excludes
                .iter()
                .any(|e| named(&e.body1) || named(&e.body2));
        (fixed && plain(p) && plain(c) && p.gravcomp == c.gravcomp && !referenced).then_some(j)
    })
}

/// Removes `bodies` and `joints` from `robot` and renumbers every index into them; a removed
/// joint's references move to its replacement (`(removed, replacement)`).
///
/// # Panics
/// If something refers to a removed joint without a replacement (the callers check first).
fn drop_items(robot: &mut MjcfRobot, bodies: &[usize], joints: &[(usize, Option<usize>)]) {
    let renumber = |n: usize, dropped: &dyn Fn(usize) -> bool| -> Vec<usize> {
        let mut next = 0;
        (0..n)
            .map(|i| {
                let k = next;
                if !dropped(i) {
                    next += 1;
                }
                k
            })
            .collect()
    };
    let body_map = renumber(robot.bodies.len(), &|i| bodies.contains(&i));
    let joint_map_raw = renumber(robot.joints.len(), &|i| joints.iter().any(|&(j, _)| j == i));
    let joint_map = |j: usize| {
        let j = match joints.iter().find(|&&(d, _)| d == j) {
            Some(&(_, r)) => r.expect("a removed joint without replacement is still referenced"),
            None => j,
        };
        joint_map_raw[j]
    };
    let mut i = 0;
    robot.bodies.retain(|_| {
        i += 1;
        !bodies.contains(&(i - 1))
    });
    let mut i = 0;
    robot.joints.retain(|_| {
        i += 1;
        !joints.iter().any(|&(j, _)| j == i - 1)
    });
    for j in &mut robot.joints {
        j.link1 = body_map[j.link1];
        j.link2 = body_map[j.link2];
    }
    for e in &mut robot.equality_joints {
        e.link1 = body_map[e.link1];
        e.link2 = body_map[e.link2];
    }
    for c in &mut robot.joint_couplings {
        c.joint1 = joint_map(c.joint1);
        c.joint2 = joint_map(c.joint2);
    }
    for a in &mut robot.actuators {
        a.joint_index = a.joint_index.map(joint_map);
    }
    for s in &mut robot.sensors {
        match &mut s.object {
            SensorObjectRef::Body(b) | SensorObjectRef::Site { body: b, .. } => *b = body_map[*b],
            SensorObjectRef::Joint(j) => *j = joint_map(*j),
            SensorObjectRef::None => {}
        }
    }
    for d in &mut robot.qpos_dofs {
        d.body = body_map[d.body];
        d.joint = d.joint.map(joint_map);
    }
    let remap = |m: &mut HashMap<String, usize>, f: &dyn Fn(usize) -> usize| {
        m.values_mut().for_each(|v| *v = f(*v));
    };
    remap(&mut robot.body_name_to_idx, &|b| body_map[b]);
    remap(&mut robot.joint_name_to_idx, &joint_map);
    for (b, _) in robot.geom_name_to_collider.values_mut() {
        *b = body_map[*b];
    }
}
