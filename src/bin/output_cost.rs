//! Benchmark report (not a pass/fail test): what writing the outputs costs a run. Runs
//! dam_break_2d (the default case, 5,000 fluid particles; or `--set` overrides) to `--until`
//! with no outputs, with the Rerun recording only, with the VTK series only, with a checkpoint
//! every frame interval, and with recording, VTK and pictures, alternating the configurations `--repeats` times, and prints the median wall
//! time of each, its ratio to the run without outputs, and the size of what was written.
//!
//! `cargo run --release --bin output_cost [-- --until 0.1 --repeats 3 --set spacing_m=0.00146]`

use isph::prelude::*;
use std::path::{Path, PathBuf};

fn dir_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| {
            let p = e.path();
            if p.is_dir() {
                dir_bytes(&p)
            } else {
                e.metadata().map_or(0, |m| m.len())
            }
        })
        .sum()
}

/// The report's options (a bad value stops with clap's message and exit 2).
#[derive(clap::Parser)]
#[command(about = "What writing the outputs costs a run of the default dam break")]
struct Args {
    /// Simulated time of each run, s.
    #[arg(long, value_name = "T", default_value_t = 0.1)]
    until: f64,
    /// Runs of each configuration (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Case overrides, as `isph run --set KEY=VALUE`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

fn main() {
    let args = <Args as clap::Parser>::parse();
    let (until, repeats, overrides) = (args.until, args.repeats, args.overrides);
    if !(until > 0.0) || repeats == 0 {
        eprintln!("error: --until must be a positive time and --repeats at least 1");
        std::process::exit(2);
    }
    let case_path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/cases/dam_break_2d.ron");
    let frame_interval_s = match Case::load_with_overrides(&case_path, &overrides) {
        Ok(case) => case.output.frame_interval_s,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let root = std::env::temp_dir().join(format!("isph-output-cost-{}", std::process::id()));
    // (label, rrd, vtk, pictures, checkpoint every frame interval)
    let configs = [
        ("none", false, false, false, false),
        ("rerun", true, false, false, false),
        ("vtk", false, true, false, false),
        ("ckpt", false, false, false, true),
        ("all", true, true, true, false),
    ];
    let mut walls: Vec<Vec<f64>> = vec![Vec::new(); configs.len()];
    let mut sizes = vec![0u64; configs.len()];
    let mut steps = 0;
    let mut fluid = 0;
    for _ in 0..repeats {
        for (k, (label, rrd, vtk, pictures, ckpt)) in configs.iter().enumerate() {
            let out = root.join(label);
            let _ = std::fs::remove_dir_all(&out);
            let options = RunOptions {
                case_path: case_path.clone(),
                out_dir: Some(out.clone()),
                overrides: overrides.clone(),
                until_s: Some(until),
                rrd: if *rrd {
                    RrdChoice::Default
                } else {
                    RrdChoice::Off
                },
                no_vtk: !vtk,
                no_pictures: !pictures,
                checkpoint_every_s: ckpt.then_some(frame_interval_s),
                ..Default::default()
            };
            let s = run_case(&options).expect("run");
            walls[k].push(s.wall_time_s);
            sizes[k] = dir_bytes(&out);
            steps = s.steps;
            fluid = s.particles.fluid;
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let base = median(&mut walls[0].clone());
    println!(
        "dam_break_2d {fluid} fluid particles to t = {until} s ({steps} steps), frames every {} s, {} threads, median of {repeats}:",
        frame_interval_s,
        rayon::current_num_threads()
    );
    for (k, (label, ..)) in configs.iter().enumerate() {
        let m = median(&mut walls[k]);
        println!(
            "  {label:<6} wall {m:>7.2} s  ratio {:>5.3}  output folder {:>8.1} MB",
            m / base,
            sizes[k] as f64 / 1e6
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}
