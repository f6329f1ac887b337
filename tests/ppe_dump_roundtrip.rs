//! `isph run --dump-ppe STEP` writes that step's PPE system in Matrix Market format; read back,
//! it is exactly the system the solver saw (same run in the library, deterministic).

mod common;
use isph::prelude::*;
use isph::sim_core::matrix_market::read_symmetric_matrix;
use std::process::Command;

#[test]
fn ppe_dump_roundtrip() {
    let dir = common::temp_dir("ppe-dump");
    let case = common::case_path("dam_break_2d.ron");
    let out = Command::new(env!("CARGO_BIN_EXE_isph"))
        .args([
            "run",
            case.to_str().expect("utf8"),
            "--until",
            "0.003",
            "--dump-ppe",
            "3",
            "--out",
        ])
        .arg(&dir)
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dumped =
        read_symmetric_matrix(&std::fs::read_to_string(dir.join("ppe_step3.mtx")).expect("mtx"))
            .expect("parses");
    let rhs_text = std::fs::read_to_string(dir.join("ppe_step3_rhs.mtx")).expect("rhs");
    let rhs: Vec<f64> = rhs_text
        .lines()
        .filter(|l| !l.starts_with('%'))
        .skip(1)
        .map(|l| l.parse().expect("number"))
        .collect();

    let mut sim = Simulation::new(&common::load_case("dam_break_2d.ron", &[]));
    for _ in 0..3 {
        sim.step().expect("step");
    }
    let ppe = sim.world.resource::<PpeSystem>();
    assert_eq!(
        dumped, ppe.matrix,
        "matrix read back equals the assembled one"
    );
    assert_eq!(rhs, ppe.rhs);
    let particles = std::fs::read_to_string(dir.join("ppe_step3_particles.csv")).expect("csv");
    let unknowns = particles
        .lines()
        .skip(1)
        .filter(|l| l.split(',').nth(2) != Some("-1"))
        .count();
    assert_eq!(unknowns, ppe.matrix.rows);
}
