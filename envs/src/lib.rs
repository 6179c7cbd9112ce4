//! sqt-envs: continuous-control tasks simulated with rapier3d multibody joints, behind one
//! [`Env`] trait, and a registry that builds them by name.
#![warn(missing_docs)]

mod env;
pub mod inverted_pendulum;
pub mod pendulum;
mod physics;
mod registry;
#[cfg(test)]
mod tests;

pub use env::{check_action, BodyPose, BodyShape, Env, Step, StepError};
pub use inverted_pendulum::InvertedPendulum;
pub use pendulum::Pendulum;
pub use registry::{make_env, UnknownEnv, ENV_NAMES};
