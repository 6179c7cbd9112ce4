//! `sqt table DIR...`: compare finished runs. Each DIR is a run directory or a folder searched
//! recursively for them (a study's `studies/<study>/<env>/<cell>/s<seed>/`). Runs are grouped
//! into cells (env × algo × every config field that differs between runs of the same env and
//! algo, see [`NOT_AXES`]); the table gives per cell the mean ± sample std over runs of the best
//! and the final evaluation return (and at `--at` budgets), across envs the interquartile mean
//! of normalised scores with a stratified-bootstrap CI, and the probability of improvement of
//! every pair of cells; `--target-return` adds how many runs reached a return and when,
//! `--metric q_bias` tabulates the overestimation probe instead. Markdown by default, `--csv`
//! one row per run, `--json` the whole table. The statistics are in [`crate::stats`];
//! `docs/statistics.md` describes the methods.

mod axes;
mod measures;
mod output;
mod references;
mod report;
mod runs;

use anyhow::{bail, Context, Result};

use crate::cli::TableArgs;

pub use axes::{is_axis, NOT_AXES, OPERATIONAL_FIELDS};
pub use measures::{reached, short_steps, Measure};
pub use output::{fmt_num, fmt_plain};
pub use references::{default_references, TaskReference};
pub use report::Stat;
pub use runs::{
    find_run_dirs, label_cells, list_paths, load_runs, nominal_step, read_config, read_summary,
    Evaluation, Found, Run,
};

use output::{csv, markdown, report_lines};
use references::parse_reference;
use report::build_report;

/// Runs `sqt table`.
///
/// # Errors
/// See [`load_runs`]; a bad `--reference`; the output file cannot be written.
pub fn table(args: &TableArgs) -> Result<()> {
    let mut references = default_references();
    for text in &args.references {
        let r = parse_reference(text)?;
        references.retain(|d| d.env != r.env);
        references.push(r);
    }
    if args.resamples == 0 {
        bail!("--resamples must be at least 1");
    }
    let mut budgets = args.at.clone();
    budgets.sort_unstable();
    budgets.dedup();
    let (found, notes) = load_runs(&args.runs)?;
    let report = build_report(
        &found,
        notes,
        &budgets,
        args.target_return,
        args.metric,
        &references,
        args.resamples,
        args.seed_bootstrap,
    );
    let text = if args.csv {
        for note in report_lines(&report) {
            eprintln!("{note}");
        }
        csv(&found.runs, &budgets, args.target_return)
    } else if args.json {
        for note in report_lines(&report) {
            eprintln!("{note}");
        }
        serde_json::to_string_pretty(&report)? + "\n"
    } else {
        markdown(&report, &budgets)
    };
    match &args.output {
        Some(path) => {
            std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?
        }
        None => print!("{text}"),
    }
    Ok(())
}

#[cfg(test)]
mod tests;
