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

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|k| args.get(k + 1))
            .cloned()
    };
    let until: f64 = value("--until").map_or(0.1, |s| s.parse().expect("--until T"));
    let repeats: usize = value("--repeats").map_or(3, |s| s.parse().expect("--repeats N"));
    let overrides: Vec<String> = args
        .windows(2)
        .filter(|w| w[0] == "--set")
        .map(|w| w[1].clone())
        .collect();
    let case_path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/cases/dam_break_2d.ron");
    let frame_interval_s = Case::load_with_overrides(&case_path, &overrides)
        .expect("case")
        .output
        .frame_interval_s;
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
