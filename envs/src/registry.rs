//! Tasks by name.

use crate::{Env, InvertedPendulum, Pendulum};

/// Every registered task name.
pub const ENV_NAMES: &[&str] = &["pendulum", "inverted-pendulum"];

/// A task name the registry does not know.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown env `{name}`; known envs: {}", ENV_NAMES.join(", "))]
pub struct UnknownEnv {
    /// The name asked for.
    pub name: String,
}

/// Builds the task called `name`.
///
/// # Errors
/// [`UnknownEnv`] if no task has that name.
pub fn make_env(name: &str) -> Result<Box<dyn Env>, UnknownEnv> {
    match name {
        crate::pendulum::NAME => Ok(Box::new(Pendulum::new())),
        crate::inverted_pendulum::NAME => Ok(Box::new(InvertedPendulum::new())),
        _ => Err(UnknownEnv {
            name: name.to_owned(),
        }),
    }
}
