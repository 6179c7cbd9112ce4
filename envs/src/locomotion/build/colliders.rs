//! The colliders: each with its geom's margin and tagged with its MJCF body before insertion;
//! after it, grouped per MJCF body (for recordings and the contact forces) and, with self
//! collisions on, kept from colliding with their parent body's.

use rapier3d::prelude::*;
use rapier3d_mjcf::mjcf_rs::Model;
use rapier3d_mjcf::MjcfRobot;

use super::model::{Handles, RobotFacts};
use crate::locomotion::parent_filter;
use crate::locomotion::rapier_env::ShownMjcfBody;
use crate::physics::Sets;

/// MuJoCo's geom `margin` as rapier's contact skin. In MuJoCo a contact acts from the
/// distance `margin` on, a pair's margin being the sum of its two geoms' (a resting Ant, every
/// margin 0.01, stands on its feet 0.02 m above the floor); rapier's contact skin is the same
/// (a pair's skins add, and bodies rest that far apart). rapier3d-mjcf drops margins below its
/// speculative distance, so they are put back here, each collider its geom's.
///
/// The loader makes one collider per geom that collides (not a visual-only geom, not a
/// plane), in the body's geom order.
pub(super) fn apply_geom_margins(robot: &mut MjcfRobot, model: &Model) -> Result<(), String> {
    use rapier3d_mjcf::mjcf_rs::body::GeomType;
    for body in &mut robot.bodies {
        if body.colliders.is_empty() {
            continue;
        }
        let Some(entry) = model.bodies.get(body.mjcf_body_id) else {
            continue;
        };
        let margins: Vec<f32> = entry
            .body
            .geoms
            .iter()
            .filter(|g| {
                (g.contype != 0 || g.conaffinity != 0)
                    && !matches!(g.type_, GeomType::Plane | GeomType::Sdf)
            })
            .map(|g| g.margin as f32)
            .collect();
        if margins.len() != body.colliders.len() {
            return Err(format!(
                "body `{}`: {} colliders for {} colliding geoms; cannot map the geoms' margins",
                body.name.as_deref().unwrap_or("?"),
                body.colliders.len(),
                margins.len()
            ));
        }
        for (c, m) in body.colliders.iter_mut().zip(margins) {
            c.set_contact_skin(m);
        }
    }
    Ok(())
}

/// Tags each collider with its MJCF body's id (`user_data`), which merging welded bodies
/// keeps: the contact-force rows are per MJCF body, not per link.
pub(super) fn tag_mjcf_bodies(robot: &mut MjcfRobot) {
    for b in &mut robot.bodies {
        for c in &mut b.colliders {
            c.user_data = b.mjcf_body_id as u128;
        }
    }
}

/// The colliders per MJCF body (the world's first, `n_mjcf_bodies` in all), by their tag: a
/// merged body's sit on its parent's rigid body. Returns every MJCF body with colliders, for
/// recordings, and the colliders of every MJCF body but the world, in MuJoCo's body order.
pub(super) fn by_mjcf_body(
    handles: &Handles,
    sets: &Sets,
    model: &Model,
    n_mjcf_bodies: usize,
) -> (Vec<ShownMjcfBody>, Vec<Vec<ColliderHandle>>) {
    let mut colliders_of = vec![Vec::new(); n_mjcf_bodies];
    for (bh, c) in handles
        .bodies
        .iter()
        .flatten()
        .flat_map(|bh| bh.colliders.iter().map(move |c| (bh.body, c.handle)))
    {
        colliders_of[sets.colliders[c].user_data as usize].push((bh, c));
    }
    let shown: Vec<ShownMjcfBody> = colliders_of
        .iter()
        .enumerate()
        .filter_map(|(id, cs)| {
            let &(body, _) = cs.first()?;
            let name = model.bodies.get(id).and_then(|b| b.body.name.clone());
            Some(ShownMjcfBody {
                name: name.unwrap_or_else(|| format!("body{id}")),
                body,
                colliders: cs.iter().map(|&(_, c)| c).collect(),
            })
        })
        .collect();
    let contact_bodies: Vec<Vec<ColliderHandle>> = colliders_of[1..]
        .iter()
        .map(|cs| cs.iter().map(|&(_, c)| c).collect())
        .collect();
    (shown, contact_bodies)
}

/// For self collisions: MuJoCo's parent filter on the colliders of every MJCF body but the
/// world (`contact_bodies`), so that no body collides with its parent or its children
/// ([`parent_filter`]).
///
/// # Errors
/// The mismatch message if the model has more bodies than the filter's 32 groups.
pub(super) fn filter_parents(
    sets: &mut Sets,
    contact_bodies: &[Vec<ColliderHandle>],
    facts: &RobotFacts,
) -> Result<(), String> {
    parent_filter::apply(
        &mut sets.colliders,
        contact_bodies,
        &facts.mjcf_parents,
        &facts.mjcf_has_joints,
    )
    .map_err(|parent_filter::TooManyBodies(n)| {
        format!("self_collisions supports at most 32 bodies; the model has {n}")
    })
}
