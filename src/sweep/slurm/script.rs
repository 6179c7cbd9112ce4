//! A submission's batch script, and the sqt binary and libraries it runs.

use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use sqt_common::fnv1a;

use crate::cli::SlurmSettings;
use crate::sweep::study::StudyFile;

/// The study's copy of this sqt binary, `<dir>/slurm/bin/sqt-<hash>`: made once per build.
pub(super) fn study_binary(slurm_dir: &Path, dry_run: bool) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("finding the sqt binary")?;
    let bytes = fs::read(&exe).with_context(|| format!("reading {}", exe.display()))?;
    let copy = slurm_dir
        .join("bin")
        .join(format!("sqt-{:016x}", fnv1a(&bytes)));
    if dry_run || copy.exists() {
        return Ok(copy);
    }
    let bin = slurm_dir.join("bin");
    fs::create_dir_all(&bin).with_context(|| format!("creating {}", bin.display()))?;
    let tmp = copy.with_extension("tmp");
    fs::copy(&exe, &tmp)
        .and_then(|_| fs::rename(&tmp, &copy))
        .with_context(|| format!("copying {} to {}", exe.display(), copy.display()))?;
    Ok(copy)
}

/// The folders of the shared libraries this process loaded that sqt's binary finds through
/// its rpath (libtorch, MuJoCo): a copy elsewhere finds them through `LD_LIBRARY_PATH`.
fn library_dirs() -> Vec<PathBuf> {
    let maps = fs::read_to_string("/proc/self/maps").unwrap_or_default();
    let mut dirs: Vec<PathBuf> = Vec::new();
    for path in maps.lines().filter_map(|l| l.split_whitespace().nth(5)) {
        let path = Path::new(path);
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default();
        let ours = ["libtorch", "libc10", "libmujoco", "libgomp"]
            .iter()
            .any(|p| name.starts_with(p));
        if let (true, Some(parent)) = (ours, path.parent()) {
            if !dirs.iter().any(|d| d == parent) {
                dirs.push(parent.to_path_buf());
            }
        }
    }
    dirs
}

/// The batch script of a submission of `count` cells.
pub(super) fn batch_script(
    study: &StudyFile,
    settings: &SlurmSettings,
    dir: &Path,
    binary: &Path,
    cells_file: &Path,
    count: usize,
    config: &sqt_common::RunConfig,
) -> String {
    let mut s = String::from("#!/bin/bash\n");
    let _ = writeln!(
        s,
        "# sqt sweep --slurm: study {}, {count} cell(s); task i runs line i + 1 of its cells file.",
        study.name.as_deref().unwrap_or("")
    );
    let options = sbatch_options(study, settings, dir, count, config);
    for o in options {
        let _ = writeln!(s, "#SBATCH {o}");
    }
    let libs: Vec<String> = library_dirs()
        .iter()
        .map(|d| d.display().to_string())
        .collect();
    if !libs.is_empty() {
        let _ = writeln!(
            s,
            "# The libraries sqt was built against (libtorch, MuJoCo), where the submitter found them."
        );
        let _ = writeln!(
            s,
            "export LD_LIBRARY_PATH={}${{LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}}",
            shell_quote(&libs.join(":"))
        );
    }
    let _ = writeln!(
        s,
        "exec {} slurm-task --study-dir {} --cells {}",
        shell_quote(&binary.display().to_string()),
        shell_quote(&dir.display().to_string()),
        shell_quote(&cells_file.display().to_string())
    );
    s
}

/// The `#SBATCH` options of a submission of `count` cells.
fn sbatch_options(
    study: &StudyFile,
    settings: &SlurmSettings,
    dir: &Path,
    count: usize,
    config: &sqt_common::RunConfig,
) -> Vec<String> {
    let name: String = study
        .name
        .as_deref()
        .unwrap_or("study")
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let cpus = settings
        .cpus_per_task
        .unwrap_or_else(|| default_cpus_per_task(config));
    let mut options = vec![
        format!("--job-name=sqt-{name}"),
        format!(
            "--array=0-{}{}",
            count - 1,
            settings
                .max_running
                .map_or_else(String::new, |n| format!("%{n}"))
        ),
        format!("--output={}/logs/slurm-%A_%a.out", dir.display()),
        // A requeued task's output is kept, not truncated.
        "--open-mode=append".to_owned(),
        "--requeue".to_owned(),
        // B: the batch shell, which is sqt (it execs): the run stops at its safe point.
        format!("--signal=B:TERM@{}", settings.signal_before_end()),
        "--ntasks=1".to_owned(),
        format!("--cpus-per-task={cpus}"),
    ];
    for (flag, value) in settings.sbatch_words() {
        if let Some(v) = value {
            options.push(format!("--{flag}={v}"));
        }
    }
    options.extend(settings.sbatch_args.iter().cloned());
    options
}

/// CPUs a task asks for when the settings do not say: the learner's libtorch threads and one
/// per actor (a single-process run steps its env on a thread of its own beside the learner).
fn default_cpus_per_task(config: &sqt_common::RunConfig) -> u32 {
    let actors = if config.single_process {
        1
    } else {
        config.actors
    };
    (config.torch_threads.max(1) + actors) as u32
}

fn shell_quote(s: &str) -> String {
    if s.bytes()
        .all(|b| b.is_ascii_alphanumeric() || b"/._-+:=,@%".contains(&b))
    {
        s.to_owned()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_task_asks_for_the_learners_threads_and_one_cpu_per_actor() {
        let single = sqt_common::RunConfig {
            single_process: true,
            torch_threads: 1,
            ..Default::default()
        };
        assert_eq!(default_cpus_per_task(&single), 2);
        let multi = sqt_common::RunConfig {
            single_process: false,
            actors: 3,
            torch_threads: 2,
            ..Default::default()
        };
        assert_eq!(default_cpus_per_task(&multi), 5);
    }

    #[test]
    fn paths_are_quoted_for_the_shell_only_when_they_need_it() {
        assert_eq!(shell_quote("/a/b-c_d.e"), "/a/b-c_d.e");
        assert_eq!(shell_quote("/a b/it's"), r"'/a b/it'\''s'");
    }
}
