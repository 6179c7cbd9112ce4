//! The acting loop: [`run_actor`] and the actor it runs. The actor waits for the first policy,
//! then steps its training envs on the learner's credits (uniform random actions until the
//! learner ends the random phase, then the policy plus Gaussian noise), sends the transitions in
//! batches, reports each episode, takes newer weights as they are published, and runs the
//! evaluations the learner asks for.
//!
//! Beside this file: `settings.rs` ([`ActorSettings`]), `error.rs` ([`ActorError`]),
//! `weights.rs` (loading broadcast weights, refusing another layout) and `tests.rs`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use sqt_common::{
    derive_seed, ActorReport, BatchHeader, Control, EnvSpec, EpisodeSummary, EvaluationReport,
    PolicyNet, RowLayout,
};
use sqt_envs::{make_env_with, Env, VecEnv};
use sqt_transport::{ActorTransport, LentBatch, PeerWait, TransportError};

use crate::evaluation::evaluate_policy;
use sqt_common::probe::ProbeCollector;

mod error;
mod settings;
mod weights;

pub use error::ActorError;
pub use settings::ActorSettings;
use weights::{load_weights, mismatch};

const EPISODE_SEED_STREAM: u64 = 0xe915;
const NOISE_SEED_STREAM: u64 = 0x4015e;

/// What an actor did, for the summary.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ActorStats {
    /// Env steps taken.
    pub env_steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Evaluations run.
    pub evaluations: u64,
}

/// Runs one actor until the learner says stop.
///
/// The actor waits for the first policy (up to `peer_timeout`), then steps only on credits
/// from the learner, so the learner's rate limiter decides the pace.
///
/// # Errors
/// [`ActorError`]; before returning one the actor reports it to the learner (if reachable).
pub fn run_actor<T: ActorTransport>(
    transport: &mut T,
    settings: &ActorSettings,
) -> Result<ActorStats, ActorError> {
    let result = Actor::new(transport, settings).and_then(|mut actor| actor.run());
    if let Err(e) = &result {
        let _ = transport.send_report(ActorReport::Failed {
            actor_id: settings.actor_id,
            message: e.to_string(),
        });
    }
    result
}

struct Actor<'t, T> {
    transport: &'t mut T,
    settings: &'t ActorSettings,
    /// The training envs, stepped together.
    envs: VecEnv,
    /// Per training env: its episode and exploration noise.
    slots: Vec<EnvSlot>,
    eval_env: Box<dyn Env>,
    spec: EnvSpec,
    rows: RowLayout,
    policy: PolicyNet,
    /// The policy evaluations use when the learner sends one apart (TD7's checkpoint).
    eval_policy: Option<PolicyNet>,
    policy_version: u64,
    noise: Normal<f64>,
    stats: ActorStats,
    pending: Vec<f32>,
    pending_rows: usize,
    /// Still in the uniform-random phase: until the learner's [`Control::EndRandomPhase`].
    random_phase: bool,
}

impl<'t, T: ActorTransport> Actor<'t, T> {
    fn new(transport: &'t mut T, settings: &'t ActorSettings) -> Result<Self, ActorError> {
        let envs = VecEnv::new(
            &settings.env,
            settings.physics,
            &settings.gym,
            settings.envs_per_actor,
        )?;
        let eval_env = make_env_with(&settings.env, settings.physics, &settings.gym)?;
        let spec = envs.spec().clone();
        let id = settings.actor_id;
        let first = PeerWait::run(settings.peer_timeout, |slice| {
            transport.wait_policy(0, slice)
        })
        .map_err(|error| ActorError::Transport {
            actor_id: id,
            error,
        })?;
        if settings.policy_layout.obs_dim() != spec.obs_dim
            || settings.policy_layout.act_dim() != spec.act_dim
        {
            return Err(mismatch(&spec, id, &settings.policy_layout.describe()));
        }
        let mut policy = PolicyNet::new(
            settings.policy_layout.clone(),
            vec![0.0; settings.policy_layout.num_params()],
        )
        .map_err(|error| ActorError::BadPolicy {
            actor_id: id,
            error,
        })?;
        let mut eval_policy = None;
        load_weights(&mut policy, &mut eval_policy, &spec, id, &first)?;
        let rows = RowLayout {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
        };
        Ok(Actor {
            slots: (0..envs.len())
                .map(|i| EnvSlot {
                    episode: settings.first_episode,
                    episode_return: 0.0,
                    episode_len: 0,
                    noise_rng: episode_noise_rng(settings, i, settings.first_episode),
                })
                .collect(),
            noise: Normal::new(0.0, settings.exploration_noise)
                .expect("exploration noise is finite and ≥ 0"),
            policy_version: first.version,
            pending: Vec::with_capacity(settings.transitions_per_batch * rows.row_len()),
            pending_rows: 0,
            random_phase: true,
            stats: ActorStats {
                env_steps: settings.first_env_step,
                ..ActorStats::default()
            },
            transport,
            settings,
            envs,
            eval_env,
            spec,
            rows,
            policy,
            eval_policy,
        })
    }

    fn transport_err(&self, error: TransportError) -> ActorError {
        ActorError::Transport {
            actor_id: self.settings.actor_id,
            error,
        }
    }

    fn run(&mut self) -> Result<ActorStats, ActorError> {
        for i in 0..self.envs.len() {
            let seed = self.episode_seed(i);
            let actor_id = self.settings.actor_id;
            self.envs
                .reset(i, seed)
                .map_err(|error| ActorError::Step { actor_id, error })?;
        }
        let mut grant = Grant::default();
        let (n, d, a) = (self.envs.len(), self.spec.obs_dim, self.spec.act_dim);
        let mut obs = vec![0.0f32; n * d];
        let mut normalized = vec![0.0f32; n * a];
        let mut env_action = vec![0.0f32; n * a];
        let mut next_env = 0usize;
        loop {
            if let Some(control) = self.next_control(&grant)? {
                match self.obey(control, &mut grant)? {
                    Obeyed::Stopped => return Ok(self.stats.clone()),
                    Obeyed::Continue => continue,
                }
            }

            self.refresh_policy(grant.required_version)?;
            // Each credit is one transition: with fewer credits than envs only `stepped` envs
            // move, from `next_env` on (round robin), so the actor never takes more steps than
            // it was granted and every env gets its turn however the credits come.
            let stepped = grant.credits.min(n as u64) as usize;
            let order: Vec<usize> = (0..stepped).map(|j| (next_env + j) % n).collect();
            for (j, &i) in order.iter().enumerate() {
                obs[j * d..(j + 1) * d]
                    .copy_from_slice(&self.envs.observations()[i * d..(i + 1) * d]);
            }
            self.choose_actions(&order, &obs, &mut normalized, &mut env_action);
            let steps = self
                .envs
                .step_from(next_env, stepped, &env_action[..stepped * a])
                .map_err(|error| ActorError::Step {
                    actor_id: self.settings.actor_id,
                    error,
                })?;
            next_env = (next_env + stepped) % n;
            for ((j, step), &i) in steps.into_iter().enumerate().zip(&order) {
                self.rows.push(
                    &mut self.pending,
                    &obs[j * d..(j + 1) * d],
                    &normalized[j * a..(j + 1) * a],
                    step.reward,
                    &step.obs,
                    step.terminated,
                    step.truncated,
                );
                self.pending_rows += 1;
                self.stats.env_steps += 1;
                // Saturating: an episode-bound grant may have been dropped by an earlier env's
                // episode end in this same round (one env per actor in that mode, see
                // `RunConfig::validate`).
                grant.credits = grant.credits.saturating_sub(1);
                let slot = &mut self.slots[i];
                slot.episode_return += f64::from(step.reward);
                slot.episode_len += 1;
                if step.terminated || step.truncated {
                    self.end_episode(i)?;
                    if grant.ends_with_episode {
                        grant.credits = 0;
                    }
                }
                if self.pending_rows >= self.settings.transitions_per_batch || grant.credits == 0 {
                    self.flush()?;
                }
            }
        }
    }

    /// The learner's next command: commands come first, so the actor blocks for one when out
    /// of credits (having sent what it holds), and otherwise only looks.
    fn next_control(&mut self, grant: &Grant) -> Result<Option<Control>, ActorError> {
        if grant.credits == 0 {
            self.flush()?;
            let timeout = self.settings.peer_timeout;
            let control = PeerWait::run(timeout, |slice| self.transport.recv_control(slice));
            Ok(Some(control.map_err(|e| self.transport_err(e))?))
        } else {
            self.transport
                .try_recv_control()
                .map_err(|e| self.transport_err(e))
        }
    }

    /// Carries out one command of the learner's, `grant` being the env steps it granted.
    fn obey(&mut self, control: Control, grant: &mut Grant) -> Result<Obeyed, ActorError> {
        match control {
            Control::Credits {
                steps,
                min_policy_version,
                episode_bound,
            } => {
                grant.credits += steps;
                grant.ends_with_episode = episode_bound;
                grant.required_version = grant.required_version.max(min_policy_version);
            }
            Control::Evaluate {
                request,
                min_policy_version,
                env_steps,
            } => {
                self.flush()?;
                self.refresh_policy(min_policy_version)?;
                let report = self.evaluate(request, env_steps)?;
                self.transport
                    .send_report(ActorReport::Evaluation(report))
                    .map_err(|e| self.transport_err(e))?;
            }
            Control::Heartbeat => {}
            Control::EndRandomPhase => self.random_phase = false,
            Control::Stop => {
                self.flush()?;
                return Ok(Obeyed::Stopped);
            }
        }
        Ok(Obeyed::Continue)
    }

    /// The actions of the envs in `order`, whose observations `obs` holds row by row: uniform
    /// in the random phase, else the policy's plus Gaussian noise, clipped. `normalized` gets
    /// them in [-1, 1] (what the replay stores), `env_action` in the env's range.
    fn choose_actions(
        &mut self,
        order: &[usize],
        obs: &[f32],
        normalized: &mut [f32],
        env_action: &mut [f32],
    ) {
        let (d, a) = (self.spec.obs_dim, self.spec.act_dim);
        for (j, &i) in order.iter().enumerate() {
            let action = &mut normalized[j * a..(j + 1) * a];
            let rng = &mut self.slots[i].noise_rng;
            if self.random_phase {
                action
                    .iter_mut()
                    .for_each(|x| *x = rng.random_range(-1.0..=1.0));
            } else {
                self.policy.act(&obs[j * d..(j + 1) * d], action);
                for x in action.iter_mut() {
                    *x = (f64::from(*x) + self.noise.sample(rng)).clamp(-1.0, 1.0) as f32;
                }
            }
            self.spec
                .action_from_normalized(action, &mut env_action[j * a..(j + 1) * a]);
        }
    }

    /// The reset seed of env `i`'s current episode.
    fn episode_seed(&self, i: usize) -> u64 {
        derive_seed(
            self.settings.seed,
            &[
                EPISODE_SEED_STREAM,
                u64::from(self.settings.actor_id),
                i as u64,
                self.settings.incarnation,
                self.slots[i].episode,
            ],
        )
    }

    /// Env `i`'s episode just ended: report it (after its transitions) and start the next.
    fn end_episode(&mut self, i: usize) -> Result<(), ActorError> {
        self.flush()?;
        let slot = &mut self.slots[i];
        let summary = EpisodeSummary {
            actor_id: self.settings.actor_id,
            episode_return: slot.episode_return,
            length: slot.episode_len,
            policy_version: self.policy_version,
            env_steps: self.stats.env_steps,
        };
        slot.episode += 1;
        (slot.episode_return, slot.episode_len) = (0.0, 0);
        slot.noise_rng = episode_noise_rng(self.settings, i, slot.episode);
        self.transport
            .send_report(ActorReport::Episode(summary))
            .map_err(|e| self.transport_err(e))?;
        self.stats.episodes += 1;
        let seed = self.episode_seed(i);
        let actor_id = self.settings.actor_id;
        self.envs
            .reset(i, seed)
            .map_err(|error| ActorError::Step { actor_id, error })?;
        Ok(())
    }

    /// Takes the newest published weights, waiting for `min_version` if the current ones are
    /// older.
    fn refresh_policy(&mut self, min_version: u64) -> Result<(), ActorError> {
        let message = if self.policy_version < min_version {
            let timeout = self.settings.peer_timeout;
            let policy = PeerWait::run(timeout, |slice| {
                self.transport.wait_policy(min_version, slice)
            });
            Some(policy.map_err(|e| self.transport_err(e))?)
        } else {
            self.transport
                .latest_policy(Some(self.policy_version))
                .map_err(|e| self.transport_err(e))?
        };
        if let Some(m) = message {
            load_weights(
                &mut self.policy,
                &mut self.eval_policy,
                &self.spec,
                self.settings.actor_id,
                &m,
            )?;
            self.policy_version = m.version;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), ActorError> {
        if self.pending_rows == 0 {
            return Ok(());
        }
        let header = BatchHeader {
            actor_id: self.settings.actor_id,
            policy_version: self.policy_version,
            obs_dim: self.spec.obs_dim as u32,
            act_dim: self.spec.act_dim as u32,
            env_steps: self.stats.env_steps,
        };
        let sent = self.transport.send_transitions(LentBatch {
            header,
            rows: &self.pending,
        });
        sent.map_err(|e| self.transport_err(e))?;
        self.pending.clear();
        self.pending_rows = 0;
        Ok(())
    }

    /// `eval_episodes` deterministic episodes (no exploration noise) from the fixed eval seeds,
    /// with the evaluation policy if the learner sent one apart (TD7: the checkpoint).
    fn evaluate(&mut self, request: u64, env_steps: u64) -> Result<EvaluationReport, ActorError> {
        let policy = match self.eval_policy.as_mut() {
            Some(p) => p,
            None => &mut self.policy,
        };
        let spec = self.eval_env.spec();
        let mut probe = ProbeCollector::new(self.settings.discount, spec.obs_dim, spec.act_dim);
        let done = evaluate_policy(
            self.eval_env.as_mut(),
            policy,
            self.settings.seed,
            self.settings.eval_episodes,
            &mut |_| {},
            Some(&mut probe),
        )
        .map_err(|error| ActorError::Step {
            actor_id: self.settings.actor_id,
            error,
        })?;
        self.stats.evaluations += 1;
        Ok(EvaluationReport {
            request,
            policy_version: self.policy_version,
            env_steps,
            returns: done.returns,
            lengths: done.lengths,
            probe_states: Some(Box::new(probe.finish())),
            ..EvaluationReport::default()
        })
    }
}

/// The exploration RNG of env `env_index`'s training episode `episode`: one stream per
/// episode, so an actor resumed at an episode boundary draws exactly what it would have drawn
/// without the stop. Env 0 keeps the path of a one-env actor (runs and checkpoints from before
/// `envs_per_actor` replay unchanged); env `i > 0` appends its index.
fn episode_noise_rng(settings: &ActorSettings, env_index: usize, episode: u64) -> ChaCha8Rng {
    let path = [
        NOISE_SEED_STREAM,
        u64::from(settings.actor_id),
        settings.incarnation,
        episode,
        env_index as u64,
    ];
    let path = if env_index == 0 {
        &path[..4]
    } else {
        &path[..]
    };
    ChaCha8Rng::seed_from_u64(derive_seed(settings.seed, path))
}

/// The env steps the learner has granted and not yet taken, and on what terms.
#[derive(Default)]
struct Grant {
    /// Steps left.
    credits: u64,
    /// Whether what is left is dropped at the next episode end (per-episode training).
    ends_with_episode: bool,
    /// The policy version the steps must be taken with, at least.
    required_version: u64,
}

/// What the actor does after a command.
enum Obeyed {
    /// Goes on: looks for the next command, or steps.
    Continue,
    /// Stops: the run is over.
    Stopped,
}

/// One training env's episode in progress.
struct EnvSlot {
    /// Training episodes this env has started (its seeds derive from it).
    episode: u64,
    episode_return: f64,
    episode_len: u32,
    /// Exploration noise and random actions of this episode.
    noise_rng: ChaCha8Rng,
}

#[cfg(test)]
mod tests;
