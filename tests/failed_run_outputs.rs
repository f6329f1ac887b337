//! A run that goes non-finite keeps its last good outputs: frames, recording, checkpoint and
//! probes stop at the last good step and hold no non-finite value.

mod common;

use common::rrd::read_recording;
use common::*;
use isph::output::checkpoint::{Checkpoint, CHECKPOINT_FILE};
use isph::prelude::*;
use vtkio::model::{Attribute, DataSet};

const POISON_STEP: u64 = 6;

fn poison(mut arrays: ResMut<ParticleArrays<DVec2>>, clock: Res<SimClock>) {
    if clock.step + 1 == POISON_STEP {
        if let Some(i) = arrays.kind.iter().position(|k| k.is_fluid()) {
            arrays.acceleration[i] = DVec2::new(f64::NAN, 0.0);
        }
    }
}

#[test]
fn failed_run_writes_no_non_finite_value_and_stops_at_the_last_good_step() {
    let dir = temp_dir("failed-outputs");
    let result = isph::driver::run_case_with(
        &RunOptions {
            case_path: case_path("dam_break_2d.ron"),
            out_dir: Some(dir.to_path_buf()),
            // A frame and a checkpoint after every step.
            overrides: vec![
                "spacing_m=0.00584".into(),
                "output.frame_interval_s=1e-6".into(),
            ],
            checkpoint_every_s: Some(1e-6),
            until_s: Some(0.05),
            ..Default::default()
        },
        |sim| sim.add_force_system(poison),
    );
    let err = format!("{:#}", result.expect_err("the poisoned run fails"));
    assert!(err.contains(&format!("step {POISON_STEP}")), "{err}");
    let last_good = POISON_STEP - 1;

    // VTK: frames of steps 0..=5, every value finite.
    let pvd = std::fs::read_to_string(dir.join("particles.pvd")).expect("pvd");
    let files: Vec<&str> = pvd
        .lines()
        .filter_map(|l| l.split("file=\"").nth(1))
        .map(|l| l.trim_end_matches("\"/>"))
        .collect();
    assert_eq!(files.len() as u64, last_good + 1, "{pvd}");
    for f in &files {
        let vtk = vtkio::Vtk::import(dir.join(f)).expect("vtu parses");
        let DataSet::UnstructuredGrid { pieces, .. } = vtk.data else {
            panic!("unstructured grid")
        };
        let piece = pieces[0].load_piece_data(None).expect("piece");
        let points = piece.points.cast_into::<f64>().expect("f64");
        assert!(points.iter().all(|x| x.is_finite()), "{f}: positions");
        for a in piece.data.point {
            if let Attribute::DataArray(d) = a {
                let v = d.data.cast_into::<f64>().expect("f64");
                assert!(v.iter().all(|x| x.is_finite()), "{f}: {}", d.name);
            }
        }
    }
    // Rerun: the fluid frames stop at the last good step, every value finite.
    let (rec, _) = read_recording(&dir.join("recording.rrd"));
    let fluid = &rec["particles/fluid"];
    let steps: Vec<i64> = fluid["Points2D:positions"]
        .rows
        .iter()
        .map(|r| r.0.unwrap())
        .collect();
    assert_eq!(steps.iter().max().copied(), Some(last_good as i64));
    for (name, column) in fluid {
        for row in &column.rows {
            assert!(row.2.iter().all(|x| x.is_finite()), "{name}");
        }
    }
    for (entity, columns) in rec.iter().filter(|(e, _)| e.starts_with("scalars/")) {
        for column in columns.values() {
            assert!(
                column
                    .rows
                    .iter()
                    .all(|r| r.2.iter().all(|x| x.is_finite())),
                "{entity}"
            );
        }
    }
    // The checkpoint is the last good step's, finite, and resumable data.
    let c = Checkpoint::read(&dir.join(CHECKPOINT_FILE)).expect("checkpoint");
    assert_eq!(c.step, last_good);
    assert!(c.fluid.position_m.iter().all(|x| x.is_finite()));
    assert!(c.fluid.velocity_m_s.iter().all(|x| x.is_finite()));
    // Probes and pictures of the last good step.
    let (_, rows) = read_probes(&dir.join("probes.csv"));
    assert!(rows.iter().flatten().all(|x| x.is_finite()));
    assert!(dir.join("snapshot.png").exists());
    let summary = std::fs::read_to_string(dir.join("summary.json")).expect("summary");
    assert!(
        summary.contains(&format!("failed at step {POISON_STEP}")),
        "{summary}"
    );
}
