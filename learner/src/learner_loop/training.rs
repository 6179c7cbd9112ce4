//! Training iterations, episode-end bursts, their metrics events, and weight broadcasts.

use sqt_common::PolicyMessage;
use sqt_transport::LearnerTransport;

use super::events::utd_since;
use super::timing::Phase;
use super::{Divergence, Learner, LearnerError, LearnerEvent, METRICS_EVERY};

impl Learner<'_> {
    /// Broadcasts the policy, unless its weights are not finite: then the run has diverged
    /// and the actors keep the last good policy.
    pub(super) fn publish<T: LearnerTransport>(&mut self, transport: &mut T) {
        let was = self.clock.switch(Phase::Publish);
        let weights = self.agent.policy_weights();
        if let Some(bad) = weights.iter().find(|w| !w.is_finite()) {
            self.diverge("the policy weights", f64::from(*bad));
            self.clock.switch(was);
            return;
        }
        transport.publish_policy(PolicyMessage {
            version: self.outcome.policy_version,
            learner_step: self.agent.updates(),
            layout_hash: self.layout_hash,
            weights: weights.into(),
            eval_weights: self.agent.eval_policy_weights().map(Into::into),
        });
        self.clock.switch(was);
    }

    /// `n` training iterations in a row (an episode-end burst), then one broadcast. A burst
    /// can outlast the actors' patience (20 episodes of 1,000 steps at 40 updates/s is 500 s),
    /// so they hear a heartbeat every second.
    pub(super) fn train_burst<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        n: u64,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) -> Result<(), LearnerError> {
        if n == 0 || self.outcome.diverged.is_some() {
            return Ok(());
        }
        for _ in 0..n {
            self.update();
            if self.outcome.diverged.is_some() {
                return Ok(());
            }
            self.report_metrics(on_event);
            self.heartbeat_if_due(transport)?;
        }
        self.outcome.policy_version += 1;
        self.publish(transport);
        Ok(())
    }

    /// A [`LearnerEvent::Metrics`] every [`METRICS_EVERY`] updates.
    pub(super) fn report_metrics(&self, on_event: &mut dyn FnMut(&LearnerEvent<'_>)) {
        let updates = self.agent.updates();
        if let (Some(metrics), true) = (
            &self.outcome.last_metrics,
            updates.is_multiple_of(METRICS_EVERY),
        ) {
            on_event(&LearnerEvent::Metrics {
                env_steps: self.outcome.env_steps,
                updates,
                policy_lag: self.policy_lag,
                utd: utd_since(self.limiter.train_from, self.outcome.env_steps, updates),
                metrics,
            });
        }
    }

    /// One training iteration. A non-finite loss marks the run diverged
    /// ([`LearnerOutcome::diverged`]): the loops stop before the next step.
    ///
    /// [`LearnerOutcome::diverged`]: super::LearnerOutcome::diverged
    pub(super) fn update(&mut self) {
        let was = self.clock.switch(Phase::Update);
        let metrics = self.agent.train(&mut self.replay);
        self.clock.switch(was);
        let watched = [
            ("the critic loss", Some(metrics.critic_loss)),
            ("the actor loss", metrics.actor_loss),
            ("the encoder loss", metrics.encoder_loss),
            ("the mean Q value", Some(metrics.mean_q)),
        ];
        if let Some((quantity, Some(value))) = watched
            .into_iter()
            .find(|(_, v)| v.is_some_and(|v| !v.is_finite()))
        {
            self.diverge(quantity, value);
        }
        self.outcome.last_metrics = Some(metrics);
    }

    /// Marks the run diverged at the current update, unless it already is (the first cause
    /// is the one reported).
    fn diverge(&mut self, quantity: &'static str, value: f64) {
        if self.outcome.diverged.is_none() {
            self.outcome.diverged = Some(Divergence {
                update: self.agent.updates(),
                quantity,
                value,
            });
        }
    }

    /// One training iteration, and a broadcast every `publish_every` of them.
    pub(super) fn train<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        on_event: &mut dyn FnMut(&LearnerEvent<'_>),
    ) {
        if self.replay.is_empty() {
            // Resumed without its replay: nothing to learn from until new rows arrive.
            return;
        }
        self.update();
        if self.outcome.diverged.is_some() {
            return;
        }
        self.report_metrics(on_event);
        if self
            .agent
            .updates()
            .is_multiple_of(self.config.publish_every)
        {
            self.outcome.policy_version += 1;
            self.publish(transport);
        }
    }
}
