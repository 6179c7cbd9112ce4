//! `sqt export DIR --csv`: the run's recorded training metrics (every `/metrics` message of
//! `run.mcap` and its resumed segments) as CSV, one row per message, in recording order. A
//! segment cut short (its writer killed, or the file truncated) gives the rows before the cut,
//! and stderr says what was cut.

use std::io::Write;
use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::record::{read_topic, recording_paths, METRICS_FIELDS, METRICS_TOPIC};

/// Writes the metrics of the run in `run` to `output` (standard output if `None`).
///
/// # Errors
/// A run without a recording; a segment that cannot be read or is not MCAP; segments cut
/// short before any `/metrics` message (so nothing could be exported); the output file cannot
/// be written.
pub(super) fn export_metrics_csv(run: &Path, output: Option<&Path>) -> Result<()> {
    let paths = recording_paths(run);
    if paths.is_empty() {
        bail!(
            "{} has no recording (run.mcap); train with recording on (the default, --record)",
            run.display()
        );
    }
    let mut text = String::new();
    let header: Vec<&str> = METRICS_FIELDS.iter().map(|(name, _)| *name).collect();
    text.push_str(&header.join(","));
    text.push('\n');
    let mut rows = 0usize;
    let mut cuts = vec![];
    for path in &paths {
        let read = read_topic(path, METRICS_TOPIC)?;
        if let Some(cut) = read.cut {
            cuts.push(format!(
                "{} is cut short: {} {METRICS_TOPIC} rows read before the cut; {cut}",
                path.display(),
                read.messages.len()
            ));
        }
        for message in read.messages {
            let row: Vec<String> = METRICS_FIELDS
                .iter()
                .map(|(name, _)| match &message[*name] {
                    serde_json::Value::Null => String::new(),
                    v => v.to_string(),
                })
                .collect();
            text.push_str(&row.join(","));
            text.push('\n');
            rows += 1;
        }
    }
    // A header alone with exit 0 read as "this run recorded no metrics".
    if rows == 0 && !cuts.is_empty() {
        bail!(
            "no {METRICS_TOPIC} message of {} could be read: {}",
            run.display(),
            cuts.join("; ")
        );
    }
    for cut in &cuts {
        eprintln!("warning: {cut}");
    }
    match output {
        Some(file) => {
            std::fs::write(file, text).with_context(|| format!("writing {}", file.display()))?
        }
        None => std::io::stdout().write_all(text.as_bytes())?,
    }
    Ok(())
}
