//! One module per subcommand of `sqt`, each the command's entry point: it reads its arguments
//! and calls the library modules that do the work. `sqt-learner` and `sqt-actor` are
//! [`crate::learner_process`] and [`crate::actor_process`].

pub mod bench;
pub mod env_check;
pub mod eval;
pub mod export;
pub mod plot;
pub mod slurm_task;
pub mod sweep;
pub mod table;
pub mod train;
