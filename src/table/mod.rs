//! Comparing finished runs as `sqt table DIR...` does. Each DIR is a run directory or a folder
//! searched recursively for them (a study's `studies/<study>/<env>/<cell>/s<seed>/`). Runs are
//! grouped into cells (env × algo × every config field that differs between runs of the same env
//! and algo, see [`NOT_AXES`]); the table gives per cell the mean ± sample std over runs of the
//! best and the final evaluation return (and at `--at` budgets), across envs the interquartile mean
//! of normalised scores with a stratified-bootstrap CI, and the probability of improvement of every
//! pair of cells; `--target-return` adds how many runs reached a return and when, `--metric q_bias`
//! tabulates the overestimation probe instead. Markdown by default, `--csv` one row per run,
//! `--json` the whole table. The statistics are in [`crate::stats`]; `docs/statistics.md` describes
//! the methods.

mod axes;
mod measures;
mod output;
mod references;
mod report;
mod runs;

pub use axes::{is_axis, NOT_AXES, OPERATIONAL_FIELDS};
pub use measures::{reached, short_steps, Measure};
pub use output::{fmt_num, fmt_plain};
pub use references::{default_references, TaskReference};
pub use report::Stat;
pub use runs::{
    find_run_dirs, label_cells, list_paths, load_runs, nominal_step, read_config, read_summary,
    Evaluation, Found, Run,
};

pub(crate) use output::{csv, markdown, report_lines};
pub(crate) use references::parse_reference;
pub(crate) use report::build_report;

#[cfg(test)]
mod tests;
