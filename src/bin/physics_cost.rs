//! What each optional physics system costs a step: the default dam break (5,000 fluid
//! particles) run for a fixed number of steps with the case's physics list varied, in one
//! process, alternating, median of the repeats. A system the case does not use is not in the
//! schedule, so the `forces` stage of a case without viscosity holds gravity alone.
//!
//! `cargo run --release --bin physics_cost [-- --steps 100 --repeats 3]`

use isph::prelude::*;
use std::time::Instant;

/// The report's options (a bad value stops with clap's message and exit 2).
#[derive(clap::Parser)]
#[command(about = "What each optional physics system costs a step of the default dam break")]
struct Args {
    /// Steps of each run.
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Runs of each variant (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
}

fn main() {
    let args = <Args as clap::Parser>::parse();
    let (steps, repeats) = (args.steps, args.repeats);
    let variants: [(&str, &[&str]); 4] = [
        ("default (gravity, viscosity, shifting)", &[]),
        ("no viscosity", &["viscosity=false"]),
        ("no shifting", &["shifting=None"]),
        (
            "no viscosity, no shifting",
            &["viscosity=false", "shifting=None"],
        ),
    ];
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/cases/dam_break_2d.ron");
    let mut times: Vec<Vec<(f64, f64, usize)>> = vec![Vec::new(); variants.len()];
    for _ in 0..repeats {
        for (k, (_, set)) in variants.iter().enumerate() {
            let o: Vec<String> = set.iter().map(|s| s.to_string()).collect();
            let case = Case::load_with_overrides(&path, &o).expect("case");
            let mut sim = Simulation::new(&case);
            sim.initialize().expect("schedule");
            let systems = sim.schedule.systems_len();
            let start = Instant::now();
            for _ in 0..steps {
                sim.step().expect("step");
            }
            let wall = start.elapsed().as_secs_f64();
            let forces = sim.world.resource::<StageTimers>().seconds[Stage::Forces as usize];
            times[k].push((wall, forces, systems));
        }
    }
    println!("| physics | systems in the schedule | wall per step (ms) | forces stage per step (ms) | wall vs default |");
    println!("|---|---|---|---|---|");
    let median = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    let base = median(&mut times[0].iter().map(|t| t.0).collect());
    for (k, (label, _)) in variants.iter().enumerate() {
        let wall = median(&mut times[k].iter().map(|t| t.0).collect());
        let forces = median(&mut times[k].iter().map(|t| t.1).collect());
        println!(
            "| {label} | {} | {:.2} | {:.3} | {:.3} |",
            times[k][0].2,
            1e3 * wall / steps as f64,
            1e3 * forces / steps as f64,
            wall / base
        );
    }
}
