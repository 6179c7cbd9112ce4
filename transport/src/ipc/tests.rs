//! The iceoryx2 transport end to end: an actor and a learner in one process, each test in a
//! domain of its own.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use sqt_common::probe::ProbeStates;
use sqt_common::{
    ActorReport, BatchHeader, Control, EpisodeSummary, EvaluationReport, PolicyMessage, RowLayout,
    TransitionBatch,
};

use super::codec::probe_row_len;
use super::tunables::{POLICY_REOFFER, REPORT_BYTES};
use super::*;
use crate::{ActorTransport, Incoming, LearnerTransport, Lent, LentBatch, TransportError};
const ROWS: RowLayout = RowLayout {
    obs_dim: 2,
    act_dim: 1,
};

/// A fresh domain per test (its own run directory, so its own prefix).
struct TestDomain {
    dir: PathBuf,
    domain: IpcDomain,
}

impl TestDomain {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!(
            "sqt-ipc-test-{name}-{}-{:?}",
            std::process::id(),
            Instant::now()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let domain = IpcDomain::for_run_dir(&dir).unwrap();
        TestDomain { dir, domain }
    }

    fn learner(&self) -> IpcLearner {
        IpcLearner::open(LearnerEndpoint {
            domain: self.domain.clone(),
            num_actors: 2,
            rows: ROWS,
            policy_params: 3,
        })
        .unwrap()
    }

    /// A learner that has published policy 0 and actor `actor_id`, which has received it
    /// and whose join the learner has seen.
    fn joined(&self, actor_id: u32) -> (IpcLearner, IpcActor) {
        let mut learner = self.learner();
        learner.publish_policy(policy(0, false));
        let mut actor = self.actor(actor_id, 0);
        tick(&mut learner);
        actor.wait_policy(0, Duration::from_secs(5)).unwrap();
        assert_eq!(recv(&mut learner), Incoming::Joined { actor_id });
        (learner, actor)
    }

    fn actor(&self, actor_id: u32, incarnation: u64) -> IpcActor {
        IpcActor::open(ActorEndpoint {
            domain: self.domain.clone(),
            num_actors: 2,
            actor_id,
            incarnation,
            rows: ROWS,
            transitions_per_batch: 4,
            peer_timeout: Duration::from_secs(5),
        })
        .unwrap()
    }
}

impl Drop for TestDomain {
    fn drop(&mut self) {
        self.domain.remove_all();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn policy(version: u64, eval: bool) -> PolicyMessage {
    PolicyMessage {
        version,
        learner_step: 10 * version,
        layout_hash: 77,
        weights: Arc::new(vec![version as f32; 3]),
        eval_weights: eval.then(|| Arc::new(vec![-1.0; 3])),
    }
}

fn batch(actor_id: u32, rows: Vec<f32>) -> TransitionBatch {
    TransitionBatch {
        header: BatchHeader {
            actor_id,
            sequence: 0,
            policy_version: 1,
            obs_dim: 2,
            act_dim: 1,
            env_steps: 1,
        },
        rows,
    }
}

/// One turn of the learner's loop after an actor started: it re-offers the latest policy
/// to subscribers that joined since (in a real run the loop does this all the time).
fn tick(learner: &mut IpcLearner) {
    std::thread::sleep(POLICY_REOFFER + Duration::from_millis(10));
    assert_eq!(learner.try_recv().unwrap(), None);
}

fn recv(learner: &mut IpcLearner) -> Incoming {
    learner
        .recv(Duration::from_secs(5))
        .unwrap()
        .expect("a message within 5 s")
}

#[test]
fn policy_is_latest_only_and_reaches_late_actors() {
    let t = TestDomain::new("policy");
    let mut learner = t.learner();
    learner.publish_policy(policy(1, false));
    learner.publish_policy(policy(2, true));
    // Started after both broadcasts: it gets the latest at once, with its eval weights.
    let mut actor = t.actor(0, 0);
    tick(&mut learner);
    let p = actor.wait_policy(0, Duration::from_secs(5)).unwrap();
    assert_eq!(p.version, 2);
    assert_eq!(p.learner_step, 20);
    assert_eq!(*p.weights, vec![2.0; 3]);
    assert_eq!(p.eval_weights.as_deref(), Some(&vec![-1.0; 3]));
    assert_eq!(actor.latest_policy(Some(2)).unwrap(), None);
    let err = actor.wait_policy(3, Duration::from_millis(50)).unwrap_err();
    assert!(matches!(err, TransportError::Timeout { .. }), "{err}");
    // The first policy makes the actor join.
    assert_eq!(recv(&mut learner), Incoming::Joined { actor_id: 0 });
}

#[test]
fn batches_reports_and_commands_flow_in_order() {
    let t = TestDomain::new("flow");
    let (mut learner, mut actor) = t.joined(1);

    learner
        .send_control(
            1,
            Control::Credits {
                steps: 8,
                min_policy_version: 3,
                episode_bound: true,
            },
        )
        .unwrap();
    learner.send_control(1, Control::Heartbeat).unwrap();
    learner.send_control(1, Control::EndRandomPhase).unwrap();
    assert_eq!(
        actor.recv_control(Duration::from_secs(5)).unwrap(),
        Control::Credits {
            steps: 8,
            min_policy_version: 3,
            episode_bound: true
        }
    );
    assert_eq!(actor.try_recv_control().unwrap(), Some(Control::Heartbeat));
    assert_eq!(
        actor.try_recv_control().unwrap(),
        Some(Control::EndRandomPhase)
    );
    assert_eq!(actor.try_recv_control().unwrap(), None);

    let rows = vec![0.1, 0.2, 0.5, -1.0, 0.3, 0.4, 0.0, 1.0];
    for _ in 0..3 {
        actor
            .send_transitions(LentBatch::from(&batch(1, rows.clone())))
            .unwrap();
    }
    let summary = EpisodeSummary {
        actor_id: 1,
        episode_return: -12.5,
        length: 3,
        policy_version: 1,
        env_steps: 3,
    };
    actor.send_report(ActorReport::Episode(summary)).unwrap();
    // The report was sent after three batches and arrives after them.
    for _ in 0..3 {
        match recv(&mut learner) {
            Incoming::Transitions(b) => {
                assert_eq!(b.rows, rows);
                assert_eq!(b.header.actor_id, 1);
            }
            other => panic!("expected a batch, got {other:?}"),
        }
    }
    assert_eq!(
        recv(&mut learner),
        Incoming::Report(ActorReport::Episode(summary))
    );
    let eval = EvaluationReport {
        request: 4,
        policy_version: 9,
        env_steps: 100,
        returns: vec![1.5, -2.25],
        ..EvaluationReport::default()
    };
    actor
        .send_report(ActorReport::Evaluation(eval.clone()))
        .unwrap();
    assert_eq!(
        recv(&mut learner),
        Incoming::Report(ActorReport::Evaluation(eval))
    );
    assert!(learner.send_control(2, Control::Stop).is_err());
}

/// An evaluation's probe states travel in chunks of their own ahead of it and come back
/// whole, in order, however many chunks they take; an empty probe keeps its counts.
#[test]
fn evaluation_probe_states_arrive_whole_across_chunks() {
    let t = TestDomain::new("probe");
    let (mut learner, mut actor) = t.joined(0);
    let n = 3 * REPORT_BYTES / (4 * probe_row_len(ROWS)) + 7;
    let probe = ProbeStates {
        obs: (0..2 * n).map(|i| i as f32 * 0.5).collect(),
        actions: (0..n).map(|i| (i % 3) as f32 - 1.0).collect(),
        mc_returns: (0..n).map(|i| -(i as f32)).collect(),
        visited: 5000,
        eligible: n as u64 + 11,
    };
    for probe in [
        probe,
        ProbeStates {
            visited: 9,
            ..ProbeStates::default()
        },
    ] {
        let eval = EvaluationReport {
            request: 2,
            policy_version: 3,
            env_steps: 40,
            returns: vec![10.0, -0.5, 7.25],
            probe_states: Some(Box::new(probe)),
            ..EvaluationReport::default()
        };
        actor
            .send_report(ActorReport::Evaluation(eval.clone()))
            .unwrap();
        assert_eq!(
            recv(&mut learner),
            Incoming::Report(ActorReport::Evaluation(eval))
        );
    }
}

/// Rows are lent straight from shared memory and each chunk goes back at the next
/// receive: more batches than the subscriber may borrow at once arrive one after another.
#[test]
fn lent_rows_are_the_sent_rows_and_chunks_go_back() {
    let t = TestDomain::new("lent");
    let (mut learner, mut actor) = t.joined(0);
    let sent: Vec<Vec<f32>> = (0..6)
        .map(|k| (0..8).map(|i| (k * 8 + i) as f32 * 0.01).collect())
        .collect();
    for rows in &sent {
        actor
            .send_transitions(LentBatch::from(&batch(0, rows.clone())))
            .unwrap();
    }
    for rows in &sent {
        match learner.recv_lent(Duration::from_secs(5)).unwrap() {
            Some(Lent::Transitions(b)) => {
                assert_eq!(b.rows, &rows[..]);
                assert_eq!(b.header.actor_id, 0);
            }
            other => panic!("expected lent rows, got {other:?}"),
        }
    }
    assert_eq!(learner.try_recv_lent().unwrap(), None);
}

#[test]
fn values_pass_through_for_validation_but_bad_shapes_are_malformed() {
    let t = TestDomain::new("shapes");
    let (mut learner, mut actor) = t.joined(0);
    // NaN rows are delivered as they are: the learner loop rejects and counts them.
    let mut rows = vec![0.0; 8];
    rows[0] = f32::NAN;
    actor
        .send_transitions(LentBatch::from(&batch(0, rows)))
        .unwrap();
    match recv(&mut learner) {
        Incoming::Transitions(b) => assert!(b.rows[0].is_nan()),
        other => panic!("expected a batch, got {other:?}"),
    }
    // A payload that is not a whole number of rows is refused by the transport.
    actor
        .send_transitions(LentBatch::from(&batch(0, vec![0.0; 5])))
        .unwrap();
    match recv(&mut learner) {
        Incoming::Malformed {
            actor_id, reason, ..
        } => {
            assert_eq!(actor_id, 0);
            assert!(reason.contains("does not hold"), "{reason}");
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn an_actor_notices_a_vanished_learner() {
    let t = TestDomain::new("gone");
    let mut learner = t.learner();
    learner.publish_policy(policy(0, false));
    let mut actor = t.actor(0, 0);
    tick(&mut learner);
    actor.wait_policy(0, Duration::from_secs(5)).unwrap();
    drop(learner);
    let started = Instant::now();
    let err = actor.recv_control(Duration::from_secs(30)).unwrap_err();
    assert!(matches!(err, TransportError::PeerGone { .. }), "{err}");
    assert!(started.elapsed() < Duration::from_secs(5));
}

#[test]
fn an_actor_waiting_for_its_first_policy_notices_a_learner_that_went_away() {
    let t = TestDomain::new("gone-early");
    // Up (its policy publisher exists) but gone before it published anything, as a
    // learner killed while it builds its networks or loads a checkpoint.
    let learner = t.learner();
    let mut actor = t.actor(0, 0);
    let err = actor
        .wait_policy(0, Duration::from_millis(700))
        .unwrap_err();
    assert!(
        matches!(err, TransportError::Timeout { .. }),
        "a live learner that has not published yet is waited for: {err}"
    );
    drop(learner);
    let started = Instant::now();
    let err = actor.wait_policy(0, Duration::from_secs(30)).unwrap_err();
    assert!(matches!(err, TransportError::PeerGone { .. }), "{err}");
    assert!(started.elapsed() < Duration::from_secs(5));
}

#[test]
fn an_actor_started_before_the_learner_waits_for_it() {
    let t = TestDomain::new("early-actor");
    let mut actor = t.actor(0, 0);
    // No learner yet: not an error, however often the actor looks.
    let err = actor
        .wait_policy(0, Duration::from_millis(1200))
        .unwrap_err();
    assert!(matches!(err, TransportError::Timeout { .. }), "{err}");
    let mut learner = t.learner();
    learner.publish_policy(policy(1, false));
    tick(&mut learner);
    assert_eq!(
        actor
            .wait_policy(1, Duration::from_secs(5))
            .unwrap()
            .version,
        1
    );
}

#[test]
fn the_learner_hears_when_an_actor_process_is_gone() {
    let t = TestDomain::new("left");
    let (mut learner, actor) = t.joined(1);
    drop(actor);
    assert_eq!(recv(&mut learner), Incoming::Left { actor_id: 1 });
}

#[test]
fn domains_of_different_runs_do_not_meet() {
    let a = TestDomain::new("iso-a");
    let b = TestDomain::new("iso-b");
    assert_ne!(a.domain.prefix(), b.domain.prefix());
    let mut learner_a = a.learner();
    learner_a.publish_policy(policy(5, false));
    let mut actor_b = b.actor(0, 0);
    tick(&mut learner_a);
    assert!(actor_b.wait_policy(0, Duration::from_millis(200)).is_err());
    drop(actor_b);
    drop(learner_a);
    a.domain.remove_all();
    assert!(a.domain.shm_files().is_empty());
}

/// A command of a kind this build does not know (a learner of another sqt version) is an
/// error the actor reports, not a command it guesses at.
#[test]
fn an_unknown_command_is_an_error_for_the_actor() {
    use super::codec::WireControl;
    use super::services::{control_service, Limits};
    let t = TestDomain::new("unknown-command");
    let mut actor = t.actor(1, 0);
    let node = super::domain::open_node(&t.domain, "stranger").unwrap();
    let publisher = control_service(&node, Limits::new(2), 1)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let wire = WireControl {
        kind: 77,
        ..WireControl::default()
    };
    let reached = publisher
        .loan_slice_uninit(1)
        .unwrap()
        .write_from_slice(&[wire])
        .send()
        .unwrap();
    assert_eq!(reached, 1, "the actor's subscriber is connected");
    let err = actor.try_recv_control().unwrap_err();
    assert!(
        matches!(&err, TransportError::Unreadable { what, .. } if what.contains("unknown kind 77")),
        "{err}"
    );
    assert!(err.to_string().contains("same sqt build"), "{err}");
}
