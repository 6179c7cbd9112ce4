//! `sqt plot DIR... -o curves.png`: the learning curves of [`crate::plot`] as a PNG. A DIR is a
//! run directory or a folder searched recursively for them; `--metric q_bias` plots the
//! overestimation probe's Q bias, `--metric length` the mean evaluation episode length.

use anyhow::{bail, Result};

use crate::cli::PlotArgs;
use crate::plot::{check_output_format, describe, draw, panels, read_curves, write_png, MAX_SIDE};

/// Runs `sqt plot`.
///
/// # Errors
/// Too small or too large an image; an output file not named `.png`; a DIR that does not exist or holds no run; a run with a bad config or
/// summary; no run with anything to plot; drawing or writing the PNG.
pub fn plot(args: &PlotArgs) -> Result<()> {
    if args.width < 200 || args.height < 150 {
        bail!("the plot must be at least 200 x 150 pixels");
    }
    if args.width > MAX_SIDE || args.height > MAX_SIDE {
        bail!(
            "the plot must be at most {MAX_SIDE} x {MAX_SIDE} pixels (--width {} --height {} asked for {:.1} GB of pixels)",
            args.width,
            args.height,
            f64::from(args.width) * f64::from(args.height) * 3.0 / 1e9
        );
    }
    check_output_format(&args.output)?;
    let runs = read_curves(&args.runs, args.metric)?;
    let (cells, panels) = panels(runs);
    let (w, h) = (args.width, args.height);
    let pixels = draw(w, h, &cells, &panels, args.metric)?;
    write_png(&args.output, w, h, &pixels)?;
    println!(
        "wrote {} ({} x {}): {}",
        args.output.display(),
        w,
        h,
        describe(&panels)
    );
    Ok(())
}
