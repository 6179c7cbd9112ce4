//! One body of an evaluation rollout as a Foxglove `SceneEntity`: its primitive shapes, posed
//! and coloured (a capsule becomes a cylinder between two spheres).

use serde_json::{json, Value};
use sqt_envs::{BodyPose, BodyShape};

fn vec3(v: [f32; 3]) -> Value {
    json!({ "x": v[0], "y": v[1], "z": v[2] })
}

fn quat(q: [f32; 4]) -> Value {
    json!({ "x": q[0], "y": q[1], "z": q[2], "w": q[3] })
}

/// Hamilton product a·b of (x, y, z, w) quaternions.
fn quat_mul(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// `v` rotated by the unit quaternion `q`.
fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let p = quat_mul(
        quat_mul(q, [v[0], v[1], v[2], 0.0]),
        [-q[0], -q[1], -q[2], q[3]],
    );
    [p[0], p[1], p[2]]
}

/// The shortest rotation taking +Z to the unit vector `d`.
fn z_to(d: [f32; 3]) -> [f32; 4] {
    let w = 1.0 + d[2];
    if w < 1e-6 {
        return [1.0, 0.0, 0.0, 0.0];
    }
    let q = [-d[1], d[0], 0.0, w];
    let n = q.iter().map(|c| c * c).sum::<f32>().sqrt();
    q.map(|c| c / n)
}

const BODY_COLOR: [f32; 4] = [0.2, 0.5, 0.9, 1.0];

fn primitive(position: [f32; 3], orientation: [f32; 4], size: [f32; 3]) -> Value {
    let [r, g, b, a] = BODY_COLOR;
    json!({
        "pose": { "position": vec3(position), "orientation": quat(orientation) },
        "size": vec3(size),
        "color": { "r": r, "g": g, "b": b, "a": a },
    })
}

/// A body's Foxglove entity: its shape as cubes, spheres and cylinders in the world frame (a
/// capsule is a cylinder with a sphere at each end).
pub(super) fn scene_entity(pose: &BodyPose, stamp: &Value, metadata: &Value) -> Value {
    let at = |local: [f32; 3]| {
        let r = rotate(pose.orientation, local);
        [0, 1, 2].map(|i| pose.position[i] + r[i])
    };
    let (mut cubes, mut spheres, mut cylinders) = (vec![], vec![], vec![]);
    match pose.shape {
        BodyShape::Box { half_extents } => cubes.push(primitive(
            pose.position,
            pose.orientation,
            half_extents.map(|h| 2.0 * h),
        )),
        BodyShape::Sphere { radius } => spheres.push(primitive(
            pose.position,
            pose.orientation,
            [2.0 * radius; 3],
        )),
        BodyShape::Cylinder {
            half_height,
            radius,
        } => {
            // Rapier's cylinders run along y, Foxglove's along z: turn +z onto +y first.
            let z_to_y = [
                -std::f32::consts::FRAC_1_SQRT_2,
                0.0,
                0.0,
                std::f32::consts::FRAC_1_SQRT_2,
            ];
            cylinders.push(primitive(
                pose.position,
                quat_mul(pose.orientation, z_to_y),
                [2.0 * radius, 2.0 * radius, 2.0 * half_height],
            ))
        }
        BodyShape::Capsule { a, b, radius } => {
            let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let len = d.iter().map(|c| c * c).sum::<f32>().sqrt();
            let mid = [0, 1, 2].map(|i| (a[i] + b[i]) / 2.0);
            let along = if len > 0.0 {
                z_to(d.map(|c| c / len))
            } else {
                [0.0, 0.0, 0.0, 1.0]
            };
            cylinders.push(primitive(
                at(mid),
                quat_mul(pose.orientation, along),
                [2.0 * radius, 2.0 * radius, len],
            ));
            for end in [a, b] {
                spheres.push(primitive(at(end), pose.orientation, [2.0 * radius; 3]));
            }
        }
    }
    json!({
        "timestamp": stamp,
        "frame_id": "world",
        "id": pose.name,
        "lifetime": { "sec": 0, "nsec": 0 },
        "frame_locked": false,
        "metadata": metadata,
        "arrows": [],
        "cubes": cubes,
        "spheres": spheres,
        "cylinders": cylinders,
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn z_to_turns_z_onto_the_direction() {
        for d in [
            [1.0, 0.0, 0.0],
            [0.0, -1.0, 0.0],
            [0.6, 0.0, 0.8],
            [0.0, 0.0, 1.0],
        ] {
            let r = rotate(z_to(d), [0.0, 0.0, 1.0]);
            for i in 0..3 {
                assert!((r[i] - d[i]).abs() < 1e-6, "{d:?} -> {r:?}");
            }
        }
    }

    #[test]
    fn a_capsule_becomes_a_cylinder_between_two_spheres() {
        let pose = BodyPose {
            name: "rod".into(),
            position: [1.0, 0.0, 0.0],
            orientation: [0.0, 0.0, 0.0, 1.0],
            shape: BodyShape::Capsule {
                a: [0.0, 0.0, 0.0],
                b: [0.0, 0.0, 2.0],
                radius: 0.1,
            },
        };
        let e = scene_entity(&pose, &json!({"sec": 0, "nsec": 0}), &json!([]));
        assert_eq!(e["id"], "rod");
        let c = &e["cylinders"][0];
        assert_eq!(c["pose"]["position"]["z"], 1.0);
        assert_eq!(c["pose"]["position"]["x"], 1.0);
        assert!((c["size"]["z"].as_f64().unwrap() - 2.0).abs() < 1e-6);
        let tips: Vec<f64> = e["spheres"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["pose"]["position"]["z"].as_f64().unwrap())
            .collect();
        assert_eq!(tips, [0.0, 2.0]);
    }
}
