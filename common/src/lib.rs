//! sqt-common: what every sqt process shares: the run configuration, env specs, the wire
//! types and transport traits between actors and the learner, the policy-weight layout with its
//! nalgebra forward pass, and seeding.
#![warn(missing_docs)]

mod config;
mod config_diff;
pub mod ipc;
mod policy;
pub mod probe;
mod seed;
mod spec;
pub mod transport;
mod wire;

pub use config::{
    Algo, ClipOrder, ConfigError, DeviceChoice, Penalty, PenaltyPlacement, PhysicsEngine,
    Precision, RunConfig, RunConfigOverrides,
};
pub use config_diff::{config_changes, ConfigChange, RESUMABLE_FIELDS};
pub use policy::{fnv1a, Activation, PolicyLayout, PolicyLoadError, PolicyNet};
pub use seed::derive_seed;
pub use spec::EnvSpec;
pub use wire::{
    ActorReport, BatchHeader, Control, EpisodeSummary, EvaluationReport, PolicyMessage, RowLayout,
    TransitionBatch,
};
