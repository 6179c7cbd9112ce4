//! The TD7 agent's checkpoint state.

use super::{Td7, ValueClip};
use crate::checkpoint::{CheckpointLoadError, Checkpointable, StateReader, StateWriter};

/// Checkpoint state (issue 6): the SALE encoder and its fixed and fixed-target copies, actor,
/// critic and their targets, the three optimisers, value-clip bounds, the target-noise RNG, the
/// iteration counter, TD7's policy checkpoint, and the LAP priorities when the replay is saved
/// too (they belong to its slots).
impl Checkpointable for Td7 {
    fn save_state(&self, w: &mut StateWriter, with_replay: bool) {
        w.tensors("td7.encoder", &self.encoder.params());
        w.tensors("td7.fixed_encoder", &self.fixed_encoder.params());
        w.tensors(
            "td7.fixed_encoder_target",
            &self.fixed_encoder_target.params(),
        );
        w.tensors("td7.actor", &self.actor.params());
        w.tensors("td7.actor_target", &self.actor_target.params());
        w.tensors("td7.critic", &self.critic_params);
        w.tensors("td7.critic_target", &self.critic_target.params());
        self.encoder_opt.save_state(w, "td7.encoder_opt");
        self.actor_opt.save_state(w, "td7.actor_opt");
        self.critic_opt.save_state(w, "td7.critic_opt");
        let v = &self.value_clip;
        w.f64s(
            "td7.value_clip",
            &[v.min_target, v.max_target, v.running_min, v.running_max],
        );
        w.rng("td7.noise_rng", &self.noise_rng);
        w.u64("td7.training_steps", self.training_steps);
        if let Some(c) = &self.policy_checkpoints {
            w.u64("td7.ckpt.eps_since_update", c.eps_since_update);
            w.u64("td7.ckpt.timesteps_since_update", c.timesteps_since_update);
            w.u64("td7.ckpt.max_eps_before_update", c.max_eps_before_update);
            w.f64("td7.ckpt.min_return", c.min_return);
            w.f64("td7.ckpt.best_min_return", c.best_min_return);
            w.f32s("td7.ckpt.weights", &c.weights);
        }
        if with_replay {
            self.lap.save_state(w, "td7.lap");
        }
    }

    fn load_state(&mut self, r: &StateReader) -> Result<(), CheckpointLoadError> {
        r.tensors_into("td7.encoder", &self.encoder.params())?;
        r.tensors_into("td7.fixed_encoder", &self.fixed_encoder.params())?;
        r.tensors_into(
            "td7.fixed_encoder_target",
            &self.fixed_encoder_target.params(),
        )?;
        r.tensors_into("td7.actor", &self.actor.params())?;
        r.tensors_into("td7.actor_target", &self.actor_target.params())?;
        r.tensors_into("td7.critic", &self.critic_params)?;
        r.tensors_into("td7.critic_target", &self.critic_target.params())?;
        self.encoder_opt.load_state(r, "td7.encoder_opt")?;
        self.actor_opt.load_state(r, "td7.actor_opt")?;
        self.critic_opt.load_state(r, "td7.critic_opt")?;
        match r.f64s("td7.value_clip")? {
            &[min_target, max_target, running_min, running_max] => {
                self.value_clip = ValueClip {
                    min_target,
                    max_target,
                    running_min,
                    running_max,
                }
            }
            other => {
                return Err(CheckpointLoadError::Mismatch {
                    name: "td7.value_clip".into(),
                    expected: "4 f64s".into(),
                    found: format!("{} f64s", other.len()),
                })
            }
        }
        self.noise_rng = r.rng("td7.noise_rng")?;
        self.training_steps = r.u64("td7.training_steps")?;
        if let Some(c) = self.policy_checkpoints.as_mut() {
            c.eps_since_update = r.u64("td7.ckpt.eps_since_update")?;
            c.timesteps_since_update = r.u64("td7.ckpt.timesteps_since_update")?;
            c.max_eps_before_update = r.u64("td7.ckpt.max_eps_before_update")?;
            c.min_return = r.f64("td7.ckpt.min_return")?;
            c.best_min_return = r.f64("td7.ckpt.best_min_return")?;
            r.f32s_into("td7.ckpt.weights", &mut c.weights)?;
        }
        if r.has("td7.lap.max_priority") {
            self.lap.load_state(r, "td7.lap", self.replay_capacity)?;
        }
        // bf16: the frozen copies' cached compute weights must follow the loaded values.
        self.actor_target.refresh_compute_copies();
        self.critic_target.refresh_compute_copies();
        self.fixed_encoder_target.refresh_compute_copies();
        self.fixed_encoder.refresh_compute_copies();
        Ok(())
    }
}
