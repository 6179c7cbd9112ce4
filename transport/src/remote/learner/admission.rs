//! How the learner admits a remote actor: the join's code, version, id and nonce are checked,
//! the id's next incarnation is given, and the welcome carries the run's config.

use zenoh::query::Query;
use zenoh::Wait;

use super::ZenohLearner;
use crate::remote::frame::{FrameKind, FrameReader, FrameWriter};
use crate::remote::key::KEY_FILE;
use crate::remote::link::JOIN;
use crate::Incoming;

/// The sqt version a joining actor must run (the wire formats are the build's).
pub(crate) const SQT_VERSION: &str = env!("CARGO_PKG_VERSION");

/// A remote actor admitted to the run.
#[derive(Clone, Copy, Debug)]
pub(super) struct Member {
    /// The incarnation the learner gave it (its frames carry it).
    pub(super) incarnation: u64,
    /// Its join's nonce, which names its liveliness token.
    pub(super) nonce: [u8; 16],
    /// Counter of the last frame taken from it, its join's at first (a replayed or
    /// reordered frame is dropped).
    pub(super) last_counter: u64,
}

impl ZenohLearner {
    /// Answers a join: a welcome with the run's config, or the reason it is refused.
    pub(super) fn answer(&mut self, query: &Query) {
        let payload = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        match self.admit(&payload) {
            Ok((actor_id, welcome)) => {
                if query.reply(JOIN, welcome).wait().is_ok() {
                    self.census.joined.insert(actor_id);
                    self.ready.push_back(Incoming::Joined { actor_id });
                    self.send_latest_policy();
                } else {
                    self.members[actor_id as usize] = None;
                }
            }
            Err((actor_id, reason)) => {
                self.census.refused_joins += 1;
                let _ = query.reply_err(reason.clone()).wait();
                self.ready.push_back(Incoming::Refused {
                    actor_id,
                    reason: format!("join refused: {reason}"),
                });
            }
        }
    }

    /// The admitted actor and its welcome, or the claimed id and why it is refused.
    fn admit(&mut self, payload: &[u8]) -> Result<(u32, Vec<u8>), (u32, String)> {
        let claimed = payload.get(8..12).map_or(u32::MAX, |b| {
            u32::from_le_bytes(b.try_into().expect("4 bytes"))
        });
        let (head, mut body) = FrameReader::open(&self.key, payload).map_err(|e| {
            (
                claimed,
                format!("{e}: its --key-file is not the key of this learner's run (`{KEY_FILE}` in the learner's run directory)"),
            )
        })?;
        let id = head.sender;
        if head.kind != FrameKind::Join {
            return Err((
                id,
                format!("a {:?} message where a join was expected", head.kind),
            ));
        }
        let nonce: [u8; 16] = body.array().map_err(|e| (id, e.to_string()))?;
        let version = String::from_utf8_lossy(body.rest()).into_owned();
        if version != SQT_VERSION {
            return Err((
                id,
                format!("it runs sqt {version} and the learner sqt {SQT_VERSION}: run the same sqt build on every machine"),
            ));
        }
        if id as usize >= self.members.len() {
            return Err((
                id,
                format!(
                    "actor id {id} is outside this run's 0..{}",
                    self.members.len()
                ),
            ));
        }
        if self.held_locally.contains(&id) {
            return Err((id, format!("actor id {id} is taken by a local actor of the run: give the remote actor another --id")));
        }
        if let Some(m) = self.members[id as usize] {
            if m.incarnation >= head.incarnation {
                return Err((
                    id,
                    format!("actor {id} is in the run already: give the new one another --id"),
                ));
            }
        }
        if !self.used_nonces.insert(nonce) {
            return Err((id, "its join was replayed".to_owned()));
        }
        // A process that asks for an incarnation of this id seen before (a restarted
        // `sqt-actor --id K`) gets the next one, so its seeds are new.
        let incarnation = self.admitted[id as usize]
            .map_or(head.incarnation, |seen| head.incarnation.max(seen + 1));
        self.admitted[id as usize] = Some(incarnation);
        self.members[id as usize] = Some(Member {
            incarnation,
            nonce,
            last_counter: head.counter,
        });
        let head = self.head(FrameKind::Welcome);
        let mut w = FrameWriter::new(head, 16 + 8 + 4 + self.config_text.len());
        w.bytes(&nonce)
            .u64(incarnation)
            .u32(self.members.len() as u32)
            .bytes(self.config_text.as_bytes());
        Ok((id, w.seal(&self.key)))
    }
}
