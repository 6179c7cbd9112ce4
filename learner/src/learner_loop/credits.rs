//! Credits: how many env steps each actor may take. Free-running per-step agents get them from
//! the samples-per-insert [`RateLimiter`], shared out by [`fill_up`]; episodic agents one
//! episode at a time.

use sqt_common::{Control, RunConfig};
use sqt_transport::LearnerTransport;

#[cfg(doc)]
use super::Schedule;
use super::{Learner, LearnerError};

/// Samples-per-insert rate limiting (Reverb's `SampleToInsertRatio`). From `train_from`
/// inserts on, updates × batch_size follows `samples_per_insert` × inserts: actors may run ahead of
/// the ratio by `slack_inserts` rows, the learner by `tolerance` (relative). So the measured
/// ratio stays within [1 − slack/inserts, 1 + tolerance] of the target whichever side is
/// faster, instead of settling at the slow side's edge of a ±band.
///
/// The slack is one message's worth of rows, or one update's worth (batch_size /
/// samples_per_insert inserts) where that is more. An update cannot be split: with less slack
/// than an update's worth the actors would use up their credits before the rows that pay for
/// the next update were in, and each side would wait for the other for good (samples per
/// insert 4 at batch 256 is 64 inserts an update, more than the 32 rows of a message).
#[derive(Clone, Copy, Debug)]
pub(super) struct RateLimiter {
    /// The insert count at which updates begin: one past `start_steps` (the first policy
    /// step's, TD3's main.py), or for the TD7 algorithms one past the first episode end beyond
    /// `start_steps` (TD7.py's `allow_train`). `None` while that episode end is awaited.
    pub(super) train_from: Option<u64>,
    /// Inserts allowed while `train_from` is unknown: the random steps and one episode per
    /// actor, so that whichever way the credits are shared one actor can end its episode
    /// (otherwise the actors would wait for updates and the learner for an episode end).
    warmup_inserts: u64,
    updates_per_insert: f64,
    tolerance: f64,
    pub(super) slack_inserts: u64,
}

impl RateLimiter {
    pub(super) fn new(config: &RunConfig, train_from: Option<u64>, warmup_inserts: u64) -> Self {
        RateLimiter {
            train_from,
            warmup_inserts,
            updates_per_insert: config.samples_per_insert / config.batch_size as f64,
            tolerance: config.rate_tolerance,
            slack_inserts: (config.transitions_per_batch as u64).max(inserts_per_update(
                config.batch_size,
                config.samples_per_insert,
            )),
        }
    }

    /// Inserts the actors may have made when `updates` updates are done.
    pub(super) fn allowed_inserts(&self, updates: u64) -> u64 {
        let Some(train_from) = self.train_from else {
            return self.warmup_inserts + self.slack_inserts;
        };
        let paid_for = (updates as f64 / self.updates_per_insert).ceil() as u64;
        train_from + paid_for + self.slack_inserts
    }

    /// Credits to hand out now of the `extra` the ratio allows beyond those granted: none
    /// until half a message's worth has gathered, unless the actors hold none (`outstanding`)
    /// or the run's `last` steps are due. Each grant wakes an actor process, and on a small
    /// machine a wake-up per update (the credits one update frees) costs the learner's threads
    /// far more than the step it pays for; the actors stay between half and a whole message
    /// ahead of the ratio, so the learner does not wait for them.
    pub(super) fn grant_now(&self, extra: u64, outstanding: u64, last: bool) -> u64 {
        let quantum = (self.slack_inserts / 2).max(1);
        if extra >= quantum || outstanding == 0 || last {
            extra
        } else {
            0
        }
    }

    /// Whether one more update keeps the ratio once `inserts` transitions are stored.
    pub(super) fn may_update(&self, updates: u64, inserts: u64) -> bool {
        self.train_from.is_some_and(|from| {
            inserts >= from
                && ((updates + 1) as f64)
                    <= (inserts - from + 1) as f64
                        * self.updates_per_insert
                        * (1.0 + self.tolerance)
        })
    }

    /// Whether the step that brought the inserts to `inserts` is followed by an update
    /// (step-locked runs).
    pub(super) fn trains_after(&self, inserts: u64) -> bool {
        self.train_from.is_some_and(|from| inserts >= from)
    }
}

/// Inserts that pay for one update: batch_size / samples_per_insert, rounded up (at least 1).
fn inserts_per_update(batch_size: usize, samples_per_insert: f64) -> u64 {
    // Saturating: a tiny ratio pays for no update within any run, and the credits stop at
    // the run's steps anyway.
    (batch_size as f64 / samples_per_insert).ceil().max(1.0) as u64
}

/// What the learner knows about one actor's credits.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct ActorCredits {
    /// The actor said it listens (commands sent before are lost).
    pub(super) joined: bool,
    /// Credits granted and not yet used by a batch that arrived.
    pub(super) outstanding: u64,
}

impl Learner<'_> {
    /// Credits for one actor. Episodic agents get one episode's worth at a time, dropped at the
    /// episode's end, and the version of the policy trained after the previous one.
    pub(super) fn credits(&self, steps: u64) -> Control {
        Control::Credits {
            steps,
            min_policy_version: if self.schedule.pins_policy_version() {
                self.outcome.policy_version
            } else {
                0
            },
            episode_bound: self.schedule.trains_in_bursts(),
        }
    }

    pub(super) fn use_credits(&mut self, actor_id: u32, rows: u64) {
        if let Some(a) = self.actors.get_mut(actor_id as usize) {
            a.outstanding = a.outstanding.saturating_sub(rows);
        }
    }

    /// One episode's credits for `actor_id` (`Schedule::FreeRunningBursts`).
    pub(super) fn grant_episode<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
        actor_id: u32,
    ) -> Result<(), LearnerError> {
        let left = self.config.steps.saturating_sub(self.outcome.env_steps);
        let steps = self.episode_limit.min(left);
        if let Some(a) = self.actors.get_mut(actor_id as usize).filter(|_| steps > 0) {
            a.outstanding += steps;
            transport.send_control(actor_id, self.credits(steps))?;
        }
        Ok(())
    }

    /// Credits up to what the limiter allows for the updates done, shared out evenly among the
    /// actors that listen; credits of an actor that failed or restarted are re-issued.
    pub(super) fn grant_ratio_credits<T: LearnerTransport>(
        &mut self,
        transport: &mut T,
    ) -> Result<(), LearnerError> {
        let mut allowed = self.limiter.allowed_inserts(self.agent.updates());
        if self.replay.is_empty() {
            // Resumed without the replay: the updates so far may have paid for every insert,
            // and the learner cannot train on nothing, so let one message's worth of rows in.
            allowed = allowed.max(self.outcome.env_steps + self.limiter.slack_inserts);
        }
        let allowed = allowed.min(self.config.steps);
        let outstanding: u64 = self.actors.iter().map(|a| a.outstanding).sum();
        let extra = allowed.saturating_sub(self.outcome.env_steps + outstanding);
        let listening: Vec<u32> = (0..self.actors.len() as u32)
            .filter(|&id| self.actors[id as usize].joined)
            .collect();
        let extra = self
            .limiter
            .grant_now(extra, outstanding, allowed >= self.config.steps);
        if extra == 0 || listening.is_empty() {
            return Ok(());
        }
        let held: Vec<u64> = listening
            .iter()
            .map(|&id| self.actors[id as usize].outstanding)
            .collect();
        for (id, share) in listening.into_iter().zip(fill_up(&held, extra)) {
            if share > 0 {
                self.actors[id as usize].outstanding += share;
                transport.send_control(id, self.credits(share))?;
            }
        }
        Ok(())
    }
}

/// Shares `extra` credits out so the actors holding the fewest end up level (water filling):
/// an actor that joined late or restarted gets credits first instead of never.
fn fill_up(held: &[u64], extra: u64) -> Vec<u64> {
    let mut order: Vec<usize> = (0..held.len()).collect();
    order.sort_by_key(|&i| held[i]);
    let mut shares = vec![0u64; held.len()];
    let mut left = extra;
    // Raise the lowest k actors to the level of the (k+1)-th while credits last.
    let mut k = 0;
    while left > 0 && k < order.len() {
        k += 1;
        let next_level = order.get(k).map_or(u64::MAX, |&i| held[i]);
        let level = held[order[k - 1]] + shares[order[k - 1]];
        let room = (next_level.saturating_sub(level)).saturating_mul(k as u64);
        if room >= left {
            let each = left / k as u64;
            let rest = left % k as u64;
            for (j, &i) in order[..k].iter().enumerate() {
                shares[i] += each + u64::from((j as u64) < rest);
            }
            left = 0;
        } else {
            let raise = next_level - level;
            for &i in &order[..k] {
                shares[i] += raise;
            }
            left -= room;
        }
    }
    shares
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn credits_go_to_the_actors_holding_fewest() {
        // A late joiner (0 held) is raised to the others' level first.
        assert_eq!(fill_up(&[1000, 0], 600), vec![0, 600]);
        assert_eq!(fill_up(&[1000, 0], 1200), vec![100, 1100]);
        assert_eq!(fill_up(&[5, 5, 5], 4), vec![2, 1, 1]);
        assert_eq!(fill_up(&[3, 0, 7], 1), vec![0, 1, 0]);
        assert_eq!(fill_up(&[3, 0, 7], 0), vec![0, 0, 0]);
        let shares = fill_up(&[10, 2, 4], 20);
        assert_eq!(shares.iter().sum::<u64>(), 20);
        assert_eq!(shares, vec![2, 10, 8]);
    }

    #[test]
    fn rate_limiter_keeps_one_update_per_insert() {
        let config = RunConfig {
            transitions_per_batch: 4,
            ..RunConfig::default()
        };
        let l = RateLimiter::new(&config, Some(100), 100);
        // Before start-up only the random steps (and the batch slack) are granted.
        assert_eq!(l.allowed_inserts(0), 104);
        assert!(!l.may_update(0, 99));
        assert!(l.may_update(0, 100));
        // 1000 updates pay for 1000 inserts past start-up, plus one message of slack.
        assert_eq!(l.allowed_inserts(1000), 100 + 1000 + 4);
        // 1000 inserts past start-up allow at most 1100 updates.
        assert!(l.may_update(1099, 1100));
        assert!(!l.may_update(1101, 1100));
    }

    #[test]
    fn td7_rate_limiter_waits_for_the_episode_end_past_start_steps() {
        let config = RunConfig {
            transitions_per_batch: 4,
            ..RunConfig::default()
        };
        // 100 random steps, 2 actors with 200-step episodes.
        let mut l = RateLimiter::new(&config, None, 100 + 2 * 200);
        // Until an episode ends past start-up: no update, and credits for every actor to
        // finish the episode it is in.
        assert_eq!(l.allowed_inserts(0), 504);
        assert!(!l.may_update(0, 400));
        assert!(!l.trains_after(400));
        // The episode end at 400 inserts: updates are paid for from the next step on.
        l.train_from = Some(401);
        assert!(!l.may_update(0, 400));
        assert!(!l.trains_after(400));
        assert!(l.may_update(0, 401));
        assert!(l.trains_after(401));
        assert_eq!(l.allowed_inserts(100), 401 + 100 + 4);
    }

    /// Issue 30: `--samples-per-insert 4` at batch 256 (64 inserts an update, 32 rows a
    /// message) granted 32 rows past start-up and then waited for an update those rows could
    /// not pay for. Actors that use every credit they get and a learner that updates whenever
    /// the limiter allows must reach the run's end for any ratio, message and tolerance.
    #[test]
    fn credits_always_pay_for_the_next_update() {
        for (batch_size, samples_per_insert) in [
            (256, 4.0),
            (256, 256.0),
            (256, 0.5),
            (200_000, 256.0),
            (100, 3.0),
            (7, 1.0),
        ] {
            for transitions_per_batch in [1, 32, 64, 1000] {
                for rate_tolerance in [0.0, 0.1] {
                    let config = RunConfig {
                        batch_size,
                        samples_per_insert,
                        transitions_per_batch,
                        rate_tolerance,
                        ..RunConfig::default()
                    };
                    let (train_from, steps) = (1001, 20_000);
                    let l = RateLimiter::new(&config, Some(train_from), train_from);
                    let (mut inserts, mut updates) = (0u64, 0u64);
                    while inserts < steps {
                        let granted = l.allowed_inserts(updates).min(steps);
                        let mut progressed = granted > inserts;
                        inserts = inserts.max(granted);
                        while l.may_update(updates, inserts) {
                            updates += 1;
                            progressed = true;
                        }
                        assert!(
                            progressed,
                            "stalled at {inserts} inserts and {updates} updates: {config:?}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn credits_go_out_in_grants_of_half_a_message() {
        let config = RunConfig {
            transitions_per_batch: 32,
            ..RunConfig::default()
        };
        let l = RateLimiter::new(&config, Some(100), 100);
        // The credits single updates free are held back while the actors still hold some...
        assert_eq!(l.grant_now(1, 31, false), 0);
        assert_eq!(l.grant_now(15, 17, false), 0);
        // ...and go out together once half a message has gathered.
        assert_eq!(l.grant_now(16, 16, false), 16);
        // Actors holding nothing, or the run's last steps, get whatever there is.
        assert_eq!(l.grant_now(3, 0, false), 3);
        assert_eq!(l.grant_now(2, 9, true), 2);
        // One-row messages: every credit goes out at once, as before.
        let one = RateLimiter::new(
            &RunConfig {
                transitions_per_batch: 1,
                ..RunConfig::default()
            },
            Some(0),
            0,
        );
        assert_eq!(one.grant_now(1, 5, false), 1);
    }
}
