//! End-of-run pictures (PNG, plotters): `snapshot.png`, the final particles coloured by a field
//! with a colour bar, and `probe_<name>.png`, each probe against time with its reference data
//! (measured or analytic) where the case names one.

use super::frame::Frame;
use super::recording::{colormap, colours_for};
use anyhow::{Context, Result};
use plotters::prelude::*;
use sim_core::case::ProbeReference;
use std::path::Path;

/// Register the embedded DejaVu Sans as plotters' "sans-serif" (once per process): text then
/// renders the same on every machine, fonts installed or not.
pub fn ensure_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

fn draw_err<E: std::fmt::Debug>(path: &Path) -> impl FnOnce(E) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("drawing {}: {e:?}", path.display())
}

/// The particles of `frame` seen along z (2D, or the x-y projection of 3D), coloured by
/// `field`, boundary particles grey.
pub fn write_snapshot(frame: &Frame, field: &str, title: &str, path: &Path) -> Result<()> {
    ensure_font();
    let values = frame
        .field(field)
        .with_context(|| format!("no field {field:?} in the frame"))?;
    let (lo, hi) = frame.position_m.iter().fold(
        ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]),
        |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1])],
                [hi[0].max(p[0]), hi[1].max(p[1])],
            )
        },
    );
    let pad = 2.0 * frame.spacing_m;
    let (x0, x1, y0, y1) = (lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad);
    // Plot area at the scene's aspect ratio, about 1400 px wide.
    let plot_w = 1400u32;
    let plot_h = ((plot_w as f64) * (y1 - y0) / (x1 - x0)).clamp(200.0, 1400.0) as u32;
    let (width, height) = (plot_w + 260, plot_h + 110);
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err(path))?;
    let (plot, bar) = root.split_horizontally(plot_w + 80);
    let mut chart = ChartBuilder::on(&plot)
        .caption(title, ("sans-serif", 24))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(draw_err(path))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(draw_err(path))?;
    let fluid: Vec<usize> = (0..frame.len())
        .filter(|&i| frame.kind[i].is_fluid())
        .collect();
    let fluid_values: Vec<f64> = fluid.iter().map(|&i| values[i]).collect();
    let (colours, (vmin, vmax)) = colours_for(field, &fluid_values);
    let px_per_m = plot_w as f64 / (x1 - x0);
    let radius = ((0.5 * frame.spacing_m * px_per_m).round() as i32).max(1);
    chart
        .draw_series(
            (0..frame.len())
                .filter(|&i| !frame.kind[i].is_fluid())
                .map(|i| {
                    let p = frame.position_m[i];
                    Circle::new((p[0], p[1]), radius, RGBColor(150, 150, 150).filled())
                }),
        )
        .map_err(draw_err(path))?;
    chart
        .draw_series(fluid.iter().zip(&colours).map(|(&i, c)| {
            let p = frame.position_m[i];
            Circle::new((p[0], p[1]), radius, RGBColor(c[0], c[1], c[2]).filled())
        }))
        .map_err(draw_err(path))?;
    // Colour bar with its range.
    let mut bar_chart = ChartBuilder::on(&bar)
        .margin_top(60)
        .margin_bottom(60)
        .margin_right(20)
        .y_label_area_size(110)
        .caption(field, ("sans-serif", 18))
        .build_cartesian_2d(
            0.0..1.0,
            vmin..(if vmax > vmin { vmax } else { vmin + 1.0 }),
        )
        .map_err(draw_err(path))?;
    bar_chart
        .configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_label_style(("sans-serif", 15))
        .y_label_formatter(&|v| format!("{v:.3e}"))
        .draw()
        .map_err(draw_err(path))?;
    let steps = 100;
    let span = if vmax > vmin { vmax - vmin } else { 1.0 };
    bar_chart
        .draw_series((0..steps).map(|k| {
            let a = vmin + span * k as f64 / steps as f64;
            let b = vmin + span * (k + 1) as f64 / steps as f64;
            let c = colormap((k as f64 + 0.5) / steps as f64);
            Rectangle::new([(0.0, a), (1.0, b)], RGBColor(c[0], c[1], c[2]).filled())
        }))
        .map_err(draw_err(path))?;
    root.present().map_err(draw_err(path))?;
    Ok(())
}

/// Reference points of one probe: (t in s, value in SI units), read from its CSV file.
pub fn read_reference(reference: &ProbeReference) -> Result<Vec<(f64, f64)>, String> {
    let file = &reference.file;
    let text = std::fs::read_to_string(file).map_err(|e| format!("{file}: {e}"))?;
    let mut lines = text.lines().enumerate();
    let (_, header) = lines.next().ok_or_else(|| format!("{file}: empty file"))?;
    let columns: Vec<&str> = header.split(',').map(str::trim).collect();
    let col = |name: &str| {
        columns.iter().position(|c| *c == name).ok_or_else(|| {
            format!(
                "{file}: no column {name:?} (columns: {})",
                columns.join(", ")
            )
        })
    };
    let (tc, vc) = (col(&reference.time_column)?, col(&reference.value_column)?);
    let filter = match (&reference.filter_column, &reference.filter_value) {
        (Some(c), Some(v)) => Some((col(c)?, v.as_str())),
        _ => None,
    };
    let mut points = Vec::new();
    for (n, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if let Some((fc, fv)) = filter {
            if cells.get(fc) != Some(&fv) {
                continue;
            }
        }
        let number = |c: usize| {
            cells
                .get(c)
                .and_then(|s| s.parse::<f64>().ok())
                .ok_or_else(|| format!("{file}, line {}: column {} is not a number", n + 1, c + 1))
        };
        points.push((
            number(tc)? * reference.time_unit_s,
            number(vc)? * reference.value_unit,
        ));
    }
    Ok(points)
}

/// One probe against time, with reference points.
pub fn write_probe_chart(
    name: &str,
    unit: &str,
    samples: &[(f64, f64)],
    reference: Option<(&str, &[(f64, f64)])>,
    path: &Path,
) -> Result<()> {
    ensure_font();
    // The chart spans the run; reference points beyond it are left out.
    let t_end = samples
        .iter()
        .map(|s| s.0)
        .fold(f64::NEG_INFINITY, f64::max);
    let in_run: Vec<(f64, f64)> = reference
        .map(|r| r.1)
        .unwrap_or(&[])
        .iter()
        .copied()
        .filter(|p| !t_end.is_finite() || p.0 <= t_end * 1.02)
        .collect();
    let all = samples.iter().chain(in_run.iter());
    let (mut t0, mut t1, mut v0, mut v1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(t, v) in all.filter(|(t, v)| t.is_finite() && v.is_finite()) {
        (t0, t1, v0, v1) = (t0.min(t), t1.max(t), v0.min(v), v1.max(v));
    }
    if t0 > t1 {
        (t0, t1, v0, v1) = (0.0, 1.0, 0.0, 1.0);
    }
    if t1 <= t0 {
        t1 = t0 + 1.0;
    }
    let pad = if v1 > v0 { 0.05 * (v1 - v0) } else { 1.0 };
    let root = BitMapBackend::new(path, (1000, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err(path))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("probe {name}"), ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(80)
        .build_cartesian_2d(t0..t1, (v0 - pad)..(v1 + pad))
        .map_err(draw_err(path))?;
    chart
        .configure_mesh()
        .x_desc("t (s)")
        .y_desc(format!("{name} ({unit})"))
        .label_style(("sans-serif", 15))
        .y_label_formatter(&|v| format!("{v:.3}"))
        .draw()
        .map_err(draw_err(path))?;
    let blue = RGBColor(40, 110, 220);
    chart
        .draw_series(LineSeries::new(
            samples.iter().copied(),
            blue.stroke_width(2),
        ))
        .map_err(draw_err(path))?
        .label("this run")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], blue.stroke_width(2)));
    if let Some((label, _)) = reference {
        let red = RGBColor(210, 60, 40);
        chart
            .draw_series(
                in_run
                    .iter()
                    .map(|&(t, v)| Circle::new((t, v), 5, red.filled())),
            )
            .map_err(draw_err(path))?
            .label(label)
            .legend(move |(x, y)| Circle::new((x + 10, y), 5, red.filled()));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()
        .map_err(draw_err(path))?;
    root.present().map_err(draw_err(path))?;
    Ok(())
}
