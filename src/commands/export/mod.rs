//! `sqt export DIR`: what a run made, in formats other tools read. `metrics_csv.rs` writes
//! its recorded training metrics as CSV (`--csv`), `policy_onnx.rs` its evaluation policy as an
//! ONNX model (`--onnx PATH`, the graph from [`crate::onnx`]).

use anyhow::Result;

use crate::cli::ExportArgs;

mod metrics_csv;
mod policy_onnx;

/// Runs `sqt export`: `--csv` or `--onnx PATH`, one of them (the command line refuses both
/// and neither).
///
/// # Errors
/// Those of the export asked for.
pub fn export(args: &ExportArgs) -> Result<()> {
    match &args.onnx {
        Some(path) => policy_onnx::export_policy_onnx(&args.run, path),
        None => metrics_csv::export_metrics_csv(&args.run, args.output.as_deref()),
    }
}
