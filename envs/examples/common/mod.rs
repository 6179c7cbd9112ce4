//! What the line-protocol examples share.

/// One action from a stdin line of comma-separated controls (`line_no` counts from 1, for
/// the message).
pub fn parse_action(line: &str, line_no: usize) -> Result<Vec<f32>, String> {
    line.split(',')
        .map(|c| c.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("stdin line {line_no}: {e}"))
}

/// `values` as one comma-separated line (shortest round-tripping decimals).
pub fn join_csv(values: impl IntoIterator<Item = f32>) -> String {
    values
        .into_iter()
        .map(|v| v.to_string())
        .collect::<Vec<_>>()
        .join(",")
}
