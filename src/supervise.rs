//! `sqt train` without `--single-process`: start one `sqt-learner` and `actors` `sqt-actor`
//! processes on the run directory (its own iceoryx2 prefix), restart crashed actors with a
//! bounded budget, and stop everything and remove the run's shared memory on Ctrl-C or SIGTERM.
//!
//! The supervisor owns SIGINT/SIGTERM: the children run in a process group of their own, the
//! learner's (a terminal's Ctrl-C and Ctrl-Z reach only the supervisor), with iceoryx2's signal
//! handling off; Ctrl-Z stops the children's group with the supervisor, and `fg` or `bg`
//! continues it. On the first signal
//! the supervisor sends SIGTERM to the learner, which stops at its next safe point, writes its
//! final checkpoint and summary and tells the actors to stop; a second signal (or a learner that
//! does not exit within the peer timeout) kills every child at once.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use sqt_common::RunConfig;
use sqt_learner::ResumePoint;
use sqt_transport::ipc::IpcDomain;

use crate::run_dir::{RunDir, SUMMARY_FILE};
use crate::stop_signal::{self, SecondSignal};
use crate::summary::RunSummary;

/// How long actors get to exit after the learner did before they are killed.
const ACTOR_GRACE: Duration = Duration::from_secs(10);

/// How long a child gets between SIGTERM and SIGKILL.
const TERM_GRACE: Duration = Duration::from_secs(3);

struct Children {
    exe_dir: PathBuf,
    run_dir: PathBuf,
    learner: Child,
    actors: Vec<Option<Child>>,
    restarts: Vec<u64>,
    /// Where a resumed run's actors start.
    resume_point: ResumePoint,
}

impl Children {
    fn spawn_actor(&mut self, id: usize) -> Result<()> {
        let mut command = Command::new(self.exe_dir.join("sqt-actor"));
        command.arg("--run").arg(&self.run_dir).args([
            "--id",
            &id.to_string(),
            "--incarnation",
            &self.restarts[id].to_string(),
            "--first-episode",
            &self.resume_point.episodes.to_string(),
            "--first-env-step",
            &self.resume_point.env_steps.to_string(),
        ]);
        // The learner's process group, which job control reaches; if the learner has just
        // exited (the group is gone), one of its own.
        let learner_group = self.learner.id() as i32;
        std::os::unix::process::CommandExt::process_group(&mut command, learner_group);
        let child = command.spawn().or_else(|_| {
            std::os::unix::process::CommandExt::process_group(&mut command, 0);
            command.spawn()
        });
        let child = child
            .with_context(|| format!("starting {}", self.exe_dir.join("sqt-actor").display()))?;
        self.actors[id] = Some(child);
        Ok(())
    }

    fn all(&mut self) -> impl Iterator<Item = &mut Child> {
        std::iter::once(&mut self.learner).chain(self.actors.iter_mut().flatten())
    }

    /// SIGTERM to every child still running, SIGKILL to those left after the grace period.
    fn stop_all(&mut self) {
        for child in self.all() {
            if matches!(child.try_wait(), Ok(None)) {
                // SAFETY: plain kill(2) on our own child's pid.
                unsafe {
                    libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
                }
            }
        }
        let deadline = Instant::now() + TERM_GRACE;
        for child in self.all() {
            while matches!(child.try_wait(), Ok(None)) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            if matches!(child.try_wait(), Ok(None)) {
                let _ = child.kill();
            }
            let _ = child.wait();
        }
    }

    /// Looks at every actor: one that failed is restarted while it has restarts left and the
    /// run is not `stopping`. Returns how many still run.
    fn tend_actors(&mut self, config: &RunConfig, stopping: bool) -> Result<usize> {
        let mut running = 0;
        for id in 0..config.actors {
            let Some(child) = self.actors[id].as_mut() else {
                continue;
            };
            let Some(status) = child.try_wait()? else {
                running += 1;
                continue;
            };
            self.actors[id] = None;
            if status.success() {
                // Stopped by the learner: the run is ending.
                continue;
            }
            if stopping {
                // Stopping: a failing actor is not restarted.
                continue;
            }
            if self.restarts[id] < config.max_actor_restarts {
                self.restarts[id] += 1;
                eprintln!(
                "sqt train: actor {id} exited with {status}; restarting it (restart {} of at most {})",
                self.restarts[id], config.max_actor_restarts
            );
                self.spawn_actor(id)?;
                running += 1;
            } else {
                eprintln!(
                "sqt train: actor {id} exited with {status} and has used its {} restarts (max_actor_restarts); the run goes on without it",
                config.max_actor_restarts
            );
            }
        }
        Ok(running)
    }

    /// Gives the actors [`ACTOR_GRACE`] to exit, then kills those still running.
    fn await_actors(&mut self) {
        let deadline = Instant::now() + ACTOR_GRACE;
        for child in self.actors.iter_mut().flatten() {
            while matches!(child.try_wait(), Ok(None)) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            if matches!(child.try_wait(), Ok(None)) {
                let _ = child.kill();
            }
            let _ = child.wait();
        }
    }
}

/// Runs a multi-process training run on `run` (its `config.toml` already written), from
/// `resume_point` (the default for a fresh run; the learner loads the matching checkpoint).
/// The learner shares the directory's lock, so it stays locked while the learner writes,
/// even if this process is killed first.
///
/// # Errors
/// A child that cannot start, a learner that fails, every actor failing beyond its restart
/// budget, or a stop signal.
pub fn supervise(run: &RunDir, config: &RunConfig, resume_point: ResumePoint) -> Result<()> {
    let run_dir = run.path.as_path();
    stop_signal::install(SecondSignal::Flag);
    let domain = IpcDomain::for_run_dir(run_dir)?;
    // No other process of this run is running (this one holds the run's lock), so anything
    // under its prefix is left over from a crash.
    domain.remove_all();
    let exe_dir = std::env::current_exe()
        .context("locating the sqt binary")?
        .parent()
        .context("locating the sqt binary's directory")?
        .to_path_buf();
    for name in ["sqt-learner", "sqt-actor"] {
        if !exe_dir.join(name).exists() {
            bail!(
                "{} is missing: build all binaries (`cargo build --release --bins` or `make build`), or run with --single-process",
                exe_dir.join(name).display()
            );
        }
    }
    let mut learner_command = Command::new(exe_dir.join("sqt-learner"));
    learner_command.arg("--run").arg(run_dir);
    run.lock.pass_to(&mut learner_command);
    std::os::unix::process::CommandExt::process_group(&mut learner_command, 0);
    let learner = learner_command.spawn().context("starting sqt-learner")?;
    stop_signal::forward_job_control(learner.id());
    let mut children = Children {
        exe_dir,
        run_dir: run_dir.to_path_buf(),
        learner,
        actors: (0..config.actors).map(|_| None).collect(),
        restarts: vec![0; config.actors],
        resume_point,
    };
    let result = watch(&mut children, config);
    if result.is_err() {
        children.stop_all();
    }
    domain.remove_all();
    let status = result?;
    if let Some(signal) = stop_signal::first_signal() {
        if run_dir.join(SUMMARY_FILE).exists() {
            record_restarts(run_dir, &children.restarts)?;
        }
        return Err(stop_signal::StoppedBySignal {
            signal,
            message: format!(
                "stopped by {}: the learner wrote its final checkpoint and summary.json (stopped_by_signal: true) in {}, the actors are stopped and the run's shared memory is removed; run `sqt train --run {}` again to resume",
                stop_signal::signal_name(signal),
                run_dir.display(),
                run_dir.display()
            ),
        }
        .into());
    }
    if !status.success() {
        bail!("{}", learner_failure(run_dir, status));
    }
    record_restarts(run_dir, &children.restarts)
}

/// What a failed learner's exit means: an exit status follows its own error message; a
/// signal left none.
fn learner_failure(run_dir: &Path, status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    let Some(signal) = status.signal() else {
        return format!("the learner exited with {status}; see its error above");
    };
    let resume = if sqt_learner::latest_checkpoint(run_dir).is_ok() {
        format!(
            "its latest periodic checkpoint is kept: run `sqt train --run {}` again to resume from it",
            run_dir.display()
        )
    } else {
        format!(
            "it had written no checkpoint yet: run `sqt train --run {}` again to start it from the beginning",
            run_dir.display()
        )
    };
    let how = match signal {
        libc::SIGKILL => "was killed by SIGKILL, so it printed no error of its own (the kernel's out-of-memory killer? `dmesg` says)".to_owned(),
        libc::SIGSEGV => "crashed (SIGSEGV)".to_owned(),
        libc::SIGABRT => "aborted (SIGABRT; libtorch may have printed why above)".to_owned(),
        libc::SIGBUS => "crashed (SIGBUS)".to_owned(),
        other => format!("was ended by signal {other}"),
    };
    format!("the learner process {how}; the actors are stopped and {resume}")
}

/// Starts the actors and watches every child until the learner exits; returns its status once
/// the actors are gone too.
fn watch(children: &mut Children, config: &RunConfig) -> Result<ExitStatus> {
    for id in 0..config.actors {
        children.spawn_actor(id)?;
    }
    // When the learner must have exited after it was asked to stop.
    let mut stop_deadline: Option<Instant> = None;
    let status = loop {
        if stop_signal::second_signal() {
            bail!("stopped by a second signal: killed the learner and the actors at once and removed the run's shared memory; the latest periodic checkpoint is kept");
        }
        if let Some(status) = children.learner.try_wait()? {
            break status;
        }
        if let Some(deadline) = stop_deadline {
            if Instant::now() >= deadline {
                bail!("the learner did not stop within {:.0} s of SIGTERM; killed it and the actors (the latest periodic checkpoint is kept)", config.peer_timeout_s + TERM_GRACE.as_secs_f64());
            }
        } else if let Some(signal) = stop_signal::first_signal() {
            eprintln!(
                "sqt train: {}: stopping at the next safe point with a final checkpoint (press Ctrl-C again to kill at once)",
                stop_signal::signal_name(signal)
            );
            // SAFETY: plain kill(2) on our own child's pid.
            unsafe {
                libc::kill(children.learner.id() as libc::pid_t, libc::SIGTERM);
            }
            stop_deadline =
                Some(Instant::now() + Duration::from_secs_f64(config.peer_timeout_s) + TERM_GRACE);
        }
        let running = children.tend_actors(config, stop_deadline.is_some())?;
        // While stopping, the actors leave on the learner's Stop before the learner is done.
        if running == 0 && children.actors.iter().all(Option::is_none) && stop_deadline.is_none() {
            if let Some(status) = children.learner.try_wait()? {
                break status;
            }
            // Give the learner a moment: actors exit right after a normal Stop.
            std::thread::sleep(Duration::from_millis(500));
            if let Some(status) = children.learner.try_wait()? {
                break status;
            }
            bail!("every actor has stopped and none can be restarted (see their errors above); stopping the learner");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    children.await_actors();
    Ok(status)
}

/// Adds the restart counts to the learner's summary.json.
fn record_restarts(run_dir: &Path, restarts: &[u64]) -> Result<()> {
    RunSummary::amend(run_dir, |summary| {
        summary.actor_restarts = Some(restarts.to_vec());
    })
}
