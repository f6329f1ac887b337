//! Running a case to disk: `probes.csv` (appended and flushed as the run goes, so a run that
//! fails keeps every sample up to its last good step), `case.ron` (the resolved case),
//! `summary.json` (written at the end, whatever the outcome), and the outputs of
//! [`crate::output`]: the Rerun recording, the VTK series, checkpoints and pictures.

use crate::output::checkpoint::{Checkpoint, CHECKPOINT_FILE};
use crate::output::{self, OutputPlan, Outputs};
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use sim_core::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use systems::ppe_assembly::{PpeDumpRequest, PpeSnapshot};
use systems::prelude::*;

/// Where the Rerun recording goes.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum RrdChoice {
    /// `recording.rrd` in the output folder (`recording_resumed_step<N>.rrd` on resume),
    /// unless the case sets `output.rerun: false`.
    #[default]
    Default,
    Path(PathBuf),
    Off,
}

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
    pub rrd: RrdChoice,
    /// Override the case's `output.color_by`.
    pub color_by: Option<ColorField>,
    /// Write `checkpoint.isph` every this many simulated seconds (and at the end).
    pub checkpoint_every_s: Option<f64>,
    /// Skip the VTK files and the pictures whatever the case says (quick runs, tests).
    pub no_vtk: bool,
    pub no_pictures: bool,
}

/// `isph resume DIR`: continue the run whose outputs are in `dir` from its checkpoint.
#[derive(Clone, Debug, Default)]
pub struct ResumeOptions {
    pub dir: PathBuf,
    pub threads: Option<usize>,
    /// Stop at this simulated time instead of the case's end time.
    pub until_s: Option<f64>,
    pub progress: bool,
    pub rrd: RrdChoice,
    pub no_vtk: bool,
    pub no_pictures: bool,
}

/// Load, validate and build a case; returns the case and its simulation.
pub fn load(options: &RunOptions) -> Result<(Case, Simulation)> {
    load_with(options, |_| {})
}

/// As [`load`], with `customise` called on the simulation before its schedule is built (to
/// register systems of one's own).
pub fn load_with(
    options: &RunOptions,
    customise: impl FnOnce(&mut Simulation),
) -> Result<(Case, Simulation)> {
    let mut case = Case::load_with_overrides(&options.case_path, &options.overrides)?;
    if let Some(t) = options.until_s {
        set_end_time(&mut case, t)?;
    }
    let sim = build(&case, customise)?;
    Ok((case, sim))
}

fn set_end_time(case: &mut Case, t: f64) -> Result<()> {
    if !(t.is_finite() && t > 0.0) {
        bail!("--until: must be a positive time in s, got {t}");
    }
    case.time.end_s = t;
    Ok(())
}

fn build(case: &Case, customise: impl FnOnce(&mut Simulation)) -> Result<Simulation> {
    let mut sim = Simulation::try_new(case).map_err(|e| {
        anyhow::anyhow!(
            "backend: {e} (the case or --backend asked for the GPU; use --backend cpu or auto)"
        )
    })?;
    customise(&mut sim);
    sim.initialize()
        .map_err(|e| anyhow::anyhow!("schedule: {e}"))?;
    Ok(sim)
}

pub fn default_out_dir(case_path: &Path) -> PathBuf {
    let stem = case_path
        .file_stem()
        .map_or("case".into(), |s| s.to_string_lossy().into_owned());
    PathBuf::from("out").join(stem)
}

fn in_pool<T: Send>(threads: Option<usize>, f: impl FnOnce() -> Result<T> + Send) -> Result<T> {
    match threads {
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .context("building the thread pool")?
            .install(f),
        None => f(),
    }
}

/// Run a case to its end time (or `until_s`), writing outputs. Returns the summary; a run
/// stopped by a fault is an error after its summary has been written.
pub fn run_case(options: &RunOptions) -> Result<Summary> {
    run_case_with(options, |_| {})
}

/// As [`run_case`], with `customise` called on the simulation before its schedule is built:
/// a program that adds its own systems runs them with every output of the `isph` command.
pub fn run_case_with(
    options: &RunOptions,
    customise: impl FnOnce(&mut Simulation) + Send,
) -> Result<Summary> {
    in_pool(options.threads, || {
        let (case, sim) = load_with(options, customise)?;
        let out_dir = options
            .out_dir
            .clone()
            .unwrap_or_else(|| default_out_dir(&options.case_path));
        std::fs::create_dir_all(&out_dir)
            .with_context(|| format!("creating {}", out_dir.display()))?;
        if let Some(t) = options.checkpoint_every_s {
            if !(t.is_finite() && t > 0.0) {
                bail!("--checkpoint-every: must be a positive time in s, got {t}");
            }
        }
        let plan = plan_for(
            &case,
            &out_dir,
            options.rrd.clone(),
            options.color_by,
            options.checkpoint_every_s,
            options.no_vtk,
            options.no_pictures,
            "recording.rrd",
        );
        execute(
            case,
            sim,
            &out_dir,
            plan,
            None,
            options.progress,
            options.dump_ppe_step,
        )
    })
}

/// Continue a run from `DIR/checkpoint.isph`: the same case, state and output series; the run
/// goes on exactly as if it had not been stopped.
pub fn resume_case(options: &ResumeOptions) -> Result<Summary> {
    in_pool(options.threads, || {
        let dir = &options.dir;
        let path = dir.join(CHECKPOINT_FILE);
        if !path.exists() {
            bail!(
                "{}: no checkpoint to resume from (runs write one with --checkpoint-every T)",
                path.display()
            );
        }
        let checkpoint = Checkpoint::read(&path)?;
        let file = format!("{} (the case inside it)", path.display());
        let mut case = Case::from_text(&checkpoint.case_ron, &file)?;
        if let Some(t) = options.until_s {
            set_end_time(&mut case, t)?;
        }
        let mut sim = build(&case, |_| {})?;
        checkpoint
            .restore(&mut sim)
            .with_context(|| format!("restoring {}", path.display()))?;
        let names = sim.world.resource::<ProbeLog>().names.clone();
        output::rewrite_probes_csv(&dir.join("probes.csv"), &names, &checkpoint.probe_rows)?;
        let every = checkpoint.outputs.checkpoint_every_s;
        let rrd_name = format!("recording_resumed_step{}.rrd", checkpoint.step);
        let plan = plan_for(
            &case,
            dir,
            options.rrd.clone(),
            None,
            every.is_finite().then_some(every),
            options.no_vtk,
            options.no_pictures,
            &rrd_name,
        );
        execute(
            case,
            sim,
            dir,
            plan,
            Some(checkpoint),
            options.progress,
            None,
        )
    })
}

#[allow(clippy::too_many_arguments)]
fn plan_for(
    case: &Case,
    dir: &Path,
    rrd: RrdChoice,
    color_by: Option<ColorField>,
    checkpoint_every_s: Option<f64>,
    no_vtk: bool,
    no_pictures: bool,
    rrd_name: &str,
) -> OutputPlan {
    let o = &case.output;
    OutputPlan {
        rrd: match rrd {
            RrdChoice::Default if o.rerun => Some(dir.join(rrd_name)),
            RrdChoice::Default | RrdChoice::Off => None,
            RrdChoice::Path(p) => Some(p),
        },
        vtk: o.vtk && !no_vtk,
        pictures: o.pictures && !no_pictures,
        color_by: color_by.unwrap_or(o.color_by),
        frame_interval_s: o.frame_interval_s,
        checkpoint_every_s,
        probe_references: o.probe_references.clone(),
        probe_units: case
            .probes
            .iter()
            .map(|p| {
                let unit = match p {
                    Probe::Pressure { .. } => "Pa",
                    Probe::WaterHeight { .. } | Probe::Front { .. } => "m",
                    Probe::Velocity { .. } => "m/s",
                };
                (p.name().to_string(), unit)
            })
            .collect(),
    }
}

fn execute(
    case: Case,
    mut sim: Simulation,
    out_dir: &Path,
    plan: OutputPlan,
    resumed: Option<Checkpoint>,
    progress: bool,
    dump_ppe_step: Option<u64>,
) -> Result<Summary> {
    let resolved = ron::ser::to_string_pretty(&case, ron::ser::PrettyConfig::default())
        .context("serialising the resolved case")?;
    std::fs::write(out_dir.join("case.ron"), &resolved).context("writing case.ron")?;
    let probes_path = out_dir.join("probes.csv");
    let names = sim.world.resource::<ProbeLog>().names.clone();
    let mut written_rows = 0usize;
    let mut probes = if let Some(c) = &resumed {
        written_rows = c.probe_rows.len();
        std::io::BufWriter::new(
            std::fs::OpenOptions::new()
                .append(true)
                .open(&probes_path)
                .with_context(|| format!("opening {}", probes_path.display()))?,
        )
    } else {
        let mut f = std::io::BufWriter::new(
            std::fs::File::create(&probes_path)
                .with_context(|| format!("creating {}", probes_path.display()))?,
        );
        writeln!(f, "t,{}", names.join(",")).context("writing probes.csv")?;
        f.flush()?;
        f
    };
    let mut outputs = Outputs::start(
        out_dir,
        plan,
        &resolved,
        &mut sim,
        resumed.as_ref().map(|c| &c.outputs),
    )?;

    sim.world.insert_resource(PpeDumpRequest(dump_ppe_step));
    let end_s = case.time.end_s;
    let bar = if progress {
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
    let mut failures_reported = sim.world.resource::<SolverStats>().failures;
    let mut io_error: Option<anyhow::Error> = None;
    let result = sim.run_until(end_s, |sim| {
        if sim.world.resource::<RunFault>().0.is_some() {
            return; // keep the last good outputs
        }
        let log = sim.world.resource::<ProbeLog>();
        for row in &log.rows[written_rows..] {
            let line: Vec<String> = row.iter().map(|v| format!("{v:.9e}")).collect();
            if let Err(e) = writeln!(probes, "{}", line.join(",")) {
                io_error.get_or_insert(e.into());
            }
        }
        if log.rows.len() > written_rows {
            written_rows = log.rows.len();
            if let Err(e) = probes.flush() {
                io_error.get_or_insert(e.into());
            }
        }
        if io_error.is_none() {
            if let Err(e) = outputs.after_step(sim) {
                io_error = Some(e);
            }
        }
        let clock = sim.world.resource::<SimClock>();
        if dump_ppe_step == Some(clock.step) {
            if let Err(e) = write_ppe_dump(sim.world.resource::<PpeSnapshot>(), out_dir) {
                io_error.get_or_insert(e.into());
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
            bar.set_position(((clock.time_s / end_s) * 1000.0) as u64);
            bar.set_message(format!(
                "t={:.4}s step={} dt={:.2e}s ({}) solver it={}",
                clock.time_s, clock.step, clock.dt_s, clock.dt_limit, stats.last_iterations
            ));
        }
    });
    bar.finish_and_clear();
    if let Some(e) = io_error {
        return Err(e.context(format!("writing the outputs in {}", out_dir.display())));
    }
    outputs.finish(&mut sim, result.is_ok())?;
    let wall_s = outputs.wall_time_s();
    let status = match &result {
        Ok(()) => "completed".to_string(),
        Err(f) => format!("failed at step {} in {}: {}", f.step, f.stage, f.message),
    };
    let mut summary = Summary::collect(&sim, &case.name, status, wall_s);
    summary.output_wall_time_s = outputs.output_wall_s;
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
