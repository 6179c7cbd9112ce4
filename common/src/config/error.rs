//! [`ConfigError`]: why a configuration cannot run.

/// A configuration that cannot run.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {error}")]
    Read {
        /// The file.
        path: String,
        /// Why (in the message, so not also a `source`, which would print it twice).
        error: std::io::Error,
    },
    /// The file is not valid TOML for a [`RunConfig`] (syntax, wrong type, unknown field).
    #[error("config file {path} is not a valid sqt config: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message, with line and column.
        message: String,
    },
    /// A field has a value outside its range.
    #[error("config field `{field}` = {value} is invalid: {why}")]
    Invalid {
        /// The field.
        field: &'static str,
        /// Its value, as text.
        value: String,
        /// What it must be.
        why: &'static str,
    },
    /// A minibatch larger than the replay will ever hold: every update would draw the same
    /// rows over and over (and free-running, wait for more rows than the run has).
    #[error(
        "config field `batch_size` = {batch_size} is invalid: the replay never holds more than \
         {most_rows} transitions (`{bound}` = {most_rows}), so every batch would repeat its rows; \
         use --batch-size {most_rows} or less, or raise --{flag}"
    )]
    BatchLargerThanReplay {
        /// The batch size.
        batch_size: usize,
        /// The most transitions the replay holds: the smaller of `steps` and `replay_capacity`.
        most_rows: u64,
        /// The field that bounds it.
        bound: &'static str,
        /// Its flag.
        flag: &'static str,
    },
}
