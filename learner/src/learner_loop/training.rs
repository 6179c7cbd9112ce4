//! Training iterations, episode-end bursts, their metrics events, and weight broadcasts.

use sqt_common::PolicyMessage;
use sqt_transport::LearnerTransport;

use super::events::utd_since;
use super::timing::Phase;
use super::{Learner, LearnerError, LearnerEvent, METRICS_EVERY};

impl Learner<'_> {
    pub(super) fn publish<T: LearnerTransport>(&mut self, transport: &mut T) {
        let was = self.clock.switch(Phase::Publish);
        let weights = self.agent.policy_weights();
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
        if n == 0 {
            return Ok(());
        }
        for _ in 0..n {
            self.update();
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

    /// One training iteration.
    pub(super) fn update(&mut self) {
        let was = self.clock.switch(Phase::Update);
        self.outcome.last_metrics = Some(self.agent.train(&mut self.replay));
        self.clock.switch(was);
    }

    /// One training iteration, and a broadcast every `policy_every` of them.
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
        self.report_metrics(on_event);
        if self
            .agent
            .updates()
            .is_multiple_of(self.config.policy_every)
        {
            self.outcome.policy_version += 1;
            self.publish(transport);
        }
    }
}
