//! What a transport operation reports when it cannot complete.

use std::time::Duration;

/// A transport operation that could not complete.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransportError {
    /// The other side is gone (its thread or process ended).
    #[error("the {peer} is gone: it stopped or crashed (its own error, if it could print one, says why)")]
    PeerGone {
        /// Which peer: `learner` or `actor K`.
        peer: String,
    },
    /// Nothing arrived within the deadline.
    #[error("waited {} for {what} from the {peer} and got nothing; is it running? (raise `peer_timeout_s` if it is just slow)", seconds(*.waited))]
    Timeout {
        /// What was awaited.
        what: &'static str,
        /// From whom.
        peer: String,
        /// How long.
        waited: Duration,
    },
    /// A message arrived that this side cannot read: the peer runs another sqt version.
    #[error("the {peer} sent {what}, which this sqt cannot read: start every process of a run from the same sqt build")]
    Unreadable {
        /// From whom.
        peer: String,
        /// What arrived.
        what: String,
    },
}

impl TransportError {
    /// The learner is gone.
    pub fn learner_gone() -> Self {
        TransportError::PeerGone {
            peer: "learner".to_owned(),
        }
    }

    /// An actor's wait for policy weights ran out: for its first ones if `had_one` is false.
    pub fn no_policy_within(had_one: bool, waited: Duration) -> Self {
        TransportError::Timeout {
            what: if had_one {
                "newer policy weights"
            } else {
                "the first policy weights"
            },
            peer: "learner".into(),
            waited,
        }
    }
}

/// A duration as a wait's message says it: `3 s`, `0.25 s`, `1.5 s`.
pub fn seconds(d: Duration) -> String {
    let s = d.as_secs_f64();
    if s.fract() == 0.0 {
        format!("{s:.0} s")
    } else {
        // Up to millisecond precision, without trailing zeros.
        let text = format!("{s:.3}");
        format!("{} s", text.trim_end_matches('0').trim_end_matches('.'))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: fn(u64) -> Duration = Duration::from_millis;

    #[test]
    fn a_timeout_says_how_long_it_waited_once() {
        assert_eq!(seconds(Duration::from_secs(10)), "10 s");
        assert_eq!(seconds(MS(250)), "0.25 s");
        assert_eq!(seconds(MS(1500)), "1.5 s");
        let e = TransportError::Timeout {
            what: "the first policy weights",
            peer: "learner".into(),
            waited: Duration::from_secs(3),
        }
        .to_string();
        assert!(
            e.starts_with("waited 3 s for the first policy weights from the learner"),
            "{e}"
        );
        assert_eq!(e.matches("waited").count(), 1, "{e}");
    }
}
