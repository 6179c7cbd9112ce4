//! Studies, which `sqt sweep STUDY.toml` runs: a grid of ordinary runs, a few at a time.
//!
//! A study file holds a base config (any [`RunConfig`] fields), one or more grids (each field
//! listed there takes each of its values; a grid's cells are the product) and how many runs go
//! at once. Each cell is an ordinary run directory,
//! `<dir>/<env>/<algo>[,<field>=<value>...]/s<seed>`, so `sqt train`, `sqt eval`, `sqt plot`,
//! `sqt export` and `sqt table` work on it. Re-running the command resumes: finished cells are
//! skipped, interrupted ones resume from their checkpoints (`sqt train` does that), missing
//! ones start. The study file is kept as `<dir>/study.toml`; a later file may add grid values
//! and grids, and change what a resumed run may change ([`RESUMABLE_FIELDS`]), but nothing else.
//!
//! Each run is a child `sqt train --single-process`-or-not process, as its config says, with
//! its output in `<dir>/logs/<cell>.log`, in a process group of its own: a Ctrl-C reaches the
//! sweep, which passes exactly one SIGINT to every run (each stops at its safe point with a
//! checkpoint), and a second one kills them. A run whose parent dies gets SIGTERM (the same safe
//! stop). Only one sweep works on a study at a time (a lock file).
//!
//! `--slurm` submits the cells to a Slurm cluster instead ([`slurm`]), and `--status` says
//! where every cell is, whichever ran it ([`status`]).

mod field_lines;
mod runner;
mod slurm;
mod status;
mod study;

pub(crate) use runner::{
    cell_config_path, cell_log, refuse_if_queued_on_slurm, run_cells, stopped_by, take_study,
};
pub use slurm::parse_time_limit;
pub(crate) use slurm::{
    cancel as cancel_on_slurm, slurm_command, submit as submit_to_slurm, task_state, SLURM_DIR,
    STARTED_DIR,
};
pub(crate) use status::print_status;
pub use study::{cell_state, Cell, CellState, StudyFile, STUDY_FILE};
