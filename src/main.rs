//! `isph`: run and check incompressible SPH cases.

use anyhow::Result;
use clap::{Parser, Subcommand};
use isph::driver::{self, ResumeOptions, RrdChoice, RunOptions};
use isph::sim_core::case::ColorField;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "isph",
    version,
    about = "Incompressible SPH (projection method) on a bevy_ecs schedule"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Output flags shared by `run` and `resume`.
#[derive(clap::Args, Clone, Debug, Default)]
struct OutputFlags {
    /// Write the Rerun recording here (default DIR/recording.rrd).
    #[arg(long, value_name = "PATH", conflicts_with = "no_rrd")]
    rrd: Option<PathBuf>,
    /// Write no Rerun recording.
    #[arg(long)]
    no_rrd: bool,
    /// Write no VTK files.
    #[arg(long)]
    no_vtk: bool,
    /// Write no end-of-run pictures.
    #[arg(long)]
    no_pictures: bool,
}

impl OutputFlags {
    fn rrd(&self) -> RrdChoice {
        match (&self.rrd, self.no_rrd) {
            (_, true) => RrdChoice::Off,
            (Some(p), _) => RrdChoice::Path(p.clone()),
            _ => RrdChoice::Default,
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run a case: probes.csv, case.ron, summary.json, recording.rrd (Rerun), particles.pvd and
    /// frames/ (ParaView), snapshot.png and probe_<name>.png, and checkpoints on request.
    Run {
        /// Case file (RON).
        case: PathBuf,
        /// Output folder (default out/<case file stem>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override a case key: --set time.end_s=0.1 --set 'solver=Cg(tol: 1e-6)'
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// Where the heavy kernels run: cpu, gpu (wgpu; an error without an adapter) or
        /// auto (the GPU if found). Overrides the case's `backend` key.
        #[arg(long, value_enum)]
        backend: Option<BackendArg>,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Stop at this simulated time in s.
        #[arg(long)]
        until: Option<f64>,
        /// Write step N's PPE system (Matrix Market) and particles into the output folder.
        #[arg(long = "dump-ppe", value_name = "STEP")]
        dump_ppe: Option<u64>,
        /// Colour the particles by: pressure_pa, speed_m_s, kind, free_surface, neighbours.
        #[arg(long = "color-by", value_name = "FIELD", value_parser = parse_color_field)]
        color_by: Option<ColorField>,
        /// Write DIR/checkpoint.isph every T simulated seconds and at the end (resume with
        /// `isph resume DIR`).
        #[arg(long = "checkpoint-every", value_name = "T")]
        checkpoint_every: Option<f64>,
        #[command(flatten)]
        outputs: OutputFlags,
    },
    /// Continue a run from DIR/checkpoint.isph, bit for bit as if it had not stopped.
    Resume {
        /// The run's output folder.
        dir: PathBuf,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Stop at this simulated time in s (default: the case's end time).
        #[arg(long)]
        until: Option<f64>,
        #[command(flatten)]
        outputs: OutputFlags,
    },
    /// Run a study (assets/studies/*.ron): a case over resolutions and solver settings;
    /// writes study.csv and study.svg (error against wall time, log-log).
    Study {
        study: PathBuf,
        /// Output folder (default out/study_<file stem>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Score the runs already in the output folder instead of running them.
        #[arg(long)]
        rescore: bool,
    },
    /// Parse and validate a case; print the resolved parameters and particle counts.
    Check {
        case: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
    },
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum BackendArg {
    Cpu,
    Gpu,
    Auto,
}

impl BackendArg {
    /// The case key's value (`backend: Gpu`).
    fn case_value(self) -> &'static str {
        match self {
            BackendArg::Cpu => "Cpu",
            BackendArg::Gpu => "Gpu",
            BackendArg::Auto => "Auto",
        }
    }
}

fn parse_color_field(name: &str) -> Result<ColorField, String> {
    ColorField::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = ColorField::ALL.iter().map(|f| f.name()).collect();
        format!("unknown field {name:?}; one of {}", names.join(", "))
    })
}

fn print_summary(s: &isph::systems::summary::Summary, out_dir: &std::path::Path) {
    println!(
        "{}: {} after {} steps, t = {:.4} s, {:.1} s wall, {:.2} us/particle-step, {:.1} solver iterations/step (max {}), outputs in {}",
        s.case, s.status, s.steps, s.sim_time_s, s.wall_time_s, s.us_per_particle_step,
        s.solver_iterations_mean, s.solver_iterations_max, out_dir.display()
    );
}

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    match Cli::parse().command {
        Command::Run {
            case,
            out,
            mut overrides,
            backend,
            threads,
            until,
            dump_ppe,
            color_by,
            checkpoint_every,
            outputs,
        } => {
            if threads == Some(0) {
                anyhow::bail!("--threads: must be at least 1");
            }
            if let Some(b) = backend {
                overrides.push(format!("backend={}", b.case_value()));
            }
            let options = RunOptions {
                case_path: case,
                out_dir: out,
                overrides,
                threads,
                until_s: until,
                progress: true,
                dump_ppe_step: dump_ppe,
                rrd: outputs.rrd(),
                color_by,
                checkpoint_every_s: checkpoint_every,
                no_vtk: outputs.no_vtk,
                no_pictures: outputs.no_pictures,
            };
            let out_dir = options
                .out_dir
                .clone()
                .unwrap_or_else(|| driver::default_out_dir(&options.case_path));
            let s = driver::run_case(&options)?;
            print_summary(&s, &out_dir);
            Ok(())
        }
        Command::Resume {
            dir,
            threads,
            until,
            outputs,
        } => {
            if threads == Some(0) {
                anyhow::bail!("--threads: must be at least 1");
            }
            let options = ResumeOptions {
                dir: dir.clone(),
                threads,
                until_s: until,
                progress: true,
                rrd: outputs.rrd(),
                no_vtk: outputs.no_vtk,
                no_pictures: outputs.no_pictures,
            };
            let s = driver::resume_case(&options)?;
            print_summary(&s, &dir);
            Ok(())
        }
        Command::Study {
            study,
            out,
            threads,
            rescore,
        } => {
            let out_dir = out.unwrap_or_else(|| isph::study::default_out_dir(&study));
            let rows = if rescore {
                isph::study::rescore_study(&study, &out_dir)?
            } else {
                isph::study::run_study(&study, &out_dir, threads)?
            };
            println!(
                "series,point,fluid_particles,wall_s,error,error_vs_finest,observed_order,status"
            );
            for r in &rows {
                println!(
                    "{},{},{},{:.1},{:.4e},{:.4e},{:.2},{}",
                    r.series,
                    r.point,
                    r.fluid_particles,
                    r.wall_s,
                    r.error,
                    r.error_vs_finest,
                    r.observed_order,
                    r.status
                );
            }
            println!("wrote {}/study.csv and study.svg", out_dir.display());
            Ok(())
        }
        Command::Check { case, overrides } => {
            let options = RunOptions {
                case_path: case,
                overrides,
                ..Default::default()
            };
            let (case, sim) = driver::load(&options)?;
            let text = ron::ser::to_string_pretty(&case, ron::ser::PrettyConfig::default())?;
            println!("{text}");
            let c = sim.particle_counts;
            println!(
                "particles: fluid {}, wall {}, dummy {} (total {}); support radius {} m; cells {}",
                c.fluid,
                c.wall,
                c.dummy,
                c.total(),
                case.support_radius_m(),
                sim.world
                    .resource::<isph::sim_core::resources::GridIndex>()
                    .grid
                    .cell_count()
            );
            println!("ok");
            Ok(())
        }
    }
}
