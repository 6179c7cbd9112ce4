//! The rapier backend's [`Locomotion`] env: its state (the robot's multibody in a [`World`],
//! the qpos/qvel slots, motors, switched limits), one env step (actuator torques and fluid
//! forces per physics step, the reward, the health rule), the reset and the observation.
//! `build` makes it from a task file and its MJCF model.

use rapier3d::prelude::*;
use sqt_common::EnvSpec;

use super::{body_terms, fluid, reset_noise, Forward, TaskFile};
use crate::physics::{Sets, ShownBody, World};
use crate::{check_action, BodyPose, BodyShape, Env, Step, StepError};

/// One MuJoCo joint's slot in qpos/qvel.
#[derive(Clone, Copy, Debug)]
pub(super) enum Slot {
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
pub(super) struct Limit {
    pub(super) joint: MultibodyJointHandle,
    pub(super) coord: usize,
    pub(super) range: [f32; 2],
}

/// An MJCF body with colliders, as recordings show it.
#[derive(Clone, Debug)]
pub(super) struct ShownMjcfBody {
    /// Its MJCF name (`body{id}` when unnamed).
    pub(super) name: String,
    /// The rigid body that carries it (its parent's, when welded and merged).
    pub(super) body: RigidBodyHandle,
    pub(super) colliders: Vec<ColliderHandle>,
}

/// A hinge motor: `gear·ctrl` about the joint axis.
#[derive(Clone, Copy, Debug)]
pub(super) struct Motor {
    pub(super) parent: RigidBodyHandle,
    pub(super) child: RigidBodyHandle,
    /// The hinge axis in the parent body's frame.
    pub(super) local_axis: Vector,
    pub(super) gear: f32,
}

/// A locomotion task on a rapier multibody loaded from MJCF.
pub struct Locomotion {
    pub(super) spec: EnvSpec,
    pub(super) task: TaskFile,
    pub(super) world: World,
    pub(super) slots: Vec<Slot>,
    pub(super) nq: usize,
    pub(super) nv: usize,
    pub(super) motors: Vec<Motor>,
    /// Rapier physics steps per env step ([`Physics::frame_skip`], default the task's).
    pub(super) physics_steps: usize,
    /// The joint limits switched per physics step (empty with several substeps).
    pub(super) limits: Vec<Limit>,
    /// Every body of the robot with mass, and its mass (centre of mass, fluid).
    pub(super) massive: Vec<(RigidBodyHandle, f32)>,
    /// Bodies whose forces and torques are written each physics step.
    pub(super) driven: Vec<RigidBodyHandle>,
    pub(super) fluid: Vec<fluid::FluidBody>,
    pub(super) torso: RigidBodyHandle,
    /// Every MJCF body with colliders, for recordings.
    pub(super) shown: Vec<ShownMjcfBody>,
    /// The colliders of every MJCF body but the world, in MuJoCo's body order (the rows of
    /// `cfrc_ext[1:]`).
    pub(super) contact_bodies: Vec<Vec<ColliderHandle>>,
    /// `cfrc_ext[1:]` of the last physics step, clipped to ±`contact_force_clip`: per body
    /// torque then force.
    pub(super) contact_forces: Vec<f32>,
    /// Humanoid's `cinert`, `cvel` and `qfrc_actuator` terms.
    pub(super) body_terms: body_terms::BodyTerms,
    /// The clipped control of the last env step (zero after a reset, as MuJoCo's `ctrl`).
    pub(super) ctrl: Vec<f32>,
    pub(super) qpos: Vec<f32>,
    pub(super) qvel: Vec<f32>,
    pub(super) steps: u32,
    pub(super) live: bool,
}

impl Locomotion {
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

    pub(super) fn observation(&self) -> Vec<f32> {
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
    pub(super) fn com(&self) -> Vector {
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

/// The mask bit of spatial coordinate `coord` (0..3 linear, 3..6 angular).
pub(super) fn axis_mask(coord: usize) -> JointAxesMask {
    JointAxesMask::from_bits_truncate(1 << coord)
}

/// The multibody that robot body `body` is a link of, and the link's index.
pub(super) fn multibody_of(sets: &mut Sets, body: RigidBodyHandle) -> (&mut Multibody, usize) {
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

/// [`multibody_of`] for reading.
pub(super) fn multibody_of_ref(sets: &Sets, body: RigidBodyHandle) -> (&Multibody, usize) {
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
