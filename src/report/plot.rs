//! PNG line plots with 95 % interval bars (plotters, bitmap backend, embedded DejaVu Sans), drawn
//! for print: 1500 × 900 pixels on white, text of 20 px and more, each series told apart without
//! colour too (its own dash pattern and marker shape, and a palette whose greys differ), the
//! legend beside the plotting area rather than over the data, and integer ticks on an x axis whose
//! values are all whole numbers (horizons, steps, iterations).

use std::path::Path;
use std::sync::Once;

use crate::error::{err, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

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

/// Image size in pixels.
pub(crate) const SIZE: (u32, u32) = (1500, 900);
const TITLE_PX: u32 = 30;
const AXIS_TITLE_PX: u32 = 24;
const TICK_PX: u32 = 21;
const LEGEND_PX: u32 = 21;

/// Okabe–Ito colours ordered so that neighbouring series differ most in grey (Rec. 601 luma:
/// black 0, blue 87, orange 162, vermillion 119, bluish green 106, reddish purple 151).
const PALETTE: [RGBColor; 6] = [
    RGBColor(0, 0, 0),
    RGBColor(0, 114, 178),
    RGBColor(230, 159, 0),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
];

/// A dash pattern: lengths in pixels, drawn and skipped in turn.
type Dash = &'static [u32];

/// The series' dash patterns; `None` is a solid line. No series is dash-dotted: that is the
/// first reference line's.
const DASHES: [Option<Dash>; 4] = [None, Some(&[18, 9]), Some(&[6, 6]), Some(&[2, 6])];

#[derive(Clone, Copy)]
enum Marker {
    Circle,
    Square,
    Triangle,
    Diamond,
    InvertedTriangle,
    Cross,
}

const MARKERS: [Marker; 6] = [
    Marker::Circle,
    Marker::Square,
    Marker::Triangle,
    Marker::Diamond,
    Marker::InvertedTriangle,
    Marker::Cross,
];

/// How series `i` is drawn: colour, dash and marker each cycle with a different period, so the
/// first 12 series differ in at least two of them.
#[derive(Clone, Copy)]
struct Look {
    color: RGBColor,
    dash: Option<Dash>,
    marker: Marker,
    /// Open markers are filled white, so they stay visible over the line.
    open: bool,
}

fn look(i: usize) -> Look {
    Look {
        color: PALETTE[i % PALETTE.len()],
        dash: DASHES[i % DASHES.len()],
        marker: MARKERS[i % MARKERS.len()],
        open: i % 2 == 1,
    }
}

/// A legend's entry: its label, and the look of the series or of the reference line it names.
type LegendEntry = (String, Option<Look>, Option<(RGBColor, Dash)>);

/// Reference lines: mid grey dash-dotted, then dark grey dotted, thinner than the series.
fn ref_look(i: usize) -> (RGBColor, Dash) {
    if i.is_multiple_of(2) {
        (RGBColor(120, 120, 120), &[16, 5, 3, 5])
    } else {
        (RGBColor(60, 60, 60), &[4, 5])
    }
}

const MARKER_R: i32 = 8;
const LINE_W: u32 = 3;

/// The marker drawn at backend pixel `c`.
fn draw_marker<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    c: (i32, i32),
    l: Look,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (x, y) = c;
    let r = MARKER_R;
    let fill = if l.open {
        WHITE.filled()
    } else {
        l.color.filled()
    };
    let edge = l.color.stroke_width(2);
    let poly = |pts: Vec<(i32, i32)>| -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        area.draw(&Polygon::new(pts.clone(), fill))?;
        let mut closed = pts.clone();
        closed.push(pts[0]);
        area.draw(&PathElement::new(closed, edge))
    };
    match l.marker {
        Marker::Circle => {
            area.draw(&Circle::new((x, y), r, fill))?;
            area.draw(&Circle::new((x, y), r, edge))
        }
        Marker::Square => {
            let s = r - 1;
            poly(vec![
                (x - s, y - s),
                (x + s, y - s),
                (x + s, y + s),
                (x - s, y + s),
            ])
        }
        Marker::Triangle => poly(vec![
            (x, y - r - 1),
            (x + r + 1, y + r - 1),
            (x - r - 1, y + r - 1),
        ]),
        Marker::InvertedTriangle => poly(vec![
            (x, y + r + 1),
            (x + r + 1, y - r + 1),
            (x - r - 1, y - r + 1),
        ]),
        Marker::Diamond => poly(vec![
            (x, y - r - 1),
            (x + r + 1, y),
            (x, y + r + 1),
            (x - r - 1, y),
        ]),
        Marker::Cross => {
            let s = l.color.stroke_width(3);
            area.draw(&PathElement::new(vec![(x - r, y - r), (x + r, y + r)], s))?;
            area.draw(&PathElement::new(vec![(x - r, y + r), (x + r, y - r)], s))
        }
    }
}

/// A polyline in backend pixels, solid or with the dash pattern running on across its
/// vertices.
fn draw_path<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    pts: &[(i32, i32)],
    color: RGBColor,
    width: u32,
    dash: Option<Dash>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let style = color.stroke_width(width);
    let Some(dash) = dash else {
        return area.draw(&PathElement::new(pts.to_vec(), style));
    };
    // the pattern's piece and how far into it the path has gone
    let (mut piece, mut into) = (0usize, 0.0f64);
    for w in pts.windows(2) {
        let (a, b) = (
            (w[0].0 as f64, w[0].1 as f64),
            (w[1].0 as f64, w[1].1 as f64),
        );
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let at = |t: f64| {
            let f = if len > 0.0 { t / len } else { 0.0 };
            (
                (a.0 + f * (b.0 - a.0)).round() as i32,
                (a.1 + f * (b.1 - a.1)).round() as i32,
            )
        };
        let mut t = 0.0;
        while t < len {
            let rest = dash[piece] as f64 - into;
            let end = (t + rest).min(len);
            if piece % 2 == 0 && end > t {
                area.draw(&PathElement::new(vec![at(t), at(end)], style))?;
            }
            // Either the piece ends on this segment (the next piece starts there) or the segment
            // ends inside the piece. Deciding it by comparing positions, not by accumulating
            // `into` up to the piece's size, means rounding can never leave a sliver of a piece
            // that no step gets past (that looped forever).
            if t + rest <= len {
                (piece, into) = ((piece + 1) % dash.len(), 0.0);
            } else {
                into += len - t;
            }
            t = end;
        }
    }
    Ok(())
}

/// One x-axis tick in backend pixels at column `x`: a faint grid line from the axis (`bottom`) up
/// to `top`, an 8-pixel mark below the axis and its label under that.
fn draw_x_tick<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    x: i32,
    top: i32,
    bottom: i32,
    label: &str,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    area.draw(&PathElement::new(
        vec![(x, bottom), (x, top)],
        BLACK.mix(0.12),
    ))?;
    area.draw(&PathElement::new(
        vec![(x, bottom), (x, bottom + 8)],
        BLACK.stroke_width(2),
    ))?;
    let style = TextStyle::from(("sans-serif", TICK_PX).into_font())
        .color(&BLACK)
        .pos(Pos::new(HPos::Center, VPos::Top));
    area.draw_text(label, &style, (x, bottom + 12))
}

/// Tick positions for `lo..hi`: the data's own x values when they are whole numbers and few
/// (at most 12), otherwise multiples of a 1-2-5 step giving at most `max` ticks (a whole step
/// of at least 1 on an integer axis).
fn axis_ticks(xs: &[f64], lo: f64, hi: f64, integer: bool, max: usize) -> Vec<f64> {
    let mut d: Vec<f64> = xs.to_vec();
    d.sort_by(f64::total_cmp);
    d.dedup();
    if integer && !d.is_empty() && d.len() <= 12 {
        return d;
    }
    let span = (hi - lo).max(1e-12);
    let mut step = 10f64.powf((span / max as f64).log10().floor());
    for m in [1.0, 2.0, 5.0, 10.0] {
        if span / (step * m) <= max as f64 {
            step *= m;
            break;
        }
    }
    if integer {
        step = step.max(1.0).round();
    }
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

/// A tick label: whole numbers without decimals, others with the decimals the step needs; a
/// minus sign (U+2212) rather than a hyphen.
fn tick_label(v: f64, ticks: &[f64]) -> String {
    let s = tick_digits(v, ticks);
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().any(|c| c != '0' && c != '.') => format!("\u{2212}{rest}"),
        Some(rest) => rest.to_string(),
        None => s,
    }
}

fn tick_digits(v: f64, ticks: &[f64]) -> String {
    if ticks.iter().all(|t| t.fract() == 0.0) {
        return format!("{}", v.round() as i64);
    }
    let step = ticks
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::MAX, f64::min);
    let dec = if step.is_finite() && step > 0.0 {
        (-step.log10().floor()).max(0.0) as usize
    } else {
        2
    };
    format!("{v:.dec$}")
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
        return Err(err!("{}: nothing to plot", path.display()));
    }
    let xs: Vec<f64> = all.iter().map(|(x, _)| *x).collect();
    let integer = xs.iter().all(|x| x.fract() == 0.0);
    let (mut x0, mut x1) = xs
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(*x), b.max(*x)));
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
    let xpad = (x1 - x0) * 0.07;
    let ticks = axis_ticks(&xs, x0 - xpad, x1 + xpad, integer, 10);
    let y_ticks = axis_ticks(&[], y0, y1, false, 8);
    // series at the same x sit a little apart, so their interval bars do not cover each other
    let n = series.len();
    // (1.5 % of the range apart, all of them within 8 % of it)
    let gap = if n > 1 {
        0.015f64.min(0.08 / (n - 1) as f64)
    } else {
        0.0
    };
    let dodge = |i: usize| (i as f64 - (n as f64 - 1.0) / 2.0) * gap * (x1 - x0);
    let tmp = crate::io::temp_path(path).with_extension("png");
    {
        let root = BitMapBackend::new(&tmp, SIZE).into_drawing_area();
        let err = |e: &dyn std::fmt::Display| err!("{}: cannot draw ({e})", path.display());
        root.fill(&WHITE).map_err(|e| err(&e))?;
        // the whole image, for marks placed in absolute pixels
        let full = root.clone();
        let title_font = ("sans-serif", TITLE_PX).into_font();
        let legend_font = ("sans-serif", LEGEND_PX).into_font();
        let root = root
            .margin(18, 0, 0, 0)
            .titled(title, title_font.color(&BLACK))
            .map_err(|e| err(&e))?;
        // the legend: one entry per labelled reference line and per series, in a column right
        // of the plotting area, as wide as its longest label
        let mut entries: Vec<LegendEntry> = vec![];
        for s in series.iter().enumerate() {
            entries.push((s.1.label.clone(), Some(look(s.0)), None));
        }
        for (i, r) in refs.iter().enumerate() {
            if let Some(l) = &r.label {
                entries.push((l.clone(), None, Some(ref_look(i))));
            }
        }
        let sample_w = 64i32;
        let text_w = entries
            .iter()
            .map(|(l, _, _)| {
                root.estimate_text_size(l, &TextStyle::from(legend_font.clone()))
                    .map(|s| s.0 as i32)
                    .unwrap_or(12 * l.chars().count() as i32)
            })
            .max()
            .unwrap_or(0);
        let legend_w = if entries.is_empty() {
            20
        } else {
            (sample_w + 16 + text_w + 24).clamp(160, SIZE.0 as i32 / 2)
        };
        let (w, _) = root.dim_in_pixel();
        let (plot, legend) = root.split_horizontally(w as i32 - legend_w);
        let mut chart = ChartBuilder::on(&plot)
            .margin(20)
            .x_label_area_size(80)
            .y_label_area_size(120)
            .build_cartesian_2d((x0 - xpad)..(x1 + xpad), y0..y1)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .axis_desc_style(("sans-serif", AXIS_TITLE_PX))
            .label_style(("sans-serif", TICK_PX))
            // the x ticks are drawn below, where the data put them
            .x_labels(0)
            .y_labels(0)
            .disable_mesh()
            .bold_line_style(BLACK.mix(0.12))
            .light_line_style(TRANSPARENT)
            .axis_style(BLACK.stroke_width(2))
            .draw()
            .map_err(|e| err(&e))?;
        let area = chart.plotting_area();
        // mapped to absolute pixels: the marks are drawn on `full` (the axis range covers them)
        let px = |x: f64, y: f64| area.map_coordinate(&(x, y));
        for &t in &ticks {
            let (bottom, top) = (px(t, y0), px(t, y1));
            draw_x_tick(&full, bottom.0, top.1, bottom.1, &tick_label(t, &ticks))
                .map_err(|e| err(&e))?;
        }
        let y_tick_style = TextStyle::from(("sans-serif", TICK_PX).into_font())
            .color(&BLACK)
            .pos(Pos::new(HPos::Right, VPos::Center));
        for &t in &y_ticks {
            let (left, right) = (px(x0 - xpad, t), px(x1 + xpad, t));
            full.draw(&PathElement::new(vec![left, right], BLACK.mix(0.12)))
                .map_err(|e| err(&e))?;
            full.draw(&PathElement::new(
                vec![(left.0 - 8, left.1), left],
                BLACK.stroke_width(2),
            ))
            .map_err(|e| err(&e))?;
            full.draw_text(
                &tick_label(t, &y_ticks),
                &y_tick_style,
                (left.0 - 12, left.1),
            )
            .map_err(|e| err(&e))?;
        }
        for (i, r) in refs.iter().enumerate() {
            let (c, d) = ref_look(i);
            let line = [px(x0 - xpad, r.y), px(x1 + xpad, r.y)];
            draw_path(&full, &line, c, 2, Some(d)).map_err(|e| err(&e))?;
        }
        for (i, s) in series.iter().enumerate() {
            let l = look(i);
            let dx = dodge(i);
            let pts: Vec<(i32, i32)> = s
                .points
                .iter()
                .filter(|(_, e)| e.mean.is_finite())
                .map(|(x, e)| px(x + dx, e.mean))
                .collect();
            draw_path(&full, &pts, l.color, LINE_W, l.dash).map_err(|e| err(&e))?;
            for (x, e) in &s.points {
                if !(e.lo.is_finite() && e.hi.is_finite()) {
                    continue;
                }
                let (a, b) = (px(x + dx, e.lo), px(x + dx, e.hi));
                let st = l.color.stroke_width(2);
                for seg in [
                    vec![a, b],
                    vec![(a.0 - 7, a.1), (a.0 + 7, a.1)],
                    vec![(b.0 - 7, b.1), (b.0 + 7, b.1)],
                ] {
                    full.draw(&PathElement::new(seg, st)).map_err(|e| err(&e))?;
                }
            }
            for p in &pts {
                draw_marker(&full, *p, l).map_err(|e| err(&e))?;
            }
        }
        // the legend column, its top level with the plotting area's
        let top = 20 + 10;
        let row_h = LEGEND_PX as i32 + 16;
        for (j, (label, lk, rf)) in entries.iter().enumerate() {
            let y = top + j as i32 * row_h + row_h / 2;
            let (a, b) = ((4, y), (4 + sample_w, y));
            match (lk, rf) {
                (Some(l), _) => {
                    draw_path(&legend, &[a, b], l.color, LINE_W, l.dash).map_err(|e| err(&e))?;
                    draw_marker(&legend, (4 + sample_w / 2, y), *l).map_err(|e| err(&e))?;
                }
                (None, Some((c, d))) => {
                    draw_path(&legend, &[a, b], *c, 2, Some(*d)).map_err(|e| err(&e))?;
                }
                _ => {}
            }
            legend
                .draw_text(
                    label,
                    &legend_font
                        .color(&BLACK)
                        .pos(Pos::new(HPos::Left, VPos::Center)),
                    (4 + sample_w + 14, y),
                )
                .map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    std::fs::rename(&tmp, path)
        .map_err(|e| err!("{}: cannot rename into place ({e})", path.display()))
}

/// One labelled row of an [`interval_rows_png`] chart.
pub(crate) struct IntervalRow {
    pub label: String,
    pub value: Estimate,
}

/// A dot-and-interval chart, one row per category (top to bottom in the given order): the
/// mean as a marker, its 95 % interval as a capped bar, the numbers written right of the axis,
/// and dashed vertical reference lines (a baseline's upper bound). The x axis spans
/// `x_range`; written to a temporary file and renamed into place.
pub(crate) fn interval_rows_png(
    path: &Path,
    title: &str,
    x_label: &str,
    x_range: (f64, f64),
    rows: &[IntervalRow],
    refs: &[RefLine],
) -> Result<()> {
    register_font();
    if rows.is_empty() {
        return Err(err!("{}: nothing to plot", path.display()));
    }
    let (x0, x1) = x_range;
    let n = rows.len();
    let tmp = crate::io::temp_path(path).with_extension("png");
    {
        let root = BitMapBackend::new(&tmp, SIZE).into_drawing_area();
        let err = |e: &dyn std::fmt::Display| err!("{}: cannot draw ({e})", path.display());
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let full = root.clone();
        let font = |px: u32| ("sans-serif", px).into_font();
        let root = root
            .margin(18, 0, 0, 0)
            .titled(title, font(TITLE_PX).color(&BLACK))
            .map_err(|e| err(&e))?;
        // the row labels in a column left of the plotting area, as wide as the longest; the
        // numbers in one right of it
        let width_of = |s: &str| {
            root.estimate_text_size(s, &TextStyle::from(font(LEGEND_PX)))
                .map(|s| s.0 as i32)
                .unwrap_or(12 * s.chars().count() as i32)
        };
        let text = |e: &Estimate| format!("{:.3} [{:.3}, {:.3}]", e.mean, e.lo, e.hi);
        let label_w = rows.iter().map(|r| width_of(&r.label)).max().unwrap_or(0) + 30;
        let value_w = rows
            .iter()
            .map(|r| width_of(&text(&r.value)))
            .max()
            .unwrap_or(0)
            + 40;
        let (w, _) = root.dim_in_pixel();
        let label_w = label_w.min(w as i32 / 2);
        let (_labels, rest) = root.split_horizontally(label_w);
        let (w_rest, _) = rest.dim_in_pixel();
        let (plot, _right) = rest.split_horizontally((w_rest as i32 - value_w).max(200));
        let mut chart = ChartBuilder::on(&plot)
            .margin(20)
            .x_label_area_size(80)
            .y_label_area_size(10)
            .build_cartesian_2d(x0..x1, -0.5f64..(n as f64 - 0.5))
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .axis_desc_style(("sans-serif", AXIS_TITLE_PX))
            .label_style(("sans-serif", TICK_PX))
            .x_labels(0)
            .y_labels(0)
            .disable_mesh()
            .axis_style(BLACK.stroke_width(2))
            .draw()
            .map_err(|e| err(&e))?;
        let area = chart.plotting_area();
        // row 0 at the top
        let px = |x: f64, row: usize| area.map_coordinate(&(x, (n - 1 - row) as f64));
        let ticks = axis_ticks(&[], x0, x1, false, 10);
        let (top, bottom) = (
            area.map_coordinate(&(x0, n as f64 - 0.5)).1,
            area.map_coordinate(&(x0, -0.5)).1,
        );
        for &t in &ticks {
            let x = area.map_coordinate(&(t, 0.0)).0;
            draw_x_tick(&full, x, top, bottom, &tick_label(t, &ticks)).map_err(|e| err(&e))?;
        }
        for (i, r) in refs.iter().enumerate() {
            let (c, d) = ref_look(i);
            let x = area.map_coordinate(&(r.y, 0.0)).0;
            draw_path(&full, &[(x, top), (x, bottom)], c, 2, Some(d)).map_err(|e| err(&e))?;
            if let Some(l) = &r.label {
                let st = TextStyle::from(font(TICK_PX))
                    .color(&c)
                    .pos(Pos::new(HPos::Left, VPos::Top));
                full.draw_text(l, &st, (x + 6, top + 4))
                    .map_err(|e| err(&e))?;
            }
        }
        let label_style = TextStyle::from(font(LEGEND_PX))
            .color(&BLACK)
            .pos(Pos::new(HPos::Right, VPos::Center));
        let value_style = TextStyle::from(font(LEGEND_PX))
            .color(&BLACK)
            .pos(Pos::new(HPos::Left, VPos::Center));
        let (plot_right, _) = area.map_coordinate(&(x1, 0.0));
        for (i, r) in rows.iter().enumerate() {
            let l = look(i);
            let e = &r.value;
            let (_, y) = px(x0, i);
            // the label column starts at the image's left edge
            full.draw_text(&r.label, &label_style, (label_w - 14, y))
                .map_err(|e| err(&e))?;
            if e.lo.is_finite() && e.hi.is_finite() {
                let (a, b) = (px(e.lo, i), px(e.hi, i));
                let st = l.color.stroke_width(3);
                for seg in [
                    vec![a, b],
                    vec![(a.0, a.1 - 10), (a.0, a.1 + 10)],
                    vec![(b.0, b.1 - 10), (b.0, b.1 + 10)],
                ] {
                    full.draw(&PathElement::new(seg, st)).map_err(|e| err(&e))?;
                }
            }
            if e.mean.is_finite() {
                draw_marker(&full, px(e.mean, i), l).map_err(|e| err(&e))?;
            }
            full.draw_text(&text(e), &value_style, (plot_right + 28, y))
                .map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    std::fs::rename(&tmp, path)
        .map_err(|e| err!("{}: cannot rename into place ({e})", path.display()))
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
        line_plot_png(
            &p,
            "Action sensitivity against horizon",
            "horizon k (predicted frames)",
            "Δ cos@k = cos(GT actions) − cos(zero actions)",
            &series,
        )
        .unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        // the print size, on white
        let mut reader = png::Decoder::new(std::io::Cursor::new(&bytes))
            .read_info()
            .unwrap();
        let mut px = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut px).unwrap();
        assert_eq!((info.width, info.height), SIZE);
        assert_eq!(&px[..3], &[255, 255, 255], "the corner is white");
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

    #[test]
    fn interval_rows_put_each_row_at_its_own_height_and_value() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("success.png");
        let row = |label: &str, m: f64| IntervalRow {
            label: label.into(),
            value: Estimate {
                mean: m,
                lo: m - 0.1,
                hi: m + 0.1,
                n: 50,
            },
        };
        let rows = [row("random actions", 0.2), row("(c) model", 0.8)];
        let refs = [RefLine {
            label: Some("upper bound".into()),
            y: 0.3,
        }];
        interval_rows_png(&p, "success", "success rate", (0.0, 1.0), &rows, &refs).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let mut reader = png::Decoder::new(std::io::Cursor::new(&bytes))
            .read_info()
            .unwrap();
        let mut px = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut px).unwrap();
        assert_eq!((info.width, info.height), SIZE);
        // the second row's colour (the palette's blue) lies lower and further right than the
        // first row's marks (black): rows run top to bottom, values left to right
        let (w, ch) = (info.width as usize, info.color_type.samples());
        let centre = |c: [u8; 3]| {
            let (mut sx, mut sy, mut k) = (0usize, 0usize, 0usize);
            for (i, p) in px.chunks(ch).enumerate() {
                if p[..3] == c {
                    sx += i % w;
                    sy += i / w;
                    k += 1;
                }
            }
            assert!(k > 0, "no pixel of {c:?}");
            (sx / k, sy / k)
        };
        let (blue, black) = (centre([0, 114, 178]), centre([0, 0, 0]));
        assert!(blue.1 > black.1 && blue.0 > black.0, "{blue:?} {black:?}");
        assert!(interval_rows_png(&p, "t", "x", (0.0, 1.0), &[], &refs).is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn an_axis_of_whole_numbers_gets_whole_ticks() {
        // few whole values: the values themselves (horizons, evaluation steps)
        assert_eq!(
            axis_ticks(&[1.0, 3.0, 5.0, 10.0], 0.55, 10.45, true, 10),
            vec![1.0, 3.0, 5.0, 10.0]
        );
        // many: a whole 1-2-5 step, never 2.5
        let xs: Vec<f64> = (0..=40).map(f64::from).collect();
        let t = axis_ticks(&xs, -2.0, 42.0, true, 10);
        assert!(t.iter().all(|v| v.fract() == 0.0), "{t:?}");
        assert_eq!(t[1] - t[0], 5.0, "{t:?}");
        let xs: Vec<f64> = (0..=14).map(f64::from).collect();
        assert_eq!(axis_ticks(&xs, -0.6, 14.6, true, 4), vec![0.0, 5.0, 10.0]);
        // a short whole axis keeps a whole step of 1, not 0.5
        let t = axis_ticks(&[], -0.1, 3.1, true, 10);
        assert_eq!(t, vec![0.0, 1.0, 2.0, 3.0]);
        // labels: whole numbers bare, others with the step's decimals, a true minus sign
        assert_eq!(tick_label(10.0, &[0.0, 5.0, 10.0]), "10");
        let y = axis_ticks(&[], -0.012, 0.061, false, 8);
        assert!(y.len() <= 9 && y.len() >= 3, "{y:?}");
        let labels: Vec<String> = y.iter().map(|v| tick_label(*v, &y)).collect();
        assert!(labels.contains(&"0.00".to_string()), "{labels:?}");
        assert!(labels[0].starts_with('\u{2212}'), "{labels:?}");
    }

    #[test]
    fn series_differ_in_more_than_colour() {
        for i in 0..12 {
            for j in 0..i {
                let (a, b) = (look(i), look(j));
                let differs = [
                    a.dash != b.dash,
                    std::mem::discriminant(&a.marker) != std::mem::discriminant(&b.marker),
                    a.open != b.open,
                ];
                assert!(
                    differs.iter().any(|&d| d),
                    "series {i} and {j} differ only in colour"
                );
            }
        }
        // the first three series' greys are far apart (Rec. 601 luma)
        let luma = |c: RGBColor| 0.299 * c.0 as f64 + 0.587 * c.1 as f64 + 0.114 * c.2 as f64;
        let l: Vec<f64> = (0..3).map(|i| luma(look(i).color)).collect();
        for i in 0..3 {
            for j in 0..i {
                assert!((l[i] - l[j]).abs() > 40.0, "{l:?}");
            }
        }
    }
}
