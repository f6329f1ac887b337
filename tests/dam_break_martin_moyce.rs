//! Dam break 2D against Martin & Moyce (1952), n^2 = 2, a = 2.25 in series, T <= 3.5:
//! mean |Z_sim - Z_exp| of the surge front. Prints the figure.

mod common;
use isph::prelude::*;

/// Bound on the mean front error: the target of the ISPH core issue, the figure SPlisHSPlasH
/// DFSPH measured on this scene here (0.33 to 0.35, `../shared/peers/dam_break_2d.csv`).
const FRONT_MAE_BOUND: f64 = 0.35;

fn experiment() -> Vec<(f64, f64)> {
    let text =
        std::fs::read_to_string(common::validation_file("martin_moyce_1952_surge_front.csv"))
            .expect("../shared/validation/martin_moyce_1952_surge_front.csv");
    let mut lines = text.lines().filter(|l| !l.starts_with('#'));
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect("column");
    let (ds, tc, zc) = (col("dataset"), col("T"), col("Z_x_over_a"));
    lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[ds] == "MM1952_n2=2_a=2.25in")
        .map(|f| {
            (
                f[tc].parse::<f64>().expect("T"),
                f[zc].parse::<f64>().expect("Z"),
            )
        })
        .filter(|(t, _)| *t <= 3.5)
        .collect()
}

#[test]
fn dam_break_2d_front_matches_martin_moyce() {
    let exp = experiment();
    assert_eq!(exp.len(), 5, "five points with T <= 3.5");
    let case_path = common::case_path("dam_break_2d.ron");
    let case = Case::load(&case_path).expect("case");
    let a = case.fluid_blocks[0].max_m[0];
    let out = common::temp_dir("dam-break");
    let summary = run_case(&RunOptions {
        case_path,
        out_dir: Some(out.to_path_buf()),
        ..Default::default()
    })
    .expect("run completes");
    assert_eq!(summary.status, "completed");
    assert_eq!(summary.wall_guard_events, 0, "the wall guard fired");
    let (header, rows) = common::read_probes(&out.join("probes.csv"));
    let col = header
        .iter()
        .position(|h| h == "front")
        .expect("front probe");
    let t_scale = (2.0 * 9.81 / a).sqrt();
    let mut sum = 0.0;
    for (t_exp, z_exp) in &exp {
        let z = common::interpolate(&rows, col, t_exp / t_scale).expect("run reaches T") / a;
        println!("T = {t_exp:.3}: Z_sim = {z:.3}, Z_exp = {z_exp:.3}");
        sum += (z - z_exp).abs();
    }
    let mae = sum / exp.len() as f64;
    println!(
        "dam break 2D front: mean |Z_sim - Z_exp| = {mae:.3} over T <= 3.5 ({} fluid particles)",
        summary.particles.fluid
    );
    assert!(
        mae <= FRONT_MAE_BOUND,
        "front error {mae:.3} above {FRONT_MAE_BOUND}"
    );
    // The front must move: an unmoving column would have error ~1.5.
    let z_end = rows.last().expect("rows")[col] / a;
    assert!(z_end > 3.5, "front at the end {z_end}");
}
