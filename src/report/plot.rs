//! PNG line plots with 95 % interval bars (plotters, bitmap backend, embedded DejaVu Sans).

use std::path::Path;
use std::sync::Once;

use anyhow::{anyhow, Result};
use plotters::prelude::*;

use super::stats::Estimate;

static FONT: Once = Once::new();

pub(crate) fn register_font() {
    FONT.call_once(|| {
        // The embedded font means plots never depend on the machine's font set-up.
        let bytes: &'static [u8] = include_bytes!("../../assets/DejaVuSans.ttf");
        if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_err() {
            tracing::warn!("could not register the embedded font; plot text may be missing");
        }
    });
}

pub(crate) struct Series {
    pub label: String,
    pub points: Vec<(f64, Estimate)>,
}

/// A dashed horizontal reference line, in the legend when it has a label.
pub(crate) struct RefLine {
    pub label: Option<String>,
    pub y: f64,
}

/// Draws one line per series (mean, with the interval as error bars) and a dashed zero line,
/// written to a temporary file and renamed into place.
pub(crate) fn line_plot_png(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<()> {
    let zero = RefLine {
        label: None,
        y: 0.0,
    };
    line_plot_png_with_refs(path, title, x_label, y_label, series, &[zero])
}

/// [`line_plot_png`] with other reference lines than zero (an upper bound, chance).
pub(crate) fn line_plot_png_with_refs(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    refs: &[RefLine],
) -> Result<()> {
    register_font();
    let all: Vec<&(f64, Estimate)> = series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|(_, e)| e.mean.is_finite())
        .collect();
    if all.is_empty() {
        return Err(anyhow!("{}: nothing to plot", path.display()));
    }
    let (mut x0, mut x1) = all.iter().fold((f64::MAX, f64::MIN), |(a, b), (x, _)| {
        (a.min(*x), b.max(*x))
    });
    // the y range covers every point, interval and reference line (NaN bounds are skipped)
    let (mut y0, mut y1) = all
        .iter()
        .flat_map(|(_, e)| [e.lo, e.mean, e.hi])
        .chain(refs.iter().map(|r| r.y))
        .filter(|v| v.is_finite())
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    if x1 <= x0 {
        (x0, x1) = (x0 - 1.0, x1 + 1.0);
    }
    let pad = ((y1 - y0) * 0.1).max(1e-4);
    (y0, y1) = (y0 - pad, y1 + pad);
    let xpad = (x1 - x0) * 0.05;
    let tmp = crate::util::temp_path(path).with_extension("png");
    {
        let root = BitMapBackend::new(&tmp, (900, 560)).into_drawing_area();
        let err = |e: &dyn std::fmt::Display| anyhow!("{}: cannot draw ({e})", path.display());
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(70)
            .build_cartesian_2d((x0 - xpad)..(x1 + xpad), y0..y1)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(|e| err(&e))?;
        for (i, r) in refs.iter().enumerate() {
            // grey for the first line, darker greys after it, so two lines stay apart
            let style = BLACK.mix(0.5 - 0.15 * (i as f64).min(2.0)).stroke_width(1);
            let drawn = chart
                .draw_series(DashedLineSeries::new(
                    vec![(x0 - xpad, r.y), (x1 + xpad, r.y)],
                    6,
                    4,
                    style,
                ))
                .map_err(|e| err(&e))?;
            if let Some(l) = &r.label {
                drawn
                    .label(l.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
            }
        }
        for (i, s) in series.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let pts: Vec<(f64, f64)> = s.points.iter().map(|(x, e)| (*x, e.mean)).collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|e| err(&e))?
                .label(s.label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 4, color.filled())))
                .map_err(|e| err(&e))?;
            chart
                .draw_series(s.points.iter().map(|(x, e)| {
                    ErrorBar::new_vertical(*x, e.lo, e.mean, e.hi, color.stroke_width(1), 8)
                }))
                .map_err(|e| err(&e))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 15))
            .draw()
            .map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    std::fs::rename(&tmp, path)
        .map_err(|e| anyhow!("{}: cannot rename into place ({e})", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_a_png_with_every_series() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("delta.png");
        let est = |m: f64| Estimate {
            mean: m,
            lo: m - 0.01,
            hi: m + 0.02,
            n: 10,
        };
        let series = vec![
            Series {
                label: "v6b".into(),
                points: vec![(1.0, est(0.01)), (3.0, est(0.03)), (10.0, est(0.05))],
            },
            Series {
                label: "v6e".into(),
                points: vec![(1.0, est(0.02)), (3.0, est(0.06)), (10.0, est(0.09))],
            },
        ];
        line_plot_png(&p, "GT - Zero gap", "horizon k", "delta cos", &series).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        assert!(
            bytes.len() > 5000,
            "a plot with axes, lines and a legend is not tiny ({} bytes)",
            bytes.len()
        );
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no temporary file left"
        );
        if let Ok(keep) = std::env::var("LJEPA_KEEP_PLOT") {
            std::fs::copy(&p, keep).unwrap();
        }
    }
}
