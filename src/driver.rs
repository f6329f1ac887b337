//! Running a case to disk: `probes.csv` (appended and flushed as the run goes, so a run that
//! fails keeps every sample up to its last good step), `case.ron` (the resolved case), and
//! `summary.json` (written at the end, whatever the outcome).

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use sim_core::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use systems::ppe_assembly::{PpeDumpRequest, PpeSnapshot};
use systems::prelude::*;

#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    pub case_path: PathBuf,
    /// Output folder; default `out/<case file stem>`.
    pub out_dir: Option<PathBuf>,
    /// `KEY=VALUE` overrides.
    pub overrides: Vec<String>,
    /// Rayon threads; default all cores.
    pub threads: Option<usize>,
    /// Stop at this simulated time instead of the case's end time.
    pub until_s: Option<f64>,
    /// Show a progress bar (hidden anyway when stderr is not a terminal).
    pub progress: bool,
    /// Write the PPE system of this step (1-based) in Matrix Market format.
    pub dump_ppe_step: Option<u64>,
}

/// Load, validate and build a case; returns the case and its simulation.
pub fn load(options: &RunOptions) -> Result<(Case, Simulation)> {
    let mut case = Case::load_with_overrides(&options.case_path, &options.overrides)?;
    if let Some(t) = options.until_s {
        if !(t.is_finite() && t > 0.0) {
            bail!("--until: must be a positive time in s, got {t}");
        }
        case.time.end_s = t;
    }
    let mut sim = Simulation::new(&case);
    sim.initialize()
        .map_err(|e| anyhow::anyhow!("schedule: {e}"))?;
    Ok((case, sim))
}

pub fn default_out_dir(case_path: &Path) -> PathBuf {
    let stem = case_path
        .file_stem()
        .map_or("case".into(), |s| s.to_string_lossy().into_owned());
    PathBuf::from("out").join(stem)
}

/// Run a case to its end time (or `until_s`), writing outputs. Returns the summary; a run
/// stopped by a fault is an error after its summary has been written.
pub fn run_case(options: &RunOptions) -> Result<Summary> {
    match options.threads {
        Some(n) => {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .context("building the thread pool")?;
            pool.install(|| run_inner(options))
        }
        None => run_inner(options),
    }
}

fn run_inner(options: &RunOptions) -> Result<Summary> {
    let (case, mut sim) = load(options)?;
    let out_dir = options
        .out_dir
        .clone()
        .unwrap_or_else(|| default_out_dir(&options.case_path));
    std::fs::create_dir_all(&out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let resolved = ron::ser::to_string_pretty(&case, ron::ser::PrettyConfig::default())
        .context("serialising the resolved case")?;
    std::fs::write(out_dir.join("case.ron"), resolved).context("writing case.ron")?;
    let probes_path = out_dir.join("probes.csv");
    let mut probes = std::io::BufWriter::new(
        std::fs::File::create(&probes_path)
            .with_context(|| format!("creating {}", probes_path.display()))?,
    );
    let names = sim.world.resource::<ProbeLog>().names.clone();
    writeln!(probes, "t,{}", names.join(",")).context("writing probes.csv")?;
    probes.flush()?;

    sim.world
        .insert_resource(PpeDumpRequest(options.dump_ppe_step));
    let end_s = case.time.end_s;
    let bar = if options.progress {
        let bar = ProgressBar::new(1000);
        bar.set_style(
            ProgressStyle::with_template(
                "{bar:30} {percent:>3}% {msg} [{elapsed_precise} < {eta_precise}]",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar
    } else {
        ProgressBar::hidden()
    };
    let wall = Instant::now();
    let mut written_rows = 0usize;
    let mut failures_reported = 0u64;
    let mut io_error: Option<std::io::Error> = None;
    let result = sim.run_until(end_s, |sim| {
        let log = sim.world.resource::<ProbeLog>();
        for row in &log.rows[written_rows..] {
            let line: Vec<String> = row.iter().map(|v| format!("{v:.9e}")).collect();
            if let Err(e) = writeln!(probes, "{}", line.join(",")) {
                io_error.get_or_insert(e);
            }
        }
        if log.rows.len() > written_rows {
            written_rows = log.rows.len();
            if let Err(e) = probes.flush() {
                io_error.get_or_insert(e);
            }
        }
        let clock = sim.world.resource::<SimClock>();
        if options.dump_ppe_step == Some(clock.step) {
            if let Err(e) = write_ppe_dump(sim.world.resource::<PpeSnapshot>(), &out_dir) {
                io_error.get_or_insert(e);
            }
        }
        let stats = sim.world.resource::<SolverStats>();
        if stats.failures > failures_reported {
            failures_reported = stats.failures;
            bar.suspend(|| {
                eprintln!(
                    "warning: step {}: pressure solve stopped at max_iter with relative residual {:.3e} \
                     (on_solver_failure: Warn; {} so far, counted in summary.json)",
                    clock.step, stats.last_relative_residual, stats.failures
                )
            });
        }
        if clock.step % 10 == 0 {
            let stats = sim.world.resource::<SolverStats>();
            bar.set_position(((clock.time_s / end_s) * 1000.0) as u64);
            bar.set_message(format!(
                "t={:.4}s step={} dt={:.2e}s ({}) solver it={}",
                clock.time_s, clock.step, clock.dt_s, clock.dt_limit, stats.last_iterations
            ));
        }
    });
    bar.finish_and_clear();
    let wall_s = wall.elapsed().as_secs_f64();
    if let Some(e) = io_error {
        bail!("writing {}: {e}", probes_path.display());
    }
    let status = match &result {
        Ok(()) => "completed".to_string(),
        Err(f) => format!("failed at step {} in {}: {}", f.step, f.stage, f.message),
    };
    let summary = Summary::collect(&sim, &case.name, status, wall_s);
    let json = serde_json::to_string_pretty(&summary).context("serialising the summary")?;
    std::fs::write(out_dir.join("summary.json"), json + "\n").context("writing summary.json")?;
    if let Err(f) = result {
        bail!(
            "run stopped at step {} (t = {:.6} s) in stage {}: {}\n(outputs up to the last good step are in {})",
            f.step,
            sim.time_s(),
            f.stage,
            f.message,
            out_dir.display()
        );
    }
    Ok(summary)
}

/// `ppe_step{N}.mtx` (matrix, symmetric lower triangle), `ppe_step{N}_rhs.mtx` and
/// `ppe_step{N}_particles.csv` (every particle at assembly time: kind, free-surface flag,
/// unknown index or -1, position in m).
pub fn write_ppe_dump(snap: &PpeSnapshot, dir: &Path) -> std::io::Result<()> {
    use sim_core::matrix_market::{write_symmetric_matrix, write_vector};
    let stem = dir.join(format!("ppe_step{}", snap.step));
    let comment = format!(
        "isph PPE system, step {}: A p = b over the {} unknown (non-free-surface fluid) particles, SPD",
        snap.step, snap.matrix.rows
    );
    let mut f = std::io::BufWriter::new(std::fs::File::create(stem.with_extension("mtx"))?);
    write_symmetric_matrix(&mut f, &snap.matrix, &comment)?;
    f.flush()?;
    let mut f = std::io::BufWriter::new(std::fs::File::create(
        dir.join(format!("ppe_step{}_rhs.mtx", snap.step)),
    )?);
    write_vector(&mut f, &snap.rhs, &comment)?;
    f.flush()?;
    let mut f = std::io::BufWriter::new(std::fs::File::create(
        dir.join(format!("ppe_step{}_particles.csv", snap.step)),
    )?);
    let axes = ["x_m", "y_m", "z_m"];
    writeln!(
        f,
        "kind,free_surface,unknown,{}",
        axes[..snap.dimension].join(",")
    )?;
    for i in 0..snap.kinds.len() {
        let u = snap.unknown_of_particle[i];
        let u = if u == u32::MAX { -1 } else { u as i64 };
        let p: Vec<String> = (0..snap.dimension)
            .map(|k| format!("{:.17e}", snap.positions_m[i * snap.dimension + k]))
            .collect();
        writeln!(
            f,
            "{:?},{},{},{}",
            snap.kinds[i],
            snap.free_surface[i] as u8,
            u,
            p.join(",")
        )?;
    }
    f.flush()
}
