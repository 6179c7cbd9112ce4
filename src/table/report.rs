//! The table's content: per-cell statistics, IQM rows, probabilities of improvement.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use serde::Serialize;

use crate::cli::Metric;
use crate::stats;

use super::measures::{first_reaching, measures, probe, probe_at, Measure, Probe};
use super::references::TaskReference;
use super::runs::{Evaluation, Found, Run};

/// Mean ± sample std over `n` values (NaN where undefined; JSON null).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Stat {
    /// Values.
    pub n: usize,
    /// Their mean.
    pub mean: f64,
    /// Their sample std (n − 1).
    pub std: f64,
}

impl Stat {
    pub(super) fn of(values: &[f64]) -> Stat {
        Stat {
            n: values.len(),
            mean: stats::mean(values),
            std: stats::sample_std(values),
        }
    }
}

/// One measure of one cell.
#[derive(Clone, Debug, Serialize)]
pub(super) struct MeasureStat {
    pub(super) measure: String,
    #[serde(flatten)]
    pub(super) stat: Stat,
}

/// `--target-return` of one cell.
#[derive(Clone, Debug, Serialize)]
pub(super) struct TargetStat {
    pub(super) reached: usize,
    pub(super) runs: usize,
    pub(super) median_env_steps: f64,
    pub(super) median_wall_s: f64,
    pub(super) runs_with_wall_s: usize,
}

/// `--metric q_bias` of one cell.
#[derive(Clone, Debug, Serialize)]
pub(super) struct QBiasStat {
    pub(super) runs_with_probe: usize,
    pub(super) final_q_bias: Stat,
    pub(super) final_q_bias_relative: Stat,
    pub(super) mean_q_bias: Stat,
    pub(super) mean_q_bias_relative: Stat,
    pub(super) at: Vec<QBiasAt>,
}

#[derive(Clone, Debug, Serialize)]
pub(super) struct QBiasAt {
    pub(super) env_steps: u64,
    pub(super) q_bias: Stat,
    pub(super) q_bias_relative: Stat,
}

/// Episode lengths of one cell: of its runs that recorded them, the mean episode length of
/// the best and of the final evaluation, and their return per env step.
#[derive(Clone, Debug, Serialize)]
pub(super) struct LengthStat {
    pub(super) runs_with_lengths: usize,
    pub(super) best_length: Stat,
    pub(super) best_return_per_step: Stat,
    pub(super) final_length: Stat,
    pub(super) final_return_per_step: Stat,
}

#[derive(Clone, Debug, Serialize)]
pub(super) struct CellReport {
    pub(super) env: String,
    pub(super) cell: String,
    pub(super) runs: usize,
    pub(super) seeds: Vec<u64>,
    pub(super) measures: Vec<MeasureStat>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) target: Option<TargetStat>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) q_bias: Option<QBiasStat>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) lengths: Option<LengthStat>,
}

#[derive(Clone, Debug, Serialize)]
pub(super) struct IqmValue {
    pub(super) measure: String,
    pub(super) runs: usize,
    pub(super) iqm: f64,
    pub(super) ci_low: f64,
    pub(super) ci_high: f64,
}

#[derive(Clone, Debug, Serialize)]
pub(super) struct IqmRow {
    pub(super) cell: String,
    pub(super) envs: Vec<String>,
    pub(super) values: Vec<IqmValue>,
}

#[derive(Clone, Debug, Serialize)]
pub(super) struct PairValue {
    pub(super) measure: String,
    pub(super) envs: usize,
    pub(super) p: f64,
    pub(super) ci_low: f64,
    pub(super) ci_high: f64,
    pub(super) per_env: BTreeMap<String, f64>,
}

#[derive(Clone, Debug, Serialize)]
pub(super) struct PairRow {
    pub(super) a: String,
    pub(super) b: String,
    pub(super) values: Vec<PairValue>,
}

#[derive(Clone, Debug, Serialize)]
pub(crate) struct Report {
    pub(super) runs: usize,
    pub(super) left_out: Vec<PathBuf>,
    pub(super) notes: Vec<String>,
    pub(super) metric: &'static str,
    pub(super) measures: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) target_return: Option<f64>,
    pub(super) cells: Vec<CellReport>,
    pub(super) resamples: usize,
    pub(super) bootstrap_seed: u64,
    pub(super) normalisation: Vec<TaskReference>,
    pub(super) not_normalised: Vec<String>,
    pub(super) iqm: Vec<IqmRow>,
    pub(super) probability_of_improvement: Vec<PairRow>,
}

/// The bootstrap's settings.
#[derive(Clone, Copy, Debug)]
pub(super) struct Bootstrap {
    pub(super) resamples: usize,
    pub(super) seed: u64,
}

impl Bootstrap {
    /// The 95 % interval of `statistic` over `strata`; NaN ends without data.
    pub(super) fn ci<F: FnMut(&[Vec<f64>]) -> f64>(
        self,
        strata: &[Vec<f64>],
        statistic: F,
    ) -> stats::Interval {
        if strata.iter().all(Vec::is_empty) {
            return stats::Interval {
                lo: f64::NAN,
                hi: f64::NAN,
            };
        }
        let refs: Vec<&[f64]> = strata.iter().map(Vec::as_slice).collect();
        stats::bootstrap_ci(&refs, self.resamples, self.seed, statistic)
    }
}

/// The measure `m` of every run of cell `label` on `env`.
pub(super) fn scores(runs: &[Run], label: &str, env: &str, m: Measure) -> Vec<f64> {
    runs.iter()
        .filter(|r| r.cell == label && r.config.env == env)
        .filter_map(|r| m.of(r))
        .collect()
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn build_report(
    found: &Found,
    mut notes: Vec<String>,
    budgets: &[u64],
    target: Option<f64>,
    metric: Metric,
    references: &[TaskReference],
    resamples: usize,
    seed: u64,
) -> Report {
    let measures = measures(budgets);
    let boot = Bootstrap { resamples, seed };
    let cell_reports = cell_reports(found, &measures, budgets, target, metric, &mut notes);
    let (normalisation, not_normalised) = normalisation(found, references);
    let (iqm, pairs) = if metric == Metric::Return {
        (
            iqm_rows(&found.runs, &normalisation, &measures, boot),
            pair_rows(&found.runs, &measures, boot),
        )
    } else {
        (vec![], vec![])
    };
    Report {
        runs: found.runs.len(),
        left_out: found.unfinished.clone(),
        notes,
        metric: match metric {
            Metric::Return => "return",
            Metric::QBias => "q_bias",
            Metric::Length => "length",
        },
        measures: measures.iter().map(|m| m.key()).collect(),
        target_return: target,
        cells: cell_reports,
        resamples,
        bootstrap_seed: seed,
        normalisation,
        not_normalised,
        iqm,
        probability_of_improvement: pairs,
    }
}

/// Each (env, cell)'s statistics over its runs; a warning in `notes` for two runs of a cell
/// with the same seed.
fn cell_reports(
    found: &Found,
    measures: &[Measure],
    budgets: &[u64],
    target: Option<f64>,
    metric: Metric,
    notes: &mut Vec<String>,
) -> Vec<CellReport> {
    // (env, cell) -> runs.
    let mut cells: BTreeMap<(String, String), Vec<&Run>> = BTreeMap::new();
    for run in &found.runs {
        cells
            .entry((run.config.env.clone(), run.cell.clone()))
            .or_default()
            .push(run);
    }
    cells
        .iter()
        .map(|((env, cell), runs)| {
            let mut seeds: Vec<u64> = runs.iter().map(|r| r.config.seed).collect();
            seeds.sort_unstable();
            if seeds.windows(2).any(|w| w[0] == w[1]) {
                notes.push(format!(
                    "warning: two runs of {env} {cell} have the same seed (seeds {seeds:?})"
                ));
            }
            CellReport {
                env: env.clone(),
                cell: cell.clone(),
                runs: runs.len(),
                seeds,
                measures: measures
                    .iter()
                    .map(|m| MeasureStat {
                        measure: m.key(),
                        stat: Stat::of(&runs.iter().filter_map(|r| m.of(r)).collect::<Vec<_>>()),
                    })
                    .collect(),
                target: target.map(|t| target_stat(runs, t)),
                q_bias: (metric == Metric::QBias).then(|| q_bias_stat(runs, budgets)),
                lengths: (metric != Metric::QBias).then(|| length_stat(runs)),
            }
        })
        .collect()
}

/// The references of the envs found, and the envs without one (their scores are not
/// normalised).
fn normalisation(found: &Found, references: &[TaskReference]) -> (Vec<TaskReference>, Vec<String>) {
    let envs: BTreeSet<&str> = found.runs.iter().map(|r| r.config.env.as_str()).collect();
    let normalisation: Vec<TaskReference> = references
        .iter()
        .filter(|r| envs.contains(r.env.as_str()))
        .cloned()
        .collect();
    let not_normalised: Vec<String> = envs
        .iter()
        .filter(|e| !references.iter().any(|r| r.env == **e))
        .map(|e| e.to_string())
        .collect();
    (normalisation, not_normalised)
}

/// Per cell label: the IQM of its runs' normalised scores pooled over the envs that have
/// references, with a stratified-bootstrap CI (one stratum per env).
pub(super) fn iqm_rows(
    runs: &[Run],
    normalisation: &[TaskReference],
    measures: &[Measure],
    boot: Bootstrap,
) -> Vec<IqmRow> {
    let labels: BTreeSet<&str> = runs.iter().map(|r| r.cell.as_str()).collect();
    let mut rows = vec![];
    for label in labels {
        let envs: Vec<&TaskReference> = normalisation
            .iter()
            .filter(|r| {
                runs.iter()
                    .any(|x| x.cell == label && x.config.env == r.env)
            })
            .collect();
        if envs.is_empty() {
            continue;
        }
        let values = measures
            .iter()
            .map(|&m| {
                // One stratum per env: (score − random) / (reference − random).
                let strata: Vec<Vec<f64>> = envs
                    .iter()
                    .map(|r| {
                        scores(runs, label, &r.env, m)
                            .into_iter()
                            .map(|s| (s - r.random) / (r.reference - r.random))
                            .collect()
                    })
                    .collect();
                let all = strata.concat();
                let ci = boot.ci(&strata, |s| stats::iqm(&s.concat()));
                IqmValue {
                    measure: m.key(),
                    runs: all.len(),
                    iqm: stats::iqm(&all),
                    ci_low: ci.lo,
                    ci_high: ci.hi,
                }
            })
            .collect();
        rows.push(IqmRow {
            cell: label.to_owned(),
            envs: envs.iter().map(|r| r.env.clone()).collect(),
            values,
        });
    }
    rows
}

/// P(A > B) of one pair for each measure: the mean over shared envs of the per-env
/// Mann-Whitney statistic, with a stratified-bootstrap CI (A's and B's runs of each env are
/// strata of their own).
pub(super) fn pair_values(
    runs: &[Run],
    a: &str,
    b: &str,
    measures: &[Measure],
    boot: Bootstrap,
) -> Vec<PairValue> {
    let envs: BTreeSet<&str> = runs.iter().map(|r| r.config.env.as_str()).collect();
    measures
        .iter()
        .map(|&m| {
            let mut per_env = BTreeMap::new();
            // [A on env 1, B on env 1, A on env 2, ...]
            let mut strata = vec![];
            for env in &envs {
                let (x, y) = (scores(runs, a, env, m), scores(runs, b, env, m));
                if !x.is_empty() && !y.is_empty() {
                    per_env.insert(env.to_string(), stats::prob_improvement(&x, &y));
                    strata.push(x);
                    strata.push(y);
                }
            }
            let ci = boot.ci(&strata, |s| {
                let per: Vec<f64> = s
                    .chunks(2)
                    .map(|p| stats::prob_improvement(&p[0], &p[1]))
                    .collect();
                stats::mean(&per)
            });
            PairValue {
                measure: m.key(),
                envs: per_env.len(),
                p: stats::mean(&per_env.values().copied().collect::<Vec<_>>()),
                ci_low: ci.lo,
                ci_high: ci.hi,
                per_env,
            }
        })
        .collect()
}

/// Every pair of cell labels that share an env, once, the better by the first measure as A.
pub(super) fn pair_rows(runs: &[Run], measures: &[Measure], boot: Bootstrap) -> Vec<PairRow> {
    let labels: Vec<&str> = runs
        .iter()
        .map(|r| r.cell.as_str())
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let mut rows = vec![];
    for (i, &first) in labels.iter().enumerate() {
        for &second in &labels[i + 1..] {
            let (mut a, mut b) = (first, second);
            let mut values = pair_values(runs, a, b, measures, boot);
            if values[0].p < 0.5 {
                (a, b) = (b, a);
                values = pair_values(runs, a, b, measures, boot);
            }
            if values.iter().any(|v| v.envs > 0) {
                rows.push(PairRow {
                    a: a.to_owned(),
                    b: b.to_owned(),
                    values,
                });
            }
        }
    }
    rows
}

pub(super) fn target_stat(runs: &[&Run], target: f64) -> TargetStat {
    let hits: Vec<&Evaluation> = runs
        .iter()
        .filter_map(|r| first_reaching(r, target))
        .collect();
    let steps: Vec<f64> = hits.iter().map(|e| e.record.env_steps as f64).collect();
    let walls: Vec<f64> = hits.iter().filter_map(|e| e.record.wall_s).collect();
    TargetStat {
        reached: hits.len(),
        runs: runs.len(),
        median_env_steps: stats::median(&steps),
        median_wall_s: stats::median(&walls),
        runs_with_wall_s: walls.len(),
    }
}

pub(super) fn q_bias_stat(runs: &[&Run], budgets: &[u64]) -> QBiasStat {
    let probes: Vec<Probe> = runs.iter().map(|r| probe(r)).collect();
    let collect = |f: &dyn Fn(&Probe) -> Option<f64>| -> Stat {
        Stat::of(&probes.iter().filter_map(f).collect::<Vec<_>>())
    };
    QBiasStat {
        runs_with_probe: probes.iter().filter(|p| p.last.is_some()).count(),
        final_q_bias: collect(&|p| p.last.as_ref().and_then(|l| l.record.probe.q_bias)),
        final_q_bias_relative: collect(&|p| {
            p.last.as_ref().and_then(|l| l.record.probe.q_bias_relative)
        }),
        mean_q_bias: collect(&|p| p.mean_q_bias),
        mean_q_bias_relative: collect(&|p| p.mean_q_bias_relative),
        at: budgets
            .iter()
            .map(|&b| {
                let at: Vec<(f64, Option<f64>)> =
                    runs.iter().filter_map(|r| probe_at(r, b)).collect();
                QBiasAt {
                    env_steps: b,
                    q_bias: Stat::of(&at.iter().map(|a| a.0).collect::<Vec<_>>()),
                    q_bias_relative: Stat::of(&at.iter().filter_map(|a| a.1).collect::<Vec<_>>()),
                }
            })
            .collect(),
    }
}

/// Episode lengths of a cell's runs that recorded them ([`LengthStat`]).
pub(super) fn length_stat(runs: &[&Run]) -> LengthStat {
    let with: Vec<&Run> = runs.iter().copied().filter(|r| r.has_lengths()).collect();
    let of = |m: Measure, f: fn(&Evaluation) -> Option<f64>| {
        Stat::of(
            &with
                .iter()
                .filter_map(|r| m.evaluation(r).and_then(f))
                .collect::<Vec<_>>(),
        )
    };
    LengthStat {
        runs_with_lengths: with.len(),
        best_length: of(Measure::Best, Evaluation::mean_length),
        best_return_per_step: of(Measure::Best, Evaluation::return_per_step),
        final_length: of(Measure::Final, Evaluation::mean_length),
        final_return_per_step: of(Measure::Final, Evaluation::return_per_step),
    }
}
