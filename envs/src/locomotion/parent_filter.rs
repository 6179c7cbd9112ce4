//! MuJoCo's parent filter for a robot whose links collide with each other: a body never
//! collides with its parent or its children (MJCF bodies, `filterparent`).
//!
//! Rapier skips the contacts of two links joined by a joint with contacts disabled, but an
//! MJCF body with several joints becomes a chain of links through massless intermediate
//! bodies, so its first and last link are not joined directly: Humanoid's thigh would
//! collide with its pelvis, which it overlaps at rest. Collision groups put it right: MJCF
//! body `k` is a member of group `k` and filters out its own group, its parent's and its
//! children's. The floor keeps rapier's default groups (all), so it meets every body.

use rapier3d::prelude::*;

/// Groups are 32 bits: one per MJCF body but the world.
const MAX_BODIES: usize = 32;

/// A robot with more bodies than collision groups.
#[derive(Debug)]
pub(super) struct TooManyBodies(pub usize);

/// Sets the collision groups of every collider of the robot. `colliders_of[k]` holds the
/// colliders of MJCF body `k + 1` and `parent[k]` that body's parent's MJCF id (0: the
/// world).
pub(super) fn apply(
    colliders: &mut ColliderSet,
    colliders_of: &[Vec<ColliderHandle>],
    parent: &[usize],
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
    for (k, handles) in colliders_of.iter().enumerate() {
        let id = k + 1;
        let children = parent
            .iter()
            .enumerate()
            .filter(|&(_, &p)| p == id)
            .fold(0u32, |acc, (c, _)| acc | bit(c + 1));
        let excluded = bit(id) | bit(parent[k]) | children;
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
