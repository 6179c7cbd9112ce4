//! Learning curves as `sqt plot` draws them: one panel per env in a grid, one curve per cell in
//! each panel (the cells of `sqt table`: algo plus the config fields that differ between runs of
//! the same env and algo). Each curve is the mean across the cell's runs at each evaluation step,
//! with a 95 % bootstrap band of that mean (runs resampled with replacement, [`crate::stats`]); the
//! legend gives the number of runs. The Q-bias metric skips evaluations without the overestimation
//! probe, the length metric those without episode lengths.
//!
//! Evaluations come from each run's `summary.json`, or, for a run still going (or killed),
//! from the `/evaluations` messages of its recordings. Evaluation steps are the nominal ones
//! ([`table::nominal_step`]), so free-running runs line up.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;
use sqt_common::RunConfig;

use crate::cli::Metric;
use crate::record::{read_topic, recording_paths, EVALUATION_TOPIC};
use crate::run_dir::SUMMARY_FILE;
use crate::stats;
use crate::summary::{EvaluationSummary, RunSummary};
use crate::table::{self, Evaluation};

/// Fonts tried for the labels (plotters draws text with ab_glyph from a TTF file).
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/Library/Fonts/Arial.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Bootstrap resamples of each band point, and their seed.
const BAND_RESAMPLES: usize = 1000;
const BAND_SEED: u64 = 0;

/// One run's evaluations, from its summary or, while it runs, its recordings.
fn run_evaluations(dir: &Path, config: &RunConfig) -> Result<Vec<Evaluation>> {
    let summary = dir.join(SUMMARY_FILE);
    let mut evaluations = vec![];
    if summary.exists() {
        for e in RunSummary::read(&summary)?.evaluations {
            evaluations.push(Evaluation::new(e, config.eval_every));
        }
    } else {
        for path in recording_paths(dir) {
            for (i, e) in read_topic(&path, EVALUATION_TOPIC)?
                .messages
                .into_iter()
                .enumerate()
            {
                let e: EvaluationSummary = serde_json::from_value(e).with_context(|| {
                    format!("{}: /evaluations message {i} does not read", path.display())
                })?;
                evaluations.push(Evaluation::new(e, config.eval_every));
            }
        }
    }
    evaluations.sort_by_key(|e| e.record.env_steps);
    Ok(evaluations)
}

/// One run's curve: (nominal step, value) in step order.
pub(crate) type Curve = Vec<(u64, f64)>;

/// (step, mean, band low, band high) across runs.
type Point = (u64, f64, f64, f64);

/// At each step any run has a value at: the mean across runs and the 95 % bootstrap interval
/// of that mean. A run with two values at one step counts its last.
fn aggregate(curves: &[Curve]) -> Vec<Point> {
    let mut at: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for curve in curves {
        let mut last: BTreeMap<u64, f64> = BTreeMap::new();
        for &(step, v) in curve {
            last.insert(step, v);
        }
        for (step, v) in last {
            at.entry(step).or_default().push(v);
        }
    }
    at.into_iter()
        .map(|(step, v)| {
            let ci = stats::bootstrap_ci(&[&v], BAND_RESAMPLES, BAND_SEED, |s| stats::mean(&s[0]));
            (step, stats::mean(&v), ci.lo, ci.hi)
        })
        .collect()
}

fn register_font() -> bool {
    for path in FONT_PATHS {
        if let Ok(bytes) = std::fs::read(path) {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return true;
            }
        }
    }
    false
}

/// One curve: a cell on one env.
pub(crate) struct Series {
    cell: String,
    runs: usize,
    points: Vec<Point>,
}

/// Each panel's curves, as `sqt plot` lists them: "cell env (N runs)".
pub(crate) fn describe(panels: &[(String, Vec<Series>)]) -> String {
    panels
        .iter()
        .flat_map(|(env, series)| {
            series.iter().map(move |s| {
                format!(
                    "{} {env} ({} run{})",
                    s.cell,
                    s.runs,
                    if s.runs == 1 { "" } else { "s" }
                )
            })
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn legend(cell: &str, runs: usize) -> String {
    format!("{cell} ({runs} run{})", if runs == 1 { "" } else { "s" })
}

/// The longest side of a plot in pixels: the image is drawn in memory, 3 bytes a pixel (300
/// MB at the bound), and plotters indexes out of bounds on far larger ones.
pub(crate) const MAX_SIDE: u32 = 10_000;

/// The image formats `sqt plot` writes, by file extension: PNG only (the pixels go to the `png`
/// crate; plotters is built without its image encoders).
const OUTPUT_EXTENSIONS: &[&str] = &["png"];

/// Refuses an output file whose extension names a format the plot is not written in: `-o
/// out.jpg` wrote PNG bytes under a JPEG name, which image viewers and LaTeX then reject.
pub(crate) fn check_output_format(output: &Path) -> Result<()> {
    let extension = output
        .extension()
        .map(|e| e.to_string_lossy().to_lowercase());
    match extension {
        Some(e) if OUTPUT_EXTENSIONS.contains(&e.as_str()) => Ok(()),
        _ => bail!(
            "-o {}: sqt plot writes only {} images; give a file name ending in {}",
            output.display(),
            OUTPUT_EXTENSIONS.join(", ").to_uppercase(),
            OUTPUT_EXTENSIONS
                .iter()
                .map(|e| format!(".{e}"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// Each run under `paths` with its config and its curve of `metric`; runs with nothing to plot
/// are left out and named, and none at all is an error.
pub(crate) fn read_curves(paths: &[PathBuf], metric: Metric) -> Result<Vec<(RunConfig, Curve)>> {
    let mut runs = vec![];
    let mut empty = vec![];
    for dir in table::find_run_dirs(paths)? {
        let config = table::read_config(&dir)?;
        let curve: Curve = run_evaluations(&dir, &config)?
            .iter()
            .filter_map(|e| match metric {
                Metric::Return => Some((e.at, e.mean())),
                Metric::QBias => e.record.probe.q_bias.map(|q| (e.at, q)),
                Metric::Length => e.mean_length().map(|l| (e.at, l)),
            })
            .collect();
        if curve.is_empty() {
            empty.push(dir);
        } else {
            runs.push((config, curve));
        }
    }
    let what = match metric {
        Metric::Return => "no evaluations yet",
        Metric::QBias => "no evaluation with a q_bias (the overestimation probe)",
        Metric::Length => "no evaluation with episode lengths (runs made before sqt recorded them)",
    };
    if runs.is_empty() {
        bail!(
            "nothing to plot: {} {} {what} (no summary.json, nothing in run.mcap)",
            table::list_paths(&empty),
            if empty.len() == 1 { "has" } else { "have" },
        );
    }
    if !empty.is_empty() {
        eprintln!(
            "left out {} run{} with {what}: {}",
            empty.len(),
            if empty.len() == 1 { "" } else { "s" },
            table::list_paths(&empty)
        );
    }
    Ok(runs)
}

/// The cells' labels (one colour each, the same on every panel) and one panel per env with
/// each cell's aggregated curve.
pub(crate) fn panels(runs: Vec<(RunConfig, Curve)>) -> (Vec<String>, Vec<(String, Vec<Series>)>) {
    let configs: Vec<&RunConfig> = runs.iter().map(|r| &r.0).collect();
    let (labels, notes) = table::label_cells(&configs);
    for note in notes {
        eprintln!("{note}");
    }
    // env -> cell -> curves.
    let mut by_env: BTreeMap<String, BTreeMap<String, Vec<Curve>>> = BTreeMap::new();
    for ((config, curve), label) in runs.into_iter().zip(&labels) {
        by_env
            .entry(config.env)
            .or_default()
            .entry(label.clone())
            .or_default()
            .push(curve);
    }
    let cells: Vec<String> = labels
        .iter()
        .cloned()
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let panels = by_env
        .into_iter()
        .map(|(env, by_cell)| {
            let series = by_cell
                .into_iter()
                .map(|(cell, curves)| Series {
                    cell,
                    runs: curves.len(),
                    points: aggregate(&curves),
                })
                .collect();
            (env, series)
        })
        .collect();
    (cells, panels)
}

/// The RGB pixels of a `w` x `h` plot: the panels in a grid, the legend below them.
pub(crate) fn draw(
    w: u32,
    h: u32,
    cells: &[String],
    panels: &[(String, Vec<Series>)],
    metric: Metric,
) -> Result<Vec<u8>> {
    let has_font = register_font();
    if !has_font {
        eprintln!(
            "warning: no TTF font found (tried {}); the plot has no labels",
            FONT_PATHS.join(", ")
        );
    }
    let mut pixels = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("drawing: {e}"))?;
        let legend_rows = cells.len().div_ceil(legend_columns(w)) as u32;
        let legend_height = if has_font {
            (LEGEND_ROW * legend_rows + 6).min(h / 3)
        } else {
            0
        };
        let (charts, legend_area) = root.split_vertically(h - legend_height);
        if has_font {
            draw_legend(&legend_area, cells, panels)?;
        }
        let cols = (panels.len() as f64).sqrt().ceil() as usize;
        let rows = panels.len().div_ceil(cols);
        let areas = charts.split_evenly((rows, cols));
        for ((env, series), area) in panels.iter().zip(&areas) {
            draw_panel(area, env, series, cells, metric, has_font)?;
        }
        root.present().map_err(|e| anyhow!("drawing: {e}"))?;
    }
    Ok(pixels)
}

/// An x tick: `250`, `1.5k`, `20k`, `1.25M`, with as many decimals (up to 3) as it has, so
/// ticks closer than the unit never read alike ("1k 1k 1k" for 1,000, 1,250 and 1,500).
fn steps_label(x: &f64) -> String {
    let x = *x;
    let (value, unit) = if x.abs() >= 1e6 {
        (x / 1e6, "M")
    } else if x.abs() >= 1e3 {
        (x / 1e3, "k")
    } else {
        (x, "")
    };
    let text = format!("{value:.3}");
    let text = text.trim_end_matches('0').trim_end_matches('.');
    format!("{text}{unit}")
}

/// Height in pixels of one row of the legend strip under the panels.
const LEGEND_ROW: u32 = 22;

/// The legend, once for the whole figure under its panels (a cell has one colour on every
/// panel; inside a panel the legend covered curves and was cut at its edge): each cell with
/// its colour and its runs per panel.
fn draw_legend(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    cells: &[String],
    panels: &[(String, Vec<Series>)],
) -> Result<()> {
    let (width, _) = area.dim_in_pixel();
    let per_row = legend_columns(width);
    let column = i32::try_from(width / per_row as u32).unwrap_or(i32::MAX);
    for (i, cell) in cells.iter().enumerate() {
        let counts: BTreeSet<usize> = panels
            .iter()
            .flat_map(|(_, series)| series.iter().filter(|s| s.cell == *cell).map(|s| s.runs))
            .collect();
        let (lo, hi) = (
            counts.first().copied().unwrap_or(0),
            counts.last().copied().unwrap_or(0),
        );
        let runs = if lo == hi {
            legend(cell, lo)
        } else {
            format!("{cell} ({lo}–{hi} runs per env)")
        };
        let x = 12 + column * (i % per_row) as i32;
        let y = (LEGEND_ROW * (i / per_row) as u32 + LEGEND_ROW / 2) as i32;
        let color = Palette99::pick(i).to_rgba();
        area.draw(&PathElement::new(
            vec![(x, y), (x + 24, y)],
            color.stroke_width(3),
        ))
        .map_err(|e| anyhow!("drawing: {e}"))?;
        area.draw(&Text::new(
            runs,
            (x + 30, y - 8),
            ("sans-serif", 14).into_font(),
        ))
        .map_err(|e| anyhow!("drawing: {e}"))?;
    }
    Ok(())
}

/// Cells per legend row at `width` pixels (about 260 pixels each).
fn legend_columns(width: u32) -> usize {
    (width / 260).max(1) as usize
}

fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    env: &str,
    series: &[Series],
    cells: &[String],
    metric: Metric,
    has_font: bool,
) -> Result<()> {
    let x_max = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .max()
        .unwrap_or(1)
        .max(1);
    let (y_min, y_max) = series
        .iter()
        .flat_map(|s| s.points.iter().flat_map(|p| [p.1, p.2, p.3]))
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    let pad = ((y_max - y_min) * 0.05).max(1.0);
    let mut builder = ChartBuilder::on(area);
    builder.margin(12);
    if has_font {
        let title = match metric {
            Metric::Return => format!("{env}: evaluation return"),
            Metric::QBias => format!("{env}: Q bias (estimate − MC return)"),
            Metric::Length => format!("{env}: evaluation episode length"),
        };
        builder
            .caption(title, ("sans-serif", 20))
            .x_label_area_size(35)
            .y_label_area_size(60);
    }
    let mut chart = builder
        .build_cartesian_2d(0f64..x_max as f64, (y_min - pad)..(y_max + pad))
        .map_err(|e| anyhow!("drawing: {e}"))?;
    let mut mesh = chart.configure_mesh();
    if has_font {
        mesh.x_desc("env steps")
            .x_label_formatter(&steps_label)
            .y_desc(match metric {
                Metric::Return => "return (mean of eval episodes)",
                Metric::QBias => "Q bias",
                Metric::Length => "env steps per episode (mean of eval episodes)",
            });
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(|e| anyhow!("drawing: {e}"))?;
    for s in series {
        let index = cells.iter().position(|c| *c == s.cell).unwrap_or(0);
        let color = Palette99::pick(index).to_rgba();
        let mut band: Vec<(f64, f64)> = s.points.iter().map(|p| (p.0 as f64, p.3)).collect();
        band.extend(s.points.iter().rev().map(|p| (p.0 as f64, p.2)));
        chart
            .draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled())))
            .map_err(|e| anyhow!("drawing: {e}"))?;
        chart
            .draw_series(LineSeries::new(
                s.points.iter().map(|p| (p.0 as f64, p.1)),
                color.stroke_width(2),
            ))
            .map_err(|e| anyhow!("drawing: {e}"))?;
    }
    Ok(())
}

pub(crate) fn write_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<()> {
    let file =
        std::fs::File::create(path).map_err(|e| anyhow!("creating {}: {e}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aggregate_takes_mean_and_bootstrap_band_at_each_step() {
        let a = vec![(0, -10.0), (100, -4.0)];
        let b = vec![(0, -20.0), (100, -2.0), (200, 5.0)];
        let points = aggregate(&[a, b]);
        assert_eq!(
            points.iter().map(|p| (p.0, p.1)).collect::<Vec<_>>(),
            [(0, -15.0), (100, -3.0), (200, 5.0)]
        );
        // Two runs: every resampled mean is −20, −15 or −10, and with 1,000 resamples both
        // ends occur, so the 95 % band is the whole range.
        assert_eq!((points[0].2, points[0].3), (-20.0, -10.0));
        // One run: no spread.
        assert_eq!((points[2].2, points[2].3), (5.0, 5.0));
    }

    #[test]
    fn a_run_with_two_values_at_one_step_counts_its_last() {
        let a = vec![(0, 1.0), (0, 3.0)];
        assert_eq!(aggregate(&[a]), [(0, 3.0, 3.0, 3.0)]);
    }

    #[test]
    fn close_ticks_never_read_alike() {
        let labels: Vec<String> = [0.0, 250.0, 1000.0, 1250.0, 1500.0, 20_000.0, 1_250_000.0]
            .iter()
            .map(steps_label)
            .collect();
        assert_eq!(labels, ["0", "250", "1k", "1.25k", "1.5k", "20k", "1.25M"]);
    }

    #[test]
    fn the_legend_strip_fits_every_cell_under_the_panels() {
        assert_eq!(legend_columns(1024), 3);
        assert_eq!(legend_columns(200), 1);
    }
}
