//! `sqt table DIR...`: compare finished runs, as [`crate::table`] describes; Markdown by
//! default, `--csv` one row per run, `--json` the whole table.

use anyhow::{bail, Context, Result};

use crate::cli::TableArgs;
use crate::table::{
    build_report, csv, default_references, load_runs, markdown, parse_reference, report_lines,
};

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
