//! What a task looks like from outside: dimensions, action bounds, episode limits.

use serde::{Deserialize, Serialize};

/// The static description of a task, shared by the actor (which steps it) and the learner
/// (which only needs its dimensions). Actions inside the agents are normalised to [-1, 1];
/// [`EnvSpec::action_from_normalized`] maps them onto the task's bounds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Registry name, e.g. `pendulum`.
    pub name: String,
    /// Length of the observation vector.
    pub obs_dim: usize,
    /// Length of the action vector.
    pub act_dim: usize,
    /// Lower action bound per dimension, in the task's units.
    pub action_low: Vec<f32>,
    /// Upper action bound per dimension, in the task's units.
    pub action_high: Vec<f32>,
    /// Steps after which an episode is truncated (a time limit, not a terminal state).
    pub max_episode_steps: u32,
    /// Simulated seconds per env step (physics timestep × frame skip).
    pub dt: f32,
    /// Uniform-random steps before learning starts, as in the reference `run_experiments.sh`:
    /// 1,000 for the small pendulum tasks, 25,000 for locomotion.
    pub default_start_steps: u64,
}

impl EnvSpec {
    /// Maps an action in [-1, 1]^act_dim onto the task's bounds (values outside are clipped).
    pub fn action_from_normalized(&self, normalized: &[f32], out: &mut [f32]) {
        for (i, (o, a)) in out.iter_mut().zip(normalized).enumerate() {
            let (lo, hi) = (self.action_low[i], self.action_high[i]);
            *o = lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalized_actions_map_onto_bounds() {
        let spec = EnvSpec {
            name: "t".into(),
            obs_dim: 1,
            act_dim: 2,
            action_low: vec![-2.0, 0.0],
            action_high: vec![2.0, 1.0],
            max_episode_steps: 10,
            dt: 0.1,
            default_start_steps: 1,
        };
        let mut out = [0.0; 2];
        spec.action_from_normalized(&[1.0, -1.0], &mut out);
        assert_eq!(out, [2.0, 0.0]);
        spec.action_from_normalized(&[0.5, 3.0], &mut out);
        assert_eq!(out, [1.0, 1.0]);
    }
}
