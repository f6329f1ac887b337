//! `isph`: run and check incompressible SPH cases.

use anyhow::Result;
use clap::{Parser, Subcommand};
use isph::driver::{self, RunOptions};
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

#[derive(Subcommand)]
enum Command {
    /// Run a case and write probes.csv, case.ron and summary.json.
    Run {
        /// Case file (RON).
        case: PathBuf,
        /// Output folder (default out/<case file stem>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override a case key: --set time.end_s=0.1 --set 'solver=Cg(tol: 1e-6)'
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Stop at this simulated time in s.
        #[arg(long)]
        until: Option<f64>,
        /// Write step N's PPE system (Matrix Market) and particles into the output folder.
        #[arg(long = "dump-ppe", value_name = "STEP")]
        dump_ppe: Option<u64>,
    },
    /// Parse and validate a case; print the resolved parameters and particle counts.
    Check {
        case: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
    },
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
            overrides,
            threads,
            until,
            dump_ppe,
        } => {
            if threads == Some(0) {
                anyhow::bail!("--threads: must be at least 1");
            }
            let options = RunOptions {
                case_path: case,
                out_dir: out,
                overrides,
                threads,
                until_s: until,
                progress: true,
                dump_ppe_step: dump_ppe,
            };
            let out_dir = options
                .out_dir
                .clone()
                .unwrap_or_else(|| driver::default_out_dir(&options.case_path));
            let s = driver::run_case(&options)?;
            println!(
                "{}: {} after {} steps, t = {:.4} s, {:.1} s wall, {:.2} us/particle-step, {:.1} solver iterations/step (max {}), outputs in {}",
                s.case, s.status, s.steps, s.sim_time_s, s.wall_time_s, s.us_per_particle_step,
                s.solver_iterations_mean, s.solver_iterations_max, out_dir.display()
            );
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
