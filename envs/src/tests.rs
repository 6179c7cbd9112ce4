//! Tests every registered task through the registry and the `Env` trait.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use sqt_common::PhysicsEngine;

use crate::{make_env, Env, Step, StepError, ENV_NAMES};

fn random_action(env: &dyn Env, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let s = env.spec();
    (0..s.act_dim)
        .map(|i| rng.random_range(s.action_low[i]..=s.action_high[i]))
        .collect()
}

/// A full episode (up to `max` steps) from `seed` with actions from `action_seed`.
fn rollout(env: &mut dyn Env, seed: u64, action_seed: u64, max: usize) -> Vec<Step> {
    let mut rng = ChaCha8Rng::seed_from_u64(action_seed);
    let first = env.reset(seed);
    let mut out = vec![Step {
        obs: first,
        reward: 0.0,
        terminated: false,
        truncated: false,
    }];
    for _ in 0..max {
        let a = random_action(env, &mut rng);
        let s = env.step(&a).unwrap();
        let done = s.terminated || s.truncated;
        out.push(s);
        if done {
            break;
        }
    }
    out
}

fn bits(steps: &[Step]) -> Vec<u32> {
    steps
        .iter()
        .flat_map(|s| {
            s.obs.iter().map(|v| v.to_bits()).chain([
                s.reward.to_bits(),
                u32::from(s.terminated),
                u32::from(s.truncated),
            ])
        })
        .collect()
}

#[test]
fn specs_have_the_gymnasium_dims_and_bounds() {
    let p = make_env("pendulum", PhysicsEngine::Rapier).unwrap();
    let s = p.spec();
    assert_eq!((s.name.as_str(), s.obs_dim, s.act_dim), ("pendulum", 3, 1));
    assert_eq!(
        (s.action_low.clone(), s.action_high.clone()),
        (vec![-2.0], vec![2.0])
    );
    assert_eq!(
        (s.max_episode_steps, s.dt, s.default_start_steps),
        (200, 0.05, 1000)
    );

    let ip = make_env("inverted-pendulum", PhysicsEngine::Rapier).unwrap();
    let s = ip.spec();
    assert_eq!(
        (s.name.as_str(), s.obs_dim, s.act_dim),
        ("inverted-pendulum", 4, 1)
    );
    assert_eq!(
        (s.action_low.clone(), s.action_high.clone()),
        (vec![-3.0], vec![3.0])
    );
    assert_eq!((s.max_episode_steps, s.default_start_steps), (1000, 1000));
    assert!((s.dt - 0.04).abs() < 1e-7, "{}", s.dt);

    for name in ENV_NAMES {
        let mut env = make_env(name, PhysicsEngine::Rapier).unwrap();
        assert_eq!(env.spec().name, *name);
        assert_eq!(env.reset(0).len(), env.spec().obs_dim);
    }
}

#[test]
fn unknown_env_lists_the_known_ones() {
    let err = make_env("hoppr", PhysicsEngine::Rapier)
        .err()
        .expect("hoppr is not registered");
    let crate::MakeEnvError::Unknown(unknown) = &err else {
        panic!("{err:?}");
    };
    assert_eq!(unknown.name, "hoppr");
    let msg = err.to_string();
    assert!(msg.contains("unknown env `hoppr`"), "{msg}");
    assert!(
        msg.contains("pendulum") && msg.contains("inverted-pendulum") && msg.contains("hopper"),
        "{msg}"
    );
    assert!(msg.contains("mjcf:PATH"), "{msg}");
}

#[test]
fn envs_are_send() {
    fn assert_send<T: Send>(_: &T) {}
    for name in ENV_NAMES {
        let env = make_env(name, PhysicsEngine::Rapier).unwrap();
        assert_send(&env);
        // And really usable from another thread.
        let len = std::thread::spawn(move || {
            let mut env = env;
            rollout(env.as_mut(), 1, 2, 10).len()
        })
        .join()
        .unwrap();
        assert!(len > 1);
    }
}

#[test]
fn same_seed_is_bit_identical_and_seeds_differ() {
    for name in ENV_NAMES {
        let mut a = make_env(name, PhysicsEngine::Rapier).unwrap();
        let mut b = make_env(name, PhysicsEngine::Rapier).unwrap();
        let max = a.spec().max_episode_steps as usize;
        // `a` runs another episode first: a reset must not depend on history.
        rollout(a.as_mut(), 77, 5, max);
        let ra = rollout(a.as_mut(), 42, 9, max);
        let rb = rollout(b.as_mut(), 42, 9, max);
        assert_eq!(
            bits(&ra),
            bits(&rb),
            "{name}: same seed, different trajectory"
        );
        let last = ra.last().unwrap();
        assert!(
            last.terminated || last.truncated,
            "{name}: episode did not end"
        );
        let rc = rollout(b.as_mut(), 43, 9, max);
        assert_ne!(ra[0].obs, rc[0].obs, "{name}: seeds 42 and 43 start alike");
        assert_ne!(
            bits(&ra),
            bits(&rc),
            "{name}: seeds 42 and 43 give one trajectory"
        );
    }
}

#[test]
fn no_nan_over_20k_random_steps() {
    for name in ENV_NAMES {
        let mut env = make_env(name, PhysicsEngine::Rapier).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut seed = 0;
        let mut obs = env.reset(seed);
        let mut max_abs = 0.0f32;
        for _ in 0..20_000 {
            assert!(obs.iter().all(|v| v.is_finite()), "{name}: {obs:?}");
            // Humanoid's contact forces are not clipped (newtons); its qpos and qvel are.
            let bounded = if *name == "humanoid" { 45 } else { obs.len() };
            max_abs = obs[..bounded].iter().fold(max_abs, |m, v| m.max(v.abs()));
            // Also out-of-range actions, which must be clipped.
            let a: Vec<f32> = random_action(env.as_ref(), &mut rng)
                .iter()
                .map(|v| v * 1.5)
                .collect();
            let s = env.step(&a).unwrap();
            assert!(s.reward.is_finite(), "{name}: reward {}", s.reward);
            obs = s.obs;
            if s.terminated || s.truncated {
                assert!(obs.iter().all(|v| v.is_finite()), "{name}: {obs:?}");
                seed += 1;
                obs = env.reset(seed);
            }
        }
        eprintln!("{name}: max |obs| {max_abs:.1}");
        assert!(max_abs < 100.0, "{name}: |obs| reached {max_abs}");
    }
}

#[test]
fn bad_actions_are_refused_and_leave_state_alone() {
    for name in ENV_NAMES {
        let mut a = make_env(name, PhysicsEngine::Rapier).unwrap();
        let mut b = make_env(name, PhysicsEngine::Rapier).unwrap();
        let n = a.spec().act_dim;
        assert_eq!(a.reset(3), b.reset(3));

        let err = a.step(&vec![0.1; n + 1]).unwrap_err();
        assert!(
            matches!(err, StepError::WrongActionDim { expected, got, .. } if expected == n && got == n + 1),
            "{err:?}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains(name)
                && msg.contains(&format!("{} values", n + 1))
                && msg.contains(&format!("{n} dim")),
            "{msg}"
        );
        assert!(a.step(&[]).is_err());

        let mut nan = vec![0.0; n];
        nan[n - 1] = f32::NAN;
        let err = a.step(&nan).unwrap_err();
        assert!(
            matches!(err, StepError::NonFiniteAction { index, .. } if index == n - 1),
            "{err:?}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains(name) && msg.contains("NaN") && msg.contains("not a finite"),
            "{msg}"
        );
        let err = a.step(&vec![f32::INFINITY; n]).unwrap_err();
        assert!(err.to_string().contains("inf"), "{err}");

        // The refused actions did not advance `a`: it still matches `b` bit for bit.
        let act: Vec<f32> = a.spec().action_high.iter().map(|h| 0.3 * h).collect();
        for _ in 0..3 {
            assert_eq!(a.step(&act).unwrap(), b.step(&act).unwrap(), "{name}");
        }
        // Out-of-range actions are clipped to the bound.
        let hi = a.spec().action_high.clone();
        let far: Vec<f32> = hi.iter().map(|h| h * 10.0).collect();
        assert_eq!(a.step(&far).unwrap(), b.step(&hi).unwrap(), "{name}");
    }
}

#[test]
fn stepping_needs_a_live_episode() {
    for name in ENV_NAMES {
        let mut env = make_env(name, PhysicsEngine::Rapier).unwrap();
        let zero = vec![0.0; env.spec().act_dim];
        let err = env.step(&zero).unwrap_err();
        assert!(matches!(err, StepError::NeedsReset { .. }), "{err:?}");
        assert!(err.to_string().contains("call reset"), "{err}");
        env.reset(0);
        assert!(env.step(&zero).is_ok());
    }
}

#[test]
fn pendulum_truncates_at_200_and_never_terminates() {
    let mut env = make_env("pendulum", PhysicsEngine::Rapier).unwrap();
    for seed in 0..3 {
        let steps = rollout(env.as_mut(), seed, seed, 1000);
        assert_eq!(steps.len(), 201, "reset obs + 200 steps");
        for s in &steps[1..200] {
            assert!(!s.terminated && !s.truncated);
            assert!(
                s.reward <= 0.0 && s.reward >= -(std::f32::consts::PI.powi(2) + 6.4 + 0.004) - 1e-4
            );
        }
        let last = steps.last().unwrap();
        assert!(last.truncated && !last.terminated);
        let err = env.step(&[0.0]).unwrap_err();
        assert!(matches!(err, StepError::NeedsReset { .. }));
    }
}

#[test]
fn inverted_pendulum_truncates_at_1000_when_balanced() {
    // A hand-tuned PD balancer keeps the pole up for the whole episode.
    let mut env = make_env("inverted-pendulum", PhysicsEngine::Rapier).unwrap();
    let mut obs = env.reset(0);
    for t in 1..=1000 {
        let a = (10.0 * obs[1] + 2.0 * obs[3] + 0.5 * obs[0] + 1.0 * obs[2]).clamp(-3.0, 3.0);
        let s = env.step(&[a]).unwrap();
        assert!(!s.terminated, "pole fell at step {t}: {:?}", s.obs);
        assert_eq!(s.reward, 1.0);
        assert_eq!(s.truncated, t == 1000, "step {t}");
        obs = s.obs;
    }
    assert!(env.step(&[0.0]).is_err());
}

/// Rotates `v` by the unit quaternion `q` = (x, y, z, w).
fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let (u, w) = ([q[0], q[1], q[2]], q[3]);
    let cross = |a: [f32; 3], b: [f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let t = cross(u, v).map(|c| 2.0 * c);
    let ut = cross(u, t);
    [0, 1, 2].map(|i| v[i] + w * t[i] + ut[i])
}

#[test]
fn pendulum_rod_pose_follows_the_angle() {
    let mut env = crate::Pendulum::new();
    for theta in [0.0f32, 0.7, -2.0, 3.0] {
        env.reset_to(theta, 0.5);
        let poses = env.body_poses();
        assert_eq!(poses.len(), 1);
        let rod = &poses[0];
        assert_eq!(rod.name, "rod");
        let crate::BodyShape::Capsule { b, .. } = rod.shape else {
            panic!("rod is a capsule: {:?}", rod.shape)
        };
        let tip = rotate(rod.orientation, b);
        let want = [theta.sin(), 0.0, theta.cos()];
        for i in 0..3 {
            assert!(
                (rod.position[i] + tip[i] - want[i]).abs() < 1e-5,
                "θ {theta}: tip {tip:?} at {:?}",
                rod.position
            );
        }
    }
}

#[test]
fn inverted_pendulum_poses_match_the_observation() {
    let mut env = make_env("inverted-pendulum", PhysicsEngine::Rapier).unwrap();
    let mut obs = env.reset(3);
    for _ in 0..5 {
        obs = env.step(&[0.2]).unwrap().obs;
    }
    let poses = env.body_poses();
    let names: Vec<&str> = poses.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["cart", "pole"]);
    assert!(
        (poses[0].position[0] - obs[0]).abs() < 1e-5,
        "{poses:?} {obs:?}"
    );
    // The pole's local +Z leans by the hinge angle about Y.
    let up = rotate(poses[1].orientation, [0.0, 0.0, 1.0]);
    assert!((up[0].atan2(up[2]) - obs[1]).abs() < 1e-5, "{up:?} {obs:?}");
}

/// Friction on a multibody link that cannot move along one of the contact's tangents: a
/// capsule on the planar robots' root chain (slide X, slide Z, hinge Y) on each kind of floor,
/// pushed along X with twice its friction force for 1 s, moves ½·μg·t² = 2.453 m (4.905 m
/// without friction). rapier 0.36.1 as published moved it 4.736 m on a half-space and 3.845 m
/// on a box: its per-tangent solve gave the Y tangent, whose effective mass is rounding
/// noise, the whole friction cone (vendor/README.md).
#[test]
fn a_planar_link_keeps_its_friction() {
    use crate::physics::{Sets, World};
    use rapier3d::prelude::*;
    let (mu, g) = (0.5, 9.81);
    for half_space in [true, false] {
        let mut sets = Sets::new();
        let floor = sets.bodies.insert(RigidBodyBuilder::fixed());
        let shape = if half_space {
            ColliderBuilder::halfspace(rapier3d::na::Unit::new_unchecked(Vector::Z))
        } else {
            ColliderBuilder::cuboid(500.0, 500.0, 0.5).translation(Vector::new(0.0, 0.0, -0.5))
        };
        sets.colliders
            .insert_with_parent(shape.friction(mu), floor, &mut sets.bodies);
        let dynamic = || {
            RigidBodyBuilder::dynamic()
                .can_sleep(false)
                .translation(Vector::new(0.0, 0.0, 0.1))
        };
        let anchor = sets.bodies.insert(RigidBodyBuilder::fixed());
        let slide_x = sets.bodies.insert(dynamic().additional_mass(1e-3));
        let slide_z = sets.bodies.insert(dynamic().additional_mass(1e-3));
        let link = sets.bodies.insert(dynamic());
        let capsule = ColliderBuilder::capsule_x(0.1, 0.05)
            .density(1000.0)
            .friction(mu);
        sets.colliders
            .insert_with_parent(capsule, link, &mut sets.bodies);
        let slide = |axis| {
            PrismaticJointBuilder::new(axis)
                .contacts_enabled(false)
                .build()
        };
        let hinge = RevoluteJointBuilder::new(Vector::Y).contacts_enabled(false);
        let chain: [(_, _, GenericJoint); 3] = [
            (anchor, slide_x, slide(Vector::X).into()),
            (slide_x, slide_z, slide(Vector::Z).into()),
            (slide_z, link, hinge.build().into()),
        ];
        for (parent, child, joint) in chain {
            sets.multibody_joints
                .insert(parent, child, joint, true)
                .unwrap();
        }
        let params = IntegrationParameters {
            dt: 0.01,
            ..IntegrationParameters::default()
        };
        let mut world = World::new(sets, params, Vector::new(0.0, 0.0, -g));
        for _ in 0..50 {
            world.step();
        }
        let mass = world.sets.bodies[link].mass();
        let x0 = world.sets.bodies[link].translation().x;
        for _ in 0..100 {
            let body = &mut world.sets.bodies[link];
            body.reset_forces(true);
            body.add_force(Vector::new(2.0 * mu * mass * g, 0.0, 0.0), true);
            world.step();
        }
        let moved = world.sets.bodies[link].translation().x - x0;
        let want = 0.5 * mu * g;
        assert!(
            (moved - want).abs() < 0.01 * want,
            "half-space {half_space}: moved {moved} m, {want} m with friction"
        );
    }
}
