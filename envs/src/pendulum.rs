//! `pendulum`: Gymnasium's Pendulum-v1, simulated as a rapier3d multibody.
//!
//! Gymnasium integrates Pendulum-v1 in closed form. Here the same task is a rigid rod on a
//! revolute multibody joint driven by a joint torque, so it exercises the same physics path as
//! the articulated tasks while keeping Gymnasium's MDP:
//!
//! - a uniform rod, m = 1 kg, l = 1 m, pivoting at one end about world +Y (inertia about the
//!   pivot m l²/3), rooted on a collider-less fixed anchor; the rod has explicit mass
//!   properties and no collider, so nothing can collide; g = 10; joint damping 0 (rapier's
//!   default of 0.1 on angular DoFs is overridden) and armature 0;
//! - θ = 0 is upright (the rod along +Z); positive torque increases θ, and gravity gives
//!   θ̈ = +3g/(2l)·sin θ, as in Gymnasium;
//! - obs `[cos θ, sin θ, θ̇]`; action: one torque in [−2, 2] N·m, clipped;
//! - reward −(angle_normalize(θ)² + 0.1 θ̇² + 0.001 u²), from the state *before* the step and
//!   the clipped torque, as Gymnasium computes it;
//! - 200 steps, then truncated; never terminated;
//! - reset: θ ~ U(−π, π), θ̇ ~ U(−1, 1) from a ChaCha8 RNG seeded with the reset seed.
//!
//! **Substeps.** One env step is one rapier step of dt = 0.05 s with a single substep
//! (`num_solver_iterations = 1`). Rapier integrates a multibody with semi-implicit Euler per
//! substep (v += a·dt, then q += v·dt), which with one substep is exactly Gymnasium's update
//! `θ̇ += (3g/(2l)·sin θ + 3u/(m l²))·dt; θ += θ̇·dt`. More substeps would approach the
//! continuous-time ODE instead, which drifts *away* from Gymnasium's coarse discrete map. The
//! test `tracks_gymnasium_closed_form` compares 20 steps against the f64 closed form with
//! tolerance 1e-5 on θ and θ̇; measured: |Δθ| ≤ 6e-7 rad and |Δθ̇| ≤ 2e-6 rad/s, speed clip
//! included (f32 rounding only). With 2, 4 or 8 substeps the gap is 0.06–0.17 rad.
//!
//! **Speed clip.** Gymnasium clips θ̇ to ±8 after the velocity update and *before* the
//! position update. Rapier does both updates inside one step, so the generalized velocity is
//! clipped after the physics step, and the coordinate is then corrected by
//! (θ̇_clipped − θ̇_raw)·dt, which with one substep gives Gymnasium's θ exactly. The only
//! residual deviation is that the state is f32 (Gymnasium: f64).
//!
//! **Angle wrapping.** The joint coordinate is kept in [−π, π] (shifted by 2π when it leaves
//! that range) so that f32 keeps its precision on a spinning pendulum; cos, sin and
//! angle_normalize are unaffected by the shift.

use std::f32::consts::PI;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;
use sqt_common::EnvSpec;

use crate::physics::{Sets, ShownBody, World};
use crate::{check_action, BodyPose, BodyShape, Env, Step, StepError};

/// Registry name.
pub const NAME: &str = "pendulum";
/// Gravity (m/s²).
pub const G: f32 = 10.0;
/// Rod mass (kg).
pub const MASS: f32 = 1.0;
/// Rod length (m).
pub const LENGTH: f32 = 1.0;
/// Seconds per env step.
pub const DT: f32 = 0.05;
/// Largest torque (N·m).
pub const MAX_TORQUE: f32 = 2.0;
/// Speed clip (rad/s).
pub const MAX_SPEED: f32 = 8.0;
/// Episode length.
pub const MAX_STEPS: u32 = 200;
/// Rapier substeps per env step; one makes rapier's semi-implicit Euler Gymnasium's update.
pub const SUBSTEPS: usize = 1;
/// Index of the hinge angle in a revolute joint's `coords()` (angular X of the joint frame).
const ANG: usize = 3;

/// Gymnasium's `angle_normalize`: maps x into [−π, π).
pub fn angle_normalize(x: f32) -> f32 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

/// Gymnasium's per-step cost; the reward is its negative.
pub fn cost(theta: f32, theta_dot: f32, torque: f32) -> f32 {
    let th = angle_normalize(theta);
    th * th + 0.1 * theta_dot * theta_dot + 0.001 * torque * torque
}

/// The Pendulum-v1 task on a rapier multibody.
pub struct Pendulum {
    spec: EnvSpec,
    world: World,
    rod: RigidBodyHandle,
    hinge: MultibodyJointHandle,
    steps: u32,
    live: bool,
}

impl Pendulum {
    /// Builds the task with [`SUBSTEPS`] rapier substeps per env step.
    pub fn new() -> Self {
        Self::with_substeps(SUBSTEPS)
    }

    /// Builds the task with `substeps` rapier substeps per env step (for measurements; the
    /// registry uses [`SUBSTEPS`]).
    pub fn with_substeps(substeps: usize) -> Self {
        let mut sets = Sets::new();
        let anchor = sets.bodies.insert(RigidBodyBuilder::fixed());
        // Body origin at the pivot, rod along +Z at θ = 0. Only the inertia about the hinge
        // (Y) matters; the other two axes get the same value so the world inertia tensor is
        // exactly invariant under the rod's rotation.
        let i_com = MASS * LENGTH * LENGTH / 12.0;
        let mprops = MassProperties::new(
            Vector::new(0.0, 0.0, LENGTH / 2.0),
            MASS,
            Vector::splat(i_com),
        );
        let rod = sets.bodies.insert(
            RigidBodyBuilder::dynamic()
                .additional_mass_properties(mprops)
                .can_sleep(false)
                .angular_damping(0.0)
                .linear_damping(0.0),
        );
        let joint = RevoluteJointBuilder::new(Vector::Y).contacts_enabled(false);
        let hinge = sets
            .multibody_joints
            .insert(anchor, rod, joint, true)
            .expect("anchor-rod joint forms a tree");
        World::finish_model(&mut sets, &[(hinge, 0.0, 0.0)]);

        let params = IntegrationParameters {
            dt: DT,
            num_solver_iterations: substeps,
            ..IntegrationParameters::default()
        };
        let world = World::new(sets, params, Vector::new(0.0, 0.0, -G));
        let spec = EnvSpec {
            name: NAME.to_owned(),
            obs_dim: 3,
            act_dim: 1,
            action_low: vec![-MAX_TORQUE],
            action_high: vec![MAX_TORQUE],
            max_episode_steps: MAX_STEPS,
            dt: DT,
            default_start_steps: 1000,
        };
        Self {
            spec,
            world,
            rod,
            hinge,
            steps: 0,
            live: false,
        }
    }

    /// The current (θ, θ̇).
    pub fn state(&self) -> (f32, f32) {
        self.world.dof(self.hinge, ANG)
    }

    /// Starts an episode from the given (θ, θ̇) instead of a seeded draw.
    pub fn reset_to(&mut self, theta: f32, theta_dot: f32) -> Vec<f32> {
        self.world.restore();
        self.world.displace_dof(self.hinge, theta, theta_dot);
        self.world.sync_poses(self.hinge);
        self.steps = 0;
        self.live = true;
        self.obs()
    }

    fn obs(&self) -> Vec<f32> {
        let (th, thdot) = self.state();
        vec![th.cos(), th.sin(), thdot]
    }
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let theta = rng.random_range(-PI..PI);
        let theta_dot = rng.random_range(-1.0..1.0);
        self.reset_to(theta, theta_dot)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, StepError> {
        check_action(&self.spec, action)?;
        if !self.live {
            return Err(StepError::NeedsReset {
                env: self.spec.name.clone(),
            });
        }
        let u = action[0].clamp(-MAX_TORQUE, MAX_TORQUE);
        let (th0, thdot0) = self.state();
        let reward = -cost(th0, thdot0, u);

        // The hinge axis is world +Y at every θ (the anchor is fixed), so this body torque is
        // exactly the joint torque u (rapier maps it through Jᵀ). The anchor's reaction
        // would go to the fixed world, so it is not applied. Torques persist: reset first.
        let rod = &mut self.world.sets.bodies[self.rod];
        rod.reset_torques(false);
        rod.add_torque(Vector::new(0.0, u, 0.0), true);
        self.world.step();

        let (th, thdot) = self.state();
        let clipped = thdot.clamp(-MAX_SPEED, MAX_SPEED);
        let mut dq = (clipped - thdot) * DT; // zero unless the speed clip acted
        let unwrapped = th + dq;
        if unwrapped.abs() > PI {
            dq += angle_normalize(unwrapped) - unwrapped; // a multiple of 2π
        }
        if dq != 0.0 || clipped != thdot {
            self.world.displace_dof(self.hinge, dq, clipped);
            self.world.sync_poses(self.hinge);
        }

        self.steps += 1;
        let truncated = self.steps >= MAX_STEPS;
        self.live = !truncated;
        Ok(Step {
            obs: self.obs(),
            reward,
            terminated: false,
            truncated,
        })
    }

    /// The rod: a capsule of radius 0.05 from the pivot to its tip (body origin at the pivot).
    fn body_poses(&self) -> Vec<BodyPose> {
        self.world.body_poses(&[ShownBody {
            name: "rod",
            handle: self.rod,
            colliders: None,
            shape: BodyShape::Capsule {
                a: [0.0; 3],
                b: [0.0, 0.0, LENGTH],
                radius: 0.05,
            },
        }])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Gymnasium's Pendulum-v1 update, in f64.
    fn closed_form(th: f64, thdot: f64, u: f64) -> (f64, f64) {
        let (g, m, l, dt) = (10.0, 1.0, 1.0, 0.05);
        let u = u.clamp(-2.0, 2.0);
        let mut v = thdot + (3.0 * g / (2.0 * l) * th.sin() + 3.0 / (m * l * l) * u) * dt;
        v = v.clamp(-8.0, 8.0);
        (th + v * dt, v)
    }

    fn wrap64(x: f64) -> f64 {
        use std::f64::consts::PI;
        (x + PI).rem_euclid(2.0 * PI) - PI
    }

    /// Largest |Δθ| (wrapped) and |Δθ̇| between rapier and the closed form.
    fn tracking_error(env: &mut Pendulum, th0: f32, v0: f32, torques: &[f32]) -> (f64, f64) {
        env.reset_to(th0, v0);
        let (mut th, mut v) = (f64::from(th0), f64::from(v0));
        let (mut eth, mut ev) = (0.0f64, 0.0f64);
        for &u in torques {
            env.step(&[u]).unwrap();
            (th, v) = closed_form(th, v, f64::from(u));
            let (rth, rv) = env.state();
            eth = eth.max(wrap64(f64::from(rth) - th).abs());
            ev = ev.max((f64::from(rv) - v).abs());
        }
        (eth, ev)
    }

    /// A torque sequence that swings up through the speed clip, with out-of-range values.
    fn torques() -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut t: Vec<f32> = (0..10).map(|_| rng.random_range(-2.0..2.0)).collect();
        t.extend([2.0, 3.0, 2.0, 2.0, 2.0, 5.0, -1.0, -2.0, -2.5, 0.0]);
        t
    }

    #[test]
    fn tracks_gymnasium_closed_form() {
        let mut env = Pendulum::new();
        // Falls from near upright with the torque along the fall: exceeds 8 rad/s.
        let (eth, ev) = tracking_error(&mut env, 0.3, 1.0, &[2.0; 20]);
        eprintln!("pendulum tracking (speed clip active): max |dθ| {eth:.2e}, max |dθ̇| {ev:.2e}");
        assert!(eth < 1e-5 && ev < 1e-5, "dθ {eth}, dθ̇ {ev}");
        let (eth, ev) = tracking_error(&mut env, -2.0, -0.5, &torques());
        eprintln!("pendulum tracking (mixed torques): max |dθ| {eth:.2e}, max |dθ̇| {ev:.2e}");
        assert!(eth < 1e-5 && ev < 1e-5, "dθ {eth}, dθ̇ {ev}");
        // The swing-up run really hits the clip.
        env.reset_to(0.3, 1.0);
        let top = (0..20)
            .map(|_| env.step(&[2.0]).unwrap().obs[2].abs())
            .fold(0.0, f32::max);
        assert_eq!(top, MAX_SPEED);
    }

    /// Prints how the tracking error depends on the substep count, and checks that one
    /// substep is the best choice.
    #[test]
    fn substep_choice_report() {
        let mut best = (0, f64::INFINITY);
        for n in [1, 2, 4, 8] {
            let mut env = Pendulum::with_substeps(n);
            let (eth, ev) = tracking_error(&mut env, -2.0, -0.5, &torques());
            let (eth2, ev2) = tracking_error(&mut env, 0.3, 1.0, &[2.0; 20]);
            eprintln!(
                "substeps {n}: mixed dθ {eth:.2e} dθ̇ {ev:.2e}; swing-up dθ {eth2:.2e} dθ̇ {ev2:.2e}"
            );
            let worst = eth.max(ev).max(eth2).max(ev2);
            if worst < best.1 {
                best = (n, worst);
            }
        }
        assert_eq!(best.0, SUBSTEPS);
    }

    #[test]
    fn signs_match_gymnasium() {
        let mut env = Pendulum::new();
        // Gravity pushes away from upright.
        env.reset_to(0.1, 0.0);
        env.step(&[0.0]).unwrap();
        assert!(env.state().0 > 0.1 && env.state().1 > 0.0);
        // Positive torque increases θ from rest at the bottom.
        env.reset_to(PI, 0.0);
        env.step(&[2.0]).unwrap();
        let (th, v) = env.state();
        assert!(v > 0.0, "θ̇ {v}");
        assert!(angle_normalize(th - PI) > 0.0, "θ {th}");
        let expected_v = 3.0 * 2.0 * DT; // gravity torque vanishes at the bottom
        assert!((v - expected_v).abs() < 1e-4, "θ̇ {v} vs {expected_v}");
    }

    #[test]
    fn reward_formula_on_known_state() {
        let mut env = Pendulum::new();
        env.reset_to(1.0, -2.0);
        let r = env.step(&[3.0]).unwrap().reward; // clipped to 2
        let expected = -(1.0 + 0.1 * 4.0 + 0.001 * 4.0);
        assert!((r - expected).abs() < 1e-5, "{r} vs {expected}");
        // angle_normalize folds 2π + 0.5 onto 0.5 and -π - 0.5 onto π - 0.5.
        assert!((angle_normalize(2.0 * PI + 0.5) - 0.5).abs() < 1e-5);
        assert!((angle_normalize(-PI - 0.5) - (PI - 0.5)).abs() < 1e-5);
        env.reset_to(PI, 0.0);
        let r = env.step(&[0.0]).unwrap().reward;
        assert!((r + PI * PI).abs() < 1e-4, "{r}");
        // The first observation is [cos, sin, θ̇] of the state set.
        let obs = env.reset_to(0.5, 0.25);
        assert_eq!(obs, vec![0.5f32.cos(), 0.5f32.sin(), 0.25]);
    }

    #[test]
    fn reset_draws_within_gymnasium_ranges() {
        let mut env = Pendulum::new();
        let mut seen = Vec::new();
        for seed in 0..200 {
            env.reset(seed);
            let (th, v) = env.state();
            assert!(
                (-PI..=PI).contains(&th) && (-1.0..=1.0).contains(&v),
                "{th} {v}"
            );
            seen.push(th);
        }
        assert!(seen.iter().any(|&t| t > 2.5) && seen.iter().any(|&t| t < -2.5));
    }

    #[test]
    fn angle_stays_wrapped_while_spinning() {
        let mut env = Pendulum::new();
        env.reset_to(PI - 0.1, 8.0);
        for _ in 0..MAX_STEPS {
            let s = env.step(&[2.0]).unwrap();
            let (th, _) = env.state();
            assert!(th.abs() <= PI + 1e-6, "{th}");
            assert!((s.obs[0] - th.cos()).abs() < 1e-6);
        }
    }
}
