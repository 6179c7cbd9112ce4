//! How many libtorch threads a free-running learner may use: as many as the config asks for
//! while the cores are free, fewer while other processes are using them.
//!
//! Why: libtorch's OpenMP threads spin at every barrier waiting for each other. Two runs with
//! two threads each on two cores keep each other's second thread off the cores, and each
//! waits at every barrier for a thread that cannot run: both fell to 2–10 % of their speed
//! (`scripts/contention.py`). Bounding the spin (`GOMP_SPINCOUNT`) did not help (17 % each,
//! and 25 % off a run alone), so the learner measures instead: every progress period it reads
//! how much CPU time the machine spent outside this process (`/proc/stat` less
//! `/proc/self/stat`), and caps its threads at the cores that left free, never below one and
//! never above the config's `torch_threads`. Two runs then settle at one thread each, a run
//! beside a busy process at one, a run alone at its full count (checked again every period).
//! Step-locked (`--sync`) runs keep their thread count: their results must not depend on what
//! else runs.

use std::cell::Cell;
use std::time::Instant;

thread_local! {
    /// The cap on libtorch's intra-op threads of the learner loop's thread (0: none), read by
    /// [`crate::ensure_intra_threads`] before every update. Per thread, as OpenMP's
    /// count is: the learner loop sets it on the thread that trains.
    static THREAD_CAP: Cell<i32> = const { Cell::new(0) };
}

/// The intra-op thread count to use on this thread for a config asking for `wanted`.
pub fn capped_threads(wanted: i32) -> i32 {
    match THREAD_CAP.get() {
        0 => wanted,
        cap => wanted.min(cap),
    }
}

/// Other processes' use of the cores, in cores, below which a thread is given back (a little
/// under half a core: the actors of a multi-process run and the system's own work stay
/// below it).
const FREE_BELOW: f64 = 0.4;

/// Watches the machine's CPU time and sets the thread cap.
#[derive(Debug)]
pub struct CoreShare {
    cores: usize,
    wanted: i32,
    last: Option<(Instant, CpuTicks)>,
    /// The cap in force and what others used when it was set.
    pub state: Option<ThreadCap>,
}

/// A cap below the config's thread count.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ThreadCap {
    /// Threads in use.
    pub threads: i32,
    /// Threads the config asks for.
    pub wanted: i32,
    /// Cores the other processes used over the last period.
    pub others: f64,
    /// Cores of the machine.
    pub cores: usize,
}

#[derive(Clone, Copy, Debug)]
struct CpuTicks {
    /// Non-idle ticks of all cores.
    busy: u64,
    /// This process's user and system ticks.
    own: u64,
}

impl CoreShare {
    /// A watcher for a learner that wants `wanted` threads.
    pub fn new(wanted: i32) -> Self {
        CoreShare {
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            wanted,
            last: None,
            state: None,
        }
    }

    /// Takes a sample; from the second on, sets the calling thread's cap from what other
    /// processes used since the previous one. Without `/proc` nothing changes.
    pub fn sample(&mut self) {
        if self.wanted <= 1 {
            return;
        }
        let Some(now) = read_ticks() else { return };
        let at = Instant::now();
        if let Some((t0, before)) = self.last.replace((at, now)) {
            let secs = at.duration_since(t0).as_secs_f64();
            let ticks = clock_ticks_per_s() * secs;
            if ticks <= 0.0 {
                return;
            }
            let others = now.busy.saturating_sub(before.busy) as f64
                - now.own.saturating_sub(before.own) as f64;
            self.set(others.max(0.0) / ticks);
        }
    }

    /// Caps the threads at the cores `others` leaves free.
    fn set(&mut self, others: f64) {
        let threads = threads_for(self.cores, self.wanted, others);
        THREAD_CAP.set(if threads < self.wanted { threads } else { 0 });
        self.state = (threads < self.wanted).then_some(ThreadCap {
            threads,
            wanted: self.wanted,
            others,
            cores: self.cores,
        });
    }
}

/// The threads of a learner wanting `wanted` on `cores` cores when other processes use
/// `others` of them: all while they use less than [`FREE_BELOW`], else the cores they leave
/// (rounded), at least one.
fn threads_for(cores: usize, wanted: i32, others: f64) -> i32 {
    if others < FREE_BELOW {
        wanted
    } else {
        ((cores as f64 - others).round() as i32).clamp(1, wanted)
    }
}

fn clock_ticks_per_s() -> f64 {
    // SAFETY: sysconf only reads a constant.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as f64
    } else {
        100.0
    }
}

/// Non-idle ticks of the machine (`/proc/stat`'s `cpu` line less idle and iowait) and this
/// process's (`/proc/self/stat`'s utime and stime).
fn read_ticks() -> Option<CpuTicks> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let busy = machine_busy_ticks(stat.lines().next()?)?;
    let own = process_ticks(&std::fs::read_to_string("/proc/self/stat").ok()?)?;
    Some(CpuTicks { busy, own })
}

/// `cpu  user nice system idle iowait irq softirq steal ...`: all but idle and iowait.
fn machine_busy_ticks(cpu_line: &str) -> Option<u64> {
    let mut fields = cpu_line.split_whitespace();
    if fields.next()? != "cpu" {
        return None;
    }
    let v: Vec<u64> = fields
        .take(8)
        .map(|f| f.parse().ok())
        .collect::<Option<_>>()?;
    let [user, nice, system, _idle, _iowait, irq, softirq, steal] = v.try_into().ok()?;
    Some(user + nice + system + irq + softirq + steal)
}

/// Fields 14 and 15 (utime, stime) of `/proc/self/stat`, counted after the `)` that ends the
/// command name (which may hold spaces).
fn process_ticks(stat: &str) -> Option<u64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // rest starts at field 3 (state): utime is field 14, stime 15.
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proc_lines_are_read() {
        assert_eq!(
            machine_busy_ticks("cpu  100 5 30 1000 7 1 2 3 0 0"),
            Some(100 + 5 + 30 + 1 + 2 + 3)
        );
        assert_eq!(machine_busy_ticks("cpu0 1 2 3 4 5 6 7 8"), None);
        let stat = "4242 (sqt train) S 1 2 3 4 5 6 7 8 9 10 250 40 0 0 20 0 3 0 99";
        assert_eq!(process_ticks(stat), Some(290));
        assert!(read_ticks().is_some_and(|t| t.busy >= t.own));
    }

    #[test]
    fn the_cap_follows_the_cores_others_leave_free() {
        assert_eq!(threads_for(2, 2, 0.1), 2);
        assert_eq!(threads_for(2, 2, 1.0), 1);
        assert_eq!(threads_for(2, 2, 1.9), 1); // never below one
        assert_eq!(threads_for(2, 1, 0.0), 1);
        assert_eq!(threads_for(8, 6, 4.2), 4);
        assert_eq!(threads_for(8, 6, 0.5), 6); // never above the config's
        assert_eq!(threads_for(8, 6, 0.2), 6);
    }
}
