//! Recording a run into MCAP (`DIR/run.mcap`) for Foxglove: training metrics, episode
//! summaries, evaluation summaries, and evaluation rollouts as `foxglove.SceneUpdate` scenes of
//! every body's primitive shape per step, so the robot moves next to the plots.
//!
//! Messages are JSON with JSON-schema schemas (Foxglove recognises its well-known schemas by
//! name). Chunks are zstd-compressed and closed (and flushed to the OS) after every evaluation
//! and every [`FLUSH_EVERY`] other messages, so a file left by a killed process reads back up
//! to its last closed chunk (with the reader's `IgnoreEndMagic` option).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use anyhow::{bail, Context, Result};
use mcap::records::MessageHeader;
use mcap::sans_io::{LinearReaderOptions, MessageReadEvent, MessageReader};
use mcap::{Compression, WriteOptions, Writer};
use serde_json::{json, Value};
use sqt_actor::{evaluate_policy, EvalEpisodes, EvalStep};
use sqt_common::{EpisodeSummary, EvaluationReport, PolicyLayout, PolicyNet, RunConfig};
use sqt_envs::{make_run_env, BodyPose, Env};
use sqt_learner::LearnerEvent;

use crate::unix_time::since_unix_epoch;

mod messages;
mod scene;

pub use messages::{MetricsRecord, RunMessage, RunMessages};
use scene::scene_entity;

/// Topic of the training metrics (`sqt.Metrics`).
pub const METRICS_TOPIC: &str = "/metrics";
/// Topic of the training episode summaries (`sqt.Episode`).
pub const EPISODE_TOPIC: &str = "/episodes";
/// Topic of the evaluation summaries (`sqt.Evaluation`).
pub const EVALUATION_TOPIC: &str = "/evaluations";
/// Topic of the evaluation rollouts (`foxglove.SceneUpdate`).
pub const SCENE_TOPIC: &str = "/eval/scene";
/// The fields of a `/metrics` message and their JSON types, in export order.
pub const METRICS_FIELDS: &[(&str, &str)] = &[
    ("env_steps", "integer"),
    ("updates", "integer"),
    ("utd", "number"),
    ("policy_lag", "integer"),
    ("env_steps_per_s", "number"),
    ("updates_per_s", "number"),
    ("critic_loss", "number"),
    ("actor_loss", "number"),
    ("mean_q", "number"),
    ("encoder_loss", "number"),
    ("sqt_penalty", "number"),
    ("target_std", "number"),
    ("max_priority", "number"),
];
/// Non-evaluation messages between chunk flushes.
pub const FLUSH_EVERY: u32 = 200;

/// The part of Foxglove's `foxglove.SceneUpdate` JSON schema sqt writes (entities of cubes,
/// spheres and cylinders).
const SCENE_UPDATE_SCHEMA: &str = r##"{"title":"foxglove.SceneUpdate","type":"object","properties":{"deletions":{"type":"array","items":{"type":"object"}},"entities":{"type":"array","items":{"type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"id":{"type":"string"},"lifetime":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_locked":{"type":"boolean"},"metadata":{"type":"array"},"arrows":{"type":"array"},"cubes":{"type":"array"},"spheres":{"type":"array"},"cylinders":{"type":"array"},"lines":{"type":"array"},"triangles":{"type":"array"},"texts":{"type":"array"},"models":{"type":"array"}}}}}}"##;

fn object_schema(title: &str, fields: &[(&str, &str)]) -> String {
    let props: serde_json::Map<String, Value> = fields
        .iter()
        .map(|(name, ty)| ((*name).to_owned(), json!({ "type": ty })))
        .collect();
    json!({ "title": title, "type": "object", "properties": props }).to_string()
}

/// An open MCAP recording.
pub struct Recorder {
    writer: Writer<BufWriter<File>>,
    metrics: u16,
    episodes: u16,
    evaluations: u16,
    scene: u16,
    sequence: u32,
    since_flush: u32,
    /// Log time of the latest scene: rollouts follow each other on the timeline, never overlap.
    scene_clock: u64,
}

fn now_ns() -> u64 {
    u64::try_from(since_unix_epoch().as_nanos()).unwrap_or(u64::MAX)
}

impl Recorder {
    /// Creates `path` (replacing it) with sqt's four channels.
    ///
    /// # Errors
    /// If the file cannot be created.
    pub fn create(path: &Path) -> Result<Self> {
        let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut writer = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .chunk_size(Some(1 << 20))
            .profile("")
            .library(concat!("sqt ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .context("starting the MCAP file")?;
        let mut channel = |topic: &str, schema: &str, data: &str| -> Result<u16> {
            let id = writer.add_schema(schema, "jsonschema", data.as_bytes())?;
            Ok(writer.add_channel(id, topic, "json", &BTreeMap::new())?)
        };
        let metrics = channel(
            METRICS_TOPIC,
            "sqt.Metrics",
            &object_schema("sqt.Metrics", METRICS_FIELDS),
        )?;
        let episodes = channel(
            EPISODE_TOPIC,
            "sqt.Episode",
            &object_schema(
                "sqt.Episode",
                &[
                    ("env_steps", "integer"),
                    ("return", "number"),
                    ("length", "integer"),
                    ("policy_version", "integer"),
                ],
            ),
        )?;
        let evaluations = channel(
            EVALUATION_TOPIC,
            "sqt.Evaluation",
            &object_schema(
                "sqt.Evaluation",
                &[
                    ("env_steps", "integer"),
                    ("policy_version", "integer"),
                    ("mean", "number"),
                    ("min", "number"),
                    ("max", "number"),
                    ("returns", "array"),
                    ("lengths", "array"),
                    ("mean_length", "number"),
                    ("wall_s", "number"),
                    ("q_estimate", "number"),
                    ("q_estimate_mean_heads", "number"),
                    ("mc_return", "number"),
                    ("q_bias", "number"),
                    ("q_bias_relative", "number"),
                    ("probe_states", "integer"),
                    ("probe_eligible", "integer"),
                    ("probe_visited", "integer"),
                ],
            ),
        )?;
        let scene = channel(SCENE_TOPIC, "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA)?;
        Ok(Recorder {
            writer,
            metrics,
            episodes,
            evaluations,
            scene,
            sequence: 0,
            since_flush: 0,
            scene_clock: 0,
        })
    }

    fn write(&mut self, channel_id: u16, log_time: u64, message: &Value) -> Result<()> {
        self.sequence += 1;
        let header = MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time,
            publish_time: log_time,
        };
        self.writer
            .write_to_known_channel(&header, message.to_string().as_bytes())
            .context("writing to the MCAP file")?;
        self.since_flush += 1;
        if self.since_flush >= FLUSH_EVERY {
            self.flush()?;
        }
        Ok(())
    }

    /// Closes the current chunk and hands it to the OS.
    ///
    /// # Errors
    /// If the write fails.
    pub fn flush(&mut self) -> Result<()> {
        self.since_flush = 0;
        self.writer.flush().context("flushing the MCAP file")
    }

    /// One message of the metrics, episodes or evaluations topic; an evaluation's is
    /// flushed at once.
    ///
    /// # Errors
    /// If the write fails, or the topic is none of the three.
    pub fn message(&mut self, m: &RunMessage) -> Result<()> {
        let channel = match m.topic {
            METRICS_TOPIC => self.metrics,
            EPISODE_TOPIC => self.episodes,
            EVALUATION_TOPIC => self.evaluations,
            other => bail!("the recording has no {other} topic"),
        };
        self.write(channel, now_ns(), &m.value)?;
        if m.topic == EVALUATION_TOPIC {
            self.flush()?;
        }
        Ok(())
    }

    /// One training episode.
    ///
    /// # Errors
    /// If the write fails.
    pub fn episode(&mut self, e: &EpisodeSummary) -> Result<()> {
        self.message(&RunMessage::episode(e))
    }

    /// One evaluation's summary.
    ///
    /// # Errors
    /// If the write fails.
    pub fn evaluation(&mut self, e: &EvaluationReport) -> Result<()> {
        self.message(&RunMessage::evaluation(e))
    }

    /// One scene of an evaluation rollout: every body, at `log_time` (ns).
    ///
    /// # Errors
    /// If the write fails.
    pub fn scene(&mut self, log_time: u64, at: SceneStep, poses: &[BodyPose]) -> Result<()> {
        let stamp = json!({ "sec": log_time / 1_000_000_000, "nsec": log_time % 1_000_000_000 });
        let metadata = json!([
            { "key": "episode", "value": at.episode.to_string() },
            { "key": "step", "value": at.step.to_string() },
        ]);
        let entities: Vec<Value> = poses
            .iter()
            .map(|p| scene_entity(p, &stamp, &metadata))
            .collect();
        self.scene_clock = self.scene_clock.max(log_time);
        let message = json!({ "deletions": [], "entities": entities });
        self.write(self.scene, log_time, &message)
    }

    /// Writes the summary section and closes the file.
    ///
    /// # Errors
    /// If the write fails.
    pub fn finish(mut self) -> Result<()> {
        self.writer.finish().context("finishing the MCAP file")?;
        Ok(())
    }
}

/// Which evaluation episode and step a scene shows.
#[derive(Clone, Copy, Debug)]
pub struct SceneStep {
    /// Episode within the evaluation.
    pub episode: u32,
    /// Env steps into the episode (0: right after the reset).
    pub step: u32,
}

/// Where a run's next recording goes: `run.mcap`, or `run.2.mcap`, `run.3.mcap`, ... for
/// each resumed segment (an MCAP file cannot be appended to after its summary).
pub fn next_recording_path(dir: &Path) -> std::path::PathBuf {
    let first = dir.join("run.mcap");
    if !first.exists() {
        return first;
    }
    (2..)
        .map(|n| dir.join(format!("run.{n}.mcap")))
        .find(|p| !p.exists())
        .expect("a free name")
}

/// Every recording of a run, in order.
pub fn recording_paths(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut paths = vec![];
    let first = dir.join("run.mcap");
    if first.exists() {
        paths.push(first);
        paths.extend(
            (2..)
                .map(|n| dir.join(format!("run.{n}.mcap")))
                .take_while(|p| p.exists()),
        );
    }
    paths
}

/// The messages of one topic read from an MCAP file, and what of the file could not be read.
#[derive(Debug)]
pub struct TopicMessages {
    /// The JSON messages of the topic, in order, up to the first unreadable record.
    pub messages: Vec<Value>,
    /// Where the file is cut short (no end record), `None` for a complete file.
    pub cut: Option<RecordingCut>,
}

/// How an MCAP file without its end record ends: its writer was killed, is still writing, or
/// the file was truncated. Messages its writer had not yet flushed were never written.
#[derive(Debug, PartialEq)]
pub struct RecordingCut {
    /// Bytes at the end of the file that belong to a record the file does not hold whole.
    pub unfinished_bytes: u64,
    /// Why reading stopped before the end of the whole records, if it did (a record that does
    /// not decode).
    pub error: Option<String>,
}

impl std::fmt::Display for RecordingCut {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "it has no end record (its writer was killed, is still writing, or the file was cut)"
        )?;
        if self.unfinished_bytes > 0 {
            write!(
                f,
                "; its last {} bytes are an unfinished record and cannot be read",
                self.unfinished_bytes
            )?;
        } else {
            write!(f, "; it ends at a whole record")?;
        }
        if let Some(e) = &self.error {
            write!(f, "; reading stopped at a record that does not decode: {e}")?;
        }
        write!(
            f,
            "; messages its writer had not yet flushed (up to {FLUSH_EVERY}, or those since the last evaluation) were never written"
        )
    }
}

/// Bytes of an MCAP record's opcode and length, before its content.
const RECORD_HEADER_LEN: usize = 1 + 8;

/// Offset just past the last whole record of an MCAP file (opcode, u64 little-endian length,
/// content, after the 8-byte magic): where a cut file's unfinished record begins.
fn end_of_whole_records(bytes: &[u8]) -> usize {
    let mut offset = mcap::MAGIC.len().min(bytes.len());
    while let Some(header) = bytes.get(offset..offset + RECORD_HEADER_LEN) {
        let length = u64::from_le_bytes(header[1..].try_into().expect("8 bytes"));
        let end = u64::try_from(offset + RECORD_HEADER_LEN)
            .ok()
            .and_then(|start| start.checked_add(length));
        match end {
            Some(end) if end <= bytes.len() as u64 => offset = end as usize,
            _ => break,
        }
    }
    offset
}

/// The longest record the reader of a recording accepts, in or out of a chunk (or the file's
/// length, if longer): sqt's writer closes chunks at 1 MiB, so this leaves room for any of its
/// messages, and a damaged length field cannot make the reader allocate what it claims.
const MAX_RECORD_BYTES: usize = 64 << 20;

/// The JSON messages of `topic` in the MCAP file `path`, in order, up to the first unreadable
/// record (a killed writer's unfinished chunk), and where the file is cut if it is.
///
/// # Errors
/// If the file cannot be read or is not MCAP, or a message of `topic` is not JSON.
pub fn read_topic(path: &Path, topic: &str) -> Result<TopicMessages> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    decode_topic(&bytes, path, topic)
}

/// [`read_topic`] of the bytes of an MCAP file read from `path` (named in errors).
///
/// # Errors
/// As [`read_topic`], but for reading the file.
pub(crate) fn decode_topic(bytes: &[u8], path: &Path, topic: &str) -> Result<TopicMessages> {
    if !bytes.starts_with(mcap::MAGIC) {
        bail!("{} is not an MCAP file (no MCAP magic)", path.display());
    }
    // The sans-io reader, not `MessageStream`, whose chunk reader has no record length limit.
    let mut reader = MessageReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_record_length_limit(MAX_RECORD_BYTES.max(bytes.len())),
    );
    let mut rest = bytes;
    let mut messages = vec![];
    let mut error = None;
    while let Some(event) = reader.next_event() {
        match event {
            Ok(MessageReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            Ok(MessageReadEvent::Message(m)) => {
                if m.channel.topic == topic {
                    messages.push(serde_json::from_slice(&m.data).with_context(|| {
                        format!("a {topic} message of {} is not JSON", path.display())
                    })?);
                }
            }
            Err(e) => {
                error = Some(e.to_string());
                break;
            }
        }
    }
    let complete = bytes.len() >= 2 * mcap::MAGIC.len() && bytes.ends_with(mcap::MAGIC);
    let unfinished_bytes = if complete {
        0
    } else {
        (bytes.len() - end_of_whole_records(bytes)) as u64
    };
    // A cut file's stream ends in an error at its unfinished record: that is the cut itself.
    let error = error.filter(|_| unfinished_bytes == 0);
    let cut = (!complete || error.is_some()).then_some(RecordingCut {
        unfinished_bytes,
        error,
    });
    Ok(TopicMessages { messages, cut })
}

/// Simulated nanoseconds of `step` env steps of `dt` seconds.
pub fn sim_time_ns(step: u32, dt: f32) -> u64 {
    (f64::from(step) * f64::from(dt) * 1e9).round() as u64
}

/// Wall-clock nanoseconds now, the base of a rollout's timestamps.
pub fn wall_time_ns() -> u64 {
    now_ns()
}

/// The recording of a training run: writes the messages of its learner events, and replays
/// the first episode of each evaluation with the evaluated weights to record its scenes.
pub struct RunRecorder {
    recorder: Recorder,
    env: Box<dyn Env>,
    policy: PolicyNet,
    seed: u64,
    /// The first error; recording stops there and the run reports it at the end.
    error: Option<anyhow::Error>,
}

impl RunRecorder {
    /// Starts `path` for a run of `config` whose learner exports `layout`.
    ///
    /// # Errors
    /// If the file cannot be created or the env built.
    pub fn create(path: &Path, config: &RunConfig, layout: PolicyLayout) -> Result<Self> {
        let policy = PolicyNet::new(layout.clone(), vec![0.0; layout.num_params()])?;
        Ok(RunRecorder {
            recorder: Recorder::create(path)?,
            env: make_run_env(config)?,
            policy,
            seed: config.seed,
            error: None,
        })
    }

    /// Records `event`, whose message ([`RunMessages::of`]) is `message`.
    pub fn on_event(&mut self, event: &LearnerEvent<'_>, message: Option<&RunMessage>) {
        if self.error.is_some() {
            return;
        }
        let result = match (message, event) {
            (Some(m), _) => self.recorder.message(m),
            (None, LearnerEvent::EvaluatedPolicy { weights, .. }) => self.rollout(weights),
            (None, _) => Ok(()),
        };
        if let Err(e) = result {
            self.error = Some(e);
        }
    }

    /// The first evaluation episode of `weights`, one scene per step.
    fn rollout(&mut self, weights: &[f32]) -> Result<()> {
        self.policy.set_weights(weights)?;
        record_rollouts(
            &mut self.recorder,
            self.env.as_mut(),
            &mut self.policy,
            self.seed,
            1,
            &mut |_| {},
        )?;
        Ok(())
    }

    /// Closes the file; reports the first error recording met.
    ///
    /// # Errors
    /// That error, or a failure to finish the file.
    pub fn finish(self) -> Result<()> {
        if let Some(e) = self.error {
            return Err(e);
        }
        self.recorder.finish()
    }
}

/// Runs `episodes` evaluation episodes of `policy` (the fixed eval seeds of `seed`), recording
/// every body's pose after each reset and step; `on_step` sees each reset and step too.
/// Returns the episodes' returns and lengths.
///
/// # Errors
/// If the env refuses an action or a write fails.
pub fn record_rollouts(
    recorder: &mut Recorder,
    env: &mut dyn Env,
    policy: &mut PolicyNet,
    seed: u64,
    episodes: u32,
    on_step: &mut dyn FnMut(&EvalStep<'_>),
) -> Result<EvalEpisodes> {
    let dt = env.spec().dt;
    // Each episode starts a second after the previous scene.
    let mut last = wall_time_ns().max(recorder.scene_clock + 1_000_000_000) - 1_000_000_000;
    let mut episode_base = last;
    let mut failed = None;
    let done = evaluate_policy(
        env,
        policy,
        seed,
        episodes,
        &mut |s| {
            on_step(s);
            if failed.is_some() {
                return;
            }
            if s.step == 0 {
                episode_base = last + 1_000_000_000;
            }
            last = episode_base + sim_time_ns(s.step, dt);
            let at = SceneStep {
                episode: s.episode,
                step: s.step,
            };
            if let Err(e) = recorder.scene(last, at, &s.env.body_poses()) {
                failed = Some(e);
            }
        },
        None,
    )?;
    if let Some(e) = failed {
        return Err(e);
    }
    recorder.flush()?;
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An MCAP record: opcode, little-endian length, content.
    fn record(opcode: u8, content: &[u8]) -> Vec<u8> {
        let mut bytes = vec![opcode];
        bytes.extend_from_slice(&(content.len() as u64).to_le_bytes());
        bytes.extend_from_slice(content);
        bytes
    }

    #[test]
    fn whole_records_end_before_an_unfinished_one_whatever_its_length_field_says() {
        let whole = [mcap::MAGIC, &record(0x01, b"head")].concat();
        assert_eq!(end_of_whole_records(&whole), whole.len());
        for length in [5, 1 << 40, u64::MAX - 3, u64::MAX] {
            let mut cut = whole.clone();
            cut.push(0x06);
            cut.extend_from_slice(&length.to_le_bytes());
            cut.extend_from_slice(b"abc");
            assert_eq!(end_of_whole_records(&cut), whole.len(), "length {length}");
        }
        // Cut inside a record's header, or inside the magic.
        assert_eq!(end_of_whole_records(&whole[..13]), 8);
        assert_eq!(end_of_whole_records(&whole[..5]), 5);
        assert_eq!(end_of_whole_records(&[]), 0);
    }
}
