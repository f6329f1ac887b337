//! The level study of the source research on this machine (a report, not a pass/fail test):
//! PPE systems frozen from the 2D dam break at an early time and at a late, fragmented time,
//! and from the 3D dam break, at growing particle counts, solved from zero to the same
//! relative tolerance by CG, Jacobi-PCG and MGCG (the default: Galerkin cell operators,
//! additive, W-cycle) with 1, 2, 3 and the most levels, plus at the most levels the V-cycle,
//! the multiplicative form and the research's form (re-discretised cell Laplacian, additive,
//! V-cycle). It prints iterations, solve
//! time, hierarchy build time, per-iteration time beside the memory-bandwidth floor (a stream
//! triad measured in the same run) and solver memory, and writes `DIR/level_study.csv` and
//! `DIR/level_study.svg`.
//!
//! `cargo run --release --bin level_study -- [--quick] [--max-fluid N] [--late-time S] [--out DIR]`
//! (experiments: `--scenes 2d_early,2d_late,3d_early`, `--only-mgcg`, `--smooth N`, `--gamma 1` (V-cycle; default 2, the W-cycle), `--operator rediscretised`,
//! `--min-fill F`, `--fresh` to rerun the cached late-time base state)
//!
//! The late-time systems come from one dam break run at a / 45 (4,050 fluid particles) to
//! `--late-time` (1.0 s: after the impact on the far wall, the plunging wave has broken up),
//! carried to 2, 4, 8 and 16 times finer spacing (a fine lattice filling the base fluid, see
//! `late`), with the walls rebuilt at the fine spacing: the same broken free surface at
//! every resolution.

use isph::charts::{write_loglog_svg, Panel, Series};
use isph::prelude::*;
use isph::sim_core::case::{CellOperator, MgCycle};
use isph::systems::pressure_solve::cell_geometry;
use isph::systems::solver::{
    CellGeometry, ConjugateGradient, IdentityPreconditioner, JacobiPreconditioner,
    MultigridPreconditioner,
};
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

const A_M: f64 = 0.146;
const TOL: f64 = 1e-8;

struct Frozen {
    scene: &'static str,
    fluid: usize,
    a: CsrMatrix,
    b: Vec<f64>,
    geometry: CellGeometry,
    supported_levels: usize,
}

fn case(name: &str, overrides: &[String]) -> Case {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("assets/cases")
        .join(name);
    Case::load_with_overrides(&path, overrides).expect("case")
}

/// A case at spacing a / per_a whose own solve is skipped (one cheap Jacobi iteration, no
/// abort): the frozen system is what the study solves.
fn study_case(name: &str, per_a: f64) -> Case {
    case(
        name,
        &[
            format!("spacing_m={}", A_M / per_a),
            "solver=JacobiCg(tol: 0.9, max_iter: 1)".into(),
            "on_solver_failure=Warn".into(),
        ],
    )
}

fn freeze<V: Vector>(scene: &'static str, sim: &Simulation, case: &Case) -> Frozen {
    let ppe = sim.world.resource::<PpeSystem>();
    let grid = &sim.world.resource::<GridIndex>().grid;
    Frozen {
        scene,
        fluid: sim.particle_counts.fluid,
        a: ppe.matrix.clone(),
        b: ppe.rhs.clone(),
        geometry: cell_geometry(sim.arrays::<V>(), ppe, grid),
        supported_levels: case.cell_grid().supported_levels(),
    }
}

fn early<V: Vector>(scene: &'static str, name: &str, per_a: f64) -> Frozen {
    let c = study_case(name, per_a);
    let mut sim = Simulation::new(&c);
    sim.step().expect("first step");
    freeze::<V>(scene, &sim, &c)
}

/// Fluid state of the base run at `t_s`.
fn late_base(t_s: f64, fresh: bool) -> (Vec<DVec2>, Vec<DVec2>) {
    // The base run takes minutes; its state is kept in the temp folder between runs.
    let cache = std::env::temp_dir().join(format!("isph-level-study-late-{t_s}.txt"));
    if !fresh {
        if let Ok(text) = std::fs::read_to_string(&cache) {
            let v: Vec<f64> = text
                .split_whitespace()
                .filter_map(|w| w.parse().ok())
                .collect();
            if !v.is_empty() && v.len() % 4 == 0 {
                eprintln!(
                    "late-time base state reused from {} (--fresh reruns it)",
                    cache.display()
                );
                let p = v.chunks(4).map(|c| DVec2::new(c[0], c[1])).collect();
                let u = v.chunks(4).map(|c| DVec2::new(c[2], c[3])).collect();
                return (p, u);
            }
        }
    }
    let c = case(
        "dam_break_2d.ron",
        &[
            format!("spacing_m={}", A_M / 45.0),
            format!("time.end_s={t_s}"),
        ],
    );
    let mut sim = Simulation::new(&c);
    let wall = Instant::now();
    // A run whose time step collapses (a violent splash) is stopped rather than waited for.
    while sim.time_s() < t_s - 1e-12 {
        if let Err(f) = sim.step() {
            panic!("late-time base run failed: {f:?}");
        }
        if sim.steps() > 40_000 {
            panic!("late-time base run: the time step collapsed before t = {t_s} s (over 40,000 steps); try another --late-time");
        }
    }
    eprintln!(
        "late-time base: {} fluid particles to t = {t_s} s in {} steps, {:.1} s",
        sim.particle_counts.fluid,
        sim.steps(),
        wall.elapsed().as_secs_f64()
    );
    let a = sim.arrays::<DVec2>();
    let (mut p, mut u) = (vec![], vec![]);
    for i in 0..a.len() {
        if a.kind[i].is_fluid() {
            p.push(a.position[i]);
            u.push(a.velocity[i]);
        }
    }
    let text: String = p
        .iter()
        .zip(&u)
        .map(|(p, u): (&DVec2, &DVec2)| format!("{:e} {:e} {:e} {:e}\n", p.x, p.y, u.x, u.y))
        .collect();
    let _ = std::fs::write(&cache, text);
    (p, u)
}

/// The base state carried to spacing dx0 / m: a fresh lattice of the fine spacing over the
/// tank, a point being fluid where the Shepard sum of the base particles (kernel support
/// 2.6 dx0) reaches one half, i.e. inside the base fluid up to its free surface; velocity by
/// Shepard interpolation. The interior is then a clean lattice as at the start of a run, and
/// the broken free surface is the base run's at every resolution.
fn late(base: &(Vec<DVec2>, Vec<DVec2>), m: usize) -> Frozen {
    let dx0 = A_M / 45.0;
    let c = study_case("dam_break_2d.ron", 45.0 * m as f64);
    let dx = c.spacing_m;
    let kernel = WendlandC2::new(2.6 * dx0, 2);
    let h = 2.6 * dx0;
    let v0 = dx0 * dx0;
    // Bin the base particles.
    let key = |p: DVec2| ((p.x / h).floor() as i64, (p.y / h).floor() as i64);
    let mut bins: std::collections::HashMap<(i64, i64), Vec<usize>> = Default::default();
    for (k, p) in base.0.iter().enumerate() {
        bins.entry(key(*p)).or_default().push(k);
    }
    let (nx, ny) = (
        (c.tank.size_m[0] / dx).floor() as usize,
        (c.tank.size_m[1] / dx).floor() as usize,
    );
    let points: Vec<(DVec2, DVec2)> = (0..ny)
        .into_par_iter()
        .flat_map_iter(|j| {
            let bins = &bins;
            (0..nx).filter_map(move |i| {
                let x = DVec2::new((i as f64 + 0.5) * dx, (j as f64 + 0.5) * dx);
                let (bx, by) = key(x);
                let (mut s, mut u) = (0.0, DVec2::ZERO);
                for ox in -1..=1 {
                    for oy in -1..=1 {
                        if let Some(list) = bins.get(&(bx + ox, by + oy)) {
                            for &k in list {
                                let r = (x - base.0[k]).length();
                                if r < h {
                                    let w = v0 * kernel.w(r);
                                    s += w;
                                    u += w * base.1[k];
                                }
                            }
                        }
                    }
                }
                (s >= 0.5).then(|| (x, u / s))
            })
        })
        .collect();
    let (p, u): (Vec<DVec2>, Vec<DVec2>) = points.into_iter().unzip();
    let mut sim = Simulation::new(&c);
    sim.replace_fluid(&p, &u);
    sim.step().expect("first step of the refined state");
    freeze::<DVec2>("2d_late", &sim, &c)
}

/// Best-of-10 stream triad a = b + s c over 3 arrays of 16M doubles, GB/s (24 bytes per
/// element, as STREAM counts it).
fn stream_triad_gb_s() -> f64 {
    let n = 1 << 24;
    let b = vec![1.0f64; n];
    let c = vec![2.0f64; n];
    let mut a = vec![0.0f64; n];
    let mut best = f64::INFINITY;
    for _ in 0..10 {
        let t = Instant::now();
        a.par_chunks_mut(1 << 16)
            .zip(b.par_chunks(1 << 16))
            .zip(c.par_chunks(1 << 16))
            .for_each(|((a, b), c)| {
                for i in 0..a.len() {
                    a[i] = b[i] + 3.0 * c[i];
                }
            });
        best = best.min(t.elapsed().as_secs_f64());
    }
    std::hint::black_box(&a);
    24.0 * n as f64 / best / 1e9
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Method {
    Cg,
    JacobiCg,
    /// Levels, cell operator, cycle form, cycle index (0: the study's `--gamma`).
    Mg(usize, CellOperator, MgCycle, usize),
}

impl Method {
    fn label(&self, supported: usize) -> String {
        match self {
            Method::Cg => "CG".into(),
            Method::JacobiCg => "Jacobi-PCG".into(),
            Method::Mg(l, op, cy, gamma) => {
                let levels = if *l >= supported {
                    "max".to_string()
                } else {
                    l.to_string()
                };
                let mut variant = String::new();
                if *op == CellOperator::Rediscretised {
                    variant += " re-disc.";
                }
                if *cy == MgCycle::Multiplicative {
                    variant += " mult.";
                }
                match gamma {
                    1 => variant += " V",
                    2 => variant += " W",
                    _ => {}
                }
                format!("MGCG {levels}{variant}")
            }
        }
    }
}

/// Multigrid settings of the study (`--smooth N`, `--min-fill F`).
struct Options {
    /// Cell operator of the default rows (`--operator rediscretised`).
    operator: CellOperator,
    smooth: usize,
    gamma: usize,
    min_fill: f64,
}

struct Row {
    scene: &'static str,
    fluid: usize,
    unknowns: usize,
    label: String,
    built_levels: usize,
    iterations: usize,
    solve_s: f64,
    setup_s: f64,
    per_iter_s: f64,
    bytes_per_iter: f64,
    floor_s: f64,
    solver_bytes: usize,
    hierarchy_bytes: usize,
}

/// Bytes one CG iteration moves besides the preconditioner: the product with A (12 bytes
/// per nonzero, 24 per row) and the vector kernels (three dots of 16, two axpys and one
/// xpby of 24 bytes per row).
fn cg_bytes(a: &CsrMatrix) -> f64 {
    12.0 * a.nnz() as f64 + 24.0 * a.rows as f64 + (3.0 * 16.0 + 3.0 * 24.0) * a.rows as f64
}

fn run(f: &Frozen, m: Method, bandwidth_b_s: f64, opts: &Options) -> Row {
    let params = SolveParams {
        tol: TOL,
        max_iter: 50_000,
        record_history: false,
    };
    let mut x = vec![0.0; f.a.rows];
    let t = Instant::now();
    let (info, precond_bytes, solver_bytes, hierarchy_bytes, built) = match m {
        Method::Cg => {
            let mut s = ConjugateGradient::new(params, IdentityPreconditioner);
            let info = s.solve(&f.a, &f.b, &mut x, &CpuBackend);
            (info, 16.0 * f.a.rows as f64, s.memory_bytes(), 0, 0)
        }
        Method::JacobiCg => {
            let mut s = ConjugateGradient::new(params, JacobiPreconditioner::default());
            let info = s.solve(&f.a, &f.b, &mut x, &CpuBackend);
            (info, 24.0 * f.a.rows as f64, s.memory_bytes(), 0, 0)
        }
        Method::Mg(levels, op, cycle, gamma) => {
            let mut s = ConjugateGradient::new(
                params,
                MultigridPreconditioner::new(levels, opts.smooth, opts.smooth)
                    .with_operator(op)
                    .with_cycle(cycle),
            );
            s.preconditioner.min_fill = opts.min_fill;
            s.preconditioner.cycle_index = if gamma == 0 { opts.gamma } else { gamma };
            s.set_geometry(f.geometry.clone());
            let info = s.solve(&f.a, &f.b, &mut x, &CpuBackend);
            let pb = s.preconditioner.bytes_per_apply(&f.a);
            let built = s.preconditioner.built_levels();
            (info, pb, s.memory_bytes(), s.hierarchy_bytes(), built)
        }
    };
    let solve_s = t.elapsed().as_secs_f64();
    let info = info.unwrap_or_else(|e| panic!("{}: {e}", m.label(f.supported_levels)));
    let iters = info.iterations.max(1);
    let per_iter_s = (solve_s - info.preconditioner_setup_s) / iters as f64;
    let bytes = cg_bytes(&f.a) + precond_bytes;
    Row {
        scene: f.scene,
        fluid: f.fluid,
        unknowns: f.a.rows,
        label: m.label(f.supported_levels),
        built_levels: built,
        iterations: info.iterations,
        solve_s,
        setup_s: info.preconditioner_setup_s,
        per_iter_s,
        bytes_per_iter: bytes,
        floor_s: bytes / bandwidth_b_s,
        solver_bytes: solver_bytes + f.a.memory_bytes(),
        hierarchy_bytes,
    }
}

/// The study's options (a bad value stops with clap's message and exit 2).
#[derive(clap::Parser)]
#[command(about = "MGCG level study: iterations, time and memory against CG and Jacobi-PCG")]
struct Args {
    /// Smaller scenes only (up to 70,000 fluid particles unless --max-fluid).
    #[arg(long)]
    quick: bool,
    /// Largest fluid-particle count studied.
    #[arg(long)]
    max_fluid: Option<usize>,
    /// Time of the late (fragmented) dam-break state, s.
    #[arg(long, default_value_t = 1.0)]
    late_time: f64,
    /// Least fill of a cell to be a fluid unknown of the re-discretised levels.
    #[arg(long, default_value_t = 0.25)]
    min_fill: f64,
    #[arg(long, default_value = "galerkin", value_parser = ["galerkin", "rediscretised"])]
    operator: String,
    /// Jacobi sweeps before and after each coarse correction.
    #[arg(long, default_value_t = 2)]
    smooth: usize,
    /// Coarse corrections per level (1: V-cycle, 2: W-cycle).
    #[arg(long, default_value_t = 2)]
    gamma: usize,
    /// Only the MGCG rows (no CG, no Jacobi-PCG).
    #[arg(long)]
    only_mgcg: bool,
    /// Folder of the csv and the chart.
    #[arg(long, default_value = "docs")]
    out: PathBuf,
    /// Only redraw the chart from this csv.
    #[arg(long, value_name = "CSV")]
    chart_from: Option<PathBuf>,
    /// Comma-separated scenes: 2d_early, 2d_late, 3d_early.
    #[arg(long, default_value = "2d_early,2d_late,3d_early")]
    scenes: String,
    /// Rebuild the late state instead of reading the cached one.
    #[arg(long)]
    fresh: bool,
}

fn main() {
    let args = <Args as clap::Parser>::parse();
    let quick = args.quick;
    let max_fluid: usize = args
        .max_fluid
        .unwrap_or(if quick { 70_000 } else { 1_100_000 });
    let late_time_s = args.late_time;
    let min_fill = args.min_fill;
    let opts = Options {
        operator: match args.operator.as_str() {
            "rediscretised" => CellOperator::Rediscretised,
            _ => CellOperator::Galerkin,
        },
        smooth: args.smooth,
        gamma: args.gamma,
        min_fill,
    };
    let only_mg = args.only_mgcg;
    let out = args.out.clone();
    if let Err(e) = std::fs::create_dir_all(&out) {
        eprintln!("error: --out {}: {e}", out.display());
        std::process::exit(1);
    }
    if let Some(csv) = &args.chart_from {
        match read_points(csv) {
            Ok(points) => write_chart(&points, &out),
            Err(e) => {
                eprintln!("error: {e}");
                std::process::exit(1);
            }
        }
        return;
    }

    let bw = stream_triad_gb_s();
    println!(
        "threads: {}; stream triad: {bw:.1} GB/s; tolerance {TOL:.0e}",
        rayon::current_num_threads()
    );
    let bandwidth = bw * 1e9;
    let methods = |supported: usize| {
        let mut v = if only_mg {
            vec![]
        } else {
            vec![Method::Cg, Method::JacobiCg]
        };
        // The default (Galerkin, additive, W-cycle unless --gamma) at 1, 2, 3 and most levels.
        for l in [1, 2, 3, supported] {
            v.push(Method::Mg(l, opts.operator, MgCycle::Additive, 0));
        }
        // Variants at the most levels: V-cycle, multiplicative, and the research's form
        // (re-discretised cell Laplacian, additive, V-cycle).
        v.push(Method::Mg(
            supported,
            CellOperator::Galerkin,
            MgCycle::Additive,
            1,
        ));
        v.push(Method::Mg(
            supported,
            CellOperator::Galerkin,
            MgCycle::Multiplicative,
            0,
        ));
        v.push(Method::Mg(
            supported,
            CellOperator::Rediscretised,
            MgCycle::Additive,
            1,
        ));
        v
    };
    let mut rows: Vec<Row> = vec![];
    let mut csv = String::from(
        "scene,fluid,unknowns,solver,levels_built,iterations,solve_s,setup_s,per_iteration_ms,bytes_per_iteration,floor_ms,ratio_to_floor,solver_bytes_per_unknown,hierarchy_pct\n",
    );
    println!(
        "| scene | fluid | solver | levels | iterations | solve s | setup s | ms/iteration | floor ms | x floor | solver B/unknown | hierarchy % |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut study = |f: Frozen, rows: &mut Vec<Row>| {
        for m in methods(f.supported_levels) {
            let r = run(&f, m, bandwidth, &opts);
            let jacobi_bytes = f.a.memory_bytes() + 5 * 8 * f.a.rows;
            let line = format!(
                "{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.0},{:.4},{:.2},{:.0},{:.1}",
                r.scene,
                r.fluid,
                r.unknowns,
                r.label,
                r.built_levels,
                r.iterations,
                r.solve_s,
                r.setup_s,
                r.per_iter_s * 1e3,
                r.bytes_per_iter,
                r.floor_s * 1e3,
                r.per_iter_s / r.floor_s,
                r.solver_bytes as f64 / r.unknowns as f64,
                100.0 * r.hierarchy_bytes as f64 / jacobi_bytes as f64
            );
            let c: Vec<&str> = line.split(',').collect();
            println!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                c[0], c[1], c[3], c[4], c[5], c[6], c[7], c[8], c[10], c[11], c[12], c[13]
            );
            writeln!(csv, "{line}").expect("string");
            rows.push(r);
        }
    };
    let scenes = args.scenes.clone();
    for per_a in [90.0, 180.0, 360.0, 720.0] {
        if 2.0 * per_a * per_a > max_fluid as f64 || !scenes.contains("2d_early") {
            continue;
        }
        study(
            early::<DVec2>("2d_early", "dam_break_2d.ron", per_a),
            &mut rows,
        );
    }
    let base = if scenes.contains("2d_late") {
        late_base(late_time_s, args.fresh)
    } else {
        (vec![], vec![])
    };
    for m in [2, 4, 8, 16] {
        if base.0.is_empty() || base.0.len() * m * m > max_fluid * 11 / 10 {
            continue;
        }
        study(late(&base, m), &mut rows);
    }
    for per_a in [32.0, 40.0, 64.0, 100.0] {
        if per_a * per_a * per_a > max_fluid as f64 || !scenes.contains("3d_early") {
            continue;
        }
        study(
            early::<DVec3>("3d_early", "dam_break_3d.ron", per_a),
            &mut rows,
        );
    }
    let csv_path = out.join("level_study.csv");
    std::fs::write(&csv_path, csv).expect("write csv");

    let points: Vec<ChartPoint> = rows
        .iter()
        .map(|r| ChartPoint {
            scene: r.scene.to_string(),
            label: r.label.clone(),
            fluid: r.fluid as f64,
            iterations: r.iterations as f64,
            solve_s: r.solve_s,
        })
        .collect();
    write_chart(&points, &out);
    println!("wrote {}", csv_path.display());
}

/// One solve of the study, as the chart needs it.
struct ChartPoint {
    scene: String,
    label: String,
    fluid: f64,
    iterations: f64,
    solve_s: f64,
}

/// Read the points back from a level_study.csv (`--chart-from FILE` redraws the chart only).
fn read_points(path: &std::path::Path) -> Result<Vec<ChartPoint>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| format!("{}: no column {name:?}", path.display()))
    };
    let (cs, cf, cl, ci, ct) = (
        col("scene")?,
        col("fluid")?,
        col("solver")?,
        col("iterations")?,
        col("solve_s")?,
    );
    lines
        .enumerate()
        .map(|(k, l)| {
            let v: Vec<&str> = l.split(',').collect();
            let num = |c: usize| {
                v.get(c).and_then(|x| x.parse::<f64>().ok()).ok_or_else(|| {
                    format!(
                        "{}: line {}: bad number in column {}",
                        path.display(),
                        k + 2,
                        c + 1
                    )
                })
            };
            Ok(ChartPoint {
                scene: v.get(cs).unwrap_or(&"").to_string(),
                label: v.get(cl).unwrap_or(&"").to_string(),
                fluid: num(cf)?,
                iterations: num(ci)?,
                solve_s: num(ct)?,
            })
        })
        .collect()
}

/// Iterations and solve time against fluid particles, log-log, one line per solver.
fn write_chart(rows: &[ChartPoint], out: &std::path::Path) {
    let scenes = [
        ("2d_early", "2D dam break, first step"),
        ("2d_late", "2D dam break, t = 1 s (broken surface)"),
        ("3d_early", "3D dam break, first step"),
    ];
    let mut labels: Vec<String> = vec![];
    for r in rows {
        if !labels.contains(&r.label) {
            labels.push(r.label.clone());
        }
    }
    let panel = |scene: &str, title: &str, y: &str, f: &dyn Fn(&ChartPoint) -> f64| Panel {
        title: title.to_string(),
        x_label: "fluid particles".into(),
        y_label: y.into(),
        series: labels
            .iter()
            .map(|l| Series {
                label: l.clone(),
                points: rows
                    .iter()
                    .filter(|r| r.scene == scene && &r.label == l)
                    .map(|r| (r.fluid, f(r)))
                    .collect(),
                markers_only: false,
            })
            .filter(|s| !s.points.is_empty())
            .collect(),
    };
    let mut panels = vec![];
    for (scene, title) in scenes {
        panels.push(panel(scene, title, "CG iterations", &|r| r.iterations));
    }
    for (scene, title) in scenes {
        panels.push(panel(scene, title, "solve wall time, s", &|r| r.solve_s));
    }
    let svg = out.join("level_study.svg");
    write_loglog_svg(&svg, &panels, 3, (520, 420)).expect("chart");
    println!("wrote {}", svg.display());
}
