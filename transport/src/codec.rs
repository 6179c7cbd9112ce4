//! The wire form both multi-process transports share: what each message looks like as bytes
//! (in iceoryx2's shared memory, and inside zenoh's frames), and its encode and decode side by
//! side: the four headers, their kind codes, and the byte payloads of reports. Nothing here
//! touches a port: `ipc::actor`, `ipc::learner` and `remote::*` move what this file builds.
//! The headers are plain `repr(C)` integers; the iceoryx2 side marks them as data its shared
//! memory may hold (`ipc::services`).

use std::collections::BTreeMap;
use std::sync::Arc;

use sqt_common::probe::{probe_capacity, ProbeStates};
use sqt_common::{
    fnv1a, ActorReport, BatchHeader, Control, EpisodeSummary, EvaluationReport, PolicyMessage,
    RowLayout,
};

use crate::Incoming;

/// Bytes of a report chunk: a failure message is cut to fit, because an actor that fails exits
/// right after reporting, and a grown (reallocated) segment dies with its publisher before
/// the learner maps it.
pub(crate) const REPORT_BYTES: usize = 4096;

/// Header of a transition batch in shared memory.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct WireBatchHeader {
    /// Sender.
    pub actor_id: u32,
    /// Observation width.
    pub obs_dim: u32,
    /// Action width.
    pub act_dim: u32,
    /// Rows in the payload.
    pub rows: u32,
    /// Incarnation of the sender (which process of its actor id).
    pub incarnation: u64,
    /// Policy version that chose the actions.
    pub policy_version: u64,
    /// Env steps of the sender, this batch included.
    pub env_steps: u64,
    /// [`row_layout_hash`] of the rows.
    pub layout_hash: u64,
}

/// Header of a report in shared memory; the payload is kind-specific bytes.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct WireReportHeader {
    /// A [`ReportKind`] code.
    pub kind: u32,
    /// Sender.
    pub actor_id: u32,
    /// Incarnation of the sender (which process of its actor id).
    pub incarnation: u64,
    /// Batches the sender had sent before this report.
    pub after_batches: u64,
    /// Episode: return; evaluation: unused.
    pub episode_return: f64,
    /// Episode: length; evaluation: the number of returns.
    pub length: u64,
    /// Policy version (episode end or evaluated).
    pub policy_version: u64,
    /// Env steps (the actor's for an episode, the run's for an evaluation).
    pub env_steps: u64,
    /// Evaluation: the request answered.
    pub request: u64,
}

/// What a report's header and payload hold.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReportKind {
    /// The actor received its first policy and listens for commands; no payload.
    Joined = 0,
    /// A training episode ended; no payload.
    Episode = 1,
    /// An evaluation of `length` episodes: their returns as f64, their lengths as u64, then
    /// (with probe states) the visited and eligible counts as u64, all little-endian.
    Evaluation = 2,
    /// The actor failed; the payload is its message, cut to [`REPORT_BYTES`].
    Failed = 3,
    /// Rows of an evaluation's probe states (`obs | action | mc_return`, f32), sent in chunks
    /// of at most [`REPORT_BYTES`] right before the evaluation they belong to.
    ProbeRows = 4,
}

impl TryFrom<u32> for ReportKind {
    type Error = u32;
    fn try_from(code: u32) -> Result<Self, u32> {
        Ok(match code {
            0 => ReportKind::Joined,
            1 => ReportKind::Episode,
            2 => ReportKind::Evaluation,
            3 => ReportKind::Failed,
            4 => ReportKind::ProbeRows,
            unknown => return Err(unknown),
        })
    }
}

/// Header of a policy broadcast; the payload is the weights, then the evaluation weights.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct WirePolicyHeader {
    /// Broadcast counter.
    pub version: u64,
    /// Learner updates done.
    pub learner_step: u64,
    /// Layout hash of the weights.
    pub layout_hash: u64,
    /// Floats of the training policy; the rest of the payload is the evaluation policy.
    pub weights: u64,
}

/// A learner-to-actor command in shared memory.
#[repr(C)]
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct WireControl {
    /// A [`ControlKind`] code.
    pub kind: u32,
    /// Credits: whether they end with the episode.
    pub episode_bound: u32,
    /// Credits: steps; evaluate: request.
    pub count: u64,
    /// Minimum policy version.
    pub min_policy_version: u64,
    /// Evaluate: the run's env steps.
    pub env_steps: u64,
}

/// Which [`Control`] a [`WireControl`] carries.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlKind {
    /// [`Control::Credits`].
    Credits = 0,
    /// [`Control::Evaluate`].
    Evaluate = 1,
    /// [`Control::Heartbeat`].
    Heartbeat = 2,
    /// [`Control::Stop`].
    Stop = 3,
    /// [`Control::EndRandomPhase`].
    EndRandomPhase = 4,
}

impl TryFrom<u32> for ControlKind {
    type Error = u32;
    fn try_from(code: u32) -> Result<Self, u32> {
        Ok(match code {
            0 => ControlKind::Credits,
            1 => ControlKind::Evaluate,
            2 => ControlKind::Heartbeat,
            3 => ControlKind::Stop,
            4 => ControlKind::EndRandomPhase,
            unknown => return Err(unknown),
        })
    }
}

/// The hash a batch header carries for rows of `layout`: both sides compute it, so a sender
/// with another row format is refused even when the widths happen to agree.
pub fn row_layout_hash(layout: RowLayout) -> u64 {
    let text = format!(
        "sqt-row-v1 obs {} act {} len {}",
        layout.obs_dim,
        layout.act_dim,
        layout.row_len()
    );
    fnv1a(text.as_bytes())
}

// ---- transition batches ----

/// The header of a batch of `rows` rows from incarnation `incarnation` of its actor.
pub fn encode_batch(
    h: BatchHeader,
    rows: u32,
    incarnation: u64,
    layout_hash: u64,
) -> WireBatchHeader {
    WireBatchHeader {
        actor_id: h.actor_id,
        obs_dim: h.obs_dim,
        act_dim: h.act_dim,
        rows,
        incarnation,
        policy_version: h.policy_version,
        env_steps: h.env_steps,
        layout_hash,
    }
}

/// What the learner of `num_actors` actors with rows `own` (hash `own_hash`) accepts.
#[derive(Clone, Copy, Debug)]
pub struct BatchCheck {
    /// Actors of the run: ids from 0.
    pub num_actors: usize,
    /// The learner's rows.
    pub own: RowLayout,
    /// [`row_layout_hash`] of `own`.
    pub own_hash: u64,
}

impl BatchCheck {
    /// The message for a sender whose id lies outside the run.
    pub fn outside_range(&self, actor_id: u32, rows: u64) -> Incoming {
        Incoming::Malformed {
            actor_id,
            rows,
            reason: format!(
                "actor id {actor_id} is outside this run's 0..{}",
                self.num_actors
            ),
        }
    }

    /// The batch header of a wire batch of `floats` floats, after checking its wire-level shape
    /// (sender, layout hash, length; a bad one is boxed: it is rare, and an evaluation report
    /// makes `Incoming` large). The rows themselves (dims, NaN/Inf, action range) are checked by
    /// the learner loop on the lent slice before it stores them.
    pub fn decode_batch(
        &self,
        h: WireBatchHeader,
        floats: usize,
    ) -> Result<BatchHeader, Box<Incoming>> {
        let layout = RowLayout {
            obs_dim: h.obs_dim as usize,
            act_dim: h.act_dim as usize,
        };
        if h.actor_id as usize >= self.num_actors {
            return Err(Box::new(self.outside_range(h.actor_id, u64::from(h.rows))));
        }
        if layout == self.own && h.layout_hash != self.own_hash {
            return Err(Box::new(Incoming::Malformed {
                actor_id: h.actor_id,
                rows: u64::from(h.rows),
                reason: format!(
                    "row layout hash {:#x} differs from the learner's {:#x} (another sqt version?)",
                    h.layout_hash, self.own_hash
                ),
            }));
        }
        // Checked: a header's dims and row count can announce more floats than a usize holds.
        if (h.rows as usize).checked_mul(layout.row_len()) != Some(floats) {
            return Err(Box::new(Incoming::Malformed {
                actor_id: h.actor_id,
                rows: u64::from(h.rows),
                reason: format!(
                    "payload of {} floats does not hold the {} rows of {} floats the header announces",
                    floats,
                    h.rows,
                    layout.row_len()
                ),
            }));
        }
        Ok(BatchHeader {
            actor_id: h.actor_id,
            policy_version: h.policy_version,
            obs_dim: h.obs_dim,
            act_dim: h.act_dim,
            env_steps: h.env_steps,
        })
    }
}

// ---- reports ----

/// Floats of one probe row.
pub fn probe_row_len(rows: RowLayout) -> usize {
    rows.obs_dim + rows.act_dim + 1
}

/// The wire messages of `report`, in the order they go: an evaluation's probe rows first, in
/// [`ReportKind::ProbeRows`] chunks of at most [`REPORT_BYTES`], then the report itself. `base`
/// carries the sender's id, incarnation and batch count.
pub fn encode_report(
    report: ActorReport,
    base: WireReportHeader,
    rows: RowLayout,
) -> Vec<(WireReportHeader, Vec<u8>)> {
    let header = |kind: ReportKind| WireReportHeader {
        kind: kind as u32,
        ..base
    };
    match report {
        ActorReport::Episode(e) => vec![(
            WireReportHeader {
                episode_return: e.episode_return,
                length: u64::from(e.length),
                policy_version: e.policy_version,
                env_steps: e.env_steps,
                ..header(ReportKind::Episode)
            },
            Vec::new(),
        )],
        ActorReport::Evaluation(e) => {
            let mut messages = Vec::new();
            debug_assert_eq!(e.returns.len(), e.lengths.len(), "a length per return");
            let mut bytes: Vec<u8> = e.returns.iter().flat_map(|r| r.to_le_bytes()).collect();
            bytes.extend(e.lengths.iter().flat_map(|&l| u64::from(l).to_le_bytes()));
            if let Some(p) = &e.probe_states {
                messages.extend(
                    probe_chunks(p, rows)
                        .into_iter()
                        .map(|chunk| (header(ReportKind::ProbeRows), chunk)),
                );
                bytes.extend(p.visited.to_le_bytes());
                bytes.extend(p.eligible.to_le_bytes());
            }
            messages.push((
                WireReportHeader {
                    policy_version: e.policy_version,
                    env_steps: e.env_steps,
                    request: e.request,
                    length: e.returns.len() as u64,
                    ..header(ReportKind::Evaluation)
                },
                bytes,
            ));
            messages
        }
        ActorReport::Failed { message, .. } => {
            let mut bytes = message.into_bytes();
            bytes.truncate(REPORT_BYTES);
            vec![(header(ReportKind::Failed), bytes)]
        }
    }
}

/// The header of the report that says an actor joined.
pub fn encode_joined(base: WireReportHeader) -> WireReportHeader {
    WireReportHeader {
        kind: ReportKind::Joined as u32,
        ..base
    }
}

/// The probe's rows as chunks of at most [`REPORT_BYTES`] (at least one row each).
fn probe_chunks(p: &ProbeStates, rows: RowLayout) -> Vec<Vec<u8>> {
    let (o, a) = (rows.obs_dim, rows.act_dim);
    let per_chunk = (REPORT_BYTES / (4 * probe_row_len(rows))).max(1);
    (0..p.len())
        .step_by(per_chunk)
        .map(|start| {
            (start..p.len().min(start + per_chunk))
                .flat_map(|i| {
                    p.obs[i * o..(i + 1) * o]
                        .iter()
                        .chain(&p.actions[i * a..(i + 1) * a])
                        .chain(std::iter::once(&p.mc_returns[i]))
                        .flat_map(|v| v.to_le_bytes())
                })
                .collect()
        })
        .collect()
}

/// The message a released report holds; `probe_rows` are the [`ReportKind::ProbeRows`] bytes
/// its sender sent before it. A kind this version does not know is
/// [`Incoming::Malformed`]; so is a stray [`ReportKind::ProbeRows`], which the learner collects
/// before it decodes what follows.
pub fn decode_report(
    h: WireReportHeader,
    bytes: &[u8],
    probe_rows: Option<&[u8]>,
    rows: RowLayout,
) -> Incoming {
    let actor_id = h.actor_id;
    let malformed = |reason: String| Incoming::Malformed {
        actor_id,
        rows: 0,
        reason,
    };
    let kind = match ReportKind::try_from(h.kind) {
        Ok(kind) => kind,
        Err(code) => return malformed(format!("unknown report kind {code}")),
    };
    Incoming::Report(match kind {
        ReportKind::Joined => return Incoming::Joined { actor_id },
        ReportKind::ProbeRows => return malformed("probe rows outside an evaluation".into()),
        ReportKind::Episode => ActorReport::Episode(EpisodeSummary {
            actor_id,
            episode_return: h.episode_return,
            length: h.length as u32,
            policy_version: h.policy_version,
            env_steps: h.env_steps,
        }),
        ReportKind::Evaluation => {
            let words: Vec<u64> = bytes
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect();
            let wrong_size = || {
                malformed(format!(
                    "an evaluation of {} episodes in {} bytes (a return and a length each, \
                     then 0 or 2 probe counts, 8 bytes apiece)",
                    h.length,
                    bytes.len()
                ))
            };
            let (returns, rest) = match usize::try_from(h.length) {
                Ok(n) if bytes.len().is_multiple_of(8) && words.len() / 2 >= n => words.split_at(n),
                _ => return wrong_size(),
            };
            let (lengths, counts) = rest.split_at(returns.len());
            let probe_states = match *counts {
                [visited, eligible] => Some(Box::new(probe_states(
                    probe_rows.unwrap_or_default(),
                    rows,
                    visited,
                    eligible,
                ))),
                [] => None,
                _ => return wrong_size(),
            };
            let Ok(lengths) = lengths.iter().map(|&l| u32::try_from(l)).collect() else {
                return malformed("an evaluation episode longer than 2^32 steps".into());
            };
            ActorReport::Evaluation(EvaluationReport {
                request: h.request,
                policy_version: h.policy_version,
                env_steps: h.env_steps,
                returns: returns.iter().map(|&w| f64::from_bits(w)).collect(),
                lengths,
                probe_states,
                ..EvaluationReport::default()
            })
        }
        ReportKind::Failed => ActorReport::Failed {
            actor_id,
            message: String::from_utf8_lossy(bytes).into_owned(),
        },
    })
}

/// [`ReportKind::ProbeRows`] chunks that arrived ahead of their evaluation report, per sender
/// incarnation. A sender may hold at most the bytes of the probe's largest state set
/// ([`probe_capacity`] rows of `rows`), so no sender can grow the learner's memory without
/// bound.
#[derive(Debug, Default)]
pub struct HeldProbeRows(BTreeMap<(u32, u64), Vec<u8>>);

impl HeldProbeRows {
    /// Keeps `chunk` for the next evaluation of `actor_id`'s incarnation `incarnation`; past
    /// the limit, drops what that sender held and returns the refusal to hand on.
    pub fn keep(
        &mut self,
        actor_id: u32,
        incarnation: u64,
        chunk: &[u8],
        rows: RowLayout,
    ) -> Option<Incoming> {
        let limit = probe_capacity(rows.obs_dim, rows.act_dim) * 4 * probe_row_len(rows);
        let held = self.0.entry((actor_id, incarnation)).or_default();
        if held.len() + chunk.len() > limit {
            self.0.remove(&(actor_id, incarnation));
            return Some(Incoming::Malformed {
                actor_id,
                rows: 0,
                reason: format!(
                    "probe rows past the {limit} bytes of an evaluation's largest probe"
                ),
            });
        }
        held.extend_from_slice(chunk);
        None
    }

    /// The rows held for `actor_id`'s incarnation `incarnation`, now its evaluation is here.
    pub fn take(&mut self, actor_id: u32, incarnation: u64) -> Option<Vec<u8>> {
        self.0.remove(&(actor_id, incarnation))
    }
}

/// Probe states from the rows of [`ReportKind::ProbeRows`] chunks (a partial row is dropped).
fn probe_states(bytes: &[u8], rows: RowLayout, visited: u64, eligible: u64) -> ProbeStates {
    let (o, a) = (rows.obs_dim, rows.act_dim);
    let mut p = ProbeStates {
        visited,
        eligible,
        ..ProbeStates::default()
    };
    for row in bytes.chunks_exact(4 * probe_row_len(rows)) {
        let v: Vec<f32> = row
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        p.obs.extend_from_slice(&v[..o]);
        p.actions.extend_from_slice(&v[o..o + a]);
        p.mc_returns.push(v[o + a]);
    }
    p
}

// ---- policy broadcasts ----

/// The header of `policy`'s broadcast (its payload: the weights, then the evaluation weights).
pub fn encode_policy(policy: &PolicyMessage) -> WirePolicyHeader {
    WirePolicyHeader {
        version: policy.version,
        learner_step: policy.learner_step,
        layout_hash: policy.layout_hash,
        weights: policy.weights.len() as u64,
    }
}

/// The policy a broadcast holds.
pub fn decode_policy(h: WirePolicyHeader, payload: &[f32]) -> PolicyMessage {
    let n = (h.weights as usize).min(payload.len());
    let eval = &payload[n..];
    PolicyMessage {
        version: h.version,
        learner_step: h.learner_step,
        layout_hash: h.layout_hash,
        weights: Arc::new(payload[..n].to_vec()),
        eval_weights: (!eval.is_empty()).then(|| Arc::new(eval.to_vec())),
    }
}

// ---- commands ----

/// A command as it goes on the wire.
pub fn encode_control(control: Control) -> WireControl {
    let kind = |kind: ControlKind| WireControl {
        kind: kind as u32,
        ..WireControl::default()
    };
    match control {
        Control::Credits {
            steps,
            min_policy_version,
            episode_bound,
        } => WireControl {
            episode_bound: u32::from(episode_bound),
            count: steps,
            min_policy_version,
            ..kind(ControlKind::Credits)
        },
        Control::Evaluate {
            request,
            min_policy_version,
            env_steps,
        } => WireControl {
            count: request,
            min_policy_version,
            env_steps,
            ..kind(ControlKind::Evaluate)
        },
        Control::Heartbeat => kind(ControlKind::Heartbeat),
        Control::EndRandomPhase => kind(ControlKind::EndRandomPhase),
        Control::Stop => kind(ControlKind::Stop),
    }
}

/// The command a wire control holds; `Err(code)` for a kind this version does not know.
pub fn decode_control(c: WireControl) -> Result<Control, u32> {
    Ok(match ControlKind::try_from(c.kind)? {
        ControlKind::Credits => Control::Credits {
            steps: c.count,
            min_policy_version: c.min_policy_version,
            episode_bound: c.episode_bound != 0,
        },
        ControlKind::Evaluate => Control::Evaluate {
            request: c.count,
            min_policy_version: c.min_policy_version,
            env_steps: c.env_steps,
        },
        ControlKind::Heartbeat => Control::Heartbeat,
        ControlKind::EndRandomPhase => Control::EndRandomPhase,
        ControlKind::Stop => Control::Stop,
    })
}

#[cfg(test)]
#[path = "codec_tests.rs"]
mod tests;
