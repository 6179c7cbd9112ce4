//! `sqt export DIR --csv`: the run's recorded training metrics (every `/metrics` message of
//! `run.mcap` and its resumed segments) as CSV, one row per message, in recording order.

use std::io::Write;

use anyhow::{bail, Context, Result};

use crate::cli::ExportArgs;
use crate::record::{read_topic, recording_paths, METRICS_FIELDS, METRICS_TOPIC};

/// Runs `sqt export`.
pub fn export(args: &ExportArgs) -> Result<()> {
    let paths = recording_paths(&args.run);
    if paths.is_empty() {
        bail!(
            "{} has no recording (run.mcap); train with recording on (the default, --record)",
            args.run.display()
        );
    }
    let mut text = String::new();
    let header: Vec<&str> = METRICS_FIELDS.iter().map(|(name, _)| *name).collect();
    text.push_str(&header.join(","));
    text.push('\n');
    for path in &paths {
        for message in read_topic(path, METRICS_TOPIC)? {
            let row: Vec<String> = METRICS_FIELDS
                .iter()
                .map(|(name, _)| match &message[*name] {
                    serde_json::Value::Null => String::new(),
                    v => v.to_string(),
                })
                .collect();
            text.push_str(&row.join(","));
            text.push('\n');
        }
    }
    match &args.output {
        Some(file) => {
            std::fs::write(file, text).with_context(|| format!("writing {}", file.display()))?
        }
        None => std::io::stdout().write_all(text.as_bytes())?,
    }
    Ok(())
}
