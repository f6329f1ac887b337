//! Log a custom per-particle field to the outputs (Rerun recording and VTK files): the
//! vorticity of the 2D dam break, computed by a system of its own, logged with one call.
//!
//! Run: `cargo run --release --example record_field`, then open
//! `out/record_field/recording.rrd` in the Rerun viewer and pick `Fields:vorticity_1_s` on the
//! fluid points (or colour by `Vorticity1SColors:colors`).

use isph::prelude::*;
use std::path::{Path, PathBuf};

/// Vorticity omega_i = sum_j V_j (u_j - u_i) x grad_i W_ij (the SPH curl, z component) of
/// every fluid particle, 0 on boundary particles. Runs after the step's corrector, so it sees
/// the velocities the frame will show.
fn vorticity(
    arrays: Res<ParticleArrays<DVec2>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<DVec2>>,
    mut fields: ResMut<ParticleFields>,
) {
    let a = &*arrays;
    let omega: Vec<f64> = (0..a.len())
        .map(|i| {
            if !a.kind[i].is_fluid() || i + 1 >= list.start.len() {
                return 0.0;
            }
            list.of(i)
                .iter()
                .map(|&j| {
                    let j = j as usize;
                    let r = a.position[i] - a.position[j];
                    let grad = r * params.kernel.dw_dr_over_r(r.length());
                    let du = a.velocity[j] - a.velocity[i];
                    a.volume[j] * (du.x * grad.y - du.y * grad.x)
                })
                .sum()
        })
        .collect();
    fields.set("vorticity_1_s", omega); // <- the one call that logs the field
}

/// Run the dam break with the vorticity system to `until_s`; returns the output folder.
fn run(out: &Path, until_s: f64, overrides: &[&str]) -> anyhow::Result<Summary> {
    let case_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/cases/dam_break_2d.ron");
    let options = RunOptions {
        case_path,
        out_dir: Some(out.to_path_buf()),
        overrides: overrides.iter().map(|s| s.to_string()).collect(),
        until_s: Some(until_s),
        ..Default::default()
    };
    isph::driver::run_case_with(&options, |sim| {
        sim.add_output_system(vorticity); // <- the one registration line
    })
}

fn main() -> anyhow::Result<()> {
    let out = PathBuf::from("out/record_field");
    let s = run(&out, 0.1, &[])?;
    println!(
        "{} steps; recording with the vorticity field in {}",
        s.steps,
        out.join("recording.rrd").display()
    );
    Ok(())
}

#[cfg(test)]
#[path = "../tests/common/rrd.rs"]
mod rrd;

#[cfg(test)]
#[path = "../tests/common/temp_dir.rs"]
mod temp_dir;

#[test]
fn vorticity_field_is_in_the_recording_and_the_vtk_files() {
    let out = temp_dir::temp_dir("example-record-field");
    let s = run(&out, 0.03, &["spacing_m=0.00584", "output.pictures=false"]).expect("run");
    let (rec, _) = rrd::read_recording(&out.join("recording.rrd"));
    let field = &rec["particles/fluid"]["Fields:vorticity_1_s"];
    // Frames at t = 0 (before the system ever ran: no field), 0.01, 0.02 and 0.03.
    assert_eq!(field.rows.len(), 3, "frames with the field");
    let last = &field.rows.last().unwrap().2;
    assert_eq!(last.len(), s.particles.fluid);
    // The collapsing column rotates: a clear vorticity somewhere, finite everywhere.
    let max = last.iter().fold(0.0f64, |m, w| m.max(w.abs()));
    assert!(last.iter().all(|w| w.is_finite()));
    assert!(max > 1.0, "largest |vorticity| {max} 1/s");
    let vtu = std::fs::read_to_string(out.join("particles.pvd")).expect("pvd");
    assert!(vtu.matches("<DataSet").count() == 4);
}
