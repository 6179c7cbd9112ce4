//! Progress of a training run: an indicatif bar (env steps, rates, latest evaluation return,
//! ETA) when stdout is a terminal, plain log lines every [`LOG_EVERY`] otherwise (CI logs,
//! `nohup`, pipes). Evaluation results are printed as lines in both cases.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use sqt_learner::LearnerEvent;

/// Time between plain progress lines.
pub const LOG_EVERY: Duration = Duration::from_secs(10);

/// Shows a run's progress.
pub struct ProgressDisplay {
    bar: Option<ProgressBar>,
    total: u64,
    first_env_steps: u64,
    env_steps: u64,
    updates: u64,
    first_updates: Option<u64>,
    last_eval: Option<f64>,
    started: Instant,
    last_line: Instant,
}

impl ProgressDisplay {
    /// Progress towards `total` env steps, starting at `env_steps` (a resumed run).
    pub fn new(total: u64, env_steps: u64) -> Self {
        let bar = std::io::stdout().is_terminal().then(|| {
            let bar = ProgressBar::new(total);
            bar.set_style(
                ProgressStyle::with_template("{bar:30} {pos}/{len} env steps {msg} | ETA {eta}")
                    .expect("a valid template"),
            );
            bar.set_position(env_steps);
            bar.reset_eta();
            bar
        });
        ProgressDisplay {
            bar,
            total,
            first_env_steps: env_steps,
            env_steps,
            updates: 0,
            first_updates: None,
            last_eval: None,
            started: Instant::now(),
            last_line: Instant::now(),
        }
    }

    /// Prints a line above the bar (or plainly).
    pub fn println(&self, line: &str) {
        match &self.bar {
            Some(bar) => bar.println(line),
            None => println!("{line}"),
        }
    }

    /// The status after this run's start: rates since then and the latest evaluation.
    fn status(&self) -> String {
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        let updates = self.updates - self.first_updates.unwrap_or(self.updates);
        let eval = self
            .last_eval
            .map_or_else(|| "-".to_owned(), |r| format!("{r:.1}"));
        format!("| {:.0} updates/s | eval {eval}", updates as f64 / secs)
    }

    /// Takes the counts and evaluation results an event carries.
    pub fn on_event(&mut self, event: &LearnerEvent<'_>) {
        match event {
            LearnerEvent::Metrics {
                env_steps, updates, ..
            } => {
                self.env_steps = *env_steps;
                self.first_updates.get_or_insert(*updates);
                self.updates = *updates;
            }
            LearnerEvent::Episode(e) => self.env_steps = self.env_steps.max(e.env_steps),
            LearnerEvent::Evaluation(e) => {
                self.env_steps = self.env_steps.max(e.env_steps);
                self.last_eval = Some(e.mean());
            }
            _ => return,
        }
        match &self.bar {
            Some(bar) => {
                bar.set_position(self.env_steps);
                bar.set_message(self.status());
            }
            None if self.last_line.elapsed() >= LOG_EVERY => {
                self.last_line = Instant::now();
                let secs = self.started.elapsed().as_secs_f64().max(1e-9);
                let rate = (self.env_steps - self.first_env_steps) as f64 / secs;
                let eta = if rate > 0.0 {
                    format!(
                        "{:.0} s",
                        (self.total.saturating_sub(self.env_steps)) as f64 / rate
                    )
                } else {
                    "-".to_owned()
                };
                println!(
                    "progress: {}/{} env steps {} | ETA {eta}",
                    self.env_steps,
                    self.total,
                    self.status()
                );
            }
            None => {}
        }
    }

    /// Removes the bar.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
