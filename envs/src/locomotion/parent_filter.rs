//! MuJoCo's parent filter for a robot whose links collide with each other: a body never
//! collides with its parent or its children (MJCF bodies, `filterparent`), where a body
//! welded to its parent (no joints) counts as part of it: MuJoCo compares *weld bodies*
//! (`body_weldid`, the nearest ancestor-or-self with joints), so Humanoid's foot, welded to
//! its shin, collides with neither the shin nor the thigh.
//!
//! Rapier skips the contacts of two links joined by a joint with contacts disabled, but an
//! MJCF body with several joints becomes a chain of links through massless intermediate
//! bodies, so its first and last link are not joined directly: Humanoid's thigh would
//! collide with its pelvis, which it overlaps at rest. Collision groups put it right: MJCF
//! body `k` is a member of group `k` and filters out every body of its own weld body, of its
//! weld body's parent's, and of the weld bodies whose parent is its own. The floor keeps
//! rapier's default groups (all), so it meets every body.

use rapier3d::prelude::*;

/// Groups are 32 bits: one per MJCF body but the world.
const MAX_BODIES: usize = 32;

/// A robot with more bodies than collision groups.
#[derive(Debug)]
pub(super) struct TooManyBodies(pub usize);

/// Sets the collision groups of every collider of the robot. `colliders_of[k]` holds the
/// colliders of MJCF body `k + 1`, `parent[k]` that body's parent's MJCF id (0: the world)
/// and `has_joints[k]` whether it has joints (else it is welded to its parent).
pub(super) fn apply(
    colliders: &mut ColliderSet,
    colliders_of: &[Vec<ColliderHandle>],
    parent: &[usize],
    has_joints: &[bool],
) -> Result<(), TooManyBodies> {
    let n = colliders_of.len();
    if n > MAX_BODIES {
        return Err(TooManyBodies(n));
    }
    let bit = |id: usize| -> u32 {
        if id == 0 {
            0
        } else {
            1u32 << (id - 1)
        }
    };
    // MuJoCo's body_weldid: parents come before their children in MJCF order.
    let mut weld = vec![0; n + 1];
    for id in 1..=n {
        weld[id] = if has_joints[id - 1] {
            id
        } else {
            weld[parent[id - 1]]
        };
    }
    let weld_parent = |id: usize| {
        let w = weld[id];
        if w == 0 {
            0
        } else {
            weld[parent[w - 1]]
        }
    };
    for (k, handles) in colliders_of.iter().enumerate() {
        let id = k + 1;
        // MuJoCo's rule, for weld bodies other than the world's.
        let excluded = (1..=n)
            .filter(|&other| {
                let (w1, w2) = (weld[id], weld[other]);
                w1 == w2
                    || (w1 != 0 && w2 != 0 && (w1 == weld_parent(other) || w2 == weld_parent(id)))
            })
            .fold(0u32, |acc, other| acc | bit(other));
        let groups = InteractionGroups::new(
            Group::from_bits_retain(bit(id)),
            Group::from_bits_retain(!excluded),
            InteractionTestMode::And,
        );
        for &h in handles {
            colliders[h].set_collision_groups(groups);
        }
    }
    Ok(())
}
