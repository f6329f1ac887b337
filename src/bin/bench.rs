//! Benchmark report (not a pass/fail test): per-stage time and microseconds per particle-step
//! of dam_break_2d at about 16k, 64k and 256k fluid particles and dam_break_3d at about 64k,
//! with bytes per particle and the ECS bookkeeping share; optionally the time to solution of
//! dam_break_2d at about 20k fluid particles to T = 3.5.
//!
//! `cargo run --release --bin bench [-- --steps N] [--solver RON] [--time-to-solution]`
//! (`--solver 'Mgcg(levels: 3)'` runs every scene with that pressure solver).

use isph::prelude::*;
use std::path::PathBuf;
use std::time::Instant;

fn case(name: &str, overrides: &[String]) -> Case {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("assets/cases")
        .join(name);
    // A bad `--solver` stops here, before the scene runs, with the case's error.
    Case::load_with_overrides(&path, overrides).unwrap_or_else(|e| {
        eprintln!("error: {e}");
        std::process::exit(2)
    })
}

fn report(label: &str, case: Case, warmup: usize, steps: usize) {
    let mut sim = Simulation::new(&case);
    sim.initialize().expect("schedule");
    for _ in 0..warmup {
        sim.step().expect("warm-up step");
    }
    let t0 = sim.world.resource::<StageTimers>().clone();
    let it0 = sim.world.resource::<SolverStats>().iterations_total;
    let wall = Instant::now();
    for _ in 0..steps {
        sim.step().expect("step");
    }
    let wall_s = wall.elapsed().as_secs_f64();
    let t1 = sim.world.resource::<StageTimers>().clone();
    let its = sim.world.resource::<SolverStats>().iterations_total - it0;
    let fluid = sim.particle_counts.fluid as f64;
    let total: f64 = (0..7).map(|k| t1.seconds[k] - t0.seconds[k]).sum();
    print!(
        "{label:<22} fluid {:>8}  us/particle-step {:>7.2}  ",
        fluid as usize,
        total * 1e6 / (fluid * steps as f64)
    );
    print!(
        "cg it/step {:>6.1}  bytes/particle {:>6.0}  ecs share {:>5.1}%  |",
        its as f64 / steps as f64,
        sim.memory_bytes() as f64 / sim.particle_counts.total() as f64,
        100.0 * (t1.ecs_sync_s - t0.ecs_sync_s) / total
    );
    for s in Stage::ALL {
        print!(
            " {} {:.1}ms",
            s.name(),
            1e3 * (t1.seconds[s as usize] - t0.seconds[s as usize]) / steps as f64
        );
    }
    println!("  (wall {wall_s:.1} s for {steps} steps)");
}

/// The report's options (a bad value stops with clap's message and exit 2).
#[derive(clap::Parser)]
#[command(about = "Per-stage benchmark report of the dam breaks on the CPU")]
struct Args {
    /// Timed steps per scene.
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// The pressure solver of every scene, as in a case file (`Mgcg(levels: 3)`).
    #[arg(long, value_name = "RON")]
    solver: Option<String>,
    /// Also run dam_break_2d at about 20k fluid particles to T = 3.5.
    #[arg(long)]
    time_to_solution: bool,
}

fn main() {
    let args = <Args as clap::Parser>::parse();
    let steps = args.steps;
    let mut extra: Vec<String> = vec![];
    if let Some(solver) = &args.solver {
        extra.push(format!("solver={solver}"));
    }
    let with = |mut v: Vec<String>| {
        v.extend(extra.iter().cloned());
        v
    };
    println!("threads: {}", rayon::current_num_threads());
    let a = 0.146;
    for (per_a, label) in [
        (90.0, "dam_break_2d ~16k"),
        (180.0, "dam_break_2d ~64k"),
        (360.0, "dam_break_2d ~256k"),
    ] {
        let dx = a / per_a;
        report(
            label,
            case("dam_break_2d.ron", &with(vec![format!("spacing_m={dx}")])),
            3,
            steps,
        );
    }
    report(
        "dam_break_3d ~64k",
        case(
            "dam_break_3d.ron",
            &with(vec![format!("spacing_m={}", a / 40.0)]),
        ),
        3,
        steps,
    );
    if args.time_to_solution {
        let c = case(
            "dam_break_2d.ron",
            &with(vec![format!("spacing_m={}", a / 100.0)]),
        );
        let mut sim = Simulation::new(&c);
        let wall = Instant::now();
        sim.run_until(c.time.end_s, |_| {}).expect("run");
        let stats = sim.world.resource::<SolverStats>();
        println!(
            "time to solution: dam_break_2d {} fluid particles to T = 3.5: {:.1} s wall, {} steps, {:.1} cg it/step",
            sim.particle_counts.fluid,
            wall.elapsed().as_secs_f64(),
            sim.steps(),
            stats.iterations_total as f64 / stats.solves.max(1) as f64
        );
    }
}
