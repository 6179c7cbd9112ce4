//! `inverted-pendulum`: Gymnasium's InvertedPendulum-v5 as a rapier3d multibody.
//!
//! The model follows `inverted_pendulum.xml` (the project's own numbers, not the file):
//!
//! - a collider-less fixed anchor; a cart on a slider along world X (limit ±1 m); a pole on a
//!   hinge about world +Y at the cart's origin (limit ±90°); damping 1 and armature 0 on both
//!   DoFs (rapier's default angular damping of 0.1 is overridden);
//! - masses and inertias of the XML's capsule geoms at density 1000, given to the bodies as
//!   explicit mass properties: the cart capsule along X, radius 0.1, half-length 0.1
//!   (≈ 10.47 kg); the pole capsule from (0, 0, 0) to (0.001, 0, 0.6), radius 0.049
//!   (≈ 5.02 kg). No body has a collider, so there are no contacts at all, as in the XML
//!   (`contype = 0`);
//! - gravity 9.81 along −Z; physics timestep 0.02 s, frame skip 2 (dt 0.04 s);
//! - action: one value in [−3, 3], clipped; the motor has gear 100, so the slider gets the
//!   generalized force 100·a. It is applied as a world-X body force on the cart, which rapier
//!   maps through Jᵀ to exactly that generalized force on the slider (and nothing on the
//!   hinge, whose axis passes through the cart's origin). The equal and opposite reaction
//!   would act on the fixed anchor, so it is left out;
//! - obs `[cart x, pole angle, cart velocity, pole angular velocity]`;
//! - reward 1 per step while not terminated (v5: `int(not terminated)`); terminated when
//!   |angle| > 0.2 or any observation is not finite; truncated after 1000 steps (as with
//!   Gymnasium's `TimeLimit`, a step can be both);
//! - reset: qpos and qvel each get U(−0.01, 0.01) noise (qpos first), from a ChaCha8 RNG
//!   seeded with the reset seed.
//!
//! **Integrator.** MuJoCo uses RK4 at 0.02 s; rapier integrates with semi-implicit Euler per
//! substep, so its error against the exact dynamics halves with each doubling of substeps.
//! [`SUBSTEPS`] = 4 was chosen against an f64 RK4 solution of the same Lagrangian
//! (`tracks_rk4_reference` states the tolerance, `substep_choice_report` prints the errors):
//! over 12 env steps the pole angle is within 1.2e-3 rad of it (1 substep: 4.6e-3, 2: 2.4e-3,
//! 8: 6.2e-4). Measured mean random-policy episode length over 20 000 episodes: 5.99 with 4
//! substeps, 6.06 with 16, 6.07 for the RK4 reference model itself; MuJoCo's is 6.2. Two
//! substeps would be about 1.45× faster at 2× the integration error.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;
use sqt_common::EnvSpec;

use crate::physics::{Sets, ShownBody, World};
use crate::{check_action, BodyPose, BodyShape, Env, Step, StepError};

/// Registry name.
pub const NAME: &str = "inverted-pendulum";
/// Physics timestep (s).
pub const TIMESTEP: f32 = 0.02;
/// Physics steps per env step.
pub const FRAME_SKIP: usize = 2;
/// Motor gear on the slider.
pub const GEAR: f32 = 100.0;
/// Control range.
pub const MAX_ACTION: f32 = 3.0;
/// Gravity (m/s²).
pub const G: f32 = 9.81;
/// Geom density (kg/m³).
pub const DENSITY: f32 = 1000.0;
/// Viscous damping on both joints.
pub const DAMPING: f32 = 1.0;
/// Pole angle beyond which the episode terminates (rad).
pub const MAX_ANGLE: f32 = 0.2;
/// Reset noise half-width on qpos and qvel.
pub const RESET_NOISE: f32 = 0.01;
/// Episode length.
pub const MAX_STEPS: u32 = 1000;
/// Rapier substeps per physics step.
pub const SUBSTEPS: usize = 4;
/// Pole capsule end points (in the pole frame) and radius.
pub const POLE: ([f32; 3], [f32; 3], f32) = ([0.0, 0.0, 0.0], [0.001, 0.0, 0.6], 0.049);
/// Cart capsule end points (along X) and radius.
pub const CART: ([f32; 3], [f32; 3], f32) = ([-0.1, 0.0, 0.0], [0.1, 0.0, 0.0], 0.1);

fn capsule(c: ([f32; 3], [f32; 3], f32)) -> MassProperties {
    MassProperties::from_capsule(
        DENSITY,
        Vector::from_array(c.0),
        Vector::from_array(c.1),
        c.2,
    )
}

/// The InvertedPendulum-v5 task on a rapier multibody.
pub struct InvertedPendulum {
    spec: EnvSpec,
    world: World,
    cart: RigidBodyHandle,
    pole: RigidBodyHandle,
    slider: MultibodyJointHandle,
    hinge: MultibodyJointHandle,
    steps: u32,
    live: bool,
}

impl InvertedPendulum {
    /// Builds the task with [`SUBSTEPS`] rapier substeps per physics step.
    pub fn new() -> Self {
        Self::with_substeps(SUBSTEPS)
    }

    /// Builds the task with `substeps` rapier substeps per physics step (for measurements;
    /// the registry uses [`SUBSTEPS`]).
    pub fn with_substeps(substeps: usize) -> Self {
        let mut sets = Sets::new();
        let body = |m| {
            RigidBodyBuilder::dynamic()
                .additional_mass_properties(m)
                .can_sleep(false)
                .angular_damping(0.0)
                .linear_damping(0.0)
        };
        let anchor = sets.bodies.insert(RigidBodyBuilder::fixed());
        let cart = sets.bodies.insert(body(capsule(CART)));
        let pole = sets.bodies.insert(body(capsule(POLE)));
        let slider = PrismaticJointBuilder::new(Vector::X).limits([-1.0, 1.0]);
        let hinge = RevoluteJointBuilder::new(Vector::Y)
            .limits([-std::f32::consts::FRAC_PI_2, std::f32::consts::FRAC_PI_2])
            .contacts_enabled(false);
        let slider = sets
            .multibody_joints
            .insert(anchor, cart, slider.contacts_enabled(false), true)
            .expect("anchor-cart joint forms a tree");
        let hinge = sets
            .multibody_joints
            .insert(cart, pole, hinge, true)
            .expect("cart-pole joint forms a tree");
        World::finish_model(&mut sets, &[(slider, DAMPING, 0.0), (hinge, DAMPING, 0.0)]);

        let params = IntegrationParameters {
            dt: TIMESTEP,
            num_solver_iterations: substeps,
            ..IntegrationParameters::default()
        };
        let world = World::new(sets, params, Vector::new(0.0, 0.0, -G));
        let spec = EnvSpec {
            name: NAME.to_owned(),
            obs_dim: 4,
            act_dim: 1,
            action_low: vec![-MAX_ACTION],
            action_high: vec![MAX_ACTION],
            max_episode_steps: MAX_STEPS,
            dt: TIMESTEP * FRAME_SKIP as f32,
            default_start_steps: 1000,
        };
        Self {
            spec,
            world,
            cart,
            pole,
            slider,
            hinge,
            steps: 0,
            live: false,
        }
    }

    /// The current `[x, angle, ẋ, angle rate]` (qpos then qvel).
    pub fn state(&self) -> [f32; 4] {
        let (x, xd) = self.world.dof(self.slider, 0);
        let (a, ad) = self.world.dof(self.hinge, 3);
        [x, a, xd, ad]
    }

    /// Starts an episode from the given `[x, angle, ẋ, angle rate]` instead of a seeded draw.
    pub fn reset_to(&mut self, s: [f32; 4]) -> Vec<f32> {
        self.world.restore();
        self.world.displace_dof(self.slider, s[0], s[2]);
        self.world.displace_dof(self.hinge, s[1], s[3]);
        self.world.sync_poses(self.slider);
        self.steps = 0;
        self.live = true;
        self.state().to_vec()
    }
}

impl Default for InvertedPendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Env for InvertedPendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut s = [0.0f32; 4];
        for v in &mut s {
            *v = rng.random_range(-RESET_NOISE..RESET_NOISE);
        }
        self.reset_to(s)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, StepError> {
        check_action(&self.spec, action)?;
        if !self.live {
            return Err(StepError::NeedsReset {
                env: self.spec.name.clone(),
            });
        }
        let force = GEAR * action[0].clamp(-MAX_ACTION, MAX_ACTION);
        // The slider axis is world X at every x (its parent is the fixed anchor). Forces
        // persist until reset, so the control is held over the frame skip.
        let cart = &mut self.world.sets.bodies[self.cart];
        cart.reset_forces(false);
        cart.add_force(Vector::new(force, 0.0, 0.0), true);
        for _ in 0..FRAME_SKIP {
            self.world.step();
        }
        let obs = self.state();
        let terminated = !obs.iter().all(|v| v.is_finite()) || obs[1].abs() > MAX_ANGLE;
        self.steps += 1;
        let truncated = self.steps >= MAX_STEPS;
        self.live = !(terminated || truncated);
        Ok(Step {
            obs: obs.to_vec(),
            reward: if terminated { 0.0 } else { 1.0 },
            terminated,
            truncated,
        })
    }

    /// The cart and the pole: the capsules of InvertedPendulum-v5's geoms.
    fn body_poses(&self) -> Vec<BodyPose> {
        let capsule =
            |(a, b, radius): ([f32; 3], [f32; 3], f32)| BodyShape::Capsule { a, b, radius };
        self.world.body_poses(&[
            ShownBody {
                name: "cart",
                handle: self.cart,
                colliders: None,
                shape: capsule(CART),
            },
            ShownBody {
                name: "pole",
                handle: self.pole,
                colliders: None,
                shape: capsule(POLE),
            },
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Capsule mass and inertia about an axis through the centre, perpendicular to the
    /// capsule's axis: cylinder plus two hemispheres (the formula MuJoCo uses), in f64.
    fn capsule_mass_inertia(half_len: f64, r: f64) -> (f64, f64) {
        use std::f64::consts::PI;
        let rho = f64::from(DENSITY);
        let m_cyl = rho * PI * r * r * 2.0 * half_len;
        let m_sph = rho * 4.0 / 3.0 * PI * r * r * r;
        let i_cyl = m_cyl * (3.0 * r * r + 4.0 * half_len * half_len) / 12.0;
        let i_sph = m_sph * (0.4 * r * r + half_len * half_len + 0.75 * half_len * r);
        (m_cyl + m_sph, i_cyl + i_sph)
    }

    /// Model parameters in f64: (cart mass, pole mass, pole COM (x, z), pole inertia about
    /// the hinge).
    fn model() -> (f64, f64, f64, f64, f64) {
        let (mc, _) = capsule_mass_inertia(0.1, 0.1);
        let half = (0.001f64.powi(2) + 0.6f64.powi(2)).sqrt() / 2.0;
        let (mp, ip) = capsule_mass_inertia(half, 0.049);
        let (cx, cz) = (0.0005, 0.3);
        (mc, mp, cx, cz, ip + mp * (cx * cx + cz * cz))
    }

    /// The cart-pole Lagrangian with damping: q = (x, φ); the pole COM sits at
    /// (x + cx cos φ + cz sin φ, −cx sin φ + cz cos φ).
    fn accel(s: [f64; 4], force: f64) -> [f64; 4] {
        let (mc, mp, cx, cz, j) = model();
        let (g, d) = (f64::from(G), f64::from(DAMPING));
        let [_, phi, xd, phid] = s;
        let px = cx * phi.cos() + cz * phi.sin();
        let a = -cx * phi.sin() + cz * phi.cos(); // d(px)/dφ
                                                  // [mc+mp, mp a; mp a, j] [ẍ; φ̈] = [F − d ẋ + mp px φ̇²; mp g px − d φ̇]
        let (m11, m12, m22) = (mc + mp, mp * a, j);
        let f1 = force - d * xd + mp * px * phid * phid;
        let f2 = mp * g * px - d * phid;
        let det = m11 * m22 - m12 * m12;
        let xdd = (m22 * f1 - m12 * f2) / det;
        let phidd = (m11 * f2 - m12 * f1) / det;
        [xd, phid, xdd, phidd]
    }

    fn rk4(s: [f64; 4], force: f64, dt: f64) -> [f64; 4] {
        let add = |a: [f64; 4], b: [f64; 4], h: f64| std::array::from_fn(|i| a[i] + h * b[i]);
        let k1 = accel(s, force);
        let k2 = accel(add(s, k1, dt / 2.0), force);
        let k3 = accel(add(s, k2, dt / 2.0), force);
        let k4 = accel(add(s, k3, dt), force);
        std::array::from_fn(|i| s[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
    }

    /// Max |error| per state component between rapier and a fine RK4 over `actions`.
    fn tracking_error(env: &mut InvertedPendulum, s0: [f32; 4], actions: &[f32]) -> [f64; 4] {
        env.reset_to(s0);
        let mut s: [f64; 4] = s0.map(f64::from);
        let mut err = [0.0f64; 4];
        for &a in actions {
            let st = env.step(&[a]).unwrap();
            assert!(
                !st.terminated,
                "the reference run must stay inside |angle| <= 0.2"
            );
            let force = f64::from(GEAR * a.clamp(-MAX_ACTION, MAX_ACTION));
            for _ in 0..FRAME_SKIP * 100 {
                s = rk4(s, force, f64::from(TIMESTEP) / 100.0);
            }
            for i in 0..4 {
                err[i] = err[i].max((f64::from(st.obs[i]) - s[i]).abs());
            }
        }
        err
    }

    fn sci(v: &[f64]) -> String {
        v.iter()
            .map(|e| format!("{e:.2e}"))
            .collect::<Vec<_>>()
            .join(" ")
    }

    fn actions() -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        (0..12).map(|_| rng.random_range(-0.3..0.3)).collect()
    }

    #[test]
    fn masses_match_mujoco() {
        let (mc, mp, ..) = model();
        assert!(
            (mc - 10.47).abs() < 0.01 && (mp - 5.02).abs() < 0.01,
            "{mc} {mp}"
        );
        let (c, p) = (capsule(CART), capsule(POLE));
        assert!((f64::from(c.mass()) - mc).abs() < 1e-3 && (f64::from(p.mass()) - mp).abs() < 1e-3);
        let env = InvertedPendulum::new();
        let m = env.world.sets.bodies[env.cart].mass();
        assert!((f64::from(m) - mc).abs() < 1e-3, "cart body mass {m}");
    }

    #[test]
    fn tracks_rk4_reference() {
        let mut env = InvertedPendulum::new();
        let err = tracking_error(&mut env, [0.0, 0.02, 0.0, -0.05], &actions());
        eprintln!(
            "inverted-pendulum vs RK4, max |err| [x, φ, ẋ, φ̇]: {}",
            sci(&err)
        );
        assert!(err[0] < 2e-3 && err[1] < 2e-3, "{err:?}");
        assert!(err[2] < 2e-2 && err[3] < 2e-2, "{err:?}");
    }

    /// Prints how the error against RK4 depends on the substeps, and checks that it shrinks
    /// roughly in proportion (a first-order integrator converging to the same dynamics).
    #[test]
    fn substep_choice_report() {
        let mut prev = f64::INFINITY;
        for n in [1, 2, 4, 8] {
            let mut env = InvertedPendulum::with_substeps(n);
            let err = tracking_error(&mut env, [0.0, 0.02, 0.0, -0.05], &actions());
            eprintln!("substeps {n}: max |err| [x, φ, ẋ, φ̇] {}", sci(&err));
            assert!(err[1] < 0.7 * prev, "angle error {} after {prev}", err[1]);
            prev = err[1];
        }
    }

    #[test]
    fn signs_match_mujoco() {
        let mut env = InvertedPendulum::new();
        // Pushing the cart +x moves it +x and tips the pole back (negative angle).
        env.reset_to([0.0; 4]);
        let s = env.step(&[1.0]).unwrap().obs;
        assert!(
            s[0] > 0.0 && s[2] > 0.0 && s[1] < 0.0 && s[3] < 0.0,
            "{s:?}"
        );
        // A pole leaning +angle (towards +x) falls further that way.
        env.reset_to([0.0, 0.05, 0.0, 0.0]);
        let s = env.step(&[0.0]).unwrap().obs;
        assert!(s[1] > 0.05 && s[3] > 0.0, "{s:?}");
    }

    #[test]
    fn terminates_when_the_pole_falls() {
        for a in [0.0, 0.5, -1.0] {
            let mut env = InvertedPendulum::new();
            env.reset(11);
            let mut n = 0;
            loop {
                let s = env.step(&[a]).unwrap();
                n += 1;
                if s.terminated {
                    assert_eq!(s.reward, 0.0);
                    assert!(s.obs[1].abs() > MAX_ANGLE);
                    assert!(!s.truncated);
                    break;
                }
                assert_eq!(s.reward, 1.0);
                assert!(n < 500, "constant action {a} never let the pole fall");
            }
            assert!(matches!(
                env.step(&[0.0]),
                Err(StepError::NeedsReset { .. })
            ));
        }
    }

    /// Mean episode length under a uniform random policy; MuJoCo's is 6.2.
    fn random_policy_length(episodes: u64) -> f64 {
        let mut env = InvertedPendulum::new();
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let mut total = 0u64;
        for ep in 0..episodes {
            env.reset(1000 + ep);
            loop {
                total += 1;
                let s = env.step(&[rng.random_range(-3.0..3.0)]).unwrap();
                if s.terminated || s.truncated {
                    break;
                }
            }
        }
        total as f64 / episodes as f64
    }

    #[test]
    fn random_policy_episode_length_is_sane() {
        let len = random_policy_length(2000);
        eprintln!("inverted-pendulum random-policy mean episode length {len:.2} (MuJoCo 6.2)");
        // Within ±20 % of MuJoCo's 6.2.
        assert!((5.0..=7.5).contains(&len), "{len}");
    }

    #[test]
    fn reset_noise_is_small_and_seeded() {
        let mut env = InvertedPendulum::new();
        let a = env.reset(5);
        assert!(a.iter().all(|v| v.abs() <= RESET_NOISE), "{a:?}");
        assert!(a.iter().any(|&v| v != 0.0));
        assert_eq!(env.reset(5), a);
        assert_ne!(env.reset(6), a);
    }
}
