//! Where the learner loop's wall time goes, phase by phase ([`LearnerTime`]), and how much of
//! the update phase the learner's thread spent on a core ([`UpdateCpu`]).

use std::time::{Duration, Instant};

/// Wall and on-core time of the learner thread's updates (this process only, not kept in
/// checkpoints).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateCpu {
    /// Wall time in the update phase.
    pub wall: Duration,
    /// The learner thread's CPU time in it.
    pub on_cpu: Duration,
}

/// The calling thread's CPU time.
fn thread_cpu_time() -> Duration {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given.
    let ok = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) } == 0;
    if ok {
        Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
    } else {
        Duration::ZERO
    }
}

/// Wall time of the learner loop by what it was doing, so a run shows whether the learner
/// is starved (`waiting`) or busy, and with what. Every moment of the loop is in exactly one
/// phase; the totals cover the loop from the first broadcast to the final checkpoint, and a
/// resumed run adds its time to the checkpoint's.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LearnerTime {
    /// Blocked in the transport, waiting for transitions or reports (rate limiter: the
    /// actors have not sent what the ratio needs yet).
    pub waiting: Duration,
    /// Taking queued messages, validating batches and storing their rows.
    pub ingest: Duration,
    /// Training iterations.
    pub update: Duration,
    /// Exporting and broadcasting policy weights.
    pub publish: Duration,
    /// Everything else: credits, evaluation requests and reports, events (recording,
    /// progress, checkpoints).
    pub other: Duration,
}

impl LearnerTime {
    /// Every phase together: the learner loop's wall-clock time.
    pub fn total(&self) -> Duration {
        self.waiting + self.ingest + self.update + self.publish + self.other
    }

    /// Seconds per phase, in field order (a checkpoint's `learner.time_s`).
    pub(super) fn to_secs(self) -> [f64; 5] {
        [
            self.waiting,
            self.ingest,
            self.update,
            self.publish,
            self.other,
        ]
        .map(|d| d.as_secs_f64())
    }

    /// The inverse of [`LearnerTime::to_secs`]; `None` unless 5 finite non-negative values.
    pub(super) fn from_secs(secs: &[f64]) -> Option<Self> {
        let d: Vec<Duration> = secs
            .iter()
            .map(|&s| Duration::try_from_secs_f64(s).ok())
            .collect::<Option<_>>()?;
        let [waiting, ingest, update, publish, other] = d.try_into().ok()?;
        Some(LearnerTime {
            waiting,
            ingest,
            update,
            publish,
            other,
        })
    }
}

/// A phase of [`LearnerTime`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Phase {
    Waiting,
    Ingest,
    Update,
    Publish,
    Other,
}

/// Charges wall time to the phase the loop is in, and the thread's CPU time to the updates.
#[derive(Debug)]
pub(super) struct PhaseClock {
    phase: Phase,
    since: Instant,
    pub(super) totals: LearnerTime,
    /// The thread's CPU time when the current update phase began.
    update_cpu_since: Duration,
    pub(super) update_cpu: UpdateCpu,
}

impl PhaseClock {
    pub(super) fn new() -> Self {
        PhaseClock {
            phase: Phase::Other,
            since: Instant::now(),
            totals: LearnerTime::default(),
            update_cpu_since: Duration::ZERO,
            update_cpu: UpdateCpu::default(),
        }
    }

    /// Charges the time since the last switch to the current phase and enters `phase`;
    /// returns the phase left, so a section can switch back to it.
    pub(super) fn switch(&mut self, phase: Phase) -> Phase {
        let now = Instant::now();
        let spent = now - self.since;
        let t = &mut self.totals;
        *match self.phase {
            Phase::Waiting => &mut t.waiting,
            Phase::Ingest => &mut t.ingest,
            Phase::Update => &mut t.update,
            Phase::Publish => &mut t.publish,
            Phase::Other => &mut t.other,
        } += spent;
        self.since = now;
        if self.phase == Phase::Update {
            self.update_cpu.wall += spent;
            self.update_cpu.on_cpu += thread_cpu_time().saturating_sub(self.update_cpu_since);
        }
        if phase == Phase::Update {
            self.update_cpu_since = thread_cpu_time();
        }
        std::mem::replace(&mut self.phase, phase)
    }

    /// The totals so far, the current phase's time included.
    pub(super) fn totals(&mut self) -> LearnerTime {
        let phase = self.phase;
        self.switch(phase);
        self.totals
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learner_time_round_trips_through_seconds_and_refuses_bad_ones() {
        let t = LearnerTime {
            waiting: Duration::from_millis(1),
            ingest: Duration::from_millis(20),
            update: Duration::from_secs(300),
            publish: Duration::from_millis(4_500),
            other: Duration::ZERO,
        };
        assert_eq!(LearnerTime::from_secs(&t.to_secs()), Some(t));
        assert_eq!(LearnerTime::from_secs(&[1.0; 4]), None);
        assert_eq!(LearnerTime::from_secs(&[1.0, -1.0, 1.0, 1.0, 1.0]), None);
        assert_eq!(
            LearnerTime::from_secs(&[1.0, f64::NAN, 1.0, 1.0, 1.0]),
            None
        );
    }
}
