//! The table as markdown and the runs as CSV.

use std::collections::BTreeSet;
use std::fmt::Write as _;

use crate::run_dir::SUMMARY_FILE;

use super::measures::{first_reaching, measures, probe, short_steps, Measure};
use super::report::{Report, Stat};
use super::runs::{list_paths, Evaluation, Run};

/// The lines above the tables: runs left out, cells split.
pub(crate) fn report_lines(report: &Report) -> Vec<String> {
    let mut lines = vec![];
    if !report.left_out.is_empty() {
        lines.push(format!(
            "left out {} unfinished run{} (no {SUMMARY_FILE} with an evaluation, or stopped by \
             a signal): {}",
            report.left_out.len(),
            plural(report.left_out.len()),
            list_paths(&report.left_out)
        ));
    }
    lines.extend(report.notes.iter().cloned());
    lines
}

pub(super) fn plural(n: usize) -> &'static str {
    if n == 1 {
        ""
    } else {
        "s"
    }
}

/// `1,234.5` with `decimals` places; `—` for NaN.
pub fn fmt_num(v: f64, decimals: usize) -> String {
    if !v.is_finite() {
        return "—".to_owned();
    }
    let text = format!("{:.*}", decimals, v.abs());
    let (int, frac) = text
        .split_once('.')
        .map_or((text.as_str(), ""), |(i, f)| (i, f));
    let mut grouped = String::new();
    for (i, c) in int.chars().enumerate() {
        if i > 0 && (int.len() - i) % 3 == 0 {
            grouped.push(',');
        }
        grouped.push(c);
    }
    let negative = v < 0.0 && text.chars().any(|c| c.is_ascii_digit() && c != '0');
    format!(
        "{}{grouped}{}{frac}",
        if negative { "−" } else { "" },
        if frac.is_empty() { "" } else { "." }
    )
}

/// `v` with as many decimals as it has (at most 3), grouped: `3,512`, `17.3`, `−1,226.6`.
pub fn fmt_plain(v: f64) -> String {
    let decimals = format!("{v}")
        .split_once('.')
        .map_or(0, |(_, f)| f.len().min(3));
    fmt_num(v, decimals)
}

/// `mean ± std`, the mean alone for one value, `—` for none.
pub(super) fn fmt_stat(s: &Stat, decimals: usize) -> String {
    match s.n {
        0 => "—".to_owned(),
        1 => fmt_num(s.mean, decimals),
        _ => format!(
            "{} ± {}",
            fmt_num(s.mean, decimals),
            fmt_num(s.std, decimals)
        ),
    }
}

pub(super) fn fmt_ci(v: f64, lo: f64, hi: f64) -> String {
    if v.is_nan() {
        return "—".to_owned();
    }
    format!("{} [{}, {}]", fmt_num(v, 3), fmt_num(lo, 3), fmt_num(hi, 3))
}

pub(super) fn row(cells: &[String]) -> String {
    format!("| {} |\n", cells.join(" | "))
}

pub(super) fn header(cells: &[&str]) -> String {
    let names: Vec<String> = cells.iter().map(|c| c.to_string()).collect();
    row(&names) + &row(&vec!["---".to_owned(); cells.len()])
}

pub(crate) fn markdown(report: &Report, budgets: &[u64]) -> String {
    let mut out = String::new();
    let envs: BTreeSet<&str> = report.cells.iter().map(|c| c.env.as_str()).collect();
    let _ = writeln!(
        out,
        "{} finished run{} in {} cell{} over {} env{}",
        report.runs,
        plural(report.runs),
        report.cells.len(),
        plural(report.cells.len()),
        envs.len(),
        plural(envs.len())
    );
    for line in report_lines(report) {
        let _ = writeln!(out, "{line}");
    }
    let measures = measures(budgets);
    if report.metric == "return" {
        out += &returns_per_cell(report, budgets, &measures);
        out += &lengths_per_cell(report);
    }
    if let Some(target) = report.target_return {
        out += &reaching_target(report, target);
    }
    if report.metric == "q_bias" {
        out += &q_bias_per_cell(report, budgets);
    }
    if report.metric == "length" {
        out += &lengths_per_cell(report);
    }
    if report.metric == "return" {
        out += &iqm_across_envs(report, &measures);
        out += &probability_of_improvement(report, &measures);
    }
    out
}

/// The return table: best and final per cell, and at each budget.
fn returns_per_cell(report: &Report, budgets: &[u64], measures: &[Measure]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "\n## Evaluation return per cell\n\nbest: the run's best evaluation (each \
         evaluation is the mean over its episodes); final: its last one; mean ± std over \
         the runs (sample std, n − 1). With a budget B: the best evaluation up to B and the \
         last at or before B, over the runs that reached B (n@B of them).\n"
    );
    let mut cols: Vec<String> = ["env", "cell", "n", "best", "final"]
        .map(String::from)
        .to_vec();
    for &b in budgets {
        let s = short_steps(b);
        cols.extend([format!("n@{s}"), format!("best@{s}"), format!("final@{s}")]);
    }
    out += &header(&cols.iter().map(String::as_str).collect::<Vec<_>>());
    for c in &report.cells {
        let mut cells = vec![c.env.clone(), c.cell.clone(), c.runs.to_string()];
        for (i, m) in c.measures.iter().enumerate() {
            if let Measure::BestAt(_) = measures[i] {
                cells.push(m.stat.n.to_string());
            }
            cells.push(fmt_stat(&m.stat, 1));
        }
        out += &row(&cells);
    }
    out
}

/// The episode lengths of each cell's best and final evaluations, and their return per step.
fn lengths_per_cell(report: &Report) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "\n## Episode length per cell\n\nlength: the mean episode length (env steps) of \
         the evaluation that best and final take; return/step: its mean return over that \
         length. A long episode at a low return per step is a policy that holds still until \
         the time limit; mean ± std over the runs that recorded lengths (n).\n"
    );
    out += &header(&[
        "env",
        "cell",
        "n",
        "best length",
        "best return/step",
        "final length",
        "final return/step",
    ]);
    for c in &report.cells {
        let l = c
            .lengths
            .as_ref()
            .expect("length stats but with --metric q_bias");
        let n = if l.runs_with_lengths == c.runs {
            c.runs.to_string()
        } else {
            format!("{} of {}", l.runs_with_lengths, c.runs)
        };
        out += &row(&[
            c.env.clone(),
            c.cell.clone(),
            n,
            fmt_stat(&l.best_length, 0),
            fmt_stat(&l.best_return_per_step, 2),
            fmt_stat(&l.final_length, 0),
            fmt_stat(&l.final_return_per_step, 2),
        ]);
    }
    out
}

/// How many runs of each cell reached `target`, and when.
fn reaching_target(report: &Report, target: f64) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "\n## Reaching return {}\n\nruns whose evaluation mean reached it at least once, \
         and the median env steps and learner wall-clock seconds of their first such \
         evaluation (wall clock where the run recorded it).\n",
        fmt_num(target, 1)
    );
    out += &header(&[
        "env",
        "cell",
        "reached",
        "median env steps",
        "median wall s",
    ]);
    for c in &report.cells {
        let t = c
            .target
            .as_ref()
            .expect("target stats with --target-return");
        out += &row(&[
            c.env.clone(),
            c.cell.clone(),
            format!("{} of {}", t.reached, t.runs),
            fmt_num(t.median_env_steps, 0),
            if t.runs_with_wall_s == 0 {
                "—".to_owned()
            } else {
                fmt_num(t.median_wall_s, 0)
            },
        ]);
    }
    out
}

/// The overestimation probe per cell, final and mean, and at each budget.
fn q_bias_per_cell(report: &Report, budgets: &[u64]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "\n## Overestimation probe per cell\n\nq_bias = Q estimate − Monte-Carlo return of \
         the evaluated policy from the probe states; relative: q_bias / mean |MC return|. \
         final: the run's last probed evaluation; mean: the mean over its probed \
         evaluations; mean ± std over the runs with probe data.\n"
    );
    let mut cols: Vec<String> = [
        "env",
        "cell",
        "n",
        "probed",
        "final q_bias",
        "final relative",
        "mean q_bias",
        "mean relative",
    ]
    .map(String::from)
    .to_vec();
    for &b in budgets {
        let s = short_steps(b);
        cols.extend([format!("q_bias@{s}"), format!("relative@{s}")]);
    }
    out += &header(&cols.iter().map(String::as_str).collect::<Vec<_>>());
    for c in &report.cells {
        let q = c
            .q_bias
            .as_ref()
            .expect("q_bias stats with --metric q_bias");
        let mut cells = vec![c.env.clone(), c.cell.clone(), c.runs.to_string()];
        if q.runs_with_probe == 0 {
            cells.push("0: no probe data".to_owned());
            cells.extend(std::iter::repeat_n("—".to_owned(), 4 + 2 * budgets.len()));
        } else {
            cells.push(q.runs_with_probe.to_string());
            cells.push(fmt_stat(&q.final_q_bias, 1));
            cells.push(fmt_stat(&q.final_q_bias_relative, 3));
            cells.push(fmt_stat(&q.mean_q_bias, 1));
            cells.push(fmt_stat(&q.mean_q_bias_relative, 3));
            for a in &q.at {
                cells.push(fmt_stat(&a.q_bias, 1));
                cells.push(fmt_stat(&a.q_bias_relative, 3));
            }
        }
        out += &row(&cells);
    }
    out
}

/// The IQM of normalised scores across envs, with the normalisation it used.
fn iqm_across_envs(report: &Report, measures: &[Measure]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "\n## Across envs: IQM of normalised scores\n\nnormalised: (return − random) / \
         (reference − random); {}.{}\nIQM: the mean of the middle 50 % of the normalised \
         scores of all runs of a cell, pooled over envs, with the two edge values weighted \
         fractionally (when the count is a multiple of 4 this equals rliable's \
         scipy.stats.trim_mean(x, 0.25)). 95 % CI: stratified bootstrap (runs resampled \
         with replacement within each env, {} resamples, seed {}), percentile interval.\n",
        report
            .normalisation
            .iter()
            .map(|r| {
                let source = if r.random_source == r.reference_source {
                    format!(
                        "random {}, reference {} ({})",
                        fmt_plain(r.random),
                        fmt_plain(r.reference),
                        r.random_source
                    )
                } else {
                    format!(
                        "random {} ({}), reference {} ({})",
                        fmt_plain(r.random),
                        r.random_source,
                        fmt_plain(r.reference),
                        r.reference_source
                    )
                };
                format!("{}: {source}", r.env)
            })
            .collect::<Vec<_>>()
            .join("; "),
        if report.not_normalised.is_empty() {
            String::new()
        } else {
            format!(
                " Left out (no random/reference returns; give them with --reference \
                 ENV=RANDOM:REF): {}.",
                report.not_normalised.join(", ")
            )
        },
        fmt_num(report.resamples as f64, 0),
        report.bootstrap_seed
    );
    if report.iqm.is_empty() {
        out += "no env with random and reference returns\n";
    } else {
        let mut cols = vec!["cell".to_owned(), "envs".to_owned()];
        cols.extend(
            measures
                .iter()
                .map(|m| format!("IQM {} [95% CI]", m.name())),
        );
        out += &header(&cols.iter().map(String::as_str).collect::<Vec<_>>());
        for r in &report.iqm {
            let mut cells = vec![r.cell.clone(), r.envs.join(", ")];
            cells.extend(r.values.iter().map(|v| fmt_ci(v.iqm, v.ci_low, v.ci_high)));
            out += &row(&cells);
        }
    }
    out
}

/// The probability of improvement of every pair of cells.
fn probability_of_improvement(report: &Report, measures: &[Measure]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "\n## Probability of improvement\n\nP(A > B): on each env the Mann-Whitney \
         statistic over the runs (P(X > Y) + ½ P(X = Y) over all pairs of an A run and a B \
         run), averaged over the envs where both have runs; P(B > A) = 1 − P(A > B). 95 % \
         CI: stratified bootstrap (each env's A runs and B runs resampled apart, {} \
         resamples, seed {}), percentile interval.\n",
        fmt_num(report.resamples as f64, 0),
        report.bootstrap_seed
    );
    if report.probability_of_improvement.is_empty() {
        out += "no two cells share an env\n";
    } else {
        let mut cols = vec!["A".to_owned(), "B".to_owned(), "envs".to_owned()];
        cols.extend(
            measures
                .iter()
                .map(|m| format!("P(A > B) {} [95% CI]", m.name())),
        );
        out += &header(&cols.iter().map(String::as_str).collect::<Vec<_>>());
        for p in &report.probability_of_improvement {
            let mut cells = vec![p.a.clone(), p.b.clone(), p.values[0].envs.to_string()];
            cells.extend(p.values.iter().map(|v| fmt_ci(v.p, v.ci_low, v.ci_high)));
            out += &row(&cells);
        }
    }
    out
}

/// A CSV field, quoted when it holds a comma, quote or newline.
pub(super) fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

pub(super) fn csv_num(v: Option<f64>) -> String {
    v.filter(|v| v.is_finite())
        .map_or_else(String::new, |v| v.to_string())
}

/// One row per run.
pub(crate) fn csv(runs: &[Run], budgets: &[u64], target: Option<f64>) -> String {
    let measures = measures(budgets);
    let mut cols: Vec<String> = ["env", "algo", "cell", "seed", "env_steps", "evaluations"]
        .map(String::from)
        .to_vec();
    cols.extend(measures.iter().map(|m| m.key()));
    if target.is_some() {
        cols.extend(["target_reached", "target_env_steps", "target_wall_s"].map(String::from));
    }
    cols.extend(
        [
            "best_length",
            "best_return_per_step",
            "final_length",
            "final_return_per_step",
            "wall_s",
            "final_q_estimate",
            "final_mc_return",
            "final_q_bias",
            "final_q_bias_relative",
            "mean_q_bias",
            "mean_q_bias_relative",
            "probe_states",
            "dir",
        ]
        .map(String::from),
    );
    let mut out = cols.join(",") + "\n";
    let mut sorted: Vec<&Run> = runs.iter().collect();
    sorted.sort_by(|a, b| {
        (&a.config.env, &a.cell, a.config.seed, &a.dir).cmp(&(
            &b.config.env,
            &b.cell,
            b.config.seed,
            &b.dir,
        ))
    });
    for run in sorted {
        out += &(csv_row(run, &measures, target).join(",") + "\n");
    }
    out
}

/// The CSV cells of one run, in the columns' order.
fn csv_row(run: &Run, measures: &[Measure], target: Option<f64>) -> Vec<String> {
    let mut cells = vec![
        csv_field(&run.config.env),
        run.config.algo.name().to_owned(),
        csv_field(&run.cell),
        run.config.seed.to_string(),
        run.env_steps.to_string(),
        run.evaluations.len().to_string(),
    ];
    cells.extend(measures.iter().map(|m| csv_num(m.of(run))));
    if let Some(t) = target {
        let hit = first_reaching(run, t);
        cells.push(hit.is_some().to_string());
        cells.push(hit.map_or_else(String::new, |e| e.record.env_steps.to_string()));
        cells.push(csv_num(hit.and_then(|e| e.record.wall_s)));
    }
    for m in [Measure::Best, Measure::Final] {
        let e = m.evaluation(run);
        cells.push(csv_num(e.and_then(Evaluation::mean_length)));
        cells.push(csv_num(e.and_then(Evaluation::return_per_step)));
    }
    let p = probe(run);
    cells.push(csv_num(
        run.evaluations.last().and_then(|e| e.record.wall_s),
    ));
    cells.push(csv_num(
        p.last.as_ref().and_then(|l| l.record.probe.q_estimate),
    ));
    cells.push(csv_num(
        p.last.as_ref().and_then(|l| l.record.probe.mc_return),
    ));
    cells.push(csv_num(p.last.as_ref().and_then(|l| l.record.probe.q_bias)));
    cells.push(csv_num(
        p.last.as_ref().and_then(|l| l.record.probe.q_bias_relative),
    ));
    cells.push(csv_num(p.mean_q_bias));
    cells.push(csv_num(p.mean_q_bias_relative));
    cells.push(
        p.last
            .and_then(|l| l.record.probe.probe_states)
            .map_or_else(String::new, |n| n.to_string()),
    );
    cells.push(csv_field(&run.dir.display().to_string()));
    cells
}
