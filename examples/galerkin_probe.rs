//! Times the multigrid's set-up with its level-1 Galerkin product R A R^T on the host (f64,
//! rayon) and on the device (kernel `galerkin_level1`, `gpu.galerkin: Device`), the latter
//! with and without D0^-1 left to the device (kernel `inverse_diagonal`, taken by the
//! solve's upload), for the PPE of the 3D dam break after one CPU step, alternating them,
//! and checks that the products agree.
//!
//! `cargo run --release --example galerkin_probe -- [spacing_m] [repeats]`
//! (0.00146 m: about 1 M fluid particles; the default 0.0073 m: 8,000).

use isph::gpu::device::pcg::DevicePcg;
use isph::gpu::device::DeviceOperator;
use isph::gpu::GpuContext;
use isph::prelude::*;
use isph::sim_core::case::Case;
use isph::systems::pressure_solve::cell_geometry;
use isph::systems::solver::{MultigridPreconditioner, Preconditioner};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let spacing: f64 = args.next().map_or(Ok(0.0073), |s| s.parse())?;
    let repeats: usize = args.next().map_or(Ok(3), |s| s.parse())?;
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/cases/dam_break_3d.ron");
    let mut case = Case::load(std::path::Path::new(path))?;
    case.spacing_m = spacing;
    let mut sim = Simulation::new(&case);
    sim.step().map_err(|f| format!("{f:?}"))?;
    let ppe = sim.world.resource::<PpeSystem>();
    let grid = &sim.world.resource::<GridIndex>().grid;
    let cells = cell_geometry(sim.arrays::<DVec3>(), ppe, grid);
    let a = ppe.matrix.clone();
    let ctx = GpuContext::shared()?;
    println!(
        "device: {}; {} unknowns, {} nonzeros",
        ctx.describe(),
        a.rows,
        a.nnz()
    );
    let mut pcg = DevicePcg::new(ctx);
    pcg.operator = DeviceOperator::Assembled;
    let mut host = MultigridPreconditioner::new(6, 2, 2);
    host.set_geometry(cells.clone());
    let mut dev = MultigridPreconditioner::new(6, 2, 2);
    dev.set_geometry(cells.clone());
    let mut dev_diag = MultigridPreconditioner::new(6, 2, 2);
    dev_diag.set_geometry(cells);
    dev_diag.set_inverse_diagonal_on_device(true);
    // The matrix upload alone: under `Assembled` the product uploads it (and the solve
    // then does not); under `DeviceAssembled` the device formed it already.
    let t = Instant::now();
    let mut probe = isph::gpu::device::DeviceMatrix::new();
    probe.upload(pcg.context(), &a)?;
    let upload_s = t.elapsed().as_secs_f64();
    drop(probe);
    for _ in 0..repeats {
        let t = Instant::now();
        host.setup(&a);
        let host_s = t.elapsed().as_secs_f64();
        let (dev_s, product_s) = setup_timed(&mut dev, &mut pcg, &a);
        let (diag_s, diag_product_s) = setup_timed(&mut dev_diag, &mut pcg, &a);
        let diag_host_s = diag_s - diag_product_s;
        let (h1, d1) = (host.level_operator(0), dev.level_operator(0));
        let worst = h1
            .val
            .iter()
            .zip(&d1.val)
            .map(|(h, d)| (h - d).abs())
            .fold(0.0f64, f64::max)
            / h1.val.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert_eq!(h1.col, d1.col, "the device product's columns");
        println!(
            "set-up with the host product {host_s:.3} s; with the device product {dev_s:.3} s, \
             of which the host's part {:.3} s and the device call {product_s:.3} s (the \
             matrix upload {upload_s:.3} s, the kernel and the readback {:.3} s); {} cells, \
             worst entry {worst:.1e} of the largest; with D0^-1 on the device too, the \
             host's part {diag_host_s:.3} s",
            dev_s - product_s,
            product_s - upload_s,
            d1.rows
        );
    }
    Ok(())
}

/// The set-up of `mg` with its level-1 product on the device: (whole set-up, the device
/// call), seconds.
fn setup_timed(mg: &mut MultigridPreconditioner, pcg: &mut DevicePcg, a: &CsrMatrix) -> (f64, f64) {
    let mut product_s = 0.0;
    let t = Instant::now();
    mg.setup_with_level1(a, &mut |parent, start, child, coords| {
        let tp = Instant::now();
        let m = pcg
            .level1_galerkin(a, parent, start, child, coords)
            .expect("device product");
        product_s = tp.elapsed().as_secs_f64();
        m
    });
    (t.elapsed().as_secs_f64(), product_s)
}
