//! A dam break whose gate is lifted at a given speed, as in the experiments (Martin & Moyce
//! lifted a gate; the default case removes it instantly). The gate is boundary particles added
//! to the case, moved by a kinematic system: one file, one registration line.
//!
//! Run: `cargo run --release --example moving_gate -- 1.0` (lift speed in m/s; outputs in
//! `out/moving_gate/lift_1`). Several speeds and `instant` (no gate) make a sweep, and
//! `--set KEY=VALUE` overrides the case, e.g.
//! `cargo run --release --example moving_gate -- instant 0.5 1 2 --set spacing_m=0.00146`;
//! each row prints the front error against Martin & Moyce for T <= 3.5. `--gate-drag` puts
//! the lift's velocity into the viscous term's wall velocity (see `lift_gate`).

use isph::prelude::*;
use std::path::{Path, PathBuf};

/// Marks a gate particle; `rest_y_m` is its height before the lift.
#[derive(Component)]
struct Gate {
    rest_y_m: f64,
}

#[derive(Resource)]
struct GateLift {
    speed_m_s: f64,
    /// The gate's velocity enters the viscous term (`--gate-drag`).
    drag: bool,
}

/// The kinematic system: the gate rises at a constant speed from t = 0. A wall particle's
/// velocity enters the pressure boundary condition through its normal component, which is
/// zero for a vertical lift, and the viscous term as a no-slip wall's velocity. With the
/// lift's velocity there (`--gate-drag`) and the case's artificial viscosity (about 1.6e-4
/// m^2/s at a/50, 160 times water's) the drag lifts a film of particles up the gate, where
/// water's boundary layer after 0.1 s is about 0.3 mm thick (sqrt(nu t)), a tenth of a
/// spacing. So by default the gate particles carry zero velocity: to the viscosity the gate
/// is a wall at rest, like the tank's.
fn lift_gate(
    clock: Res<SimClock>,
    lift: Res<GateLift>,
    mut gate: Query<(&Gate, &mut Position<DVec2>, &mut Velocity<DVec2>)>,
) {
    for (g, mut x, mut u) in &mut gate {
        x.0.y = g.rest_y_m + lift.speed_m_s * clock.time_s;
        u.0 = if lift.drag {
            DVec2::new(0.0, lift.speed_m_s)
        } else {
            DVec2::ZERO
        };
    }
}

/// Gate particles just right of the water column: `layers` columns (the first, touching the
/// water, of wall particles, the rest dummy particles completing the kernel support), from the
/// floor to the top of the tank, on the case's lattice.
fn gate_particles(case: &Case) -> Vec<(DVec2, ParticleKind, DVec2)> {
    let dx = case.spacing_m;
    let column_right_m = case.fluid_blocks[0].max_m[0];
    let rows = (case.tank.size_m[1] / dx).round() as usize;
    let mut out = Vec::new();
    for layer in 0..case.wall_layers() {
        let kind = if layer == 0 {
            ParticleKind::Wall
        } else {
            ParticleKind::Dummy
        };
        for row in 0..rows {
            let p = DVec2::new(
                column_right_m + (layer as f64 + 0.5) * dx,
                (row as f64 + 0.5) * dx,
            );
            out.push((p, kind, DVec2::new(-1.0, 0.0)));
        }
    }
    out
}

/// Run the dam break with the gate lifted at `speed_m_s` (None: no gate, the default case).
#[cfg(test)]
fn run(out: &Path, speed_m_s: Option<f64>, until_s: f64, overrides: &[&str]) -> Summary {
    run_with(out, speed_m_s, false, until_s, overrides, None).expect("run")
}

fn run_with(
    out: &Path,
    speed_m_s: Option<f64>,
    drag: bool,
    until_s: f64,
    overrides: &[&str],
    checkpoint_every_s: Option<f64>,
) -> anyhow::Result<Summary> {
    let options = RunOptions {
        case_path: Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/cases/dam_break_2d.ron"),
        out_dir: Some(out.to_path_buf()),
        overrides: overrides.iter().map(|s| s.to_string()).collect(),
        until_s: Some(until_s),
        checkpoint_every_s,
        ..Default::default()
    };
    let case = Case::load_with_overrides(&options.case_path, &options.overrides)?;
    isph::driver::run_case_with(&options, |sim| {
        if let Some(speed_m_s) = speed_m_s {
            let gate = sim.add_boundary_particles(&gate_particles(&case));
            for (e, (p, _, _)) in gate.iter().zip(gate_particles(&case)) {
                sim.world.entity_mut(*e).insert(Gate { rest_y_m: p.y });
            }
            sim.world.insert_resource(GateLift { speed_m_s, drag });
            sim.add_kinematic_system(lift_gate); // <- the one registration line
        }
    })
}

/// As [`run`], writing a checkpoint at the end (the final particle state).
#[cfg(test)]
fn run_checkpointed(out: &Path, speed_m_s: Option<f64>, until_s: f64, overrides: &[&str]) {
    run_with(out, speed_m_s, false, until_s, overrides, Some(until_s)).expect("run");
}

/// Martin & Moyce's time of comparison, T = t sqrt(2 g / a) <= 3.5, in s (as the study's).
const COMPARE_UNTIL_S: f64 = 0.30196;

/// Mean |Z| front error against the case's Martin & Moyce reference for T <= 3.5 (the
/// metric of `assets/studies/dam_break_resolution.ron`), from the run in `dir`.
fn front_error(dir: &Path, case: &Case) -> anyhow::Result<f64> {
    let a_m = case.fluid_blocks[0].max_m[0] - case.fluid_blocks[0].min_m[0];
    isph::study::probe_reference_error(case, dir, "front", COMPARE_UNTIL_S, a_m).map(|(e, _)| e)
}

const USAGE: &str = "usage: moving_gate [SPEED_M_S | instant]... [--gate-drag] [--set KEY=VALUE]...
  Runs dam_break_2d with the gate lifted at each speed (default 1.0 m/s; `instant`: the case
  without a gate) to T = 3.5 and prints the front error against Martin & Moyce (T <= 3.5).
  --gate-drag: the gate enters the viscous term with its lift's velocity (it drags water up).";

fn main() {
    let mut speeds: Vec<Option<f64>> = Vec::new();
    let mut overrides: Vec<String> = Vec::new();
    let mut drag = false;
    let mut args = std::env::args().skip(1);
    let fail = |message: String| -> ! {
        eprintln!("moving_gate: {message}\n{USAGE}");
        std::process::exit(2)
    };
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--set" => match args.next() {
                Some(kv) => overrides.push(kv),
                None => fail("--set needs KEY=VALUE".into()),
            },
            "-h" | "--help" => {
                println!("{USAGE}");
                return;
            }
            "instant" => speeds.push(None),
            "--gate-drag" => drag = true,
            s => match s.parse::<f64>() {
                Ok(v) if v.is_finite() && v >= 0.0 => speeds.push(Some(v)),
                _ => fail(format!(
                    "{s:?} is not a lift speed in m/s (a number >= 0, or `instant`)"
                )),
            },
        }
    }
    if speeds.is_empty() {
        speeds.push(Some(1.0));
    }
    let case_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/cases/dam_break_2d.ron");
    let case = match Case::load_with_overrides(&case_path, &overrides) {
        Ok(c) => c,
        Err(e) => fail(format!("{e:#}")),
    };
    let set: Vec<&str> = overrides.iter().map(String::as_str).collect();
    println!("| gate | status | steps | wall (s) | front error (Z, T <= 3.5) |");
    println!("|---|---|---|---|---|");
    let mut failed = false;
    for speed in speeds {
        let label = match speed {
            Some(v) => format!("lifted at {v} m/s"),
            None => "removed instantly".to_string(),
        };
        let out = PathBuf::from("out/moving_gate").join(match speed {
            Some(v) => format!("lift_{v}"),
            None => "instant".to_string(),
        });
        let s = match run_with(&out, speed, drag, COMPARE_UNTIL_S, &set, None) {
            Ok(s) => s,
            Err(e) => {
                // The run's summary.json and probes.csv in `out` keep its last good state:
                // the front error up to the failure is still a figure.
                eprintln!("moving_gate: {label}: {e:#}");
                let error = front_error(&out, &case)
                    .map(|e| format!("({e:.4} up to the failure)"))
                    .unwrap_or_else(|e| format!("– ({e:#})"));
                println!("| {label} | failed | – | – | {error} |");
                failed = true;
                continue;
            }
        };
        let error = match front_error(&out, &case) {
            Ok(e) if s.status == "completed" => format!("{e:.4}"),
            Ok(_) => "–".to_string(),
            Err(e) => format!("– ({e:#})"),
        };
        failed |= s.status != "completed";
        println!(
            "| {label} | {} | {} | {:.1} | {error} |",
            s.status, s.steps, s.wall_time_s
        );
    }
    println!("outputs in out/moving_gate/");
    if failed {
        std::process::exit(1);
    }
}

#[cfg(test)]
#[path = "../tests/common/temp_dir.rs"]
mod temp_dir;

#[cfg(test)]
fn front_at_end(dir: &Path) -> f64 {
    let text = std::fs::read_to_string(dir.join("probes.csv")).expect("probes.csv");
    let last = text.lines().last().expect("a sample");
    last.split(',')
        .nth(1)
        .expect("front")
        .parse()
        .expect("number")
}

/// Fluid particles past x at the end of the run in `dir` (from its final checkpoint).
#[cfg(test)]
fn fluid_past(dir: &Path, x_m: f64) -> usize {
    use isph::output::checkpoint::{Checkpoint, CHECKPOINT_FILE};
    let c = Checkpoint::read(&dir.join(CHECKPOINT_FILE)).expect("final checkpoint");
    c.fluid.position_m.chunks(2).filter(|p| p[0] > x_m).count()
}

#[test]
fn gate_holds_the_water_until_it_is_lifted_and_the_opening_limits_the_outflow() {
    let tmp = temp_dir::temp_dir("example-gate");
    let dx = 0.00584;
    let coarse = [
        "spacing_m=0.00584",
        "output.rerun=false",
        "output.vtk=false",
        "output.pictures=false",
    ];
    let a = 0.146;
    // A gate that does not move holds the column: the front stays at the gate.
    let held = run(&tmp.join("held"), Some(0.0), 0.05, &coarse);
    assert_eq!(held.status, "completed");
    let front_held = front_at_end(&tmp.join("held"));
    assert!(
        front_held < a + 0.5 * dx + 1e-9,
        "held front {front_held} m"
    );
    // Lifted at 1 m/s: by t = 0.08 s the opening is 8 cm, and less water has passed the gate
    // than after an instant release (the opening limits the discharge), but some has.
    let t = 0.08;
    run_checkpointed(&tmp.join("lifted"), Some(1.0), t, &coarse);
    run_checkpointed(&tmp.join("instant"), None, t, &coarse);
    let lifted = fluid_past(&tmp.join("lifted"), a + dx);
    let instant = fluid_past(&tmp.join("instant"), a + dx);
    assert!(
        lifted > 10,
        "{lifted} particles have passed the lifted gate"
    );
    assert!(
        (lifted as f64) < 0.8 * instant as f64,
        "{lifted} particles passed the lifted gate, {instant} after the instant release"
    );
}

/// The gate's drag (`--gate-drag`): with the lift's velocity in the viscous term, the case's
/// artificial viscosity carries a film of water up the gate's face, above the column's
/// initial top; with the gate at rest to the viscosity (the default) none rises there
/// (measured at a/25, 3 m/s, t = 0.09 s: 7 particles with the drag, 0 without).
#[test]
fn the_gate_drags_a_film_up_its_face_only_with_gate_drag() {
    use isph::output::checkpoint::{Checkpoint, CHECKPOINT_FILE};
    let tmp = temp_dir::temp_dir("example-drag");
    let coarse = [
        "spacing_m=0.00584",
        "output.rerun=false",
        "output.vtk=false",
        "output.pictures=false",
    ];
    let (a, top, dx) = (0.146, 0.292, 0.00584);
    let t = 0.09;
    let film = |drag: bool| {
        let dir = tmp.join(format!("drag_{drag}"));
        run_with(&dir, Some(3.0), drag, t, &coarse, Some(t)).expect("run");
        let c = Checkpoint::read(&dir.join(CHECKPOINT_FILE)).expect("final checkpoint");
        c.fluid
            .position_m
            .chunks(2)
            .filter(|p| (p[0] - a).abs() < 2.0 * dx && p[1] > top + dx)
            .count()
    };
    let (with_drag, without) = (film(true), film(false));
    println!("particles above the column beside the gate at t = {t} s: {with_drag} with the drag, {without} without");
    assert!(
        with_drag >= 5,
        "{with_drag} particles carried up with the drag"
    );
    assert!(
        without * 5 <= with_drag,
        "{without} particles above the column without the drag, {with_drag} with it"
    );
}
