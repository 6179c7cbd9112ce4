//! Bodies welded to their parent merged into the parent's link (`compact::merge_welded_bodies`):
//! the same mass, inertia, DoFs and observation layout as the loader's fixed joints, the
//! same motion, and contact forces still told apart per MJCF body.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;

use super::rapier_env::multibody_of_ref;
use super::*;
use crate::Env;

/// A free-root sphere on three welded legs, each turned and offset differently, one carrying
/// a hinged tail: it exercises the welded bodies' poses (Ant's sit at the torso's origin
/// unturned, Humanoid's feet are only offset).
const TRIPOD_XML: &str = r#"
<mujoco model="tripod">
  <option timestep="0.01"/>
  <default><geom density="500" friction="1"/></default>
  <worldbody>
    <body name="torso" pos="0 0 0.42">
      <joint name="root" type="free" damping="0" armature="0"/>
      <geom type="sphere" size="0.1"/>
      <body name="leg1" pos="0.18 0 -0.05" euler="0 -20 15">
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03"/>
      </body>
      <body name="leg2" pos="-0.09 0.16 -0.05" euler="15 10 120">
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03"/>
      </body>
      <body name="leg3" pos="-0.09 -0.16 -0.05" euler="-15 10 240">
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03"/>
        <body name="tail" pos="0.05 0 -0.1" euler="0 0 30">
          <joint name="wag" type="hinge" axis="1 0 0" range="-40 40" damping="0.1"/>
          <geom type="capsule" fromto="0 0 0 0 0.15 0" size="0.02"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="wag" gear="1" ctrlrange="-1 1"/></actuator>
  SENSORS
</mujoco>"#;

const TRIPOD_TASK: &str = r#"
name = "tripod"
model = "tripod.xml"
torso = "torso"
frame_skip = 5
obs_skip_qpos = 2
contact_forces = true
contact_force_clip = inf
forward = "qpos0"
reset_qpos_noise = 0.0
reset_qvel_noise = 0.0
reset_qvel_noise_kind = "uniform"

[reward]
forward = 1.0
ctrl = 0.0

[physics]
substeps = 2
floor_friction = 1.0
"#;

fn tripod(merge: bool, sensors: &str, torso: &str) -> Locomotion {
    let mut task = TaskFile::parse(TRIPOD_TASK, Path::new("tripod.toml")).unwrap();
    task.physics.merge_welded_bodies = merge;
    task.torso = torso.into();
    let xml = TRIPOD_XML.replace("SENSORS", sensors);
    Locomotion::from_mjcf_str(task, &xml, Path::new(".")).unwrap()
}

fn builtin(name: &str, merge: bool) -> Locomotion {
    let b = BUILTINS.iter().find(|b| b.name == name).unwrap();
    let mut task = TaskFile::parse(b.task, Path::new("task.toml")).unwrap();
    task.physics.merge_welded_bodies = merge;
    Locomotion::from_mjcf_str(task, b.model, Path::new(".")).unwrap()
}

fn links(env: &Locomotion) -> usize {
    multibody_of_ref(&env.world.sets, env.torso).0.num_links()
}

/// The robot's composite mass properties in the torso's frame.
fn composite(env: &Locomotion) -> MassProperties {
    let bodies = &env.world.sets.bodies;
    let to_torso = bodies[env.torso].position().inverse();
    env.world
        .sets
        .multibody_joints
        .multibodies()
        .flat_map(|mb| mb.links())
        .map(|l| {
            let rb = &bodies[l.rigid_body_handle()];
            rb.mass_properties()
                .local_mprops
                .transform_by(&(to_torso * rb.position()))
        })
        .fold(MassProperties::default(), |a, b| a + b)
}

/// Ant (13 links → 9), Humanoid (feet: 20 → 18) and the tripod (5 → 2): the same total
/// mass, centre of mass and inertia about it in the torso's frame, DoFs and dims.
#[test]
fn merged_welds_keep_mass_inertia_dofs_and_dims() {
    let cases = [
        ("ant", builtin("ant", true), builtin("ant", false), 4),
        (
            "humanoid",
            builtin("humanoid", true),
            builtin("humanoid", false),
            2,
        ),
        (
            "tripod",
            tripod(true, "", "torso"),
            tripod(false, "", "torso"),
            3,
        ),
    ];
    for (name, mut merged, mut welded, fewer) in cases {
        merged.reset_to(&vec![0.0; merged.nq], &vec![0.0; merged.nv]);
        welded.reset_to(&vec![0.0; welded.nq], &vec![0.0; welded.nv]);
        assert_eq!(links(&merged) + fewer, links(&welded), "{name}");
        assert_eq!((merged.nq, merged.nv), (welded.nq, welded.nv), "{name}");
        assert_eq!(merged.spec(), welded.spec(), "{name}");
        let (m, w) = (composite(&merged), composite(&welded));
        // f32 sums of parts; the inertia also goes through principal axes (an eigen
        // decomposition, near-degenerate for Ant: Ixx ≈ Iyy), good to ~3e-5.
        let close = |a: f32, b: f32, scale: f32| (a - b).abs() <= 1e-4 * scale;
        assert!(close(m.mass(), w.mass(), w.mass()), "{name}: mass");
        assert!(
            close(merged.total_mass(), welded.total_mass(), w.mass()),
            "{name}: total mass"
        );
        for k in 0..3 {
            assert!(close(m.local_com[k], w.local_com[k], 1.0), "{name}: com");
        }
        let (im, iw) = (
            m.reconstruct_inertia_matrix(),
            w.reconstruct_inertia_matrix(),
        );
        let scale = iw.to_cols_array().iter().fold(0f32, |a, v| a.max(v.abs()));
        for (a, b) in im.to_cols_array().iter().zip(iw.to_cols_array()) {
            assert!(close(*a, b, scale), "{name}: inertia {im:?} vs {iw:?}");
        }
    }
}

/// A task without its floor and health rule (see [`merged_welds_move_as_the_welded_robot`]),
/// with `substeps` if given.
fn in_the_air(name: &str, merge: bool, substeps: Option<usize>) -> Locomotion {
    let (mut task, xml) = match BUILTINS.iter().find(|b| b.name == name) {
        Some(b) => (
            TaskFile::parse(b.task, Path::new("task.toml")).unwrap(),
            super::tests::without_floor(b.model),
        ),
        None => (
            TaskFile::parse(TRIPOD_TASK, Path::new("tripod.toml")).unwrap(),
            TRIPOD_XML.replace("SENSORS", ""),
        ),
    };
    task.physics.merge_welded_bodies = merge;
    task.physics.floor_friction = None;
    task.healthy = None;
    if let Some(n) = substeps {
        task.physics.substeps = n;
    }
    Locomotion::from_mjcf_str(task, &xml, Path::new(".")).unwrap()
}

/// The largest difference of two observations, relative to 1 + |value|.
fn obs_gap(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
        .fold(0.0, f32::max)
}

/// Merged and welded robots move alike under zero, fixed and random actions from the same
/// noisy reset, joint limits and motors on the re-anchored joints included; every observed
/// term is compared (qpos, qvel, Humanoid's cinert and cvel), 10 env steps.
///
/// Not bit for bit, and the bound is 1e-2 (relative to 1 + |value|; measured: Ant 4e-3,
/// Humanoid and the tripod 1e-5): rapier integrates the velocity-dependent (Coriolis,
/// gyroscopic) terms semi-implicitly per link, so one link for a rigid pair is another
/// discretization of the same dynamics. The gap is O(dt^1.5–2): after one Ant step at 70 %
/// of the control range it is 5e-3, 1.5e-3, 5e-4, 1.4e-4 and 2.4e-5 with 1, 2, 4, 8 and 16
/// substeps (checked below). Without the floor: landings part them further (2e-2 in qpos
/// at the Ant's first one), as the contact impulses come from one PGS iteration per substep
/// over contacts listed in another order; 100 iterations bring that to 1e-3.
#[test]
fn merged_welds_move_as_the_welded_robot() {
    for name in ["ant", "humanoid", "tripod"] {
        let (mut merged, mut welded) =
            (in_the_air(name, true, None), in_the_air(name, false, None));
        let spec = merged.spec().clone();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for policy in ["zero", "fixed", "random"] {
            // At 30 % of the control range: harder, and a joint limit is reached within the
            // 10 steps, at a step that a 1e-5 gap can shift (limits act once crossed), after
            // which the two part by whole velocities (Humanoid at 70 %: 4.6 rad/s).
            let fixed: Vec<f32> = (0..spec.act_dim)
                .map(|i| 0.3 * spec.action_high[i] * if i % 2 == 0 { 1.0 } else { -1.0 })
                .collect();
            // Equal up to rounding: Humanoid's cinert and cvel are sums over other parts.
            let gap = obs_gap(&merged.reset(11), &welded.reset(11));
            assert!(gap < 1e-5, "{name}: reset gap {gap}");
            let mut worst = 0f32;
            for _ in 0..10 {
                let a: Vec<f32> = match policy {
                    "zero" => vec![0.0; spec.act_dim],
                    "fixed" => fixed.clone(),
                    _ => (0..spec.act_dim)
                        .map(|i| 0.3 * rng.random_range(spec.action_low[i]..=spec.action_high[i]))
                        .collect(),
                };
                let (m, w) = (merged.step(&a).unwrap(), welded.step(&a).unwrap());
                worst = worst.max(obs_gap(&m.obs, &w.obs));
            }
            eprintln!("{name}, {policy}: largest gap {worst:.1e}");
            assert!(worst < 1e-2, "{name}, {policy}: gap {worst}");
        }
    }
    // The gap is one of discretization: it shrinks with the substep.
    let first_step_gap = |substeps| {
        let (mut m, mut w) = (
            in_the_air("ant", true, Some(substeps)),
            in_the_air("ant", false, Some(substeps)),
        );
        m.reset(11);
        w.reset(11);
        let a = [0.7, -0.7, 0.7, -0.7, 0.7, -0.7, 0.7, -0.7];
        obs_gap(&m.step(&a).unwrap().obs, &w.step(&a).unwrap().obs)
    };
    let (coarse, fine) = (first_step_gap(2), first_step_gap(8));
    assert!(
        fine < coarse / 5.0,
        "2 substeps {coarse}, 8 substeps {fine}"
    );
}

/// The contact force on a merged leg is its own MJCF body's row: the tripod standing on its
/// three welded legs has the torso's row at zero and each leg's pushing up, together
/// carrying its weight, as when the legs are links of their own. The rows are averaged over
/// 80 steps at rest: with the legs as links, their normal impulses rise to 107 % of the
/// weight for about steps 36–50 while the torso moves less than 1e-4 m, then go back.
#[test]
fn a_merged_body_keeps_its_contact_force_row() {
    for merge in [true, false] {
        let mut env = tripod(merge, "", "torso");
        env.reset_to(&vec![0.0; env.nq], &vec![0.0; env.nv]);
        for _ in 0..30 {
            env.step(&[0.0]).unwrap();
        }
        let window = 80;
        let mut up = vec![0.0f32; 3];
        for _ in 0..window {
            let s = env.step(&[0.0]).unwrap();
            // Rows: torso, leg1, leg2, leg3, tail.
            let cf = &s.obs[env.spec().obs_dim - 30..];
            assert!(
                cf[..6].iter().all(|&f| f == 0.0),
                "merge {merge}: torso {cf:?}"
            );
            assert!(
                cf[24..].iter().all(|&f| f == 0.0),
                "merge {merge}: tail {cf:?}"
            );
            for (b, u) in up.iter_mut().enumerate() {
                *u += cf[6 * (b + 1) + 5] / window as f32;
            }
        }
        let weight = env.total_mass() * 9.81;
        assert!(
            up.iter().all(|&f| f > 0.1 * weight),
            "merge {merge}: {up:?}"
        );
        let total: f32 = up.iter().sum();
        assert!(
            (total - weight).abs() < 0.05 * weight,
            "merge {merge}: {total} N for a weight of {weight} N"
        );
    }
}

/// A welded body something refers to stays a link: the task's torso, or a body a sensor
/// reads.
#[test]
fn welded_bodies_named_elsewhere_are_not_merged() {
    let all = links(&tripod(true, "", "torso"));
    assert_eq!(links(&tripod(true, "", "leg2")), all + 1);
    let sensor = r#"<sensor><framepos objtype="body" objname="leg1"/></sensor>"#;
    assert_eq!(links(&tripod(true, sensor, "torso")), all + 1);
}
