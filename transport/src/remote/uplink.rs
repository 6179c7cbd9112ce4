//! What an uplink frame holds once its code, sender and order have checked: a batch, a report,
//! a refusal, or nothing yet.

use super::frame::{get_batch, get_report, FrameKind, FrameReader};
use crate::codec::{decode_report, BatchCheck, HeldProbeRows, ReportKind};
use crate::Incoming;
use sqt_common::BatchHeader;

/// What one uplink sample turned out to be.
pub(crate) enum UplinkItem {
    /// Rows now in `rows_buf`.
    Batch(BatchHeader),
    /// A message to hand over.
    Message(Incoming),
    /// Nothing to hand over (probe rows kept for their evaluation, a stale frame).
    Nothing,
}

/// What the body of an uplink frame from actor `id` holds, once its code, sender and order
/// have checked: a batch (its rows left in `rows_buf`), a report, a refusal, or nothing yet
/// (probe rows kept in `probe_rows` for the evaluation they precede).
pub(crate) fn decode_uplink(
    id: u32,
    kind: FrameKind,
    mut body: FrameReader<'_>,
    check: &BatchCheck,
    rows_buf: &mut Vec<f32>,
    probe_rows: &mut HeldProbeRows,
) -> UplinkItem {
    let malformed = |reason: String| {
        UplinkItem::Message(Incoming::Malformed {
            actor_id: id,
            rows: 0,
            reason,
        })
    };
    match kind {
        FrameKind::Batch => {
            let h = match get_batch(&mut body) {
                Ok(h) if h.actor_id == id => h,
                Ok(h) => {
                    return malformed(format!(
                        "a batch of actor {} on actor {id}'s link",
                        h.actor_id
                    ))
                }
                Err(e) => return malformed(e.to_string()),
            };
            if let Err(e) = body.f32s_into(rows_buf) {
                return malformed(e.to_string());
            }
            match check.decode_batch(h, rows_buf.len()) {
                Ok(header) => UplinkItem::Batch(header),
                Err(m) => UplinkItem::Message(*m),
            }
        }
        FrameKind::Report => {
            let h = match get_report(&mut body) {
                Ok(h) if h.actor_id == id => h,
                Ok(h) => {
                    return malformed(format!(
                        "a report of actor {} on actor {id}'s link",
                        h.actor_id
                    ))
                }
                Err(e) => return malformed(e.to_string()),
            };
            let bytes = body.rest();
            if h.kind == ReportKind::ProbeRows as u32 {
                return match probe_rows.keep(id, h.incarnation, bytes, check.own) {
                    Some(refused) => UplinkItem::Message(refused),
                    None => UplinkItem::Nothing,
                };
            }
            let held = probe_rows.take(id, h.incarnation);
            UplinkItem::Message(decode_report(h, bytes, held.as_deref(), check.own))
        }
        other => malformed(format!("a {other:?} message on an actor's link")),
    }
}
