//! The wall clock as the run directory's files, TensorBoard's events and recordings note it.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Time since the Unix epoch (zero on a clock set before it).
pub(crate) fn since_unix_epoch() -> Duration {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or(Duration::ZERO)
}

/// Whole seconds since the Unix epoch.
pub(crate) fn unix_time() -> u64 {
    since_unix_epoch().as_secs()
}
