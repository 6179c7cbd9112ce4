//! The `sqt`, `sqt-learner` and `sqt-actor` commands as a library: argument types, training
//! (single- or multi-process), process supervision, and the learner and actor processes. The
//! binaries only parse arguments and map results to exit codes.

pub mod actor_process;
pub mod bench;
pub mod cli;
pub mod learner_process;
pub mod supervise;
pub mod train;
