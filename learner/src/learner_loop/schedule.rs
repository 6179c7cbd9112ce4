//! [`Schedule`]: how a run paces its actors and its updates, the one place where `--sync` and
//! the agent's way of training ([`crate::Agent::trains_at_episode_ends`]) meet.

/// How the learner loop hands out credits and when it trains. A run is step-locked (`--sync`)
/// or free-running, and its agent trains once per env step or in a burst at each episode end
/// (TD7 with policy checkpoints); every combination runs.
///
/// | schedule              | loop          | credits                          | updates           |
/// |-----------------------|---------------|----------------------------------|-------------------|
/// | [`StepLocked`]        | step-locked   | one at a time, policy pinned     | one per step      |
/// | [`StepLockedBursts`]  | step-locked   | one at a time, policy pinned     | bursts at ends    |
/// | [`FreeRunning`]       | free-running  | the rate limiter's               | as the ratio lets |
/// | [`FreeRunningBursts`] | free-running  | one episode per actor, pinned    | bursts at ends    |
///
/// [`StepLocked`]: Schedule::StepLocked
/// [`StepLockedBursts`]: Schedule::StepLockedBursts
/// [`FreeRunning`]: Schedule::FreeRunning
/// [`FreeRunningBursts`]: Schedule::FreeRunningBursts
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Schedule {
    /// `--sync` with a per-step agent: one credit, one step, one update (after start-up); the
    /// whole run is a deterministic function of the seed.
    StepLocked,
    /// `--sync` with an episodic agent: one credit, one step, and the updates in a burst at
    /// each episode end.
    StepLockedBursts,
    /// Free-running with a per-step agent: credits from the samples-per-insert rate limiter,
    /// an update whenever the ratio allows one.
    FreeRunning,
    /// Free-running with an episodic agent: one episode's credits per actor at a time (granted
    /// when it joins and after each of its episodes), a burst at each episode end.
    FreeRunningBursts,
}

impl Schedule {
    /// The schedule of a run with `sync` (`--sync`) whose agent trains at episode ends or not.
    pub(super) fn new(sync: bool, trains_at_episode_ends: bool) -> Self {
        match (sync, trains_at_episode_ends) {
            (true, false) => Schedule::StepLocked,
            (true, true) => Schedule::StepLockedBursts,
            (false, false) => Schedule::FreeRunning,
            (false, true) => Schedule::FreeRunningBursts,
        }
    }

    /// Whether each pass of the loop takes one step on one credit (otherwise whatever the
    /// actors sent).
    pub(super) fn is_step_locked(self) -> bool {
        match self {
            Schedule::StepLocked | Schedule::StepLockedBursts => true,
            Schedule::FreeRunning | Schedule::FreeRunningBursts => false,
        }
    }

    /// Whether the agent trains in bursts at episode ends (otherwise once per env step). Its
    /// credits are then bound to the episode they were granted in.
    pub(super) fn trains_in_bursts(self) -> bool {
        match self {
            Schedule::StepLockedBursts | Schedule::FreeRunningBursts => true,
            Schedule::StepLocked | Schedule::FreeRunning => false,
        }
    }

    /// Whether each actor gets one episode's credits at a time, when it joins and after each of
    /// its episodes.
    pub(super) fn grants_episodes(self) -> bool {
        match self {
            Schedule::FreeRunningBursts => true,
            Schedule::StepLocked | Schedule::StepLockedBursts | Schedule::FreeRunning => false,
        }
    }

    /// Whether each credit names the policy version the actor must act with (the newest at the
    /// grant); otherwise any version will do.
    pub(super) fn pins_policy_version(self) -> bool {
        match self {
            Schedule::StepLocked | Schedule::StepLockedBursts | Schedule::FreeRunningBursts => true,
            Schedule::FreeRunning => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_combination_of_sync_and_bursts_has_its_schedule() {
        // (sync, bursts) -> (schedule, step-locked, bursts, episode grants, pinned policy)
        let table = [
            (
                (true, false),
                (Schedule::StepLocked, true, false, false, true),
            ),
            (
                (true, true),
                (Schedule::StepLockedBursts, true, true, false, true),
            ),
            (
                (false, false),
                (Schedule::FreeRunning, false, false, false, false),
            ),
            (
                (false, true),
                (Schedule::FreeRunningBursts, false, true, true, true),
            ),
        ];
        for ((sync, bursts), (want, locked, in_bursts, episodes, pinned)) in table {
            let s = Schedule::new(sync, bursts);
            assert_eq!(s, want);
            assert_eq!(s.is_step_locked(), locked, "{s:?}");
            assert_eq!(s.is_step_locked(), sync, "{s:?}");
            assert_eq!(s.trains_in_bursts(), in_bursts, "{s:?}");
            assert_eq!(s.trains_in_bursts(), bursts, "{s:?}");
            assert_eq!(s.grants_episodes(), episodes, "{s:?}");
            assert_eq!(s.pins_policy_version(), pinned, "{s:?}");
        }
    }
}
