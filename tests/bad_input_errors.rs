//! Each kind of bad input gives a clear error naming the file and the line/column or the key,
//! and a non-zero exit, never a panic.

mod common;
use std::process::Command;

const GOOD: &str = r#"Case(
    version: 1,
    dimension: 2,
    spacing_m: 0.01,
    fluid: (density_kg_m3: 1000.0, kinematic_viscosity_m2_s: 1.0e-6),
    gravity_m_s2: [0.0, -9.81],
    tank: (size_m: [0.4, 0.3]),
    fluid_blocks: [(min_m: [0.0, 0.0], max_m: [0.1, 0.1])],
    time: (end_s: 0.01),
)"#;

fn isph(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_isph"))
        .args(args)
        .output()
        .expect("runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!text.contains("panicked"), "must not panic:\n{text}");
    (out.status.code().unwrap_or(-1), text)
}

/// `isph run` of the default dam break into a fresh folder, with extra arguments.
fn run_dam_break(tag: &str, extra: &[&str]) -> (i32, String, common::TempDir) {
    let dir = common::temp_dir(tag);
    let case = common::case_path("dam_break_2d.ron");
    let mut args = vec![
        "run",
        case.to_str().expect("utf8"),
        "--out",
        dir.to_str().expect("utf8"),
    ];
    args.extend_from_slice(extra);
    let (code, out) = isph(&args);
    (code, out, dir)
}

fn check_case(tag: &str, text: &str, expect: &[&str]) {
    let dir = common::temp_dir(&format!("bad-input-{tag}"));
    let path = dir.join(format!("{tag}.ron"));
    std::fs::write(&path, text).expect("write");
    let (code, out) = isph(&["check", path.to_str().expect("utf8")]);
    assert_ne!(code, 0, "{tag}: must fail\n{out}");
    assert!(
        out.contains(&format!("{tag}.ron")),
        "{tag}: error must name the file:\n{out}"
    );
    for e in expect {
        assert!(out.contains(e), "{tag}: error must contain {e:?}:\n{out}");
    }
}

#[test]
fn good_case_checks() {
    let dir = common::temp_dir("good-input");
    let path = dir.join("good.ron");
    std::fs::write(&path, GOOD).expect("write");
    let (code, out) = isph(&["check", path.to_str().expect("utf8")]);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("particles: fluid 100"), "{out}");
}

#[test]
fn syntax_error_names_line_and_column() {
    check_case(
        "syntax",
        &GOOD.replace("spacing_m: 0.01,", "spacing_m: 0.01,,"),
        &["syntax.ron:4:"],
    );
}

#[test]
fn unknown_key_is_an_error() {
    check_case(
        "unknown",
        &GOOD.replace("spacing_m: 0.01,", "spacing_m: 0.01,\n    spaceing: 2,"),
        &["spaceing", ":5:"],
    );
}

#[test]
fn unknown_key_inside_a_variant_is_an_error() {
    check_case(
        "variantkey",
        &GOOD.replace(
            "time: (end_s: 0.01),",
            "time: (end_s: 0.01),\n    solver: Cg(tol: 1e-6, max_iters: 10),",
        ),
        &["max_iters", ":10:"],
    );
}

/// Under `Warn` a solve that stops at max_iter continues, warns, and is counted.
#[test]
fn warn_policy_continues_and_counts() {
    let (code, out, dir) = run_dam_break(
        "warn-policy",
        &[
            "--until",
            "0.002",
            "--set",
            "solver=Cg(tol: 1e-12, max_iter: 2)",
            "--set",
            "on_solver_failure=Warn",
        ],
    );
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("warning: step 1"), "{out}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).expect("summary"))
            .expect("json");
    assert_eq!(summary["status"], "completed");
    let steps = summary["steps"].as_u64().expect("steps");
    assert!(steps >= 1);
    assert_eq!(summary["solver_failures"].as_u64(), Some(steps));
}

#[test]
fn asymmetric_multigrid_smoothing_is_an_error() {
    check_case(
        "mgsmooth",
        &GOOD.replace(
            "time: (end_s: 0.01),",
            "time: (end_s: 0.01),\n    solver: Mgcg(pre_smooth: 1, post_smooth: 2),",
        ),
        &["solver.pre_smooth", "symmetric"],
    );
}

#[test]
fn multigrid_levels_beyond_the_grid_and_bad_damping_are_errors() {
    check_case(
        "mglevels",
        &GOOD.replace(
            "time: (end_s: 0.01),",
            "time: (end_s: 0.01),\n    solver: Mgcg(levels: 16),",
        ),
        &["solver.levels", "background cells", "got 16"],
    );
    check_case(
        "mgzero",
        &GOOD.replace(
            "time: (end_s: 0.01),",
            "time: (end_s: 0.01),\n    solver: Mgcg(levels: 0),",
        ),
        &["solver.levels"],
    );
    for bad in ["0.0", "1.5", "-0.3"] {
        check_case(
            "mgdamping",
            &GOOD.replace(
                "time: (end_s: 0.01),",
                &format!("time: (end_s: 0.01),\n    solver: Mgcg(damping: {bad}),"),
            ),
            &["solver.damping", "(0, 1]"],
        );
    }
    check_case(
        "mgsmoothzero",
        &GOOD.replace(
            "time: (end_s: 0.01),",
            "time: (end_s: 0.01),\n    solver: Mgcg(pre_smooth: 0, post_smooth: 0),",
        ),
        &["solver.pre_smooth"],
    );
}

#[test]
fn wrong_type_is_an_error() {
    check_case(
        "wrongtype",
        &GOOD.replace("spacing_m: 0.01,", "spacing_m: \"small\","),
        &[":4:"],
    );
}

#[test]
fn negative_or_zero_spacing_is_an_error() {
    check_case(
        "negative",
        &GOOD.replace("spacing_m: 0.01,", "spacing_m: -0.01,"),
        &["spacing_m", "positive"],
    );
    check_case(
        "zero",
        &GOOD.replace("spacing_m: 0.01,", "spacing_m: 0.0,"),
        &["spacing_m"],
    );
}

#[test]
fn fluid_outside_the_tank_is_an_error() {
    check_case(
        "outside",
        &GOOD.replace("max_m: [0.1, 0.1]", "max_m: [0.5, 0.1]"),
        &["fluid_blocks[0]", "outside the tank"],
    );
}

#[test]
fn no_fluid_is_an_error() {
    check_case(
        "nofluid",
        &GOOD.replace(
            "fluid_blocks: [(min_m: [0.0, 0.0], max_m: [0.1, 0.1])],",
            "fluid_blocks: [],",
        ),
        &["fluid_blocks", "no fluid"],
    );
}

#[test]
fn support_radius_that_does_not_fit_the_grid_is_an_error() {
    check_case(
        "support",
        &GOOD.replace("size_m: [0.4, 0.3]", "size_m: [0.4, 0.04]"),
        &["tank.size_m", "support radius"],
    );
}

#[test]
fn wrong_version_is_an_error() {
    check_case(
        "version",
        &GOOD.replace("version: 1,", "version: 7,"),
        &["version", "reads case version 1"],
    );
}

#[test]
fn bad_override_names_the_key() {
    let case = common::case_path("dam_break_2d.ron");
    let (code, out) = isph(&[
        "check",
        case.to_str().expect("utf8"),
        "--set",
        "time.end_z=1.0",
    ]);
    assert_ne!(code, 0);
    assert!(
        out.contains("end_z") && out.contains("dam_break_2d.ron"),
        "{out}"
    );
    let (code, out) = isph(&[
        "check",
        case.to_str().expect("utf8"),
        "--set",
        "spacing_m=-1.0",
    ]);
    assert_ne!(code, 0);
    assert!(out.contains("spacing_m"), "{out}");
    for (set, key) in [
        ("ppe.relaxation_time_s=-1e-4", "ppe.relaxation_time_s"),
        ("backend=Tpu", "Tpu"),
        ("gpu.spmv=Ell", "Ell"),
        ("gpu.operator=Implicit", "Implicit"),
        ("gpu.corrector=Cpu", "Cpu"),
        ("gpu.viscosity=Gpu", "Gpu"),
        ("gpu.shifting=Yes", "Yes"),
        // The dam break has a free surface, where the split kick is not stable.
        ("time.integrator=KickDriftKick", "time.integrator"),
        ("time.integrator=Leapfrog", "Leapfrog"),
        (
            "shifting=Some(Lind(tensile_correction: -0.2))",
            "shifting.tensile_correction",
        ),
    ] {
        let (code, out) = isph(&["check", case.to_str().expect("utf8"), "--set", set]);
        assert_ne!(code, 0, "{set}: {out}");
        assert!(out.contains(key), "{set}: {out}");
    }
    // A matrix formed on the device is CSR: the sliced layout with it is refused.
    let (code, out) = isph(&[
        "check",
        case.to_str().expect("utf8"),
        "--set",
        "gpu.operator=DeviceAssembled",
        "--set",
        "gpu.spmv=SlicedEll",
    ]);
    assert_ne!(code, 0, "{out}");
    assert!(
        out.contains("gpu.operator") && out.contains("SlicedEll"),
        "{out}"
    );
    // The default operator (`Auto`) with the sliced layout is accepted: it uploads the
    // host's matrix.
    let (code, out) = isph(&[
        "check",
        case.to_str().expect("utf8"),
        "--set",
        "gpu.spmv=SlicedEll",
    ]);
    assert_eq!(code, 0, "{out}");
    let (code, out) = isph(&[
        "check",
        case.to_str().expect("utf8"),
        "--set",
        "solver=JacobiCg(tol: 1e-6)",
        "--set",
        "time.end_s=0.1",
    ]);
    assert_eq!(code, 0, "{out}");
    assert!(
        out.contains("JacobiCg") && out.contains("end_s: 0.1"),
        "{out}"
    );
}

#[test]
fn missing_file_is_an_error() {
    let (code, out) = isph(&["check", "no/such/case.ron"]);
    assert_ne!(code, 0);
    assert!(out.contains("no/such/case.ron"), "{out}");
}

/// A solve that cannot converge under `Abort` stops the run with a non-zero exit, names the
/// step and stage, and leaves summary.json and probes.csv on disk.
#[test]
fn failed_run_keeps_its_outputs() {
    let (code, out, dir) = run_dam_break(
        "failed-run",
        &["--set", "solver=Cg(tol: 1e-12, max_iter: 2)"],
    );
    assert_ne!(code, 0, "{out}");
    assert!(
        out.contains("step 1") && out.contains("pressure_solve"),
        "{out}"
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("summary.json")).expect("summary kept"),
    )
    .expect("json");
    assert!(summary["status"]
        .as_str()
        .expect("status")
        .starts_with("failed at step 1 in pressure_solve"));
    assert_eq!(summary["solver_failures"], 1);
    let (header, _) = common::read_probes(&dir.join("probes.csv"));
    assert_eq!(header[0], "t");
}

#[test]
fn the_gpu_benchmark_refuses_bad_options_before_running() {
    for (args, names) in [
        (&["--steps", "x"][..], "--steps"),
        (&["--particles", "1e6,abc"][..], "--particles"),
        (&["--particles", "0"][..], "--particles"),
        (&["--backends", "tpu"][..], "--backends"),
        (&["--operator", "dense"][..], "--operator"),
        (&["--bogus", "3"][..], "--bogus"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_gpu_bench"))
            .args(args)
            .output()
            .expect("gpu_bench runs");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(names), "{args:?} names {names}: {stderr}");
        // Refused before the device is opened or a case is built.
        assert!(out.stdout.is_empty(), "{args:?} printed a report");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
}
