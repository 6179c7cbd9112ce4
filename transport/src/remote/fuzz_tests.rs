//! Fuzz tests of everything a zenoh peer's bytes go through ([`sqt_mutate`]): frames opened
//! under the run key, and, for frames resealed under the key after mutation (a peer that
//! holds the key but sends garbage, or a bug), the learner's uplink decoding and the actor's
//! reading of policies, commands, joins and welcomes. Each must return, never panic.

use std::time::Instant;

use sqt_common::probe::ProbeStates;
use sqt_common::{ActorReport, EpisodeSummary, EvaluationReport, RowLayout};
use sqt_mutate::{cases, Mutator};

use super::frame::{
    get_control, get_policy, put_batch, put_control, put_policy, put_report, FrameHead, FrameKind,
    FrameReader, FrameWriter, LEARNER,
};
use super::key::{RunKey, MAC_LEN};
use super::uplink::{decode_uplink, UplinkItem};
use crate::codec::{
    decode_control, decode_policy, encode_control, encode_policy, encode_report, row_layout_hash,
    BatchCheck, HeldProbeRows, WireBatchHeader, WireReportHeader,
};
use crate::Incoming;
use sqt_common::{Control, PolicyMessage};

const ROWS: RowLayout = RowLayout {
    obs_dim: 3,
    act_dim: 2,
};

fn head(kind: FrameKind, sender: u32, counter: u64) -> FrameHead {
    FrameHead {
        kind,
        sender,
        incarnation: 1,
        counter,
    }
}

/// One valid frame of every kind a learner or an actor reads.
fn valid_frames(key: &RunKey) -> Vec<Vec<u8>> {
    let mut frames = Vec::new();
    let mut w = FrameWriter::new(head(FrameKind::Batch, 1, 1), 0);
    put_batch(
        &mut w,
        &WireBatchHeader {
            actor_id: 1,
            obs_dim: 3,
            act_dim: 2,
            rows: 2,
            incarnation: 1,
            policy_version: 0,
            env_steps: 2,
            layout_hash: row_layout_hash(ROWS),
        },
    );
    w.f32s(&[0.5; 2 * 11]);
    frames.push(w.seal(key));
    let base = WireReportHeader {
        actor_id: 1,
        incarnation: 1,
        ..WireReportHeader::default()
    };
    let eval = EvaluationReport {
        request: 1,
        policy_version: 2,
        env_steps: 1000,
        returns: vec![10.0, 20.0],
        lengths: vec![1000, 7],
        probe_states: Some(Box::new(ProbeStates {
            obs: vec![0.25; 3 * 4],
            actions: vec![0.5; 2 * 4],
            mc_returns: vec![1.0; 4],
            visited: 10,
            eligible: 4,
        })),
        ..EvaluationReport::default()
    };
    let reports = [
        ActorReport::Episode(EpisodeSummary {
            actor_id: 1,
            episode_return: 3.5,
            length: 200,
            policy_version: 1,
            env_steps: 200,
        }),
        ActorReport::Evaluation(eval),
        ActorReport::Failed {
            actor_id: 1,
            message: "it broke".into(),
        },
    ];
    for report in reports {
        for (h, bytes) in encode_report(report, base, ROWS) {
            let mut w = FrameWriter::new(head(FrameKind::Report, 1, 2), 0);
            put_report(&mut w, &h);
            w.bytes(&bytes);
            frames.push(w.seal(key));
        }
    }
    let policy = PolicyMessage {
        version: 3,
        learner_step: 30,
        layout_hash: 9,
        weights: vec![0.25; 6].into(),
        eval_weights: Some(vec![0.5; 6].into()),
    };
    let mut w = FrameWriter::new(head(FrameKind::Policy, LEARNER, 3), 0);
    put_policy(&mut w, &encode_policy(&policy));
    w.f32s(&policy.weights);
    w.f32s(policy.eval_weights.as_deref().unwrap());
    frames.push(w.seal(key));
    let mut w = FrameWriter::new(head(FrameKind::Control, LEARNER, 4), 0);
    put_control(
        &mut w,
        &encode_control(Control::Evaluate {
            request: 1,
            min_policy_version: 2,
            env_steps: 1000,
        }),
    );
    frames.push(w.seal(key));
    let mut w = FrameWriter::new(head(FrameKind::Join, 1, 0), 0);
    w.bytes(&[7; 16]).bytes(b"0.1.0");
    frames.push(w.seal(key));
    let mut w = FrameWriter::new(head(FrameKind::Welcome, LEARNER, 0), 0);
    w.bytes(&[7; 16]).u64(1).u32(2).bytes(b"env = \"hopper\"\n");
    frames.push(w.seal(key));
    frames
}

/// What reading one opened frame gave, for the tally.
#[derive(Debug, PartialEq, Eq, PartialOrd, Ord, Clone, Copy)]
enum Outcome {
    Refused,
    Batch,
    Report,
    Malformed,
    Kept,
    Read,
}

/// Reads `frame` as the learner (uplink frames) or an actor (the learner's frames) would.
fn read(
    key: &RunKey,
    frame: &[u8],
    check: &BatchCheck,
    rows_buf: &mut Vec<f32>,
    held: &mut HeldProbeRows,
) -> Outcome {
    let Ok((head, mut body)) = FrameReader::open(key, frame) else {
        return Outcome::Refused;
    };
    match head.kind {
        FrameKind::Batch | FrameKind::Report => {
            match decode_uplink(head.sender, head.kind, body, check, rows_buf, held) {
                UplinkItem::Batch(h) => {
                    // A batch that decodes holds exactly its header's rows.
                    let len = 2 * h.obs_dim as usize + h.act_dim as usize + 3;
                    assert_eq!(rows_buf.len() % len.max(1), 0);
                    Outcome::Batch
                }
                UplinkItem::Message(Incoming::Malformed { .. }) => Outcome::Malformed,
                UplinkItem::Message(Incoming::Report(ActorReport::Evaluation(e))) => {
                    assert_eq!(e.returns.len(), e.lengths.len());
                    Outcome::Report
                }
                UplinkItem::Message(_) => Outcome::Report,
                UplinkItem::Nothing => Outcome::Kept,
            }
        }
        FrameKind::Policy => {
            if let Ok(h) = get_policy(&mut body) {
                let mut floats = Vec::new();
                if body.f32s_into(&mut floats).is_ok() {
                    let p = decode_policy(h, &floats);
                    assert!(p.weights.len() <= floats.len());
                }
            }
            Outcome::Read
        }
        FrameKind::Control => {
            if let Ok(c) = get_control(&mut body) {
                let _ = decode_control(c);
            }
            Outcome::Read
        }
        FrameKind::Join => {
            if body.array::<16>().is_ok() {
                let _ = String::from_utf8_lossy(body.rest());
            }
            Outcome::Read
        }
        FrameKind::Welcome => {
            let _ = body
                .array::<16>()
                .and_then(|_| body.u64())
                .and_then(|_| body.u32());
            Outcome::Read
        }
    }
}

#[test]
fn no_frame_crashes_its_reader_sealed_or_not() {
    let (key, _) = RunKey::generate();
    let frames = valid_frames(&key);
    let valid: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
    // Bodies without their code, to mutate and seal again.
    let bodies: Vec<&[u8]> = frames.iter().map(|f| &f[..f.len() - MAC_LEN]).collect();
    let check = BatchCheck {
        num_actors: 4,
        own: ROWS,
        own_hash: row_layout_hash(ROWS),
    };
    let (mut rows_buf, mut held) = (Vec::new(), HeldProbeRows::default());
    let mut m = Mutator::new(29);
    let mut tally = std::collections::BTreeMap::<Outcome, u64>::new();
    let n = cases();
    let started = Instant::now();
    for i in 0..n {
        let frame = if i % 2 == 0 {
            m.case(&valid)
        } else {
            let mut body = m.case(&bodies);
            let code = key.mac(&body);
            body.extend_from_slice(&code);
            body
        };
        *tally
            .entry(read(&key, &frame, &check, &mut rows_buf, &mut held))
            .or_default() += 1;
    }
    eprintln!("{n} frames in {:.1?}: {tally:?}", started.elapsed());
    // Unsealed mutations never pass the code; resealed ones reach every decoder.
    assert!(tally[&Outcome::Refused] >= n / 2, "{tally:?}");
    for outcome in [
        Outcome::Batch,
        Outcome::Report,
        Outcome::Malformed,
        Outcome::Kept,
        Outcome::Read,
    ] {
        assert!(
            tally.get(&outcome).copied().unwrap_or(0) > n / 1000,
            "{outcome:?}: {tally:?}"
        );
    }
}

#[test]
fn a_sender_cannot_hold_more_probe_rows_than_an_evaluation_sends() {
    let mut held = HeldProbeRows::default();
    let chunk = vec![0u8; 4096];
    let mut refusals = 0;
    for _ in 0..10_000 {
        if let Some(Incoming::Malformed { reason, .. }) = held.keep(1, 1, &chunk, ROWS) {
            assert!(reason.contains("probe rows past the"), "{reason}");
            refusals += 1;
        }
    }
    // 1,000 states of 6 floats: 24,000 bytes, so a refusal every 6 chunks or so.
    assert!(refusals > 1000, "{refusals}");
    assert!(held.take(1, 1).is_none_or(|rows| rows.len() <= 24_000));
}
