//! Studies: one case run over resolutions and solver settings, with the error against a
//! reference and the wall time of every run, as a CSV table and a log-log chart of error
//! against wall time (one line per method). `isph study STUDY.ron` runs one; the studies
//! shipped are in `assets/studies/` and their charts in `docs/`.
//!
//! ```ron
//! Study(
//!     name: "taylor_green_convergence",
//!     case: "../cases/taylor_green_2d.ron",   // relative to the study file
//!     metric: TaylorGreen,
//!     series: [(label: "ISPH, MGCG", set: []), (label: "WCSPH", set: ["scheme=Wcsph()"])],
//!     points: [(label: "50^2", set: ["spacing_m=0.02"]), (label: "100^2", set: ["spacing_m=0.01"])],
//! )
//! ```

use crate::driver::{run_case, RrdChoice, RunOptions};
use crate::output::pictures::read_reference;
use anyhow::{bail, Context, Result};
use serde::Deserialize;
use sim_core::prelude::*;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Study {
    pub name: String,
    /// The case file, relative to the study file.
    pub case: String,
    pub metric: Metric,
    /// One line on the chart each: a method or solver, as case overrides.
    pub series: Vec<Variant>,
    /// The points along every line (resolutions, tolerances), as case overrides.
    pub points: Vec<Variant>,
    /// Stop every run at this simulated time instead of the case's end time.
    #[serde(default)]
    pub until_s: Option<f64>,
    /// Peer results to draw for context (`../shared/peers/*.csv`, relative to the study
    /// file): their `front_mae` against their `wall_s`, labelled as measured separately.
    #[serde(default)]
    pub peers: Option<String>,
    /// Chart title; default the name.
    #[serde(default)]
    pub title: String,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    pub label: String,
    #[serde(default)]
    pub set: Vec<String>,
}

/// What a run is scored by (smaller is better).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum Metric {
    /// Relative L2 velocity error against the Taylor-Green vortex after the last step
    /// (`taylor_green_l2_error` of summary.json).
    TaylorGreen,
    /// Mean |probe - reference| / `scale` over the reference points with t <= `max_time_s`
    /// (the case's `output.probe_references` entry for the probe; the probe is interpolated
    /// linearly in time). The dam break uses the front over the column width a (Z units).
    ProbeReference {
        probe: String,
        max_time_s: f64,
        #[serde(default = "one")]
        scale: f64,
    },
    /// No error figure: each run is classified stable or unstable with the reason
    /// ([`classify`]), and the chart is the map of classes over series and points.
    /// `still_water`: the scene is at rest, so a largest speed above 1 % of sqrt(g H) at the
    /// end counts as kinetic energy growing in still water.
    Stability {
        #[serde(default)]
        still_water: bool,
    },
}

/// Stability classes of [`classify`], in chart order.
pub const STABILITY_CLASSES: [&str; 7] = [
    "stable",
    "non-finite values",
    "speed blow-up",
    "pressure solve not converging",
    "particles through a wall",
    "energy growing in still water",
    "particle clumping",
];

/// Classify a finished run from its summary.json: stable, or the first reason it is not.
/// Clumping: two fluid neighbours closer than 0.1 spacings after the last step (the pairing
/// of the tensile instability). Measured: completed dam-break runs end with their closest
/// pair at 0.16-0.30 spacings (splash and corners), the ISPH run that blew up at CFL 0.05
/// had 0.06 (BENCHMARKS.md, stability maps).
pub fn classify(summary: &serde_json::Value, case: &Case, still_water: bool) -> &'static str {
    let status = summary["status"].as_str().unwrap_or("");
    if status != "completed" {
        return if status.contains("in stability") {
            "speed blow-up"
        } else if status.contains("pressure_solve") && status.contains("converge") {
            "pressure solve not converging"
        } else {
            "non-finite values"
        };
    }
    if summary["wall_guard_events"].as_u64().unwrap_or(0) > 0 {
        return "particles through a wall";
    }
    if still_water {
        let (g, h) = (case.gravity_norm_m_s2(), case.initial_fluid_height_m());
        if summary["final_max_speed_m_s"]
            .as_f64()
            .unwrap_or(f64::INFINITY)
            > 0.01 * (g * h).sqrt()
        {
            return "energy growing in still water";
        }
    }
    if summary["min_pair_distance_over_spacing"]
        .as_f64()
        .unwrap_or(1.0)
        < 0.1
    {
        return "particle clumping";
    }
    "stable"
}

fn one() -> f64 {
    1.0
}

/// One run of a study.
#[derive(Clone, Debug)]
pub struct StudyRow {
    pub series: String,
    pub point: String,
    pub spacing_m: f64,
    pub fluid_particles: usize,
    pub steps: u64,
    pub wall_s: f64,
    pub us_per_particle_step: f64,
    pub solver_iterations_mean: f64,
    pub error: f64,
    /// Mean |probe - the finest run's probe| / scale (probe metrics only; the finest run is
    /// the last point of the series).
    pub error_vs_finest: f64,
    /// log(e_prev / e) / log(dx_prev / dx) against the previous point of the series.
    pub observed_order: f64,
    pub status: String,
    /// Stability class (`Metric::Stability` studies; "" otherwise).
    pub stability: String,
    probe_series: Vec<(f64, f64)>,
}

impl Study {
    pub fn load(path: &Path) -> Result<Study> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let study: Study = ron::from_str(&text).map_err(|e| {
            anyhow::anyhow!(
                "{}:{}:{}: {}",
                path.display(),
                e.span.start.line,
                e.span.start.col,
                e.code
            )
        })?;
        if study.series.is_empty() || study.points.is_empty() {
            bail!(
                "{}: a study needs at least one series and one point",
                path.display()
            );
        }
        Ok(study)
    }
}

/// Run every series at every point, write `study.csv` and `study.svg` into `out_dir`, and
/// return the rows. A run that fails is a row with its status (and no error figure); the
/// study goes on.
pub fn run_study(path: &Path, out_dir: &Path, threads: Option<usize>) -> Result<Vec<StudyRow>> {
    study_rows(path, out_dir, threads, false)
}

/// As [`run_study`], but score the runs already in `out_dir/runs/` (of an earlier
/// `run_study` on the same file) without running anything: redraw a table and chart after
/// a change of metric or classification. A missing run is a row with status "not run".
pub fn rescore_study(path: &Path, out_dir: &Path) -> Result<Vec<StudyRow>> {
    study_rows(path, out_dir, None, true)
}

fn study_rows(
    path: &Path,
    out_dir: &Path,
    threads: Option<usize>,
    rescore: bool,
) -> Result<Vec<StudyRow>> {
    let study = Study::load(path)?;
    let base = path.parent().unwrap_or(Path::new("."));
    let case_path = base.join(&study.case);
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let mut rows = Vec::new();
    for (s, series) in study.series.iter().enumerate() {
        for (p, point) in study.points.iter().enumerate() {
            let mut overrides = series.set.clone();
            overrides.extend(point.set.iter().cloned());
            let run_dir = out_dir.join(format!("runs/{s}_{p}"));
            let case = Case::load_with_overrides(&case_path, &overrides)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            eprintln!(
                "study {}: {} at {} (spacing {} m)",
                study.name, series.label, point.label, case.spacing_m
            );
            let options = RunOptions {
                case_path: case_path.clone(),
                out_dir: Some(run_dir.clone()),
                overrides,
                threads,
                until_s: study.until_s,
                rrd: RrdChoice::Off,
                no_vtk: true,
                no_pictures: true,
                ..Default::default()
            };
            let result = if rescore {
                Err(anyhow::anyhow!("not run"))
            } else {
                run_case(&options)
            };
            // A run that faulted still wrote its summary.json with the status.
            let summary: Option<serde_json::Value> =
                std::fs::read_to_string(run_dir.join("summary.json"))
                    .ok()
                    .and_then(|t| serde_json::from_str(&t).ok());
            let status = match (&result, &summary) {
                (Ok(s), _) => s.status.clone(),
                (Err(_), Some(v)) => v["status"].as_str().unwrap_or("failed").to_string(),
                (Err(_), None) if rescore => "not run".to_string(),
                (Err(e), None) => format!("failed: {e:#}"),
            };
            let get = |k: &str| {
                summary
                    .as_ref()
                    .and_then(|v| v[k].as_f64())
                    .unwrap_or(f64::NAN)
            };
            let (error, probe_series) = match &study.metric {
                Metric::TaylorGreen => (
                    summary
                        .as_ref()
                        .and_then(|v| v["scalars"]["taylor_green_l2_error"].as_f64())
                        .unwrap_or(f64::NAN),
                    Vec::new(),
                ),
                Metric::ProbeReference {
                    probe,
                    max_time_s,
                    scale,
                } => probe_reference_error(&case, &run_dir, probe, *max_time_s, *scale)
                    .with_context(|| path.display().to_string())?,
                Metric::Stability { .. } => (f64::NAN, Vec::new()),
            };
            let stability = match (&study.metric, &summary) {
                (Metric::Stability { still_water }, Some(v)) => {
                    classify(v, &case, *still_water).to_string()
                }
                (Metric::Stability { .. }, None) => "non-finite values".to_string(),
                _ => String::new(),
            };
            let error = if status == "completed" {
                error
            } else {
                f64::NAN
            };
            rows.push(StudyRow {
                series: series.label.clone(),
                point: point.label.clone(),
                spacing_m: case.spacing_m,
                fluid_particles: summary
                    .as_ref()
                    .and_then(|v| v["particles"]["fluid"].as_u64())
                    .unwrap_or(0) as usize,
                steps: summary
                    .as_ref()
                    .and_then(|v| v["steps"].as_u64())
                    .unwrap_or(0),
                wall_s: get("wall_time_s"),
                us_per_particle_step: get("us_per_particle_step"),
                solver_iterations_mean: get("solver_iterations_mean"),
                error,
                error_vs_finest: f64::NAN,
                observed_order: f64::NAN,
                status,
                stability,
                probe_series,
            });
            // The table so far, after every run: a study stopped part-way keeps its rows.
            write_csv(&out_dir.join("study.csv"), &rows)?;
            let r = rows.last().expect("just pushed");
            eprintln!(
                "  {}: error {:.4e}, {:.1} s wall, {} steps {}",
                r.status, r.error, r.wall_s, r.steps, r.stability
            );
        }
    }
    // Against the finest run of each series, and the observed order between points.
    let n_points = study.points.len();
    for s in 0..study.series.len() {
        let block = &mut rows[s * n_points..(s + 1) * n_points];
        if let Metric::ProbeReference {
            max_time_s, scale, ..
        } = &study.metric
        {
            let finest = block[n_points - 1].probe_series.clone();
            let times: Vec<(f64, f64)> = finest
                .iter()
                .copied()
                .filter(|(t, _)| *t <= *max_time_s)
                .collect();
            for r in block.iter_mut() {
                if r.status == "completed" && !finest.is_empty() {
                    r.error_vs_finest = mean_abs_difference(&r.probe_series, &times) / scale;
                }
            }
        }
        for k in 1..n_points {
            let (a, b) = (&block[k - 1], &block[k]);
            if a.error > 0.0 && b.error > 0.0 && a.spacing_m != b.spacing_m {
                let order = (a.error / b.error).ln() / (a.spacing_m / b.spacing_m).ln();
                block[k].observed_order = order;
            }
        }
    }
    write_csv(&out_dir.join("study.csv"), &rows)?;
    let peers = match &study.peers {
        Some(p) => read_peers(&base.join(p))?,
        None => Vec::new(),
    };
    let title = if study.title.is_empty() {
        study.name.clone()
    } else {
        study.title.clone()
    };
    if let Metric::Stability { .. } = study.metric {
        write_stability_map(&out_dir.join("study.svg"), &title, &study, &rows)?;
    } else {
        write_chart(&out_dir.join("study.svg"), &title, &study, &rows, &peers)?;
    }
    Ok(rows)
}

/// The `ProbeReference` metric of the run in `run_dir`: the mean |probe - reference| over the
/// case's reference points for `probe` up to `max_time_s`, divided by `scale`, and the run's
/// probe series (empty, and the error NaN, where the run wrote no samples).
pub fn probe_reference_error(
    case: &Case,
    run_dir: &Path,
    probe: &str,
    max_time_s: f64,
    scale: f64,
) -> Result<(f64, Vec<(f64, f64)>)> {
    let series = read_probe(&run_dir.join("probes.csv"), probe).unwrap_or_default();
    let reference = case
        .output
        .probe_references
        .iter()
        .find(|r| r.probe == probe)
        .with_context(|| format!("the case has no probe_references entry for probe {probe:?}"))?;
    let points: Vec<(f64, f64)> = read_reference(reference)
        .map_err(|e| anyhow::anyhow!(e))?
        .into_iter()
        .filter(|(t, _)| *t <= max_time_s)
        .collect();
    Ok((mean_abs_difference(&series, &points) / scale, series))
}

/// Mean |f(t) - v| over the points (t, v), f interpolated linearly in its samples (points
/// outside the samples are skipped). NaN if no point is inside.
pub fn mean_abs_difference(samples: &[(f64, f64)], points: &[(f64, f64)]) -> f64 {
    let mut sum = 0.0;
    let mut n = 0usize;
    for &(t, v) in points {
        if let Some(f) = interpolate(samples, t) {
            sum += (f - v).abs();
            n += 1;
        }
    }
    if n == 0 {
        f64::NAN
    } else {
        sum / n as f64
    }
}

fn interpolate(samples: &[(f64, f64)], t: f64) -> Option<f64> {
    let k = samples.iter().position(|s| s.0 >= t)?;
    if k == 0 {
        return (samples[0].0 - t).abs().lt(&1e-12).then_some(samples[0].1);
    }
    let (a, b) = (samples[k - 1], samples[k]);
    let w = (t - a.0) / (b.0 - a.0);
    Some(a.1 + w * (b.1 - a.1))
}

/// The (t, value) samples of one column of a run's probes.csv.
pub fn read_probe(path: &Path, probe: &str) -> Result<Vec<(f64, f64)>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = header
        .iter()
        .position(|h| *h == probe)
        .with_context(|| format!("{}: no column {probe:?}", path.display()))?;
    Ok(lines
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f.first()?.parse().ok()?, f.get(col)?.parse().ok()?))
        })
        .collect())
}

/// One peer result: label, wall time in s, front error in Z.
pub type PeerPoint = (String, f64, f64);

/// Peers' completed runs with a wall time and a front error (`#` lines are comments).
pub fn read_peers(path: &Path) -> Result<Vec<PeerPoint>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{}: no column {name:?}", path.display()))
    };
    let (peer, method, tol, n, wall, mae) = (
        col("peer")?,
        col("method")?,
        col("tolerance")?,
        col("fluid_particles")?,
        col("wall_s")?,
        col("front_mae")?,
    );
    Ok(lines
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let wall: f64 = f.get(wall)?.parse().ok()?;
            let mae: f64 = f.get(mae)?.parse().ok()?;
            Some((
                format!(
                    "{} {} {} ({}k)",
                    f[peer],
                    f[method],
                    f[tol],
                    f.get(n)?.parse::<f64>().ok()? / 1000.0
                ),
                wall,
                mae,
            ))
        })
        .collect())
}

fn write_csv(path: &Path, rows: &[StudyRow]) -> Result<()> {
    let mut out = String::from(
        "series,point,spacing_m,fluid_particles,steps,wall_s,us_per_particle_step,solver_iterations_mean,error,error_vs_finest,observed_order,stability,status\n",
    );
    for r in rows {
        out.push_str(&format!(
            "{},{},{},{},{},{:.3},{:.3},{:.2},{:.6e},{:.6e},{:.3},{},{}\n",
            r.series.replace(',', ";"),
            r.point.replace(',', ";"),
            r.spacing_m,
            r.fluid_particles,
            r.steps,
            r.wall_s,
            r.us_per_particle_step,
            r.solver_iterations_mean,
            r.error,
            r.error_vs_finest,
            r.observed_order,
            r.stability,
            r.status.replace(',', ";").replace('\n', " "),
        ));
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

fn write_chart(
    path: &Path,
    title: &str,
    study: &Study,
    rows: &[StudyRow],
    peers: &[PeerPoint],
) -> Result<()> {
    use crate::charts::{write_loglog_svg, Panel, Series};
    let mut series: Vec<Series> = study
        .series
        .iter()
        .map(|s| Series {
            label: s.label.clone(),
            points: rows
                .iter()
                .filter(|r| r.series == s.label && r.error.is_finite())
                .map(|r| (r.wall_s, r.error))
                .collect(),
            markers_only: false,
        })
        .collect();
    for (label, wall, mae) in peers {
        series.push(Series {
            label: format!("{label}, measured separately"),
            points: vec![(*wall, *mae)],
            markers_only: true,
        });
    }
    let y_label = match &study.metric {
        Metric::TaylorGreen => "velocity L2 error (relative)".to_string(),
        Metric::ProbeReference { probe, .. } => format!("mean {probe} error"),
        Metric::Stability { .. } => "stability".to_string(),
    };
    let panel = Panel {
        title: title.to_string(),
        x_label: "wall time (s), 2 threads".to_string(),
        y_label,
        series,
    };
    write_loglog_svg(path, &[panel], 1, (900, 620)).map_err(|e| anyhow::anyhow!(e))
}

/// The default output folder of a study: `out/study_<file stem>`.
pub fn default_out_dir(path: &Path) -> PathBuf {
    let stem = path
        .file_stem()
        .map_or("study".into(), |s| s.to_string_lossy().to_string());
    PathBuf::from("out").join(format!("study_{stem}"))
}

/// The stability map: one row per series, one column per point, each cell coloured by its
/// class, with a legend of the classes.
fn write_stability_map(path: &Path, title: &str, study: &Study, rows: &[StudyRow]) -> Result<()> {
    use plotters::prelude::*;
    crate::output::pictures::ensure_font();
    // Stable green, then the failure classes in the chart palette's order.
    use crate::charts::PALETTE as P;
    let colors = [P[2], P[3], P[1], P[4], P[5], P[9], P[6]];
    let (ns, np) = (study.series.len(), study.points.len());
    let (w, h) = (
        220 + 110 * np as u32,
        120 + 46 * ns as u32 + 26 * colors.len() as u32,
    );
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("{}: {e}", path.display());
    let root = SVGBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let font = ("sans-serif", 15).into_font();
    root.draw(&Text::new(
        title.to_string(),
        (12, 10),
        ("sans-serif", 18).into_font(),
    ))
    .map_err(|e| err(&e))?;
    for (p, point) in study.points.iter().enumerate() {
        let x = 210 + 110 * p as i32;
        root.draw(&Text::new(point.label.clone(), (x + 6, 44), font.clone()))
            .map_err(|e| err(&e))?;
    }
    for (s, series) in study.series.iter().enumerate() {
        let y = 66 + 46 * s as i32;
        root.draw(&Text::new(series.label.clone(), (12, y + 14), font.clone()))
            .map_err(|e| err(&e))?;
        for p in 0..np {
            let x = 210 + 110 * p as i32;
            let row = &rows[s * np + p];
            let class = STABILITY_CLASSES
                .iter()
                .position(|c| *c == row.stability)
                .unwrap_or(1);
            root.draw(&Rectangle::new(
                [(x, y), (x + 104, y + 40)],
                colors[class].filled(),
            ))
            .map_err(|e| err(&e))?;
        }
    }
    let legend_y = 76 + 46 * ns as i32;
    for (k, class) in STABILITY_CLASSES.iter().enumerate() {
        let y = legend_y + 26 * k as i32;
        root.draw(&Rectangle::new([(12, y), (32, y + 18)], colors[k].filled()))
            .map_err(|e| err(&e))?;
        root.draw(&Text::new(class.to_string(), (40, y + 2), font.clone()))
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
