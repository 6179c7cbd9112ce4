//! The range checks of [`RunConfig`]'s fields and of their combinations, and the
//! command-line parsers of its positive integers.

use super::{ConfigError, RunConfig};
use crate::options::{
    Algo, ClipOrder, DeviceChoice, Penalty, PenaltyPlacement, PhysicsEngine, Precision,
};

/// What most counts must be.
pub(super) const AT_LEAST_ONE: &str = "must be at least 1";
/// What rates, learning rates and timeouts must be.
pub(super) const POSITIVE: &str = "must be a positive number";
/// What noise scales and exponents must be.
pub(super) const NOT_NEGATIVE: &str = "must be zero or positive";
/// What every integer must be: the run directory keeps its config as TOML, whose integers
/// are i64.
pub(super) const BEYOND_TOML: &str =
    "must be at most 9223372036854775807 (the largest integer config.toml can hold)";

/// The largest integer a TOML file holds (its integers are i64).
pub const TOML_INTEGER_MAX: u64 = i64::MAX as u64;

/// A field's value that `config.toml` cannot hold.
pub(super) trait TomlRange {
    /// The value as text if it lies beyond TOML's integers, else `None`.
    fn beyond_toml(&self) -> Option<String>;
}

impl TomlRange for u64 {
    fn beyond_toml(&self) -> Option<String> {
        (*self > TOML_INTEGER_MAX).then(|| self.to_string())
    }
}

impl TomlRange for usize {
    fn beyond_toml(&self) -> Option<String> {
        (*self as u64).beyond_toml()
    }
}

impl<T: TomlRange> TomlRange for Option<T> {
    fn beyond_toml(&self) -> Option<String> {
        self.as_ref().and_then(T::beyond_toml)
    }
}

/// Field types every value of which TOML holds.
macro_rules! always_within_toml {
    ($($ty:ty),*) => {
        $(impl TomlRange for $ty {
            fn beyond_toml(&self) -> Option<String> {
                None
            }
        })*
    };
}
always_within_toml!(
    bool,
    u32,
    f64,
    String,
    Algo,
    ClipOrder,
    DeviceChoice,
    Penalty,
    PenaltyPlacement,
    PhysicsEngine,
    Precision
);

/// [`ConfigError::Invalid`] for `field` with `value`, unless `ok`.
pub(super) fn check(
    ok: bool,
    field: &'static str,
    value: &impl CheckedValue,
    why: &'static str,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            field,
            value: value.shown(),
            why,
        })
    }
}

/// A checked field's value as [`ConfigError::Invalid`] shows it.
pub(super) trait CheckedValue {
    /// The value as text.
    fn shown(&self) -> String;
}

macro_rules! checked_as_displayed {
    ($($ty:ty),*) => {
        $(impl CheckedValue for $ty {
            fn shown(&self) -> String {
                self.to_string()
            }
        })*
    };
}
checked_as_displayed!(u32, u64, usize, f64);

/// An optional field: its value without `Some` (only a given value can fail a check).
impl<T: CheckedValue> CheckedValue for Option<T> {
    fn shown(&self) -> String {
        self.as_ref().map_or_else(|| "none".to_owned(), T::shown)
    }
}

impl RunConfig {
    /// Checks every field's range (the `#[check]`s in the field list, in its order), then the
    /// combinations of fields below.
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first bad field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.check_fields()?;
        check(
            !self.sync || self.actors == 1,
            "actors",
            &self.actors,
            "must be 1 with `sync` (a step-locked run has one actor)",
        )?;
        check(
            !self.sync || self.envs_per_actor == 1,
            "envs_per_actor",
            &self.envs_per_actor,
            "must be 1 with `sync` (a step-locked run steps one env); drop `--sync` or the flag",
        )?;
        check(
            !(self.algo.is_td7() && self.use_checkpoints) || self.envs_per_actor == 1,
            "envs_per_actor",
            &self.envs_per_actor,
            "must be 1 for TD7 with `use_checkpoints` (it trains on one episode's credits at a \
             time); set `--use-checkpoints false` or use 1 env per actor",
        )?;
        check(
            self.resolved_penalty() == Penalty::None || self.ensemble >= 2,
            "ensemble",
            &self.ensemble,
            "a penalty (sqt, sqta) needs at least 2 critic heads: the std of one head is \
             undefined; use --ensemble 2 or more, or --penalty none",
        )?;
        let (most_rows, bound, flag) = if self.steps <= self.replay_capacity as u64 {
            (self.steps, "steps", "steps")
        } else {
            (
                self.replay_capacity as u64,
                "replay_capacity",
                "replay-capacity",
            )
        };
        if self.batch_size as u64 > most_rows {
            return Err(ConfigError::BatchLargerThanReplay {
                batch_size: self.batch_size,
                most_rows,
                bound,
                flag,
            });
        }
        Ok(())
    }
}

/// `s` as an integer from 1 to `max`, or what is wrong with it.
#[cfg(feature = "cli")]
fn parse_positive(s: &str, max: u64) -> Result<u64, String> {
    let digits = s.strip_prefix('+').unwrap_or(s);
    let all_digits = !digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit());
    let too_large = || format!("{s} is too large: must be a positive integer of at most {max}");
    match s.parse::<i128>() {
        Ok(v) if (1..=i128::from(max)).contains(&v) => Ok(v as u64),
        Ok(v) if v < 1 => Err(format!(
            "{v} is not allowed: must be a positive integer (at least 1)"
        )),
        Ok(_) => Err(too_large()),
        // Digits only, but beyond even i128.
        Err(_) if all_digits => Err(too_large()),
        Err(_) => Err(format!(
            "`{s}` is not an integer: must be a positive integer (at least 1)"
        )),
    }
}

/// At most [`TOML_INTEGER_MAX`], which `config.toml` can hold.
#[cfg(feature = "cli")]
pub(super) fn parse_positive_u64(s: &str) -> Result<u64, String> {
    parse_positive(s, TOML_INTEGER_MAX)
}

#[cfg(feature = "cli")]
pub(super) fn parse_positive_u32(s: &str) -> Result<u32, String> {
    parse_positive(s, u64::from(u32::MAX)).map(|v| v as u32)
}

/// At most [`TOML_INTEGER_MAX`] (or `usize::MAX` where that is less).
#[cfg(feature = "cli")]
pub(super) fn parse_positive_usize(s: &str) -> Result<usize, String> {
    parse_positive(s, TOML_INTEGER_MAX.min(usize::MAX as u64)).map(|v| v as usize)
}
