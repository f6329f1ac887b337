//! Checkpoint and restart: a resumed run reproduces the uninterrupted run bit for bit, a run
//! killed while writing a checkpoint leaves the previous one readable, and every defect of a
//! checkpoint file is a clear error.

mod common;

use common::*;
use isph::output::checkpoint::{
    temporary_path, Checkpoint, CHECKPOINT_FILE, CHECKPOINT_VERSION, FAULT_ENV,
};
use isph::prelude::*;
use std::path::Path;
use std::process::Command;

/// A coarse 2D dam break (1,250 fluid particles): 0.06 s is about 90 steps.
const OVERRIDES: [&str; 1] = ["spacing_m=0.00584"];
const END_S: f64 = 0.06;
const EVERY_S: f64 = 0.02;

fn options(out: &Path) -> RunOptions {
    RunOptions {
        case_path: case_path("dam_break_2d.ron"),
        out_dir: Some(out.to_path_buf()),
        overrides: OVERRIDES.iter().map(|s| s.to_string()).collect(),
        until_s: Some(END_S),
        checkpoint_every_s: Some(EVERY_S),
        rrd: RrdChoice::Off,
        no_vtk: true,
        no_pictures: true,
        ..Default::default()
    }
}

fn isph() -> Command {
    Command::new(env!("CARGO_BIN_EXE_isph"))
}

fn run_args(out: &Path) -> Vec<String> {
    let mut a = vec![
        "run".to_string(),
        case_path("dam_break_2d.ron").display().to_string(),
        "--out".into(),
        out.display().to_string(),
        "--until".into(),
        END_S.to_string(),
        "--checkpoint-every".into(),
        EVERY_S.to_string(),
        "--no-rrd".into(),
        "--no-vtk".into(),
        "--no-pictures".into(),
    ];
    for o in OVERRIDES {
        a.push("--set".into());
        a.push(o.into());
    }
    a
}

/// The uninterrupted run: its final checkpoint and probes.csv.
fn reference_run(tag: &str) -> (Checkpoint, Vec<u8>, TempDir) {
    let out = temp_dir(tag);
    run_case(&options(&out)).expect("reference run");
    let c = Checkpoint::read(&out.join(CHECKPOINT_FILE)).expect("final checkpoint");
    let probes = std::fs::read(out.join("probes.csv")).expect("probes.csv");
    (c, probes, out)
}

fn resume(dir: &Path) -> Summary {
    resume_case(&ResumeOptions {
        dir: dir.to_path_buf(),
        rrd: RrdChoice::Off,
        no_vtk: true,
        no_pictures: true,
        ..Default::default()
    })
    .expect("resume")
}

/// The physics state and the records of two checkpoints agree bit for bit (wall times aside).
fn assert_same_run(a: &Checkpoint, b: &Checkpoint) {
    assert_eq!(a.step, b.step, "step");
    assert_eq!(a.time_s.to_bits(), b.time_s.to_bits(), "time");
    assert_eq!(a.dt_s.to_bits(), b.dt_s.to_bits(), "dt");
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(a.fluid.entity_bits, b.fluid.entity_bits, "particles");
    assert_eq!(
        bits(&a.fluid.position_m),
        bits(&b.fluid.position_m),
        "positions"
    );
    assert_eq!(
        bits(&a.fluid.velocity_m_s),
        bits(&b.fluid.velocity_m_s),
        "velocities"
    );
    assert_eq!(
        bits(&a.fluid.pressure_pa),
        bits(&b.fluid.pressure_pa),
        "pressures"
    );
    assert_eq!(
        bits(&a.fluid.density_kg_m3),
        bits(&b.fluid.density_kg_m3),
        "densities"
    );
    assert_eq!(a.fluid.free_surface, b.fluid.free_surface, "free surface");
    assert_eq!(a.probe_rows.len(), b.probe_rows.len(), "probe samples");
    for (ra, rb) in a.probe_rows.iter().zip(&b.probe_rows) {
        assert_eq!(bits(ra), bits(rb), "probe row");
    }
    assert_eq!(
        a.solver_iterations_total, b.solver_iterations_total,
        "solver iterations"
    );
    assert_eq!(a.outputs.frames, b.outputs.frames, "frames");
}

#[test]
fn resume_after_a_kill_in_mid_checkpoint_reproduces_the_run_bit_for_bit() {
    let (reference, reference_probes, _) = reference_run("ckpt-ref");
    assert!(reference.step > 30, "the run has steps: {}", reference.step);
    assert!((reference.time_s - END_S).abs() < 1e-12);

    // Abort (as a kill would) half way through writing the second checkpoint (t = 0.04 s).
    let out = temp_dir("ckpt-killed");
    let status = isph()
        .args(run_args(&out))
        .env(FAULT_ENV, "2")
        .status()
        .expect("isph runs");
    assert!(!status.success(), "the run was aborted");
    let tmp = temporary_path(&out.join(CHECKPOINT_FILE));
    let half = std::fs::read(&tmp).expect("the half-written temporary file is there");
    let err = Checkpoint::from_bytes(&half).expect_err("half a checkpoint is refused");
    assert!(err.contains("truncated"), "{err}");
    // The last complete checkpoint is the first one, intact.
    let first = Checkpoint::read(&out.join(CHECKPOINT_FILE)).expect("first checkpoint readable");
    assert!(
        (first.time_s - EVERY_S).abs() < 0.005,
        "first checkpoint at t = {}",
        first.time_s
    );
    // probes.csv ran ahead of the checkpoint; resume rewinds it to the checkpoint.
    let s = resume(&out);
    assert_eq!(s.status, "completed");
    let resumed = Checkpoint::read(&out.join(CHECKPOINT_FILE)).expect("final checkpoint");
    assert_same_run(&reference, &resumed);
    let probes = std::fs::read(out.join("probes.csv")).expect("probes.csv");
    assert!(
        probes == reference_probes,
        "probes.csv differs from the uninterrupted run"
    );
}

#[test]
fn resume_after_sigkill_at_an_arbitrary_moment_reproduces_the_run() {
    let (reference, reference_probes, _) = reference_run("ckpt-ref2");
    let out = temp_dir("ckpt-sigkill");
    let mut child = isph().args(run_args(&out)).spawn().expect("isph runs");
    let path = out.join(CHECKPOINT_FILE);
    let start = std::time::Instant::now();
    // Kill as soon as the first checkpoint is there: wherever the run is then.
    while !path.exists() && start.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let _ = child.kill();
    let _ = child.wait();
    assert!(path.exists(), "a checkpoint was written");
    let c = Checkpoint::read(&path).expect("the checkpoint left by a kill is readable");
    assert!(c.step > 0);
    let s = resume(&out);
    assert_eq!(s.status, "completed");
    let resumed = Checkpoint::read(&path).expect("final checkpoint");
    assert_same_run(&reference, &resumed);
    assert!(std::fs::read(out.join("probes.csv")).unwrap() == reference_probes);
}

#[test]
fn bad_checkpoints_each_give_their_error() {
    let (_, _, out) = reference_run("ckpt-bad");
    let good = std::fs::read(out.join(CHECKPOINT_FILE)).expect("checkpoint");
    assert!(Checkpoint::from_bytes(&good).is_ok());

    let mut wrong_magic = good.clone();
    wrong_magic[0] = b'X';
    let e = Checkpoint::from_bytes(&wrong_magic).unwrap_err();
    assert!(e.contains("not an isph checkpoint"), "{e}");

    let mut wrong_version = good.clone();
    wrong_version[8..12].copy_from_slice(&(CHECKPOINT_VERSION + 1).to_le_bytes());
    let e = Checkpoint::from_bytes(&wrong_version).unwrap_err();
    assert!(
        e.contains(&format!("version {}", CHECKPOINT_VERSION + 1))
            && e.contains(&format!("reads version {CHECKPOINT_VERSION}")),
        "{e}"
    );

    let truncated = &good[..good.len() - 100];
    let e = Checkpoint::from_bytes(truncated).unwrap_err();
    assert!(e.contains("truncated"), "{e}");
    let e = Checkpoint::from_bytes(&good[..10]).unwrap_err();
    assert!(e.contains("truncated"), "{e}");

    let mut flipped = good.clone();
    let k = good.len() / 2;
    flipped[k] ^= 0x10;
    let e = Checkpoint::from_bytes(&flipped).unwrap_err();
    assert!(e.contains("corrupt"), "{e}");

    let mut longer = good.clone();
    longer.extend_from_slice(b"junk");
    let e = Checkpoint::from_bytes(&longer).unwrap_err();
    assert!(e.contains("after the end"), "{e}");

    // The command line: a truncated checkpoint is a clear error naming the file, exit 1, and
    // the file is left as it was.
    let dir = temp_dir("ckpt-bad-cli");
    std::fs::write(dir.join(CHECKPOINT_FILE), truncated).unwrap();
    let o = isph()
        .args(["resume", &dir.display().to_string(), "--no-rrd"])
        .output()
        .expect("isph runs");
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(CHECKPOINT_FILE) && err.contains("truncated") && !err.contains("panicked"),
        "{err}"
    );
    assert_eq!(std::fs::read(dir.join(CHECKPOINT_FILE)).unwrap(), truncated);

    // No checkpoint at all.
    let empty = temp_dir("ckpt-none");
    let o = isph()
        .args(["resume", &empty.display().to_string()])
        .output()
        .expect("isph runs");
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no checkpoint to resume from"));
}
