//! Waiting for a peer without counting the time this process was stopped.

use std::time::{Duration, Instant};

use crate::TransportError;

/// A wait for a peer that counts only the time this process was running: a process stopped
/// by SIGSTOP or Ctrl-Z, a suspended machine or a debugger would otherwise find every
/// deadline past when it resumes and give up on a peer that was stopped with it (a
/// single-process run, or a whole `sqt train` process group). The wait goes in slices of at
/// most [`PeerWait::SLICE`]; a slice that overran its length by more than
/// [`PeerWait::STOPPED_AFTER`] was not running for the overrun, which does not count.
#[derive(Clone, Copy, Debug)]
pub struct PeerWait {
    timeout: Duration,
    counted: Duration,
}

impl PeerWait {
    /// Longest single wait.
    pub const SLICE: Duration = Duration::from_millis(250);
    /// An overrun of a slice beyond this is time the process was stopped.
    pub const STOPPED_AFTER: Duration = Duration::from_secs(1);

    /// A wait of `timeout` of running time.
    pub fn new(timeout: Duration) -> Self {
        PeerWait {
            timeout,
            counted: Duration::ZERO,
        }
    }

    /// How long to wait next; `None` once `timeout` has been waited.
    pub fn slice(&self) -> Option<Duration> {
        (self.counted < self.timeout).then(|| (self.timeout - self.counted).min(Self::SLICE))
    }

    /// Counts a wait of `slice` that took `elapsed`: at least the slice (a wait that ended
    /// early still counts whole, so the wait ends after at most `timeout / SLICE` slices), at
    /// most the slice plus [`PeerWait::STOPPED_AFTER`].
    pub fn charge(&mut self, slice: Duration, elapsed: Duration) {
        self.counted += elapsed.clamp(slice, slice + Self::STOPPED_AFTER);
    }

    /// Calls `wait` with successive slices until it returns anything but
    /// [`TransportError::Timeout`], or `timeout` of running time has passed; the final
    /// timeout reports the whole `timeout`.
    ///
    /// # Errors
    /// What `wait` returns, its last timeout once the time is up.
    pub fn run<T>(
        timeout: Duration,
        mut wait: impl FnMut(Duration) -> Result<T, TransportError>,
    ) -> Result<T, TransportError> {
        let mut clock = PeerWait::new(timeout);
        loop {
            let slice = clock.slice().unwrap_or(Duration::ZERO);
            let started = Instant::now();
            match wait(slice) {
                Err(TransportError::Timeout { what, peer, .. }) => {
                    clock.charge(slice, started.elapsed());
                    if clock.slice().is_none() {
                        return Err(TransportError::Timeout {
                            what,
                            peer,
                            waited: timeout,
                        });
                    }
                }
                other => return other,
            }
        }
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    const MS: fn(u64) -> Duration = Duration::from_millis;

    #[test]
    fn a_peer_wait_goes_in_slices_and_ignores_time_the_process_was_stopped() {
        let mut w = PeerWait::new(MS(600));
        assert_eq!(w.slice(), Some(MS(250)));
        w.charge(MS(250), MS(260));
        assert_eq!(w.slice(), Some(MS(250)));
        // Stopped for 30 s during this slice: only the slice and the 1 s allowance count.
        w.charge(MS(250), Duration::from_secs(30));
        assert_eq!(w.slice(), None);
        let mut w = PeerWait::new(Duration::from_secs(10));
        w.charge(MS(250), Duration::from_secs(30));
        assert_eq!(w.counted, MS(1250));
        // A wait that ended early counts as its whole slice.
        w.charge(MS(250), MS(1));
        assert_eq!(w.counted, MS(1500));
    }

    #[test]
    fn a_peer_wait_returns_what_arrives_and_the_whole_timeout_when_nothing_does() {
        let timeout = |waited| TransportError::Timeout {
            what: "a command",
            peer: "learner".into(),
            waited,
        };
        let mut slices = Vec::new();
        let got = PeerWait::run(MS(600), |slice| {
            slices.push(slice);
            Err::<(), _>(timeout(slice))
        });
        assert_eq!(got, Err(timeout(MS(600))));
        assert_eq!(slices, [MS(250), MS(250), MS(100)]);
        let mut calls = 0;
        let got = PeerWait::run(MS(600), |_| {
            calls += 1;
            if calls < 2 {
                Err(timeout(MS(1)))
            } else {
                Ok(calls)
            }
        });
        assert_eq!(got, Ok(2));
        let gone = TransportError::PeerGone {
            peer: "learner".into(),
        };
        assert_eq!(
            PeerWait::run(MS(600), |_| Err::<(), _>(gone.clone())),
            Err(gone)
        );
    }
}
