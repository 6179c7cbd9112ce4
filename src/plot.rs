//! `sqt plot DIR... -o curves.png`: evaluation return against env steps. Runs are grouped by
//! env and algorithm; each group gets its mean across runs as a line and the min-max spread
//! across runs as a band. Evaluations come from each run's `summary.json`, or, for a run still
//! going (or killed), from the `/evaluations` messages of its recordings.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;
use sqt_common::RunConfig;

use crate::cli::PlotArgs;
use crate::record::{read_topic, recording_paths, EVALUATION_TOPIC};
use crate::run_dir::CONFIG_FILE;

/// Fonts tried for the labels (plotters draws text with ab_glyph from a TTF file).
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/Library/Fonts/Arial.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// One run's evaluation curve: (env steps, mean return) in order.
fn run_curve(dir: &Path) -> Result<(String, Vec<(u64, f64)>)> {
    let config = RunConfig::from_toml_file(&dir.join(CONFIG_FILE))
        .with_context(|| format!("{} is not an sqt run directory", dir.display()))?;
    let label = format!("{} {}", config.algo, config.env);
    let summary = dir.join("summary.json");
    let mut points = vec![];
    if summary.exists() {
        let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary)?)
            .with_context(|| format!("{} is not JSON", summary.display()))?;
        for e in s["evaluations"].as_array().into_iter().flatten() {
            points.push(evaluation_point(e, &summary)?);
        }
    } else {
        for path in recording_paths(dir) {
            for e in read_topic(&path, EVALUATION_TOPIC)? {
                points.push(evaluation_point(&e, &path)?);
            }
        }
    }
    if points.is_empty() {
        bail!(
            "{} has no evaluations yet (no summary.json, nothing in run.mcap)",
            dir.display()
        );
    }
    Ok((label, points))
}

fn evaluation_point(e: &serde_json::Value, from: &Path) -> Result<(u64, f64)> {
    let bad = || {
        anyhow!(
            "an evaluation in {} lacks env_steps or mean",
            from.display()
        )
    };
    Ok((
        e["env_steps"].as_u64().ok_or_else(bad)?,
        e["mean"].as_f64().ok_or_else(bad)?,
    ))
}

/// (env steps, mean, min, max) across runs.
type Spread = (u64, f64, f64, f64);

/// Mean, min and max across runs at each env-step count any run evaluated at.
fn aggregate(curves: &[Vec<(u64, f64)>]) -> Vec<Spread> {
    let mut at: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for curve in curves {
        for &(step, ret) in curve {
            at.entry(step).or_default().push(ret);
        }
    }
    at.into_iter()
        .map(|(step, v)| {
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let min = v.iter().copied().fold(f64::INFINITY, f64::min);
            let max = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            (step, mean, min, max)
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

/// Runs `sqt plot`.
pub fn plot(args: &PlotArgs) -> Result<()> {
    if args.width < 200 || args.height < 150 {
        bail!("the plot must be at least 200 x 150 pixels");
    }
    let mut groups: BTreeMap<String, Vec<Vec<(u64, f64)>>> = BTreeMap::new();
    for dir in &args.runs {
        let (label, curve) = run_curve(dir)?;
        groups.entry(label).or_default().push(curve);
    }
    let series: Vec<(String, usize, Vec<Spread>)> = groups
        .into_iter()
        .map(|(label, curves)| (label, curves.len(), aggregate(&curves)))
        .collect();
    let x_max = series
        .iter()
        .flat_map(|(_, _, s)| s.iter().map(|p| p.0))
        .max()
        .unwrap_or(1)
        .max(1);
    let (y_min, y_max) = series
        .iter()
        .flat_map(|(_, _, s)| s.iter().flat_map(|p| [p.2, p.3]))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    let pad = ((y_max - y_min) * 0.05).max(1.0);
    let has_font = register_font();
    if !has_font {
        eprintln!(
            "warning: no TTF font found (tried {}); the plot has no labels",
            FONT_PATHS.join(", ")
        );
    }

    let (w, h) = (args.width, args.height);
    let mut pixels = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("drawing: {e}"))?;
        let mut builder = ChartBuilder::on(&root);
        builder.margin(20);
        if has_font {
            builder
                .caption("evaluation return", ("sans-serif", 24))
                .x_label_area_size(45)
                .y_label_area_size(70);
        }
        let mut chart = builder
            .build_cartesian_2d(0f64..x_max as f64, (y_min - pad)..(y_max + pad))
            .map_err(|e| anyhow!("drawing: {e}"))?;
        let mut mesh = chart.configure_mesh();
        if has_font {
            mesh.x_desc("env steps")
                .y_desc("return (mean of eval episodes)");
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|e| anyhow!("drawing: {e}"))?;
        for (i, (label, runs, points)) in series.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let mut band: Vec<(f64, f64)> = points.iter().map(|p| (p.0 as f64, p.3)).collect();
            band.extend(points.iter().rev().map(|p| (p.0 as f64, p.2)));
            chart
                .draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled())))
                .map_err(|e| anyhow!("drawing: {e}"))?;
            let line = chart
                .draw_series(LineSeries::new(
                    points.iter().map(|p| (p.0 as f64, p.1)),
                    color.stroke_width(2),
                ))
                .map_err(|e| anyhow!("drawing: {e}"))?;
            if has_font {
                let text = format!("{label} ({runs} run{})", if *runs == 1 { "" } else { "s" });
                line.label(text).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            }
        }
        if has_font {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| anyhow!("drawing: {e}"))?;
        }
        root.present().map_err(|e| anyhow!("drawing: {e}"))?;
    }
    write_png(&args.output, w, h, &pixels)?;
    println!(
        "wrote {} ({} x {}): {}",
        args.output.display(),
        w,
        h,
        series
            .iter()
            .map(|(label, runs, _)| format!(
                "{label} ({runs} run{})",
                if *runs == 1 { "" } else { "s" }
            ))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

fn write_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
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
    fn aggregate_takes_mean_and_spread_at_each_step() {
        let a = vec![(0, -10.0), (100, -4.0)];
        let b = vec![(0, -20.0), (100, -2.0), (200, 5.0)];
        assert_eq!(
            aggregate(&[a, b]),
            [
                (0, -15.0, -20.0, -10.0),
                (100, -3.0, -4.0, -2.0),
                (200, 5.0, 5.0, 5.0)
            ]
        );
    }
}
