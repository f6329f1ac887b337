//! What a run writes, read back with the formats' own readers: the Rerun recording with
//! Rerun's decoder, the VTK files with vtkio, the PNG pictures with the image crate.

mod common;

use common::rrd::read_recording;
use common::*;
use isph::output::checkpoint::{Checkpoint, CHECKPOINT_FILE};
use isph::prelude::*;

use std::sync::OnceLock;
use vtkio::model::{Attribute, DataSet, IOBuffer};

const END_S: f64 = 0.02;

struct Run {
    /// Held by the static, so never dropped: the folder stays, as the tests share it.
    dir: TempDir,
    summary: Summary,
}

/// One coarse 2D dam break (1,250 fluid particles) to t = 0.02 s with every output on,
/// frames every 0.01 s: frames at t = 0, 0.01 and 0.02.
fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = temp_dir("outputs");
        let summary = run_case(&RunOptions {
            case_path: case_path("dam_break_2d.ron"),
            out_dir: Some(dir.to_path_buf()),
            overrides: vec!["spacing_m=0.00584".into()],
            until_s: Some(END_S),
            checkpoint_every_s: Some(END_S),
            ..Default::default()
        })
        .expect("run");
        Run { dir, summary }
    })
}

fn final_state() -> Checkpoint {
    Checkpoint::read(&run().dir.join(CHECKPOINT_FILE)).expect("final checkpoint")
}

#[test]
fn recording_reads_back_with_rerun_decoder() {
    let r = run();
    let counts = r.summary.particles;
    let (rec, timelines) = read_recording(&r.dir.join("recording.rrd"));
    assert!(timelines.contains(&"step".to_string()), "{timelines:?}");
    assert!(timelines.contains(&"sim_time".to_string()), "{timelines:?}");
    for entity in [
        "particles/fluid",
        "particles/boundary",
        "cells/occupancy",
        "cells/level_1",
        "cells/level_2",
        "scalars/dt_s",
        "scalars/solver_iterations",
        "scalars/max_velocity_divergence_1_s",
        "probes/front",
        "timing/pressure_solve_s",
    ] {
        assert!(
            rec.contains_key(entity),
            "entity {entity} missing: {:?}",
            rec.keys()
        );
    }
    // Three frames of the fluid, each with every fluid particle.
    let fluid = &rec["particles/fluid"];
    let positions = &fluid["Points2D:positions"];
    let steps: Vec<i64> = positions
        .rows
        .iter()
        .map(|r| r.0.expect("temporal"))
        .collect();
    assert_eq!(steps.len(), 3, "frames at steps {steps:?}");
    assert_eq!(steps[0], 0);
    assert_eq!(*steps.last().unwrap(), r.summary.steps as i64);
    assert!(positions.rows.iter().all(|row| row.1 == counts.fluid));
    // Every field's values and colouring are attached to the fluid points.
    let pressure = &fluid["Fields:pressure_pa"];
    assert_eq!(pressure.rows.len(), 3);
    assert_eq!(pressure.rows[2].2.len(), counts.fluid);
    let max_p = pressure.rows[2].2.iter().cloned().fold(0.0, f64::max);
    // Hydrostatic scale rho g H = 1000 * 9.81 * 0.292 = 2.9 kPa at the floor.
    assert!(max_p > 1000.0 && max_p < 6000.0, "max pressure {max_p}");
    for colours in [
        "SpeedMSColors:colors",
        "NeighboursColors:colors",
        "KindColors:colors",
    ] {
        assert!(fluid.contains_key(colours), "{colours}: {:?}", fluid.keys());
    }
    // Boundary particles are static (logged once, no step).
    let boundary = &rec["particles/boundary"]["Points2D:positions"];
    assert_eq!(boundary.rows.len(), 1);
    assert_eq!(boundary.rows[0].0, None);
    assert_eq!(boundary.rows[0].1, counts.wall + counts.dummy);
    // One dt sample per step; the last is the summary's last dt.
    let dt = &rec["scalars/dt_s"]["Scalars:scalars"];
    assert_eq!(dt.rows.len() as u64, r.summary.steps);
    let last = dt.rows.iter().max_by_key(|row| row.0).unwrap();
    assert_eq!(last.2, vec![r.summary.last_dt_s]);
    // The front probe series matches probes.csv.
    let (_, probe_rows) = read_probes(&r.dir.join("probes.csv"));
    let front = &rec["probes/front"]["Scalars:scalars"];
    assert_eq!(front.rows.len(), probe_rows.len());
    let last_front = front.rows.iter().max_by_key(|row| row.0).unwrap().2[0];
    assert!((last_front - probe_rows.last().unwrap()[1]).abs() < 1e-9 * last_front.abs().max(1.0));
    // Level-1 cells: as many boxes as classified cells, fewer on level 2.
    let l1 = rec["cells/level_1"]["Boxes2D:half_sizes"].rows[0].1;
    let l2 = rec["cells/level_2"]["Boxes2D:half_sizes"].rows[0].1;
    assert!(l1 > l2 && l2 > 0, "level cells {l1} {l2}");
}

fn vtk_points_and_fields(path: &std::path::Path) -> (Vec<f64>, Vec<(String, Vec<f64>)>) {
    let vtk = vtkio::Vtk::import(path).expect("the .vtu parses");
    let DataSet::UnstructuredGrid { pieces, .. } = vtk.data else {
        panic!("an unstructured grid")
    };
    let piece = pieces[0].load_piece_data(None).expect("inline piece");
    let as_f64 = |b: IOBuffer| b.cast_into::<f64>().expect("f64 data");
    let points = as_f64(piece.points);
    let fields = piece
        .data
        .point
        .into_iter()
        .map(|a| match a {
            Attribute::DataArray(d) => (d.name, as_f64(d.data)),
            Attribute::Field { name, .. } => (name, Vec::new()),
        })
        .collect();
    (points, fields)
}

#[test]
fn vtk_series_parses_back_with_every_field() {
    let r = run();
    let counts = r.summary.particles;
    let pvd = std::fs::read_to_string(r.dir.join("particles.pvd")).expect("pvd");
    let files: Vec<&str> = pvd
        .lines()
        .filter_map(|l| l.split("file=\"").nth(1))
        .map(|l| l.trim_end_matches("\"/>"))
        .collect();
    assert_eq!(files.len(), 3, "{pvd}");
    let last = r.dir.join(files[2]);
    let (points, fields) = vtk_points_and_fields(&last);
    assert_eq!(points.len(), 3 * counts.total());
    let names: Vec<&str> = fields.iter().map(|f| f.0.as_str()).collect();
    for name in [
        "velocity_m_s",
        "pressure_pa",
        "speed_m_s",
        "kind",
        "free_surface",
        "neighbours",
        "density_kg_m3",
    ] {
        assert!(names.contains(&name), "{name} missing: {names:?}");
    }
    // The final frame holds the final state: fluid positions and pressures as the final
    // checkpoint has them (as multisets: the orders differ).
    let state = final_state();
    let kind = &fields.iter().find(|f| f.0 == "kind").unwrap().1;
    let pressure = &fields.iter().find(|f| f.0 == "pressure_pa").unwrap().1;
    let mut vtk_p: Vec<u64> = (0..counts.total())
        .filter(|&i| kind[i] == 0.0)
        .map(|i| pressure[i].to_bits())
        .collect();
    let mut ckpt_p: Vec<u64> = state
        .fluid
        .pressure_pa
        .iter()
        .map(|p| p.to_bits())
        .collect();
    vtk_p.sort_unstable();
    ckpt_p.sort_unstable();
    assert_eq!(vtk_p, ckpt_p);
    let mut vtk_x: Vec<(u64, u64)> = (0..counts.total())
        .filter(|&i| kind[i] == 0.0)
        .map(|i| (points[3 * i].to_bits(), points[3 * i + 1].to_bits()))
        .collect();
    let mut ckpt_x: Vec<(u64, u64)> = state
        .fluid
        .position_m
        .chunks(2)
        .map(|p| (p[0].to_bits(), p[1].to_bits()))
        .collect();
    vtk_x.sort_unstable();
    ckpt_x.sort_unstable();
    assert_eq!(vtk_x, ckpt_x);
}

#[test]
fn pictures_show_the_particles_and_the_reference() {
    let r = run();
    let snapshot = image::open(r.dir.join("snapshot.png"))
        .expect("snapshot.png")
        .to_rgb8();
    let (w, h) = snapshot.dimensions();
    assert!(w >= 1000 && h >= 300, "{w} x {h}");
    let coloured = snapshot
        .pixels()
        .filter(|p| {
            let [r, g, b] = p.0;
            r.max(g).max(b) - r.min(g).min(b) > 40
        })
        .count();
    // The water column (0.146 x 0.292 m in a 1.17 x 0.44 m view) covers several percent.
    let share = coloured as f64 / (w * h) as f64;
    assert!(share > 0.02, "coloured share {share}");
    let chart = image::open(r.dir.join("probe_front.png"))
        .expect("probe_front.png")
        .to_rgb8();
    let red = chart
        .pixels()
        .filter(|p| p.0[0] > 180 && p.0[1] < 90 && p.0[2] < 80)
        .count();
    let blue = chart
        .pixels()
        .filter(|p| p.0[2] > 180 && p.0[0] < 80)
        .count();
    assert!(red > 50, "Martin & Moyce points drawn: {red} red pixels");
    assert!(blue > 50, "the probe line drawn: {blue} blue pixels");
    for probe in ["h_back", "p_floor_back"] {
        assert!(r.dir.join(format!("probe_{probe}.png")).exists());
    }
}

#[test]
fn recording_of_a_3d_run_has_3d_points_and_cell_boxes() {
    let dir = temp_dir("outputs-3d");
    let s = run_case(&RunOptions {
        case_path: case_path("dam_break_3d.ron"),
        out_dir: Some(dir.to_path_buf()),
        until_s: Some(0.004),
        no_vtk: true,
        no_pictures: true,
        ..Default::default()
    })
    .expect("3D run");
    let (rec, _) = read_recording(&dir.join("recording.rrd"));
    let points = &rec["particles/fluid"]["Points3D:positions"];
    assert_eq!(points.rows.len(), 2, "frames at t = 0 and at the end");
    assert!(points.rows.iter().all(|r| r.1 == s.particles.fluid));
    assert!(rec["cells/level_1"].contains_key("Boxes3D:half_sizes"));
    assert!(rec["cells/occupancy"].contains_key("Boxes3D:centers"));
}

/// summary.json's closest fluid pairs against a brute force over the final state (the
/// end-of-run checkpoint): the closest pair, its midpoint, whether it touches the free
/// surface, and the closest pair off the free surface.
#[test]
fn closest_pairs_in_the_summary_match_a_brute_force_over_the_final_state() {
    let s = &run().summary;
    let f = final_state().fluid;
    let spacing = 0.00584;
    let n = f.free_surface.len();
    let x = |i: usize| [f.position_m[2 * i], f.position_m[2 * i + 1]];
    let (mut all, mut interior) = ((f64::INFINITY, 0, 0), f64::INFINITY);
    for i in 0..n {
        for j in i + 1..n {
            let (a, b) = (x(i), x(j));
            let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
            if d < all.0 {
                all = (d, i, j);
            }
            if !f.free_surface[i] && !f.free_surface[j] {
                interior = interior.min(d);
            }
        }
    }
    let (d, i, j) = all;
    println!(
        "closest pair {:.4} spacings at {:?} (free surface: {}), interior {:.4}",
        s.min_pair_distance_over_spacing,
        s.min_pair_midpoint_m,
        s.min_pair_on_free_surface,
        s.min_interior_pair_distance_over_spacing
    );
    assert!((s.min_pair_distance_over_spacing - d / spacing).abs() < 1e-9);
    assert!((s.min_interior_pair_distance_over_spacing - interior / spacing).abs() < 1e-9);
    assert!(s.min_interior_pair_distance_over_spacing >= s.min_pair_distance_over_spacing);
    let mid = [(x(i)[0] + x(j)[0]) / 2.0, (x(i)[1] + x(j)[1]) / 2.0];
    assert_eq!(s.min_pair_midpoint_m.len(), 2);
    assert!((0..2).all(|k| (s.min_pair_midpoint_m[k] - mid[k]).abs() < 1e-12));
    assert_eq!(
        s.min_pair_on_free_surface,
        f.free_surface[i] || f.free_surface[j]
    );
}
