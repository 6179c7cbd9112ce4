//! TensorBoard event files of a run (`DIR/tensorboard/`): the recording's `/metrics` and
//! `/evaluations` messages as scalars over env steps, written as the run goes so that
//! `tensorboard --logdir` shows live curves, one file per run segment.
//!
//! - `crc32c.rs` and `tfrecord.rs`: the TFRecord framing of the files;
//! - `event.rs`: the `Event` messages, written and read back;
//! - `resume.rs`: what a resumed run does to the earlier segments' files;
//! - here: the writer of a segment.
//!
//! Each tag is `<topic>/<field>` (`metrics/critic_loss`, `evaluations/mean`): every number of
//! the message but its `env_steps`, which is the step. A tag gets one point per env step, the
//! first (TD7 trains in bursts at episode ends, whose metrics share one env step). A run
//! killed after its last checkpoint wrote points past it, which the resumed run writes again:
//! the resumed run cuts the files back to its checkpoint and writes only the steps past it,
//! so each step is in the files once and the curves go on.

mod crc32c;
mod event;
mod resume;
mod tfrecord;

use std::collections::HashMap;
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::Value;

use crate::record::{RunMessage, EVALUATION_TOPIC, METRICS_TOPIC};
use crate::unix_time::{since_unix_epoch, unix_time};
use event::{file_version_event, scalars_event, session_start_event};
use tfrecord::frame;

/// The folder of a run directory that holds its event files.
pub const TENSORBOARD_DIR: &str = "tensorboard";
/// How an event file's name begins: TensorBoard reads the files whose names hold `tfevents`.
const FILE_PREFIX: &str = "events.out.tfevents.";
/// A file being rewritten, before it is renamed into place (no `tfevents` in its name, so
/// that a TensorBoard reading the folder meanwhile does not take it for an event file).
const REWRITE_TEMP_FILE: &str = ".rewrite.tmp";

/// The event file of one run segment, open for writing.
pub struct EventWriter {
    file: File,
    path: PathBuf,
    /// The steps up to which every tag is written: a resumed segment's checkpoint.
    written_to: Option<i64>,
    /// Each tag's latest step in this segment.
    latest: HashMap<String, i64>,
    /// The first error; writing stops there and the run reports it at the end.
    error: Option<anyhow::Error>,
}

impl EventWriter {
    /// Starts the event file of a run segment in `run_dir`'s [`TENSORBOARD_DIR`]. A segment
    /// resumed at the checkpoint of env step `resumed_at` first cuts the earlier files back to
    /// it (returning what it dropped; see `resume.rs`) and writes only the steps past it.
    ///
    /// The file is `events.out.tfevents.<unix seconds>.<host name>`, its seconds past every
    /// other file's there, so the files sort in the order of their segments (TensorBoard reads
    /// them in name order).
    ///
    /// # Errors
    /// If the folder or a file cannot be created, read or written.
    pub fn create(run_dir: &Path, resumed_at: Option<u64>) -> Result<(Self, Cut)> {
        let dir = run_dir.join(TENSORBOARD_DIR);
        fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let seconds = event_files(&dir)?
            .iter()
            .filter_map(|p| file_seconds(p))
            .map(|s| s.saturating_add(1))
            .fold(unix_time(), u64::max);
        let host = crate::host::hostname().unwrap_or_else(|| "localhost".to_owned());
        let path = dir.join(format!("{FILE_PREFIX}{seconds}.{host}"));
        let (file, cut) = match resumed_at {
            Some(at) => {
                let cut = resume::cut_back(&dir, step(at), Some(&path))?;
                let file = OpenOptions::new()
                    .append(true)
                    .open(&path)
                    .with_context(|| format!("opening the event file {}", path.display()))?;
                (file, cut)
            }
            None => {
                let mut file = File::create_new(&path)
                    .with_context(|| format!("creating the event file {}", path.display()))?;
                // A session start opens every segment: TensorBoard takes a run's first for
                // its start, and each later one for a restart.
                let mut opening = frame(&file_version_event(wall_time()));
                opening.extend(frame(&session_start_event(wall_time(), 0)));
                file.write_all(&opening)
                    .with_context(|| format!("writing {}", path.display()))?;
                (file, Cut::default())
            }
        };
        let writer = EventWriter {
            file,
            path,
            written_to: resumed_at.map(step),
            latest: HashMap::new(),
            error: None,
        };
        Ok((writer, cut))
    }

    /// Writes the scalars of `message` (of the `/metrics` and `/evaluations` topics; an
    /// episode's env steps are its actor's, not the run's) and hands them to the OS at once,
    /// for a TensorBoard that reads the file as it grows.
    pub fn on_message(&mut self, message: &RunMessage) {
        if self.error.is_some() || ![METRICS_TOPIC, EVALUATION_TOPIC].contains(&message.topic) {
            return;
        }
        let at = step(message.env_steps);
        if self.written_to.is_some_and(|to| at <= to) {
            return;
        }
        let topic = message.topic.trim_start_matches('/');
        let Value::Object(fields) = &message.value else {
            return;
        };
        let mut values = vec![];
        for (field, value) in fields {
            let Some(number) = value.as_f64().filter(|_| field != "env_steps") else {
                continue;
            };
            let tag = format!("{topic}/{field}");
            if self.latest.get(&tag).is_some_and(|&latest| at <= latest) {
                continue;
            }
            self.latest.insert(tag.clone(), at);
            values.push((tag, number as f32));
        }
        if values.is_empty() {
            return;
        }
        let record = frame(&scalars_event(wall_time(), at, &values));
        if let Err(e) = self.file.write_all(&record) {
            self.error =
                Some(anyhow::Error::new(e).context(format!("writing {}", self.path.display())));
        }
    }

    /// Closes the file; reports the first error writing it met.
    ///
    /// # Errors
    /// That error.
    pub fn finish(self) -> Result<()> {
        match self.error {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

/// What a resume dropped from the event files.
#[derive(Debug, Default, PartialEq)]
pub struct Cut {
    /// Events past the checkpoint (and records that were no event).
    pub events: usize,
    /// Bytes at the ends of files that were no whole record (a killed writer's last write).
    pub unreadable_bytes: usize,
}

/// Cuts every event file in `run_dir`'s [`TENSORBOARD_DIR`] back to `to`, the env step of the
/// checkpoint a run resumes from, for a resumed segment that writes none itself (with
/// `tensorboard` off): the files keep their points up to that step, rewritten beside and
/// renamed into place, and a file that keeps none is removed.
///
/// # Errors
/// If a file cannot be read, written or removed.
pub fn cut_after(run_dir: &Path, to: u64) -> Result<Cut> {
    let dir = run_dir.join(TENSORBOARD_DIR);
    if !dir.is_dir() {
        return Ok(Cut::default());
    }
    resume::cut_back(&dir, step(to), None)
}

/// The event files sqt writes in `dir`, in name order.
fn event_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let reading = || format!("reading {}", dir.display());
    let mut files = vec![];
    for entry in fs::read_dir(dir).with_context(reading)? {
        let path = entry.with_context(reading)?.path();
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        if name.starts_with(FILE_PREFIX) && path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

/// The unix seconds in an event file's name.
fn file_seconds(path: &Path) -> Option<u64> {
    let name = path.file_name()?.to_str()?;
    name.strip_prefix(FILE_PREFIX)?
        .split('.')
        .next()?
        .parse()
        .ok()
}

/// An env step as an event's `int64` step.
fn step(env_steps: u64) -> i64 {
    i64::try_from(env_steps).unwrap_or(i64::MAX)
}

/// Seconds since the Unix epoch, as an event's `wall_time`.
fn wall_time() -> f64 {
    since_unix_epoch().as_secs_f64()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn message(topic: &'static str, env_steps: u64, value: Value) -> RunMessage {
        RunMessage {
            topic,
            env_steps,
            value,
        }
    }

    fn metrics(env_steps: u64) -> RunMessage {
        let value = json!({ "env_steps": env_steps, "critic_loss": 0.5, "actor_loss": null });
        message(METRICS_TOPIC, env_steps, value)
    }

    /// The steps of the events in `path`, the file-version event's 0 first.
    fn steps(path: &Path) -> Vec<i64> {
        let bytes = fs::read(path).unwrap();
        let (records, whole) = tfrecord::whole_records(&bytes);
        assert_eq!(
            whole,
            bytes.len(),
            "{} ends in a whole record",
            path.display()
        );
        records
            .iter()
            .map(|r| event::read_event(r).unwrap().step)
            .collect()
    }

    fn evaluation(env_steps: u64) -> RunMessage {
        let value = json!({ "env_steps": env_steps, "mean": -1200.0, "returns": [-1200.0] });
        message(EVALUATION_TOPIC, env_steps, value)
    }

    #[test]
    fn a_resume_cuts_the_files_back_to_its_checkpoint_and_writes_only_the_steps_past_it() {
        let run = std::env::temp_dir().join(format!("sqt-tensorboard-{}", std::process::id()));
        let _ = fs::remove_dir_all(&run);
        fs::create_dir_all(&run).unwrap();
        let files = || event_files(&run.join(TENSORBOARD_DIR)).unwrap();

        let (mut first, cut) = EventWriter::create(&run, None).unwrap();
        assert_eq!(cut, Cut::default());
        first.on_message(&evaluation(0));
        for env_steps in [100, 100, 200] {
            first.on_message(&metrics(env_steps));
        }
        first.on_message(&evaluation(200));
        first.on_message(&metrics(300));
        first.on_message(&evaluation(300));
        // An episode's env steps are its actor's: no point of the run's.
        first.on_message(&message(
            crate::record::EPISODE_TOPIC,
            250,
            json!({ "env_steps": 250, "return": -3.0 }),
        ));
        let first_file = first.path.clone();
        first.finish().unwrap();
        // The file version and the session start, then one event per step and topic: the
        // second metrics at 100 gave none.
        assert_eq!(steps(&first_file), [0, 0, 0, 100, 200, 200, 300, 300]);

        // Killed after its checkpoint at 250, mid-write.
        let mut killed = fs::read(&first_file).unwrap();
        killed.extend_from_slice(&frame(b"unfinished")[..7]);
        fs::write(&first_file, &killed).unwrap();
        let (mut resumed, cut) = EventWriter::create(&run, Some(250)).unwrap();
        assert_eq!(
            cut,
            Cut {
                events: 2,
                unreadable_bytes: 7
            }
        );
        for env_steps in [250, 260] {
            resumed.on_message(&metrics(env_steps));
        }
        let resumed_file = resumed.path.clone();
        resumed.finish().unwrap();
        // The tags' latest points up to the checkpoint (both at 200) moved into the next file
        // after its session start there; then the steps past the checkpoint.
        assert_eq!(steps(&first_file), [0, 0, 0, 100]);
        assert_eq!(steps(&resumed_file), [0, 200, 200, 200, 260]);
        assert!(!run.join(TENSORBOARD_DIR).join(REWRITE_TEMP_FILE).exists());
        // The segments sort in their order, whatever the clock says.
        assert!(file_seconds(&resumed_file).unwrap() > file_seconds(&first_file).unwrap());
        assert_eq!(files(), [first_file.clone(), resumed_file.clone()]);
        // Cut again at a step they end at: nothing changes.
        let both = [
            fs::read(&first_file).unwrap(),
            fs::read(&resumed_file).unwrap(),
        ];
        assert_eq!(cut_after(&run, 260).unwrap(), Cut::default());
        assert_eq!(
            [
                fs::read(&first_file).unwrap(),
                fs::read(&resumed_file).unwrap()
            ],
            both
        );

        // Stopped after the next file was written but before the first was cut: the session
        // start drops the first file's points from its step on, as TensorBoard reads them.
        fs::write(&first_file, &killed).unwrap();
        assert_eq!(
            cut_after(&run, 260).unwrap(),
            Cut {
                events: 4,
                unreadable_bytes: 7
            }
        );
        assert_eq!(steps(&first_file), [0, 0, 0, 100]);
        assert_eq!(steps(&resumed_file), [0, 200, 200, 200, 260]);

        // Killed again before a checkpoint past 250: resumed from it once more, the second
        // file gives its points up to it to the third, keeps none, and goes.
        let (third, cut) = EventWriter::create(&run, Some(250)).unwrap();
        assert_eq!(
            cut,
            Cut {
                events: 1,
                unreadable_bytes: 0
            }
        );
        let third_file = third.path.clone();
        third.finish().unwrap();
        assert_eq!(files(), [first_file.clone(), third_file.clone()]);
        assert_eq!(steps(&third_file), [0, 200, 200, 200]);

        // A file that holds no whole record (killed as it was created) is removed.
        let garbage = run
            .join(TENSORBOARD_DIR)
            .join(format!("{FILE_PREFIX}1.host"));
        fs::write(&garbage, &frame(b"x")[..5]).unwrap();
        assert_eq!(
            cut_after(&run, 250).unwrap(),
            Cut {
                events: 0,
                unreadable_bytes: 5
            }
        );
        assert_eq!(files(), [first_file, third_file]);
        fs::remove_dir_all(&run).unwrap();
    }
}
