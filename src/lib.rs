//! The `sqt`, `sqt-learner` and `sqt-actor` commands as a library: argument types, training
//! (single- or multi-process), process supervision, the learner and actor processes, run
//! directories, recording, evaluation, plots and env checks. The binaries only parse arguments
//! and map results to exit codes.

pub mod actor_process;
pub mod cli;
pub mod commands;
pub mod dir_lock;
#[cfg(test)]
mod fuzz_tests;
mod host;
pub mod learner_process;
mod learner_session;
pub mod onnx;
pub mod plot;
pub mod progress;
pub mod protobuf;
pub mod record;
pub mod run_dir;
mod run_end;
pub mod run_policy;
mod run_setup;
pub mod stats;
pub mod stop_signal;
pub mod summary;
pub mod supervise;
pub mod sweep;
pub mod table;
pub mod tensorboard;
mod unix_time;
mod write_whole;
