//! The GPU backend against the CPU: one multigrid cycle on dam-break PPE systems, the whole
//! MGCG solve, and a short dam break run end to end on each backend. On Mesa's software
//! Vulkan driver in CI; without an adapter the tests print SKIPPED and pass, unless
//! ISPH_REQUIRE_GPU is set (the test command sets it), where they fail.

mod common;
use isph::driver::{run_case, RunOptions};
use isph::gpu::device::pcg::{DevicePcg, DevicePreconditioner};
use isph::gpu::device::{DeviceOperator, SpmvLayout};
use isph::gpu::{CpuBackend, FluidResults, GpuContext};
use isph::prelude::*;
use isph::sim_core::case::{CellOperator, GpuOptions, MgCycle, MgShape, StagePlace};
use isph::systems::pressure_solve::cell_geometry;
use isph::systems::solver::{
    ConjugateGradient, JacobiPreconditioner, MultigridPreconditioner, Preconditioner,
};
use std::sync::Arc;

/// Words `first..first + DIM` of a device stage's packed results, spread over every particle
/// (zero for a boundary particle), in f64.
fn spread<V: Vector>(packed: &FluidResults, kind: &[ParticleKind], first: usize) -> Vec<f64> {
    let mut out = Vec::new();
    packed
        .expand_into(kind, first..first + V::DIM, &mut out)
        .expect("one record per fluid particle");
    out
}

fn device() -> Option<Arc<GpuContext>> {
    match GpuContext::shared() {
        Ok(c) => {
            eprintln!("device: {}", c.describe());
            Some(c)
        }
        Err(e) => {
            if std::env::var_os("ISPH_REQUIRE_GPU").is_some() {
                panic!("ISPH_REQUIRE_GPU is set, but there is no GPU backend: {e}");
            }
            eprintln!("SKIPPED: no GPU adapter ({e})");
            None
        }
    }
}

/// The device stages' packed results (one record of `per` words per fluid particle, in the
/// particles' order) reach each fluid particle in place, on all threads, across the
/// walks' chunks of 4,096 particles: fluid particle i gets its rank's record (words `take`
/// of it), a boundary particle is not visited, and the spread form holds the same values
/// with zeros for the walls. Records that do not match the particles, or a target that is
/// not one per particle, are errors, not a wrong walk. No device is needed.
#[test]
fn the_packed_results_reach_each_fluid_particle_in_order() {
    let n = 3 * 4096 + 123;
    let mut seed = 12345u64;
    let kind: Vec<ParticleKind> = (0..n)
        .map(|i| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            // Runs of walls and of fluid, and a whole chunk of walls (the second).
            if (4096..8192).contains(&i) || (seed >> 33) % 3 == 0 {
                ParticleKind::Wall
            } else {
                ParticleKind::Fluid
            }
        })
        .collect();
    let fluid = kind.iter().filter(|k| k.is_fluid()).count();
    let per = 8;
    let words: Vec<f32> = (0..fluid * per).map(|w| w as f32).collect();
    let mut packed = FluidResults::default();
    packed.set(&words, per);
    let mut target = vec![[-1.0f64; 4]; n];
    packed
        .for_each_fluid(&kind, 4..7, &mut target, |i, t, w| {
            t[..3].copy_from_slice(&[w[0] as f64, w[1] as f64, w[2] as f64]);
            t[3] = i as f64;
        })
        .expect("one record per fluid particle");
    let mut spread: Vec<f64> = Vec::new();
    packed
        .expand_into(&kind, 4..7, &mut spread)
        .expect("one record per fluid particle");
    let mut rank = 0;
    for i in 0..n {
        if kind[i].is_fluid() {
            let expected = [
                (rank * per + 4) as f64,
                (rank * per + 5) as f64,
                (rank * per + 6) as f64,
            ];
            assert_eq!(target[i][..3], expected, "fluid particle {i}, rank {rank}");
            assert_eq!(target[i][3], i as f64, "fluid particle {i}'s index");
            assert_eq!(spread[3 * i..3 * i + 3], expected, "spread, particle {i}");
            rank += 1;
        } else {
            assert_eq!(target[i], [-1.0; 4], "boundary particle {i} was visited");
            assert_eq!(spread[3 * i..3 * i + 3], [0.0; 3], "boundary particle {i}");
        }
    }
    assert_eq!(rank, fluid);
    // One record short, a range past the record, a target of the wrong length.
    let mut short = FluidResults::default();
    short.set(&words[per..], per);
    let err = short.for_each_fluid(&kind, 0..3, &mut target, |_, _, _| {});
    assert!(format!("{:?}", err.expect_err("short")).contains("fluid particles"));
    assert!(packed
        .for_each_fluid(&kind, 6..9, &mut target, |_, _, _| {})
        .is_err());
    let err = packed.for_each_fluid(&kind, 0..3, &mut target[1..], |_, _, _| {});
    assert!(format!("{:?}", err.expect_err("target")).contains("targets"));
}

/// The PPE system and cells of the dam break after `steps` CPU steps.
fn frozen(
    overrides: &[&str],
    steps: usize,
) -> (CsrMatrix, Vec<f64>, isph::systems::solver::CellGeometry) {
    frozen_case::<DVec2>("dam_break_2d.ron", overrides, steps)
}

/// The PPE system and cells of a case after `steps` CPU steps.
fn frozen_case<V: Vector>(
    case: &str,
    overrides: &[&str],
    steps: usize,
) -> (CsrMatrix, Vec<f64>, isph::systems::solver::CellGeometry) {
    let mut sim = Simulation::new(&common::load_case(case, overrides));
    for _ in 0..steps {
        sim.step().expect("step");
    }
    let ppe = sim.world.resource::<PpeSystem>();
    let arrays = sim.arrays::<V>();
    let grid = &sim.world.resource::<GridIndex>().grid;
    (
        ppe.matrix.clone(),
        ppe.rhs.clone(),
        cell_geometry(arrays, ppe, grid),
    )
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

const VARIANTS: [(CellOperator, MgCycle, MgShape); 4] = [
    (CellOperator::Galerkin, MgCycle::Additive, MgShape::V),
    (CellOperator::Galerkin, MgCycle::Additive, MgShape::W),
    (CellOperator::Galerkin, MgCycle::Multiplicative, MgShape::V),
    (CellOperator::Rediscretised, MgCycle::Additive, MgShape::V),
];

fn multigrid(op: CellOperator, cycle: MgCycle, shape: MgShape) -> MultigridPreconditioner {
    MultigridPreconditioner::new(6, 2, 2)
        .with_operator(op)
        .with_cycle(cycle)
        .with_shape(shape)
}

#[test]
fn one_multigrid_cycle_on_the_device_matches_the_cpu() {
    let Some(ctx) = device() else { return };
    let (a, b, cells) = frozen(&[], 30);
    let mut pcg = DevicePcg::new(ctx);
    for (op, cycle, shape) in VARIANTS {
        let mut mg = multigrid(op, cycle, shape);
        mg.set_geometry(cells.clone());
        mg.setup(&a);
        assert!(
            mg.built_levels() >= 3,
            "{op:?}: {} levels",
            mg.built_levels()
        );
        let mut z_cpu = vec![0.0; a.rows];
        mg.apply(&a, &b, &mut z_cpu, &CpuBackend);
        let pre = DevicePreconditioner::Multigrid(mg.export_device().expect("hierarchy"));
        let z_dev = pcg
            .apply_preconditioner(&a, &pre, &b)
            .expect("device cycle");
        let diff: Vec<f64> = z_dev.iter().zip(&z_cpu).map(|(x, y)| x - y).collect();
        let rel = norm(&diff) / norm(&z_cpu);
        println!("{op:?} {cycle:?} {shape:?}: |z_gpu - z_cpu| / |z_cpu| = {rel:.2e}");
        // f32 through the levels (measured 1e-7 to 4e-7 on lavapipe).
        assert!(
            rel < 1e-5,
            "{op:?} {cycle:?} {shape:?}: relative difference {rel:.2e}"
        );
    }
}

#[test]
fn device_mgcg_solves_the_dam_break_ppe_like_the_cpu() {
    let Some(ctx) = device() else { return };
    let (a, b, cells) = frozen(&[], 30);
    let tol = 1e-8;
    let params = SolveParams {
        tol,
        max_iter: 1000,
        record_history: false,
    };
    let mut pcg = DevicePcg::new(ctx);
    for (op, cycle, shape) in VARIANTS {
        let mut cpu = ConjugateGradient::new(params.clone(), multigrid(op, cycle, shape));
        cpu.preconditioner.set_geometry(cells.clone());
        let mut x_cpu = vec![0.0; a.rows];
        let info_cpu = cpu
            .solve(&a, &b, &mut x_cpu, &CpuBackend)
            .expect("CPU MGCG");
        let mut mg = multigrid(op, cycle, shape);
        mg.set_geometry(cells.clone());
        mg.setup(&a);
        let pre = DevicePreconditioner::Multigrid(mg.export_device().expect("hierarchy"));
        let mut x_dev = vec![0.0; a.rows];
        let info = pcg
            .solve(&a, &b, &mut x_dev, &pre, tol, 1000)
            .expect("device MGCG");
        let diff: Vec<f64> = x_dev.iter().zip(&x_cpu).map(|(x, y)| x - y).collect();
        let rel = norm(&diff) / norm(&x_cpu);
        println!(
            "{op:?} {cycle:?} {shape:?}: CPU {} iterations, device {} in {} passes, |x_gpu - x_cpu| / |x_cpu| = {rel:.2e}",
            info_cpu.iterations, info.iterations, info.refinement_passes
        );
        assert!(
            info.relative_residual <= tol,
            "f64 residual {:.2e}",
            info.relative_residual
        );
        // Both meet 1e-8 in f64; measured 4e-10 to 1.4e-9 apart.
        assert!(rel < 1e-7, "solutions differ by {rel:.2e}");
        // Restarting CG at each refinement pass and the batch overshoot cost iterations:
        // the margin is 50 % plus one batch per pass.
        let margin = info_cpu.iterations * 3 / 2 + 4 * info.refinement_passes;
        assert!(
            info.iterations <= margin,
            "device {} iterations against the CPU's {}",
            info.iterations,
            info_cpu.iterations
        );
    }
}

/// The multigrid's level-1 Galerkin product R A R^T taken on the device (kernel
/// `galerkin_level1`, `gpu.galerkin: Device`) is the host's f64 product to f32 rounding: on
/// the 2D and 3D dam breaks and the periodic Taylor-Green box (cells that neighbour across
/// the boundary), with the matrix in one binding and split into row blocks, every
/// row has the host's columns and each entry is within 1e-5 of the sum of the magnitudes it
/// adds (R |A| R^T). The coarser levels come out the same size, and the solve with this
/// hierarchy (which uploads neither the matrix nor the cell maps again) meets the f64
/// tolerance within a sync batch per pass of the host product's iterations. A scheduled GPU
/// run takes the product on the device at every solve, from the matrix the device formed,
/// unless `gpu.galerkin: Host`, and iterates as with the host's product.
#[test]
fn the_level1_galerkin_product_on_the_device_is_the_hosts() {
    let Some(ctx) = device() else { return };
    let (op, cycle, shape) = VARIANTS[0];
    let tol = 1e-8;
    // The periodic box's cells wrap: a neighbour across the boundary lies dims - 1 away.
    let systems = [
        ("2D", frozen(&[], 30), false),
        (
            "3D",
            frozen_case::<DVec3>("dam_break_3d.ron", &[], 4),
            false,
        ),
        (
            "periodic 2D",
            frozen_case::<DVec2>("taylor_green_2d.ron", &["spacing_m=0.04"], 2),
            true,
        ),
    ];
    for (name, (a, b, cells), closed) in &systems {
        let setup = |m: &CsrMatrix| {
            let mut mg = multigrid(op, cycle, shape);
            mg.set_geometry(cells.clone());
            mg.setup(m);
            mg
        };
        let host = setup(a);
        let mut magnitudes = a.clone();
        magnitudes.val.iter_mut().for_each(|v| *v = v.abs());
        let bound = setup(&magnitudes);
        let (h1, m1) = (host.level_operator(0), bound.level_operator(0));
        let mut pcg_host = DevicePcg::new(ctx.clone());
        pcg_host.galerkin_on_device = false;
        pcg_host.closed_domain = *closed;
        let mut x_host = vec![0.0; a.rows];
        let pre = DevicePreconditioner::Multigrid(host.export_device().expect("hierarchy"));
        let info_host = pcg_host
            .solve(a, b, &mut x_host, &pre, tol, 1000)
            .expect("device MGCG, host product");
        for blocks in [None, Some(a.nnz() / 3)] {
            let mut pcg = DevicePcg::new(ctx.clone());
            pcg.operator = DeviceOperator::Assembled;
            pcg.closed_domain = *closed;
            pcg.a0.max_block_nonzeros = blocks;
            let mut dev = multigrid(op, cycle, shape);
            dev.set_geometry(cells.clone());
            dev.setup_with_level1(a, &mut |parent, start, child, coords| {
                pcg.level1_galerkin(a, parent, start, child, coords)
                    .expect("device product")
            });
            assert_eq!(
                pcg.level1_products, 1,
                "{name} {blocks:?}: taken on the host"
            );
            if blocks.is_some() {
                assert!(pcg.a0.block_count() >= 3, "{} blocks", pcg.a0.block_count());
            }
            let d1 = dev.level_operator(0);
            assert_eq!(d1.row_start, h1.row_start, "{name}: row lengths");
            assert_eq!(d1.col, h1.col, "{name}: columns");
            let worst = d1
                .val
                .iter()
                .zip(&h1.val)
                .zip(&m1.val)
                .map(|((d, h), m)| (d - h).abs() / m)
                .fold(0.0f64, f64::max);
            println!(
                "{name}, {} blocks: {} cells, worst |A1_dev - A1_host| / (R|A|R^T) = {worst:.1e}",
                pcg.a0.block_count(),
                d1.rows
            );
            assert!(
                worst < 1e-5,
                "{name}: entry off by {worst:.1e} of its magnitudes"
            );
            assert_eq!(dev.level_sizes(), host.level_sizes(), "{name}");
            let pre = DevicePreconditioner::Multigrid(dev.export_device().expect("hierarchy"));
            let mut x = vec![0.0; a.rows];
            let info = pcg
                .solve(a, b, &mut x, &pre, tol, 1000)
                .expect("device MGCG, device product");
            let diff: Vec<f64> = x.iter().zip(&x_host).map(|(p, q)| p - q).collect();
            let rel = norm(&diff) / norm(&x_host);
            println!(
                "  {} iterations ({} with the host's product), |x - x_host| / |x_host| = {rel:.1e}",
                info.iterations, info_host.iterations
            );
            assert!(
                info.relative_residual <= tol,
                "{name}: {:.1e}",
                info.relative_residual
            );
            assert!(rel < 1e-7, "{name}: solutions differ by {rel:.1e}");
            assert!(
                info.iterations.abs_diff(info_host.iterations) <= 4 * info.refinement_passes,
                "{name}: {} iterations against {}",
                info.iterations,
                info_host.iterations
            );
        }
    }
    // What the product uploads is for the solve that follows only: after a solve that did
    // not run (a zero right-hand side), another matrix of the same shape is uploaded.
    let (a, b, cells) = &systems[0].1;
    let mut pcg = DevicePcg::new(ctx.clone());
    pcg.operator = DeviceOperator::Assembled;
    let mut mg = multigrid(op, cycle, shape);
    mg.set_geometry(cells.clone());
    mg.setup_with_level1(a, &mut |parent, start, child, coords| {
        pcg.level1_galerkin(a, parent, start, child, coords)
            .expect("device product")
    });
    let pre = DevicePreconditioner::Multigrid(mg.export_device().expect("hierarchy"));
    let mut x = vec![0.0; a.rows];
    pcg.solve(a, &vec![0.0; a.rows], &mut x, &pre, tol, 1000)
        .expect("zero right-hand side");
    let mut doubled = a.clone();
    doubled.val.iter_mut().for_each(|v| *v *= 2.0);
    let info = pcg
        .solve(
            &doubled,
            b,
            &mut x,
            &DevicePreconditioner::Jacobi,
            tol,
            1000,
        )
        .expect("the doubled matrix, uploaded");
    assert!(
        info.relative_residual <= tol,
        "{:.1e}",
        info.relative_residual
    );
    // Scheduled: the default operator forms the matrix on the device, and the product reads it.
    let steps = 4;
    let run = |galerkin: &str| {
        let case = common::load_case(
            "dam_break_2d.ron",
            &[
                "spacing_m=0.00584",
                "backend=Gpu",
                &format!("gpu.galerkin={galerkin}"),
            ],
        );
        let mut sim = Simulation::new(&case);
        let mut iterations = Vec::new();
        for _ in 0..steps {
            sim.step().expect("step");
            iterations.push(sim.world.resource::<SolverStats>().last_iterations);
        }
        let solver = &sim
            .world
            .resource::<isph::systems::pressure_solve::PressureSolverRes>()
            .0;
        assert!(
            solver.name().contains("device-assembled"),
            "{}",
            solver.name()
        );
        (solver.device_level1_products(), iterations)
    };
    let (on_device, it_device) = run("Device");
    let (on_host, it_host) = run("Host");
    println!("scheduled: iterations {it_device:?} (host product: {it_host:?})");
    assert_eq!((on_device, on_host), (steps, 0));
    for (d, h) in it_device.iter().zip(&it_host) {
        assert!(d.abs_diff(*h) <= 4, "{it_device:?} against {it_host:?}");
    }
}

/// The solve's level-1 matrix is formed on the device from the level-1 product's slots
/// (kernel `galerkin_rows`), not uploaded from the host's copy of the same product, and
/// every level's cell maps from the cells' starts (kernel `cell_maps`: each cell's rows one
/// run, the cells numbered in the rows' order): the same arrays bit for bit, so the same
/// iterations and the same solution to the last bit, and less to the device by 8 B per
/// nonzero of level 1 (its columns and values; the row starts go up either way) and 8 B
/// per row of every level (its cells and the cells' rows), less one launch's parameters
/// each, counted exactly on a context of its own. Without the product (`gpu.galerkin:
/// Host`) the host's level 1 is uploaded.
#[test]
fn the_level1_matrix_is_formed_on_the_device_from_the_product() {
    use isph::gpu::device::Params;
    if device().is_none() {
        return;
    }
    let ctx = Arc::new(GpuContext::open().expect("a context of its own"));
    let (op, cycle, shape) = VARIANTS[0];
    let tol = 1e-8;
    let (a, b, cells) = frozen_case::<DVec3>("dam_break_3d.ron", &[], 4);
    // One solve with the device's product: (solution, iterations, level-1 nonzeros, levels
    // formed on the device, bytes to the device in the set-up and solve).
    let solve = |form: bool, galerkin: bool| {
        let mut pcg = DevicePcg::new(ctx.clone());
        pcg.operator = DeviceOperator::Assembled;
        pcg.form_hierarchy_on_device = form;
        pcg.galerkin_on_device = galerkin;
        let t0 = ctx.transferred();
        let mut mg = multigrid(op, cycle, shape);
        mg.set_geometry(cells.clone());
        mg.setup_with_level1(&a, &mut |parent, start, child, coords| {
            pcg.level1_galerkin(&a, parent, start, child, coords)
                .expect("device product")
        });
        let pre = DevicePreconditioner::Multigrid(mg.export_device().expect("hierarchy"));
        let mut x = vec![0.0; a.rows];
        let info = pcg
            .solve(&a, &b, &mut x, &pre, tol, 1000)
            .expect("device MGCG");
        let sent = (ctx.transferred() - t0).to_device_bytes;
        assert!(
            info.relative_residual <= tol,
            "{:.1e}",
            info.relative_residual
        );
        let nnz1 = mg.level_operator(0).nnz();
        // The rows of every level's maps: the particle level's, then each cell level's.
        let maps = match &pre {
            DevicePreconditioner::Multigrid(d) => std::iter::once(d.parent0.len())
                .chain(d.levels.iter().map(|l| l.parent.len()))
                .collect::<Vec<_>>(),
            _ => unreachable!(),
        };
        let formed = (pcg.level1_formed_on_device, pcg.cell_maps_formed);
        (x, info.iterations, (nnz1, maps), formed, sent)
    };
    let (x_formed, it_formed, (nnz1, maps), formed, sent_formed) = solve(true, true);
    let (x_sent, it_sent, (nnz1_sent, _), not_formed, sent_sent) = solve(false, true);
    // The coarsest level has no maps (no coarser cells).
    let with_maps = maps.iter().filter(|&&rows| rows > 0).count();
    assert_eq!(
        formed,
        (1, with_maps),
        "level 1 and every level's maps: {maps:?}"
    );
    assert_eq!(not_formed, (0, 0));
    assert_eq!(nnz1, nnz1_sent);
    assert!(nnz1 > 1000, "{nnz1} level-1 nonzeros");
    assert_eq!(it_formed, it_sent, "the same matrix, the same iterations");
    assert!(
        x_formed
            .iter()
            .zip(&x_sent)
            .all(|(p, q)| p.to_bits() == q.to_bits()),
        "the same matrix, the same solution"
    );
    let params = std::mem::size_of::<Params>() as u64;
    let map_rows: usize = maps.iter().sum();
    let launches = 1 + with_maps as u64;
    assert_eq!(
        sent_sent - sent_formed,
        (8 * nnz1 + 8 * map_rows) as u64 - launches * params,
        "level 1's columns and values and the levels' maps stayed on the device ({maps:?})"
    );
    println!(
        "level 1: {nnz1} nonzeros formed on the device; {sent_formed} B to the device \
         against {sent_sent}, {it_formed} iterations"
    );
    // The host's product (no slots on the device): uploaded.
    let (_, _, _, host_formed, _) = solve(true, false);
    assert_eq!(host_formed, (0, with_maps));
}

/// The multigrid's particle-level inverse diagonal taken on the device from its copy of the
/// matrix (kernel `inverse_diagonal`; the set-up then skips it) gives the cycle of the
/// host's D0^-1 to f32 rounding, on the 2D and 3D dam breaks, the matrix whole and in row
/// blocks; where the device holds no CSR matrix (the sliced layout) the solve says so.
#[test]
fn the_device_inverse_diagonal_gives_the_hosts_cycle() {
    let Some(ctx) = device() else { return };
    let (op, cycle, shape) = VARIANTS[0];
    let systems = [
        ("2D", frozen(&[], 30)),
        ("3D", frozen_case::<DVec3>("dam_break_3d.ron", &[], 4)),
    ];
    for (name, (a, b, cells)) in &systems {
        let setup = |on_device: bool| {
            let mut mg = multigrid(op, cycle, shape);
            mg.set_geometry(cells.clone());
            mg.set_inverse_diagonal_on_device(on_device);
            mg.setup(a);
            mg
        };
        let (host, dev) = (setup(false), setup(true));
        assert!(dev.export_device().expect("hierarchy").inv_diag0.is_empty());
        for blocks in [None, Some(a.nnz() / 3)] {
            let mut pcg = DevicePcg::new(ctx.clone());
            pcg.operator = DeviceOperator::Assembled;
            pcg.a0.max_block_nonzeros = blocks;
            assert!(pcg.inverts_diagonal());
            let pre = DevicePreconditioner::Multigrid(host.export_device().expect("hierarchy"));
            let z_host = pcg.apply_preconditioner(a, &pre, b).expect("host D0^-1");
            let pre = DevicePreconditioner::Multigrid(dev.export_device().expect("hierarchy"));
            let z_dev = pcg.apply_preconditioner(a, &pre, b).expect("device D0^-1");
            let diff: Vec<f64> = z_dev.iter().zip(&z_host).map(|(x, y)| x - y).collect();
            let rel = norm(&diff) / norm(&z_host);
            println!(
                "{name}, {} blocks: |z_dev - z_host| / |z_host| = {rel:.1e}",
                pcg.a0.block_count()
            );
            assert!(rel < 1e-6, "{name}: cycles differ by {rel:.1e}");
        }
        let mut sliced = DevicePcg::new(ctx.clone());
        sliced.operator = DeviceOperator::Assembled;
        sliced.spmv_layout = SpmvLayout::SlicedEll;
        assert!(!sliced.inverts_diagonal());
        let pre = DevicePreconditioner::Multigrid(dev.export_device().expect("hierarchy"));
        let e = sliced
            .apply_preconditioner(a, &pre, b)
            .expect_err("no CSR matrix on the device");
        assert!(e.to_string().contains("inverse diagonal"), "{e}");
    }
}

/// The three device layouts of the matrix (`gpu.spmv`) give the same MGCG solve of a
/// dam-break PPE: each meets 1e-8 in f64, within 1e-7 of the CSR solve's solution and
/// within one sync batch per refinement pass of its iterations. The case key reaches the
/// solve of a scheduled run.
#[test]
fn every_spmv_layout_solves_the_dam_break_ppe_like_csr() {
    let Some(ctx) = device() else { return };
    let (a, b, cells) = frozen(&[], 30);
    let (op, cycle, shape) = VARIANTS[0];
    let tol = 1e-8;
    let mut csr: Option<(Vec<f64>, usize)> = None;
    for layout in [
        SpmvLayout::Csr,
        SpmvLayout::SlicedEll,
        SpmvLayout::VectorCsr,
    ] {
        let mut pcg = DevicePcg::new(ctx.clone());
        pcg.spmv_layout = layout;
        let mut mg = multigrid(op, cycle, shape);
        mg.set_geometry(cells.clone());
        mg.setup(&a);
        let pre = DevicePreconditioner::Multigrid(mg.export_device().expect("hierarchy"));
        let mut x = vec![0.0; a.rows];
        let info = pcg
            .solve(&a, &b, &mut x, &pre, tol, 1000)
            .expect("device MGCG");
        assert!(
            info.relative_residual <= tol,
            "{layout:?}: f64 residual {:.2e}",
            info.relative_residual
        );
        match &csr {
            None => csr = Some((x, info.iterations)),
            Some((x_csr, it_csr)) => {
                let diff: Vec<f64> = x.iter().zip(x_csr).map(|(p, q)| p - q).collect();
                let rel = norm(&diff) / norm(x_csr);
                println!(
                    "{layout:?}: {} iterations (CSR {it_csr}), |x - x_csr| / |x_csr| = {rel:.2e}",
                    info.iterations
                );
                assert!(rel < 1e-7, "{layout:?}: solutions differ by {rel:.2e}");
                assert!(
                    info.iterations.abs_diff(*it_csr) <= 4 * info.refinement_passes,
                    "{layout:?}: {} iterations against CSR's {it_csr}",
                    info.iterations
                );
            }
        }
    }
    let case = common::load_case(
        "dam_break_2d.ron",
        &["spacing_m=0.00584", "backend=Gpu", "gpu.spmv=SlicedEll"],
    );
    let mut sim = Simulation::new(&case);
    sim.step().expect("step");
    let name = sim
        .world
        .resource::<isph::systems::pressure_solve::PressureSolverRes>()
        .0
        .name();
    assert!(name.contains("spmv=SlicedEll"), "{name}");
    // The default operator (`Auto`) cannot form a sliced matrix on the device: it uploads
    // the host's, where with CSR it forms the matrix on the device (lavapipe binds the
    // device assembly's 9 storage buffers).
    assert!(!name.contains("operator="), "{name}");
    assert!(sim.world.resource::<SolverStats>().iterations_total > 0);
    let csr = Simulation::new(&common::load_case(
        "dam_break_2d.ron",
        &["spacing_m=0.00584", "backend=Gpu"],
    ));
    let name = csr
        .world
        .resource::<isph::systems::pressure_solve::PressureSolverRes>()
        .0
        .name();
    assert!(name.contains("operator=device-assembled"), "{name}");
}

/// `gpu.operator: MatrixFree` solves every step's PPE with products evaluated from the
/// particles (no matrix on the device) as the uploaded matrix does, and `DeviceAssembled`
/// (the same operator formed as a CSR matrix on the device, no matrix upload) likewise: in
/// the 2D and 3D dam break and the closed Taylor-Green box (its diagonal shift included),
/// run side by side from the same start, each step's solve meets the case's f64 tolerance,
/// the iterations match to within a sync batch per step, and the pressures agree to f32
/// rounding; the matrix-free device holds less. No step's operator uploads a neighbour list. Without the particles of the system, the solve is an error, not a stale
/// operator.
#[test]
fn the_matrix_free_operator_solves_each_step_like_the_uploaded_matrix() {
    let Some(ctx) = device() else { return };
    for (case, overrides, steps) in [
        ("dam_break_2d.ron", vec!["spacing_m=0.00584"], 12),
        ("dam_break_3d.ron", vec![], 4),
        ("taylor_green_2d.ron", vec!["spacing_m=0.04"], 4),
    ] {
        let sim_with = |operator: &str| {
            let mut o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
            o.push("backend=Gpu".into());
            o.push(format!("gpu.operator={operator}"));
            let o: Vec<&str> = o.iter().map(|s| s.as_str()).collect();
            Simulation::new(&common::load_case(case, &o))
        };
        let mut assembled = sim_with("Assembled");
        let mut free = sim_with("MatrixFree");
        let mut formed = sim_with("DeviceAssembled");
        let solver_of = |sim: &Simulation| {
            let s = &sim
                .world
                .resource::<isph::systems::pressure_solve::PressureSolverRes>()
                .0;
            (s.name(), s.params().tol, s.device_bytes())
        };
        let (name, tol, _) = solver_of(&free);
        assert!(name.contains("operator=matrix-free"), "{case}: {name}");
        assert!(solver_of(&formed).0.contains("operator=device-assembled"));
        assert!(!solver_of(&assembled).0.contains("operator="));
        let pressure = |sim: &Simulation| {
            if case.contains("3d") {
                sim.arrays::<DVec3>().pressure.clone()
            } else {
                sim.arrays::<DVec2>().pressure.clone()
            }
        };
        let mut worst_pressure = [0.0f64; 2];
        let mut iterations = [0u64; 3];
        for step in 1..=steps {
            assembled.step().expect("step");
            free.step().expect("step");
            formed.step().expect("step");
            let sa = assembled.world.resource::<SolverStats>();
            let pa = pressure(&assembled);
            let scale = pa.iter().fold(0.0f64, |m, p| m.max(p.abs()));
            iterations[0] += sa.last_iterations;
            for (k, sim) in [&free, &formed].into_iter().enumerate() {
                let sf = sim.world.resource::<SolverStats>();
                assert_eq!(sf.failures, 0, "{case} step {step}");
                assert!(
                    sf.last_relative_residual <= tol,
                    "{case} step {step}: f64 residual {:.2e}",
                    sf.last_relative_residual
                );
                assert!(
                    sf.last_iterations.abs_diff(sa.last_iterations) <= 4,
                    "{case} step {step}: {} iterations against {}",
                    sf.last_iterations,
                    sa.last_iterations
                );
                iterations[k + 1] += sf.last_iterations;
                // Pressures relative to the largest: the runs drift apart only by what the
                // solves leave (1e-8) and f32 rounding of the operator.
                let diff = pa
                    .iter()
                    .zip(&pressure(sim))
                    .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()));
                worst_pressure[k] = worst_pressure[k].max(diff / scale);
            }
        }
        // No step's operator uploads a list: an operator that reads the list on the device
        // tells the backend at set-up, which keeps every build there from the first step on
        // (before it did, the first step's was read back whole and uploaded again).
        let uploads = |sim: &Simulation| sim.world.resource::<SolverStats>().operator_list_uploads;
        assert_eq!(uploads(&free), 0, "{case}: matrix-free list uploads");
        assert_eq!(uploads(&formed), 0, "{case}: device-assembled list uploads");
        assert_eq!(uploads(&assembled), 0, "{case}: assembled list uploads");
        // Nor do the operators upload positions: the pair stages before the solve (the
        // kernel sum and the PPE's pair terms) left their records of the same particles on
        // the device every step.
        let positions = |sim: &Simulation| {
            sim.world
                .resource::<SolverStats>()
                .operator_position_uploads
        };
        assert_eq!(positions(&free), 0, "{case}: matrix-free position uploads");
        assert_eq!(
            positions(&formed),
            0,
            "{case}: device-assembled position uploads"
        );
        let (bytes_assembled, bytes_free) = (solver_of(&assembled).2, solver_of(&free).2);
        println!(
            "{case}: {steps} steps, iterations {} (matrix-free) and {} (device-assembled) \
             against {}, largest pressure difference {:.2e} and {:.2e} of the largest \
             pressure, device bytes {bytes_free} (matrix-free) and {} (device-assembled) \
             against {bytes_assembled}",
            iterations[1],
            iterations[2],
            iterations[0],
            worst_pressure[0],
            worst_pressure[1],
            solver_of(&formed).2
        );
        for (k, what) in ["matrix-free", "device-assembled"].iter().enumerate() {
            assert!(
                worst_pressure[k] < 1e-5,
                "{case}: {what} pressures differ by {:.2e}",
                worst_pressure[k]
            );
        }
        assert!(
            bytes_free < bytes_assembled,
            "{case}: {bytes_free} >= {bytes_assembled}"
        );
    }
    // A solve without the particles of its system is refused.
    let (a, b, _) = frozen(&[], 3);
    let mut pcg = DevicePcg::new(ctx.clone());
    pcg.operator = isph::gpu::device::DeviceOperator::MatrixFree;
    let mut x = vec![0.0; a.rows];
    let refused = pcg.solve(&a, &b, &mut x, &DevicePreconditioner::Jacobi, 1e-8, 100);
    assert!(
        matches!(&refused, Err(e) if e.to_string().contains("set_particles")),
        "{refused:?}"
    );
}

/// A closed domain (the periodic Taylor-Green box: no free surface, the PPE definite only by
/// a 1e-9 diagonal shift that f32 loses) solves on the GPU as on the CPU, with the matrix
/// and matrix-free: the device iterates on the range of A (means removed) and drops a warm
/// start worse than zero. Before both, the first step's solve stalled at 2e-1 (matrix) or
/// broke down (matrix-free); with only the warm-start rule it still failed by step 4.
#[test]
fn a_closed_domain_solves_on_the_gpu_like_the_cpu() {
    if device().is_none() {
        return;
    }
    let out = common::temp_dir("gpu-closed-domain");
    let run = |backend: &str, operator: &str| {
        let options = RunOptions {
            case_path: common::case_path("taylor_green_2d.ron"),
            out_dir: Some(out.join(format!("{backend}-{operator}"))),
            overrides: vec![
                "spacing_m=0.04".into(),
                format!("backend={backend}"),
                format!("gpu.operator={operator}"),
            ],
            until_s: Some(0.05),
            no_pictures: true,
            no_vtk: true,
            ..Default::default()
        };
        run_case(&options).expect("run")
    };
    let cpu = run("Cpu", "Assembled");
    for operator in ["Assembled", "MatrixFree"] {
        let gpu = run("Gpu", operator);
        println!(
            "{operator}: {} steps, {:.2} iterations/step (cpu {:.2}), kinetic energy {:.12e} (cpu {:.12e})",
            gpu.steps,
            gpu.solver_iterations_mean,
            cpu.solver_iterations_mean,
            gpu.final_kinetic_energy_j,
            cpu.final_kinetic_energy_j
        );
        assert_eq!(gpu.status, "completed", "{operator}");
        assert!(gpu.backend.starts_with("gpu: "), "{}", gpu.backend);
        assert_eq!(gpu.steps, cpu.steps, "{operator}");
        assert_eq!(gpu.solver_failures, 0, "{operator}");
        // Each solve meets 1e-8 in f64, so the runs agree far below the scheme's error.
        let de = (gpu.final_kinetic_energy_j - cpu.final_kinetic_energy_j).abs()
            / cpu.final_kinetic_energy_j;
        assert!(de < 1e-8, "{operator}: kinetic energy differs by {de:.2e}");
        assert!(
            gpu.solver_iterations_mean <= 1.5 * cpu.solver_iterations_mean + 4.0,
            "{operator}: {} iterations/step against {}",
            gpu.solver_iterations_mean,
            cpu.solver_iterations_mean
        );
    }
}

#[test]
fn short_dam_break_on_the_gpu_matches_the_cpu() {
    if device().is_none() {
        return;
    }
    let out = common::temp_dir("gpu-dam-break");
    // a / 25 (1,250 fluid particles) to T = 1.2, past the start of the surge.
    let run = |backend: &str| {
        let options = RunOptions {
            case_path: common::case_path("dam_break_2d.ron"),
            out_dir: Some(out.join(backend)),
            overrides: vec!["spacing_m=0.00584".into(), format!("backend={backend}")],
            until_s: Some(0.1),
            no_pictures: true,
            no_vtk: true,
            ..Default::default()
        };
        let s = run_case(&options).expect("run");
        let probes = common::read_probes(&out.join(backend).join("probes.csv"));
        (s, probes)
    };
    let (cpu, (header, rows_cpu)) = run("Cpu");
    let (gpu, (_, rows_gpu)) = run("Gpu");
    println!("cpu: {} steps, {:.1} iterations/step; gpu ({}): {} steps, {:.1} iterations/step, {} device bytes",
        cpu.steps, cpu.solver_iterations_mean, gpu.backend, gpu.steps, gpu.solver_iterations_mean, gpu.device_bytes);
    assert_eq!(cpu.backend, "cpu");
    assert!(gpu.backend.starts_with("gpu: "), "{}", gpu.backend);
    assert!(gpu.solver.starts_with("device-cg"), "{}", gpu.solver);
    assert!(gpu.device_bytes > 0);
    // What crossed the host link, by stage: at least the right-hand side of each step's
    // solve went down and each step's neighbour counts came back (4 B per particle). The
    // count is the process's, so other tests' traffic may add to any stage: lower bounds.
    assert!(cpu.host_link_bytes.is_none());
    let link = gpu
        .host_link_bytes
        .as_ref()
        .expect("a GPU run counts its host link");
    let per_step = 4 * gpu.particles.total() as u64 * gpu.steps;
    assert!(
        link["neighbour_search"].to_host >= per_step,
        "{link:?}, {per_step}"
    );
    assert!(
        link["pressure_solve"].to_device >= 4 * gpu.particles.fluid as u64 / 2 * gpu.steps,
        "{link:?}"
    );
    assert_eq!(gpu.status, "completed");
    assert_eq!(gpu.particles.total(), cpu.particles.total());
    assert_eq!(gpu.particles.fluid, cpu.particles.fluid);
    // Iterations per step within 20 % plus one sync batch (4) of the CPU's.
    assert!(
        (gpu.solver_iterations_mean - cpu.solver_iterations_mean).abs()
            <= 0.2 * cpu.solver_iterations_mean + 4.0,
        "iterations/step: gpu {} cpu {}",
        gpu.solver_iterations_mean,
        cpu.solver_iterations_mean
    );
    // Probes: front and water height within a quarter spacing, floor pressure within 2 % of
    // the initial hydrostatic pressure (rho g 2a). The runs may take different step counts,
    // so compare at the probe times both have.
    let spacing = 0.00584;
    let p_ref = 1000.0 * 9.81 * 0.292;
    let col = |name: &str| header.iter().position(|h| h == name).expect(name);
    let (front, h_back, p_floor) = (col("front"), col("h_back"), col("p_floor_back"));
    let n = rows_cpu.len().min(rows_gpu.len());
    assert!(n > 20, "{n} probe rows");
    for k in 0..n {
        let (c, g) = (&rows_cpu[k], &rows_gpu[k]);
        assert!(
            (c[0] - g[0]).abs() < 1e-9,
            "probe times differ: {} {}",
            c[0],
            g[0]
        );
        assert!(
            (c[front] - g[front]).abs() < 0.25 * spacing,
            "t = {}: front {} against {}",
            c[0],
            g[front],
            c[front]
        );
        assert!(
            (c[h_back] - g[h_back]).abs() < 0.25 * spacing,
            "t = {}: h_back {} against {}",
            c[0],
            g[h_back],
            c[h_back]
        );
        assert!(
            (c[p_floor] - g[p_floor]).abs() < 0.02 * p_ref,
            "t = {}: p_floor {} against {}",
            c[0],
            g[p_floor],
            c[p_floor]
        );
    }
}

/// `isph run --backend gpu` without any adapter: a clear error and a non-zero exit;
/// `--backend auto` runs on the CPU and says so. (WGPU_BACKEND=metal leaves a Linux build
/// with no usable API, so no adapter is found.)
#[cfg(target_os = "linux")]
#[test]
fn no_adapter_is_an_error_for_gpu_and_a_cpu_fallback_for_auto() {
    let run = |backend: &str| {
        let dir = common::temp_dir(&format!("no-adapter-{backend}"));
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_isph"))
            .args([
                "run",
                common::case_path("dam_break_2d.ron")
                    .to_str()
                    .expect("utf8"),
            ])
            .args(["--out", dir.to_str().expect("utf8"), "--backend", backend])
            .args(["--until", "0.003", "--no-rrd", "--no-vtk", "--no-pictures"])
            .env("WGPU_BACKEND", "metal")
            .output()
            .expect("runs");
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(!text.contains("panicked"), "must not panic:\n{text}");
        (out.status.code().unwrap_or(-1), text, dir)
    };
    let (code, text, _) = run("gpu");
    assert_ne!(code, 0, "{text}");
    assert!(text.contains("no GPU adapter"), "{text}");
    assert!(
        text.contains("--backend cpu"),
        "the error says what to do instead:\n{text}"
    );
    let (code, text, dir) = run("auto");
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("running on the CPU"), "{text}");
    let summary = std::fs::read_to_string(dir.join("summary.json")).expect("summary");
    assert!(summary.contains("\"backend\": \"cpu\""), "{summary}");
}

/// The matrix-free PPE operator (from the particles, on the device) equals the assembled
/// matrix times a vector: dam break 2D and 3D (free surface, walls) and the periodic closed
/// Taylor-Green box (minimum image, diagonal shift).
#[test]
fn matrix_free_ppe_operator_matches_the_assembled_matrix() {
    let Some(ctx) = device() else { return };
    matrix_free_case::<DVec2>(&ctx, "dam_break_2d.ron", 30);
    matrix_free_case::<DVec3>(&ctx, "dam_break_3d.ron", 5);
    matrix_free_case::<DVec2>(&ctx, "taylor_green_2d.ron", 3);
}

/// The PPE operator's particle codes (each particle's unknown, Dirichlet or wall) and the
/// unknowns' particles are formed on the device from one unknown bit and one fluid bit per
/// particle (kernels `fluid_index`, `unknown_codes`) where the unknowns are numbered in the
/// particles' order, as the PPE assembly numbers them: the arrays the host uploads
/// otherwise, word for word, for 4 B per particle and 4 B per unknown less 2 bits per
/// particle and four launches' parameters, counted exactly on a context of its own. A
/// numbering out of the particles' order (the first two unknowns swapped) goes up as given.
/// The matrix the operator then assembles on the device (`DeviceAssembled`) takes its row
/// starts from its rows' lengths there (kernel `prefix_sum`): the same matrix (products
/// equal bit for bit), the starts read back instead of the lengths, and 4 B per row less to
/// the device (less three launches' parameters).
#[test]
fn the_operators_codes_are_formed_on_the_device_from_two_bits_per_particle() {
    use isph::gpu::device::operator::{MatrixFreeOperator, PpeParticles, DIRICHLET, WALL};
    use isph::gpu::device::{time_launches, DeviceArray, DeviceMatrix, Params};
    if device().is_none() {
        return;
    }
    let ctx = Arc::new(GpuContext::open().expect("a context of its own"));
    let frozen = Frozen::at("dam_break_2d.ron", &[], 30);
    let particles = frozen.particles::<DVec2>();
    let rows = particles.particle_of_unknown.len();
    let x: Vec<f32> = (0..rows)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let (mut xd, mut yd) = (DeviceArray::new("x"), DeviceArray::new("y"));
    xd.upload(&ctx, &x).expect("x");
    yd.reserve(&ctx, rows).expect("y");
    // The operator's upload and its matrix assembled on the device: (codes, codes formed,
    // bytes up; the matrix's product with x, bytes up and back in the assembly).
    let upload = |form: bool, p: &PpeParticles<'_>| {
        let mut op = MatrixFreeOperator::new();
        op.form_on_device = form;
        let t0 = ctx.transferred();
        op.upload(&ctx, p).expect("upload");
        let sent = (ctx.transferred() - t0).to_device_bytes;
        let mut m = DeviceMatrix::new();
        let t1 = ctx.transferred();
        op.assemble(&ctx, p, &mut m, None).expect("assemble");
        let assembly = ctx.transferred() - t1;
        let (launches, _u): (Vec<_>, Vec<_>) =
            m.spmv(&ctx, xd.view(), yd.view()).into_iter().unzip();
        time_launches(&ctx, &launches, 1).expect("product");
        let y: Vec<f32> = ctx.read_words(yd.buffer(), rows).expect("y");
        let bits: Vec<u32> = y.iter().map(|v| v.to_bits()).collect();
        let codes = op.read_codes(&ctx).expect("codes");
        (codes, op.codes_formed, sent, (bits, assembly))
    };
    let (formed, formed_count, sent_formed, (y_formed, assembly_formed)) = upload(true, &particles);
    let (uploaded, uploaded_count, sent_uploaded, (y_uploaded, assembly_uploaded)) =
        upload(false, &particles);
    assert!(
        y_formed == y_uploaded,
        "the same matrix from the starts summed on the device"
    );
    assert!(y_formed.iter().any(|&b| f32::from_bits(b) != 0.0));
    assert_eq!(
        assembly_uploaded.to_device_bytes + 3 * std::mem::size_of::<Params>() as u64,
        assembly_formed.to_device_bytes + 4 * (rows as u64 + 1),
        "the row starts did not go down"
    );
    assert_eq!(
        assembly_formed.to_host_bytes,
        assembly_uploaded.to_host_bytes + 4,
        "the starts (one more than the lengths) came back instead of the lengths"
    );
    assert_eq!((formed_count, uploaded_count), (1, 0));
    let n = particles.volumes_m3.len();
    assert!(
        rows > 100 && formed.0.contains(&WALL) && formed.0.contains(&DIRICHLET),
        "unknowns, walls and free-surface particles"
    );
    assert_eq!(formed.0.len(), n);
    assert!(formed == uploaded, "the same codes and unknowns' particles");
    let params = std::mem::size_of::<Params>() as u64;
    assert_eq!(
        sent_uploaded + (2 * 4 * n.div_ceil(32)) as u64 + 4 * params,
        sent_formed + (4 * n + 4 * rows) as u64,
        "two bits per particle went up instead of the codes and the unknowns' particles"
    );
    // The first two unknowns swapped: a numbering the device does not form.
    let (a, b) = (
        particles.particle_of_unknown[0] as usize,
        particles.particle_of_unknown[1] as usize,
    );
    let mut unknown_of = particles.unknown_of_particle.to_vec();
    unknown_of.swap(a, b);
    let mut part_of = particles.particle_of_unknown.to_vec();
    part_of.swap(0, 1);
    let swapped = PpeParticles {
        unknown_of_particle: &unknown_of,
        particle_of_unknown: &part_of,
        ..particles
    };
    let ((codes, of_unknown), swapped_count, _, _) = upload(true, &swapped);
    assert_eq!(swapped_count, 0);
    assert_eq!((codes[a], codes[b]), (1, 0));
    assert_eq!(of_unknown, part_of);
}

/// A case's PPE system at one step of a CPU run (its dump), with what the device's
/// operator needs of its particles ([`Frozen::particles`]).
struct Frozen {
    sim: Simulation,
    snap: isph::systems::ppe_assembly::PpeSnapshot,
    particle_of_unknown: Vec<u32>,
    is_fluid: Vec<bool>,
}

impl Frozen {
    fn at(case: &str, overrides: &[&str], step: u64) -> Self {
        use isph::systems::ppe_assembly::{PpeDumpRequest, PpeSnapshot};
        let mut sim = Simulation::new(&common::load_case(case, overrides));
        sim.world.resource_mut::<PpeDumpRequest>().0 = Some(step);
        for _ in 0..step {
            sim.step().expect("step");
        }
        let snap = sim.world.resource::<PpeSnapshot>().clone();
        assert_eq!(snap.step, step);
        let particle_of_unknown: Vec<u32> = (0..snap.unknown_of_particle.len() as u32)
            .filter(|&i| snap.unknown_of_particle[i as usize] != u32::MAX)
            .collect();
        assert_eq!(particle_of_unknown.len(), snap.matrix.rows);
        let is_fluid = snap.kinds.iter().map(|k| k.is_fluid()).collect();
        Self {
            sim,
            snap,
            particle_of_unknown,
            is_fluid,
        }
    }

    /// The particles of the dumped system (the snapshot is of the last step, whose system
    /// the PpeSystem still holds), with no resident list or records.
    fn particles<V: Vector>(&self) -> isph::gpu::device::operator::PpeParticles<'_> {
        let params = self.sim.world.resource::<SimParams<V>>();
        let ppe = self.sim.world.resource::<PpeSystem>();
        isph::gpu::device::operator::PpeParticles {
            dim: V::DIM,
            positions_m: &self.snap.positions_m,
            origin_m: self.sim.world.resource::<GridIndex>().grid.origin_m,
            volumes_m3: &self.sim.arrays::<V>().volume,
            is_fluid: &self.is_fluid,
            unknown_of_particle: &self.snap.unknown_of_particle,
            particle_of_unknown: &self.particle_of_unknown,
            neighbours: self.sim.world.resource::<NeighbourList>(),
            resident_list: None,
            resident_records: None,
            support_m: params.kernel.support_m,
            kernel_c20: -params.kernel.dw_dr_over_r(0.0),
            eta2_m2: ppe.eta2_m2,
            // ppe_assembly.rs shifts a closed domain's diagonal by 1e-9 of its mean.
            diagonal_shift: ppe.diagonal_shift,
            host_matrix: true,
            periodic: params.periodic,
        }
    }
}

fn matrix_free_case<V: Vector>(ctx: &Arc<GpuContext>, case: &str, step: u64) {
    use isph::gpu::device::operator::{MatrixFreeOperator, PpeParticles};
    use isph::gpu::device::{time_launches, DeviceArray};
    let frozen = Frozen::at(case, &[], step);
    let (sim, snap) = (&frozen.sim, &frozen.snap);
    let params = sim.world.resource::<SimParams<V>>();
    let list = sim.world.resource::<NeighbourList>();
    let grid = &sim.world.resource::<GridIndex>().grid;
    let arrays = sim.arrays::<V>();
    let a = &snap.matrix;
    let particles = frozen.particles::<V>();
    // Whole, and with the neighbour index split into blocks of at most 5,000 entries (as
    // past one binding): the same products, bit for bit.
    let mut op = MatrixFreeOperator::new();
    op.upload(ctx, &particles).expect("upload");
    let mut split = MatrixFreeOperator::new();
    split.max_block_pairs = Some(5000);
    split.upload(ctx, &particles).expect("upload");
    assert!(
        split.block_count() > 1,
        "{case}: {} blocks",
        split.block_count()
    );
    let x: Vec<f64> = (0..a.rows)
        .map(|k| ((k * 7919) % 1000) as f64 / 500.0 - 1.0)
        .collect();
    let mut y_cpu = vec![0.0; a.rows];
    CpuBackend.spmv(a, &x, &mut y_cpu);
    let mut xd = DeviceArray::new("x");
    xd.upload_f64(ctx, &x).expect("x");
    let mut yd = DeviceArray::new("y");
    yd.reserve(ctx, a.rows).expect("y");
    let run = |op: &MatrixFreeOperator| {
        let (launches, _u): (Vec<_>, Vec<_>) =
            op.apply(ctx, xd.view(), yd.view()).into_iter().unzip();
        time_launches(ctx, &launches, 1).expect("run");
        ctx.read_words::<f32>(yd.buffer(), a.rows).expect("read")
    };
    let y = run(&op);
    let y_split = run(&split);
    assert_eq!(y_split, y, "{case}: split neighbour index");
    // Reading a device copy of the list (as the backend's resident one, here in blocks of
    // 5,000 entries) instead of uploading its own: the same products, bit for bit. A copy
    // of another list (another tag) is not read: the operator uploads the list instead.
    let mut tagged = list.clone();
    tagged.device_tag = u64::MAX;
    let mut resident = isph::gpu::device::list::DeviceList::default();
    resident.upload_list(ctx, &tagged, 5000).expect("list");
    assert!(
        resident.block_count > 1,
        "{case}: {} blocks",
        resident.block_count
    );
    let mut on_resident = MatrixFreeOperator::new();
    on_resident
        .upload(
            ctx,
            &PpeParticles {
                neighbours: &tagged,
                resident_list: Some(&resident),
                ..particles
            },
        )
        .expect("upload");
    assert!(on_resident.reads_resident_list(), "{case}");
    let differ = |z: Vec<f32>| z.iter().zip(&y).filter(|(a, b)| a != b).count();
    let n_resident = differ(run(&on_resident));
    assert_eq!(
        n_resident, 0,
        "{case}: resident neighbour list, rows that differ"
    );
    let mut other = tagged.clone();
    other.device_tag = u64::MAX - 1;
    let mut not_resident = MatrixFreeOperator::new();
    not_resident
        .upload(
            ctx,
            &PpeParticles {
                neighbours: &other,
                resident_list: Some(&resident),
                ..particles
            },
        )
        .expect("upload");
    assert!(!not_resident.reads_resident_list(), "{case}");
    let n_other = differ(run(&not_resident));
    assert_eq!(n_other, 0, "{case}: another list's copy, rows that differ");
    // Reading the backend's records of the particles (the split positions and volumes a
    // pair stage left on the device, here the kernel sum) instead of uploading its own
    // positions: the same products, bit for bit. Moved particles get no records.
    let backend = isph::gpu::WgpuBackend::new(ctx.clone());
    let zeros = vec![0.0; snap.positions_m.len()];
    let pair = isph::gpu::PairParticles {
        dim: V::DIM,
        positions_m: &snap.positions_m,
        origin_m: grid.origin_m,
        velocity_m_s: &zeros,
        volume_m3: &arrays.volume,
        kind: &snap.kinds,
        normal: &zeros,
        neighbours: list,
        support_m: params.kernel.support_m,
        kernel_c20: -params.kernel.dw_dr_over_r(0.0),
        periodic: params.periodic,
    };
    assert!(
        backend.resident_records(&pair).is_none(),
        "{case}: no stage ran"
    );
    backend
        .kernel_sums(&isph::gpu::DensityQuery { particles: pair })
        .expect("the GPU backend computes it")
        .expect("kernel sums");
    let records = backend
        .resident_records(&pair)
        .expect("the kernel sum's records");
    let moved: Vec<f64> = snap.positions_m.iter().map(|x| x + 1e-9).collect();
    let moved_pair = isph::gpu::PairParticles {
        positions_m: &moved,
        ..pair
    };
    assert!(
        backend.resident_records(&moved_pair).is_none(),
        "{case}: moved"
    );
    let record_particles = PpeParticles {
        resident_records: Some(&records),
        ..particles
    };
    let mut on_records = MatrixFreeOperator::new();
    on_records.upload(ctx, &record_particles).expect("upload");
    assert!(on_records.reads_resident_records(), "{case}");
    assert!(!op.reads_resident_records(), "{case}");
    let n_records = differ(run(&on_records));
    assert_eq!(
        n_records, 0,
        "{case}: the backend's records, rows that differ"
    );
    // The same operator formed as a CSR matrix on the device (`DeviceAssembled`), from its
    // own list and from the resident one in blocks, into whole and split matrix blocks
    // (blocks of rows that cross the list's blocks): the host's nonzeros, and from split
    // positions a product as close to the host's f64 one as an uploaded f32 matrix is
    // (single f32 positions, as the matrix-free product, leave 2e-6 to 9e-6).
    let product = |m: &isph::gpu::device::DeviceMatrix| {
        let (launches, _u): (Vec<_>, Vec<_>) =
            m.spmv(ctx, xd.view(), yd.view()).into_iter().unzip();
        time_launches(ctx, &launches, 1).expect("run");
        ctx.read_words::<f32>(yd.buffer(), a.rows).expect("read")
    };
    let tagged_particles = PpeParticles {
        neighbours: &tagged,
        resident_list: Some(&resident),
        ..particles
    };
    let mut formed_products = Vec::new();
    for (from, p, cap) in [
        (&mut op, &particles, None),
        (&mut on_resident, &tagged_particles, Some(3000)),
        (&mut on_records, &record_particles, None),
    ] {
        let mut m = isph::gpu::device::DeviceMatrix::new();
        m.max_block_nonzeros = cap;
        from.assemble(ctx, p, &mut m, None).expect("assemble");
        assert_eq!(
            m.stored_entries(),
            a.col.len(),
            "{case}: the host's nonzeros"
        );
        if cap.is_some() {
            assert!(
                m.block_count() > 1,
                "{case}: {} matrix blocks",
                m.block_count()
            );
        }
        // Read by the scalar CSR kernel and by the vector one (8 threads per row), which
        // take the same arrays.
        for layout in [SpmvLayout::Csr, SpmvLayout::VectorCsr] {
            m.layout = layout;
            let z = product(&m);
            if cap.is_none() {
                formed_products.push(z.clone());
            }
            let worst = (0..a.rows)
                .map(|r| {
                    let scale: f64 = (a.row_start[r]..a.row_start[r + 1])
                        .map(|k| (a.val[k] * x[a.col[k] as usize]).abs())
                        .sum();
                    (z[r] as f64 - y_cpu[r]).abs() / scale
                })
                .fold(0.0f64, f64::max);
            println!(
                "{case}: device-assembled ({} matrix blocks, {layout:?}): worst row error \
                 {worst:.2e} of the row's absolute sum",
                m.block_count()
            );
            assert!(
                worst < 1.5e-6,
                "{case}: device-assembled ({layout:?}) row differs by {worst:.2e}"
            );
        }
    }
    // Formed from the backend's records, the matrix is the one formed from the operator's
    // own upload, bit for bit (both layouts' products).
    assert_eq!(formed_products.len(), 4);
    assert!(
        formed_products[2..] == formed_products[..2],
        "{case}: the matrix formed from the backend's records differs"
    );
    let mut worst = 0.0f64;
    for r in 0..a.rows {
        let scale: f64 = (a.row_start[r]..a.row_start[r + 1])
            .map(|k| (a.val[k] * x[a.col[k] as usize]).abs())
            .sum();
        let err = (y[r] as f64 - y_cpu[r]).abs() / scale;
        worst = worst.max(err);
    }
    println!(
        "{case}: {} unknowns, worst row error {worst:.2e} of the row's absolute sum",
        a.rows
    );
    // f32 positions: 1e-7 m of rounding on separations of a few mm gives a few 1e-5 of each
    // pair coefficient (measured worst rows 2e-6 to 9e-6).
    assert!(
        worst < 3e-5,
        "{case}: matrix-free row differs by {worst:.2e}"
    );
}

/// The refinement on the device (`gpu.refinement: Device`): the solve of the matrix the
/// device formed, its f64 residual taken there with the f64 diagonal of kernel
/// `ppe_assemble_f64`, meets the tolerance measured against the host's f64 matrix (the
/// device's operator is the host's matrix, not its f32 copy, whose 1e-7 per entry is ten
/// times the tolerance), and gives the host refinement's solution, whole and in row blocks,
/// from a zero, a bad (dropped) and an exact warm start.
#[test]
fn the_device_refinement_solves_the_hosts_matrix() {
    let Some(ctx) = device() else { return };
    refinement_case::<DVec2>(&ctx, "dam_break_2d.ron", 30);
    refinement_case::<DVec3>(&ctx, "dam_break_3d.ron", 4);
}

fn refinement_case<V: Vector>(ctx: &Arc<GpuContext>, case: &str, step: u64) {
    use isph::gpu::device::operator::PpeParticles;
    use isph::sim_core::linalg::SystemMatrix;
    // A GPU run refining on the host: its matrix is the one the host forms from the
    // device's f32 coefficients, the matrix the device refinement must reproduce (a CPU
    // run's f64 coefficients differ from them by 1e-7).
    let frozen = Frozen::at(case, &["backend=Gpu", "gpu.refinement=Host"], step);
    let (a, b) = (&frozen.snap.matrix, &frozen.snap.rhs);
    let n = a.rows;
    let tol = 1e-8;
    let ppe = frozen.sim.world.resource::<PpeSystem>();
    let grid = &frozen.sim.world.resource::<GridIndex>().grid;
    let (op, cycle, shape) = VARIANTS[0];
    let mut mg = multigrid(op, cycle, shape);
    mg.set_geometry(cell_geometry(frozen.sim.arrays::<V>(), ppe, grid));
    mg.setup(a);
    let pre = DevicePreconditioner::Multigrid(mg.export_device().expect("hierarchy"));
    let host_residual = |x: &[f64]| {
        let mut r = vec![0.0; n];
        CpuBackend.spmv(a, x, &mut r);
        let r: Vec<f64> = r.iter().zip(b).map(|(ax, b)| b - ax).collect();
        norm(&r) / norm(b)
    };
    let formed = |host_matrix: bool, blocks: Option<usize>| {
        let mut pcg = DevicePcg::new(ctx.clone());
        pcg.operator = DeviceOperator::DeviceAssembled;
        pcg.a0.max_block_nonzeros = blocks;
        pcg.set_particles(&PpeParticles {
            host_matrix,
            ..frozen.particles::<V>()
        })
        .expect("set_particles");
        pcg
    };
    let mut pcg_host = formed(true, None);
    let mut x_host = vec![0.0; n];
    let info_host = pcg_host
        .solve(a, b, &mut x_host, &pre, tol, 1000)
        .expect("host refinement");
    // The f64 diagonal the assembly takes in its pass (`ppe_assemble_f64`): the host's f64
    // diagonals, summed from the same f32 coefficients in the same order.
    {
        use isph::gpu::device::operator::MatrixFreeOperator;
        use isph::gpu::device::{DeviceArray, DeviceMatrix};
        let particles = frozen.particles::<V>();
        let mut op = MatrixFreeOperator::new();
        op.upload(ctx, &particles).expect("upload");
        let mut diag = DeviceArray::new("d");
        diag.reserve(ctx, 2 * n).expect("d");
        let mut m = DeviceMatrix::new();
        op.assemble(ctx, &particles, &mut m, Some(diag.view()))
            .expect("assemble");
        let d = ctx.read_words::<f64>(diag.buffer(), n).expect("read");
        let host = a.diagonal();
        let worst = d
            .iter()
            .zip(&host)
            .map(|(d, h)| (d - h).abs() / h)
            .fold(0.0f64, f64::max);
        let equal = d.iter().zip(&host).filter(|(d, h)| d == h).count();
        println!("{case}: f64 diagonals {equal} of {n} the host's to the bit, worst {worst:.1e}");
        assert!(worst < 1e-13, "{case}: diagonal off by {worst:.1e}");
    }
    let on_device = SystemMatrix::OnDevice { rows: n };
    for blocks in [None, Some(a.nnz() / 3)] {
        for start in ["zero", "bad", "exact"] {
            let mut pcg = formed(false, blocks);
            if blocks.is_some() {
                assert!(pcg.a0.block_count() >= 3, "{} blocks", pcg.a0.block_count());
            }
            let mut x = match start {
                "zero" => vec![0.0; n],
                "bad" => vec![1e9; n],
                _ => x_host.clone(),
            };
            let info = pcg
                .solve(on_device, b, &mut x, &pre, tol, 1000)
                .expect("device refinement");
            let measured = host_residual(&x);
            let diff: Vec<f64> = x.iter().zip(&x_host).map(|(p, q)| p - q).collect();
            let rel = norm(&diff) / norm(&x_host);
            println!(
                "{case}, {} blocks, {start} start: {} iterations in {} passes ({} and {} on \
                 the host), residual {:.2e} on the device, {measured:.2e} with the host's \
                 matrix; |x - x_host| / |x_host| = {rel:.1e}",
                pcg.a0.block_count(),
                info.iterations,
                info.refinement_passes,
                info_host.iterations,
                info_host.refinement_passes,
                info.relative_residual
            );
            assert!(info.relative_residual <= tol, "{case}: {info:?}");
            // The rounding of the two residuals' sums differs, 1e-16 of |A| |x|.
            assert!(
                measured <= 1.05 * tol,
                "{case} {start}: {measured:.2e} against the host's matrix"
            );
            match start {
                "exact" => {
                    assert_eq!(info.refinement_passes, 0, "{case}: exact start");
                    assert_eq!(x, x_host, "{case}: the exact start comes back as it went");
                }
                _ => {
                    assert!(rel < 1e-7, "{case} {start}: solutions differ by {rel:.1e}");
                    assert!(
                        info.iterations.abs_diff(info_host.iterations)
                            <= 4 * info.refinement_passes,
                        "{case} {start}: {} iterations against {}",
                        info.iterations,
                        info_host.iterations
                    );
                }
            }
        }
    }
    // A solve of the device's matrix without its f64 diagonal (set_particles with the host's
    // matrix), or of a closed domain's, is refused with an error.
    let mut x = vec![0.0; n];
    let err = formed(true, None)
        .solve(on_device, b, &mut x, &pre, tol, 1000)
        .expect_err("no f64 diagonal");
    assert!(err.to_string().contains("host_matrix false"), "{err}");
    let mut closed = DevicePcg::new(ctx.clone());
    closed.operator = DeviceOperator::DeviceAssembled;
    closed.closed_domain = true;
    let err = closed
        .set_particles(&PpeParticles {
            host_matrix: false,
            ..frozen.particles::<V>()
        })
        .expect_err("closed domain");
    assert!(err.to_string().contains("gpu.refinement Host"), "{err}");
}

/// Scheduled, the device refinement leaves the host without PPE rows (and without the
/// coefficients' readback) at every step but a dumped one, and takes the host
/// refinement's iterations to the same pressures; a closed domain keeps the host's rows.
#[test]
fn with_the_device_refinement_the_host_forms_no_ppe_rows() {
    use isph::systems::ppe_assembly::{PpeDumpRequest, PpeSnapshot};
    let Some(_ctx) = device() else { return };
    let steps = 4;
    let run = |refinement: &str, dump: Option<u64>| {
        let case = common::load_case(
            "dam_break_2d.ron",
            &[
                "spacing_m=0.00584",
                "backend=Gpu",
                &format!("gpu.refinement={refinement}"),
            ],
        );
        let mut sim = Simulation::new(&case);
        sim.world.resource_mut::<PpeDumpRequest>().0 = dump;
        let (mut iterations, mut host_rows) = (Vec::new(), Vec::new());
        for _ in 0..steps {
            sim.step().expect("step");
            iterations.push(sim.world.resource::<SolverStats>().last_iterations);
            let ppe = sim.world.resource::<PpeSystem>();
            assert_eq!(ppe.host_matrix, ppe.matrix.rows == ppe.rhs.len());
            host_rows.push(ppe.host_matrix);
        }
        // The solver's name (summary.json) says where it refined.
        let name = sim
            .world
            .resource::<isph::systems::pressure_solve::PressureSolverRes>()
            .0
            .name();
        assert_eq!(
            name.contains("refinement=device"),
            refinement == "Device",
            "{name}"
        );
        let snap_rows = sim.world.resource::<PpeSnapshot>().matrix.rows;
        let pressure = sim.arrays::<DVec2>().pressure.clone();
        (iterations, host_rows, snap_rows, pressure)
    };
    let (it_dev, rows_dev, _, p_dev) = run("Device", None);
    let (it_host, rows_host, _, p_host) = run("Host", None);
    let (it_dump, rows_dump, snap_rows, _) = run("Device", Some(2));
    println!(
        "iterations {it_dev:?} (host refinement {it_host:?}, a dump at step 2 {it_dump:?}); \
         host rows {rows_dev:?}, {rows_host:?}, {rows_dump:?}"
    );
    assert_eq!(rows_dev, vec![false; steps]);
    assert_eq!(rows_host, vec![true; steps]);
    assert_eq!(rows_dump, vec![false, true, false, false]);
    assert!(snap_rows > 0, "the dump holds the host's rows");
    for (d, h) in it_dev.iter().zip(&it_host) {
        assert!(d.abs_diff(*h) <= 4, "{it_dev:?} against {it_host:?}");
    }
    let p_scale = p_host.iter().fold(0.0f64, |m, p| m.max(p.abs()));
    let dp = p_dev
        .iter()
        .zip(&p_host)
        .fold(0.0f64, |m, (d, h)| m.max((d - h).abs()));
    println!("pressures within {:.1e} of the largest", dp / p_scale);
    assert!(dp < 1e-6 * p_scale, "pressures differ by {dp:.2e} Pa");
    // A closed domain (the periodic box) keeps the host's rows and refinement.
    let case = common::load_case("taylor_green_2d.ron", &["spacing_m=0.04", "backend=Gpu"]);
    let mut sim = Simulation::new(&case);
    sim.step().expect("step");
    let ppe = sim.world.resource::<PpeSystem>();
    assert!(ppe.closed_domain && ppe.host_matrix);
    let solver = &sim
        .world
        .resource::<isph::systems::pressure_solve::PressureSolverRes>()
        .0;
    assert!(!solver.name().contains("refinement"), "{}", solver.name());
}

/// The search for detached fluid on the device (kernels `anchor_sweep`, `anchor_collect`)
/// marks exactly the particles the host's `anchor_detached_groups` marks (itself checked
/// against a serial breadth-first search in tests/free_surface_anchor.rs): random points
/// with walls and gaps (many groups, some cut off), and a chain of 600 particles whose
/// surface is at its first, so that a pass carries the surface a few particles at most and
/// the search takes many batches. With the list whole and in blocks of 500 entries; the
/// CPU backend leaves the search to the host; a closed domain marks nothing.
#[test]
fn the_device_search_for_detached_fluid_marks_the_hosts_particles() {
    use isph::gpu::device::detached::FIRST_BATCH;
    use isph::gpu::{DetachedQuery, WgpuBackend};
    use isph::systems::free_surface::{anchor_detached_groups, anchor_on_backend};
    let Some(ctx) = device() else { return };
    let mut next = common::xorshift(0x9e3779b97f4a7c15u64);
    let n = 3000;
    let points: Vec<[f64; 2]> = (0..n).map(|_| [40.0 * next(), 40.0 * next()]).collect();
    let wall: Vec<bool> = (0..n).map(|_| next() < 0.1).collect();
    let surface: Vec<bool> = (0..n).map(|i| !wall[i] && next() < 0.01).collect();
    let random = common::anchor_scene(&points, &wall, &surface, 1.0);
    // The chain: x = 0..600 along the list's order, a wall between 400 and 401 (particles
    // past it are cut off), the surface at particle 0.
    let chain_points: Vec<[f64; 2]> = (0..600).map(|i| [i as f64, 0.0]).collect();
    let chain_wall: Vec<bool> = (0..600).map(|i| i == 400).collect();
    let chain_surface: Vec<bool> = (0..600).map(|i| i == 0).collect();
    let chain = common::anchor_scene(&chain_points, &chain_wall, &chain_surface, 1.5);
    for (scene, (a, list), expect_marked) in [("random", random, None), ("chain", chain, Some(199))]
    {
        let mut host = a.clone();
        let marked = anchor_detached_groups(&mut host, &list);
        if let Some(m) = expect_marked {
            assert_eq!(marked, m, "{scene}");
        } else {
            assert!(marked > 50 && marked < n / 2, "{scene}: {marked} marked");
        }
        let expected: Vec<u32> = (0..a.len() as u32)
            .filter(|&i| host.free_surface[i as usize] && !a.free_surface[i as usize])
            .collect();
        for cap in [None, Some(500)] {
            let mut gpu = WgpuBackend::new(ctx.clone());
            gpu.max_block_words = cap;
            let query = DetachedQuery {
                kind: &a.kind,
                free_surface: &a.free_surface,
                neighbours: &list,
            };
            let found = isph::gpu::ComputeBackend::detached_fluid(&gpu, &query)
                .expect("the GPU backend searches")
                .expect("device search");
            println!(
                "{scene}, blocks of {cap:?}: {} marked in {} passes, {} batches",
                found.particles.len(),
                found.passes,
                found.batches
            );
            assert_eq!(found.particles, expected, "{scene}, blocks of {cap:?}");
            if scene == "chain" {
                assert!(
                    found.passes > FIRST_BATCH && found.batches >= 2,
                    "{found:?}"
                );
            }
            // Through the free-surface system's entry point: the same flags.
            let mut dev = a.clone();
            let backend = Backend(Box::new(gpu));
            let anchored = anchor_on_backend(&mut dev, &list, &backend, true).unwrap();
            assert_eq!(anchored.marked, marked);
            // (The passes are the device's order of work: counted, not compared.)
            assert!(anchored.device_passes >= 1);
            assert_eq!(dev.free_surface, host.free_surface, "{scene}");
        }
        let mut on_cpu = a.clone();
        let cpu = Backend(Box::new(CpuBackend));
        assert!(isph::gpu::ComputeBackend::detached_fluid(
            &CpuBackend,
            &DetachedQuery {
                kind: &a.kind,
                free_surface: &a.free_surface,
                neighbours: &list,
            }
        )
        .is_none());
        let on_host = anchor_on_backend(&mut on_cpu, &list, &cpu, true).unwrap();
        assert_eq!((on_host.marked, on_host.device_passes), (marked, 0));
        assert_eq!(on_cpu.free_surface, host.free_surface);
        // No surface at all: nothing is marked, on the device either.
        let mut closed = a.clone();
        closed.free_surface.iter_mut().for_each(|f| *f = false);
        let gpu = Backend(Box::new(WgpuBackend::new(ctx.clone())));
        let none = anchor_on_backend(&mut closed, &list, &gpu, true).unwrap();
        assert_eq!((none.marked, none.device_passes), (0, 0));
        assert!(closed.free_surface.iter().all(|f| !f));
    }
}

/// Under the GPU backend's default stages (the refinement on the device, where the adapter
/// has f64 in shaders), no stage of a dam-break step reads the neighbour list's index on
/// the host, so it stays on the device: the search for detached fluid reads the device's
/// list. With `gpu.free_surface: Host` the host's search reads it every step. The two runs
/// step alike to the bit (the search is exact), and the index a host reader asks for after
/// the run is the whole list.
#[test]
fn under_the_device_stages_the_neighbour_index_stays_on_the_device() {
    use isph::gpu::WgpuBackend;
    let Some(ctx) = device() else { return };
    let steps = 4;
    let run = |free_surface: &str| {
        let case = common::load_case(
            "dam_break_2d.ron",
            &[
                "spacing_m=0.00584",
                "backend=Gpu",
                &format!("gpu.free_surface={free_surface}"),
            ],
        );
        let mut sim = Simulation::new(&case);
        let mut on_host = Vec::new();
        let mut iterations = Vec::new();
        for _ in 0..steps {
            sim.step().expect("step");
            on_host.push(sim.world.resource::<NeighbourList>().index_on_host());
            iterations.push(sim.world.resource::<SolverStats>().last_iterations);
            // The device's sweep passes are recorded (at least the batch that settled).
            let passes = sim
                .world
                .resource::<StepDiagnostics>()
                .detached_search_passes;
            assert_eq!(passes > 0, free_surface == "Device", "{passes} passes");
        }
        let backend = sim.world.resource::<Backend>();
        let gpu = backend
            .as_any()
            .downcast_ref::<WgpuBackend>()
            .expect("the GPU backend");
        assert_eq!(gpu.detached_read_resident_list(), free_surface == "Device");
        (sim, on_host, iterations)
    };
    let (dev, on_host_dev, it_dev) = run("Device");
    let (host, on_host_host, it_host) = run("Host");
    println!(
        "index on the host after each step: {on_host_dev:?} (host search {on_host_host:?});          iterations {it_dev:?}, {it_host:?}"
    );
    // The device stages said so at set-up: the first step's list stays there too.
    if ctx.has_f64() {
        assert_eq!(on_host_dev, [false; 4]);
    } else {
        println!("no f64 in shaders: the host forms the PPE rows, and reads the index");
    }
    assert_eq!(on_host_host, vec![true; steps]);
    assert_eq!(it_dev, it_host);
    // The host's run also sums the density in f64 (`free_surface: Host` takes both), so
    // the runs differ by the device density's f32 rounding (docs/gpu.md, Precision).
    let (a, b) = (dev.arrays::<DVec2>(), host.arrays::<DVec2>());
    assert_eq!(a.free_surface, b.free_surface);
    let worst = |x: &[f64], y: &[f64]| {
        let scale = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        x.iter()
            .zip(y)
            .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()))
            / scale
    };
    let dp = worst(&a.pressure, &b.pressure);
    let speed = |v: &[DVec2]| v.iter().flat_map(|u| [u.x, u.y]).collect::<Vec<f64>>();
    let du = worst(&speed(&a.velocity), &speed(&b.velocity));
    println!("pressures within {dp:.1e} and velocities within {du:.1e} of the largest");
    assert!(
        dp < 1e-5 && du < 1e-5,
        "pressures {dp:.2e}, velocities {du:.2e}"
    );
    // The run's per-step diagnostic max |div u| is summed on the device while the index is
    // there, and on the host once it is here: the same figure to f32's rounding.
    let div_device = isph::output::max_velocity_divergence::<DVec2>(&dev);
    let gpu = dev.world.resource::<Backend>();
    let gpu = gpu.as_any().downcast_ref::<WgpuBackend>().unwrap();
    assert!(gpu.divergence_read_resident_list());
    let (l_dev, l_host) = (
        dev.world.resource::<NeighbourList>(),
        host.world.resource::<NeighbourList>(),
    );
    assert!(
        !l_dev.index_on_host(),
        "the divergence brought the index to the host"
    );
    assert!(
        l_dev == l_host,
        "the index fetched after the run is the list"
    );
    assert!(l_dev.index_on_host());
    let div_host = isph::output::max_velocity_divergence::<DVec2>(&dev);
    let rel = (div_device - div_host).abs() / div_host;
    println!(
        "max |div u| {div_host:.6e} 1/s on the host, {div_device:.6e} on the device ({rel:.1e})"
    );
    assert!(
        div_host > 0.0 && rel < 1e-5,
        "{div_device} against {div_host}"
    );
}

/// The corrector's pressure gradient on the device (kernel `pressure_gradient`, f32 from
/// split positions and pressures) against the host's f64 (`host_pressure_gradients`, what
/// the CPU backend's corrector uses): the dam break in 2D and 3D (walls: the ghost
/// pressures and their tangential part), the periodic Taylor-Green box (the minimum image)
/// and KickDriftKick's half kick in a closed channel with walls (Poiseuille: rho0 / (dt/2)
/// in the ghost jump).
#[test]
fn the_device_pressure_gradient_matches_the_host() {
    let Some(ctx) = device() else { return };
    gradient_case::<DVec2>(&ctx, "dam_break_2d.ron", &[], 30);
    gradient_case::<DVec3>(&ctx, "dam_break_3d.ron", &[], 5);
    gradient_case::<DVec2>(&ctx, "taylor_green_2d.ron", &[], 3);
    let kdk = ["time.integrator=KickDriftKick"];
    gradient_case::<DVec2>(&ctx, "poiseuille_2d.ron", &kdk, 20);
}

fn gradient_case<V: Vector>(ctx: &Arc<GpuContext>, case: &str, overrides: &[&str], steps: u64) {
    use isph::gpu::device::gradient;
    use isph::gpu::device::list::PairArrays;
    use isph::gpu::ComputeBackend;
    use isph::systems::corrector::{gradient_query, host_pressure_gradients, kick_rho0_over_dt};
    let mut sim = Simulation::new(&common::load_case(case, overrides));
    for _ in 0..steps {
        sim.step().expect("step");
    }
    let params = sim.world.resource::<SimParams<V>>();
    let list = sim.world.resource::<NeighbourList>();
    let origin_m = sim.world.resource::<GridIndex>().grid.origin_m;
    let dt_s = sim.world.resource::<SimClock>().dt_s;
    let a = sim.arrays::<V>();
    let rho0_over_dt = kick_rho0_over_dt(params, dt_s);
    let host = host_pressure_gradients(a, list, params, rho0_over_dt);
    let q = gradient_query(a, list, params, origin_m, rho0_over_dt);
    let mut arrays = PairArrays::default();
    let mut packed = FluidResults::default();
    gradient::compute(ctx, &mut arrays, &q, &mut packed, None, None).expect("device gradient");
    let dev = spread::<V>(&packed, &a.kind, 0);
    // With the neighbour index split into blocks of at most 5,000 entries (as past one
    // binding): the same gradients, bit for bit, into a kept array that held NaN and one
    // word more (its earlier values are all overwritten, its length set).
    let mut split = FluidResults::default();
    split.set(&vec![f32::NAN; packed.words().len() + 1], packed.per());
    gradient::compute(ctx, &mut arrays, &q, &mut split, None, Some(5000))
        .expect("device gradient, split");
    let blocks = arrays.uploaded_blocks();
    assert!(blocks > 1, "{case}: {blocks} blocks");
    assert_eq!(
        split.words(),
        packed.words(),
        "{case}: split neighbour index"
    );
    // The gradient's `dim` words (not the kernel's fourth, padding word).
    assert_eq!(split.per(), V::DIM, "{case}: words per fluid particle");
    // Through a GPU backend whose latest neighbour build is this list: once a gradient has
    // asked for it, the device reads its resident copy (no upload), with the same result;
    // built in blocks of 5,000 too.
    let mut backend = isph::gpu::WgpuBackend::new(ctx.clone());
    for (round, cap) in [None, Some(5000), None].into_iter().enumerate() {
        backend.max_block_words = cap;
        let grid = &sim.world.resource::<GridIndex>();
        let wants: Vec<bool> = a.kind.iter().map(|k| k.is_fluid()).collect();
        let built = backend
            .neighbour_list(&isph::gpu::NeighbourQuery {
                positions: V::flatten(&a.position),
                dim: V::DIM,
                cell_of: &a.cell,
                wants: &wants,
                grid: &grid.grid,
                cell_range: &grid.cell_range,
                radius_m: params.kernel.support_m,
                records: None,
            })
            .expect("the search fits");
        if round == 0 {
            // A backend that no device stage has read from yet keeps no list.
            assert_eq!(built.device_tag, 0);
            assert_eq!(backend.device_bytes(), 0);
            backend
                .pressure_gradient(&q)
                .expect("computed")
                .expect("device gradient");
            continue;
        }
        assert_ne!(built.device_tag, 0);
        let q = gradient_query(a, &built, params, origin_m, rho0_over_dt);
        let mut expected = FluidResults::default();
        let read = gradient::compute(
            ctx,
            &mut PairArrays::default(),
            &q,
            &mut expected,
            None,
            None,
        )
        .expect("device gradient");
        assert!(!read);
        let expected = spread::<V>(&expected, &a.kind, 0);
        let resident = backend
            .pressure_gradient(&q)
            .expect("the GPU backend computes it")
            .expect("device gradient");
        assert!(backend.gradient_read_resident_list(), "{case}: uploaded");
        assert_eq!(resident, expected, "{case}: resident list, blocks {cap:?}");
        // A list that is not the backend's latest build is uploaded, not read stale.
        let mut other = built.clone();
        other.device_tag = 0;
        let q = gradient_query(a, &other, params, origin_m, rho0_over_dt);
        backend
            .pressure_gradient(&q)
            .expect("computed")
            .expect("device gradient");
        assert!(
            !backend.gradient_read_resident_list(),
            "{case}: read a list it does not hold"
        );
    }
    let scale = host.iter().fold(0.0f64, |m, g| m.max(g.norm()));
    assert!(scale > 0.0, "{case}: no pressure gradient to compare");
    let (mut worst, mut sum2, mut fluid, mut far) = (0.0f64, 0.0f64, 0usize, 0usize);
    for i in 0..a.len() {
        let d = V::from_slice(&dev[i * V::DIM..]);
        if !a.kind[i].is_fluid() {
            assert_eq!(
                d.norm(),
                0.0,
                "{case}: boundary particle {i} has a gradient"
            );
            continue;
        }
        fluid += 1;
        let e = (d - host[i]).norm() / scale;
        sum2 += e * e;
        // A splash particle whose renormalisation determinant lies within f32 rounding of
        // the threshold may take the other branch (the plain sum); those are counted.
        if e > 1e-3 {
            far += 1;
        } else {
            worst = worst.max(e);
        }
    }
    let rms = (sum2 / fluid as f64).sqrt();
    println!(
        "{case} {overrides:?}: {fluid} fluid particles, {blocks} blocks split, worst gradient \
         error {worst:.2e} of the largest gradient ({scale:.3e} Pa/m), rms {rms:.2e}, \
         {far} beyond 1e-3"
    );
    // Measured 2e-7 to 6e-7. With single f32 positions and pressures (no lo parts) the 2D
    // dam break's worst was 2.9e-6: the neighbour differences of ~60 Pa at ~3e3 Pa lose
    // 1e-5 of themselves, and more in deeper or finer tanks.
    assert!(
        worst < 2e-6,
        "{case}: device gradient differs by {worst:.2e}"
    );
    assert!(
        far * 1000 <= fluid,
        "{case}: {far} of {fluid} particles differ by > 1e-3"
    );
}

/// Scheduled runs on the GPU backend with the corrector's gradient, the viscosity and the
/// shifting on the device and on the host, side by side: the same steps, positions within
/// 1e-6 of a spacing and velocities within 1e-5 of the largest, every step (dam break 2D
/// and 3D, the periodic Taylor-Green box); `gpu.corrector`, `gpu.viscosity` and
/// `gpu.shifting` reach the systems. A third run also takes the free-surface detection's
/// kernel-sum density from the device (`gpu.free_surface`): the same free-surface counts,
/// positions within 1e-6 of a spacing and velocities within 1e-4 of the largest of the run
/// with it on the host. Its bound is wider because the density's f32 rounding (about 2e-7
/// of itself) enters the pressure through the density-invariance term, which divides it by
/// dt^2: a velocity of about alpha 2e-7 h / dt, against the 1e-2 m/s of the first steps.
#[test]
fn the_device_stages_step_like_the_host_stages() {
    if device().is_none() {
        return;
    }
    for (case, overrides, steps) in [
        ("dam_break_2d.ron", vec!["spacing_m=0.00584"], 12),
        ("dam_break_3d.ron", vec![], 4),
        ("taylor_green_2d.ron", vec!["spacing_m=0.04"], 4),
    ] {
        let sim_with = |place: &str, density: &str, assembly: &str| {
            let mut o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
            o.push("backend=Gpu".into());
            o.push(format!("gpu.corrector={place}"));
            o.push(format!("gpu.viscosity={place}"));
            o.push(format!("gpu.shifting={place}"));
            o.push(format!("gpu.free_surface={density}"));
            o.push(format!("gpu.ppe_assembly={assembly}"));
            let o: Vec<&str> = o.iter().map(|s| s.as_str()).collect();
            Simulation::new(&common::load_case(case, &o))
        };
        let mut host = sim_with("Host", "Host", "Host");
        let mut dev = sim_with("Device", "Host", "Host");
        let mut dens = sim_with("Device", "Device", "Host");
        let mut all = sim_with("Device", "Device", "Device");
        let spacing = if case.contains("3d") {
            host.world.resource::<SimParams<DVec3>>().spacing_m
        } else {
            host.world.resource::<SimParams<DVec2>>().spacing_m
        };
        let flat = |sim: &Simulation| -> (Vec<f64>, Vec<f64>) {
            if case.contains("3d") {
                let a = sim.arrays::<DVec3>();
                (
                    DVec3::flatten(&a.position).to_vec(),
                    DVec3::flatten(&a.velocity).to_vec(),
                )
            } else {
                let a = sim.arrays::<DVec2>();
                (
                    DVec2::flatten(&a.position).to_vec(),
                    DVec2::flatten(&a.velocity).to_vec(),
                )
            }
        };
        // (positions in spacings, velocities in the largest) of run `b` against run `a`.
        let differ = |a: &Simulation, b: &Simulation, step: u64| -> (f64, f64) {
            let (sa, sb) = (
                a.world.resource::<SolverStats>(),
                b.world.resource::<SolverStats>(),
            );
            assert!(
                sb.last_iterations.abs_diff(sa.last_iterations) <= 4,
                "{case} step {step}: {} iterations against {}",
                sb.last_iterations,
                sa.last_iterations
            );
            let ((xa, ua), (xb, ub)) = (flat(a), flat(b));
            assert_eq!(xa.len(), xb.len(), "{case}: particle counts");
            let max_diff = |p: &[f64], q: &[f64]| {
                p.iter()
                    .zip(q)
                    .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()))
            };
            let u_scale = ua.iter().fold(0.0f64, |m, u| m.max(u.abs()));
            (max_diff(&xa, &xb) / spacing, max_diff(&ua, &ub) / u_scale)
        };
        let (mut worst_x, mut worst_u) = (0.0f64, 0.0f64);
        let (mut density_x, mut density_u) = (0.0f64, 0.0f64);
        let (mut assembly_x, mut assembly_u) = (0.0f64, 0.0f64);
        for step in 1..=steps {
            host.step().expect("step");
            dev.step().expect("step");
            dens.step().expect("step");
            all.step().expect("step");
            // Every step's scheduled stages read the device copy of the step's neighbour
            // list, the first's too (the case's device stages said so at set-up).
            let wgpu_of = |sim: &Simulation| {
                let backend = sim.world.resource::<isph::gpu::Backend>();
                let wgpu = backend.0.as_any().downcast_ref::<isph::gpu::WgpuBackend>();
                let wgpu = wgpu.expect("a GPU backend");
                (
                    wgpu.gradient_read_resident_list(),
                    wgpu.viscosity_read_resident_list(),
                    wgpu.shifting_read_resident_list(),
                    wgpu.density_read_resident_list(),
                    wgpu.ppe_read_resident_list(),
                )
            };
            let r = true;
            assert_eq!(
                wgpu_of(&dev),
                (r, r, r, false, false),
                "{case} step {step}: where the gradient's, the viscosity's, the shifting's, \
                 the kernel sum's and the PPE terms' neighbour lists came from"
            );
            assert_eq!(wgpu_of(&dens), (r, r, r, r, false));
            assert_eq!(wgpu_of(&all), (r, r, r, r, r));
            let surface = |sim: &Simulation| {
                sim.world
                    .resource::<StepDiagnostics>()
                    .free_surface_particles
            };
            assert_eq!(
                surface(&dens),
                surface(&dev),
                "{case} step {step}: free-surface particles"
            );
            let (x, u) = differ(&host, &dev, step);
            (worst_x, worst_u) = (worst_x.max(x), worst_u.max(u));
            assert_eq!(surface(&all), surface(&dens));
            let (x, u) = differ(&dev, &dens, step);
            (density_x, density_u) = (density_x.max(x), density_u.max(u));
            let (x, u) = differ(&dens, &all, step);
            (assembly_x, assembly_u) = (assembly_x.max(x), assembly_u.max(u));
        }
        println!(
            "{case}: {steps} steps, positions within {worst_x:.2e} of a spacing, velocities \
             within {worst_u:.2e} of the largest; with the device's kernel sum, within \
             {density_x:.2e} and {density_u:.2e} of that; with the PPE's pair terms too, \
             within {assembly_x:.2e} and {assembly_u:.2e} of that"
        );
        // The f32 gradient differs from the f64 one somewhere: identical runs would mean
        // both corrected on the host (the runs are deterministic); and so for the density.
        assert!(
            worst_u > 0.0,
            "{case}: gpu.corrector=Device ran on the host"
        );
        assert!(
            density_u > 0.0,
            "{case}: gpu.free_surface=Device ran on the host"
        );
        assert!(
            worst_x < 1e-6,
            "{case}: positions differ by {worst_x:.2e} spacings"
        );
        assert!(worst_u < 1e-5, "{case}: velocities differ by {worst_u:.2e}");
        assert!(
            density_x < 1e-6,
            "{case}: with the device's kernel sum, positions differ by {density_x:.2e} spacings"
        );
        assert!(
            density_u < 1e-4,
            "{case}: with the device's kernel sum, velocities differ by {density_u:.2e}"
        );
        assert!(
            assembly_u > 0.0,
            "{case}: gpu.ppe_assembly=Device ran on the host"
        );
        assert!(
            assembly_x < 1e-6,
            "{case}: with the PPE's pair terms, positions differ by {assembly_x:.2e} spacings"
        );
        assert!(
            assembly_u < 1e-4,
            "{case}: with the PPE's pair terms, velocities differ by {assembly_u:.2e}"
        );
    }
}

/// The kernel-sum density of the free-surface detection on the device (kernel
/// `kernel_density`: the pair sum in f32 from split positions; the host adds W(0) and forms
/// rho in f64) against the host's f64 sum on the states of the 2D and 3D dam breaks and the
/// periodic Taylor-Green box; and the free-surface flags that the threshold gives from each.
#[test]
fn the_device_kernel_density_matches_the_host() {
    let Some(ctx) = device() else { return };
    density_case::<DVec2>(&ctx, "dam_break_2d.ron", 30);
    density_case::<DVec3>(&ctx, "dam_break_3d.ron", 5);
    density_case::<DVec2>(&ctx, "taylor_green_2d.ron", 3);
}

fn density_case<V: Vector>(ctx: &Arc<GpuContext>, case: &str, steps: u64) {
    use isph::systems::free_surface::backend_kernel_sums;
    let mut sim = Simulation::new(&common::load_case(case, &[]));
    for _ in 0..steps {
        sim.step().expect("step");
    }
    let params = sim.world.resource::<SimParams<V>>();
    let list = sim.world.resource::<NeighbourList>();
    let origin_m = sim.world.resource::<GridIndex>().grid.origin_m;
    let a = sim.arrays::<V>();
    let cpu = Backend(Box::new(CpuBackend));
    let mut sums = Vec::new();
    assert!(backend_kernel_sums(&cpu, a, list, params, origin_m, &mut sums).is_none());
    let dev = Backend(Box::new(isph::gpu::WgpuBackend::new(ctx.clone())));
    // A kept array from an earlier step is written whole: every value, the walls' zeros too.
    sums = vec![f64::NAN; a.len() + 7];
    backend_kernel_sums(&dev, a, list, params, origin_m, &mut sums)
        .expect("the GPU backend computes it")
        .expect("device kernel sums");
    assert_eq!(sums.len(), a.len(), "{case}: one sum per particle");
    let (kernel, w0) = (params.kernel, params.kernel.w(0.0));
    let mass_term = params.rest_density_kg_m3 * params.particle_volume_m;
    let threshold = params.free_surface_threshold * params.lattice_density_kg_m3;
    let (mut worst, mut flips, mut fluid) = (0.0f64, 0usize, 0usize);
    let mut nearest = f64::INFINITY;
    for i in 0..a.len() {
        if !a.kind[i].is_fluid() {
            assert_eq!(sums[i], 0.0, "{case}: boundary particle {i}");
            continue;
        }
        fluid += 1;
        let mut host = w0;
        for &j in list.of(i) {
            host += kernel.w(params
                .separation(a.position[i], a.position[j as usize])
                .norm());
        }
        let (rho_host, rho_dev) = (mass_term * host, mass_term * (w0 + w0 * sums[i]));
        worst = worst.max((rho_dev - rho_host).abs() / rho_host);
        flips += ((rho_host < threshold) != (rho_dev < threshold)) as usize;
        nearest = nearest.min((rho_host - threshold).abs() / threshold);
    }
    println!(
        "{case}: {fluid} fluid particles, worst density error {worst:.2e} of itself, {flips} \
         free-surface flags differ (the nearest density is {nearest:.2e} of the threshold \
         from it)"
    );
    assert!(
        worst < 2e-6,
        "{case}: device density differs by {worst:.2e}"
    );
    // A flag can only differ where the density is within the error of the threshold.
    assert!(
        flips == 0 || nearest < 2e-6,
        "{case}: {flips} flags differ, none near the threshold"
    );
}

/// The PPE assembled from the device's pair terms (kernels `ppe_coefficients` and
/// `ppe_source`; the host sums each diagonal and forms the right-hand side in f64) against
/// the host's f64 assembly of the same state: the dam break in 2D and 3D (walls and a free
/// surface), with the renormalised divergence, the closed periodic Taylor-Green box, and
/// the closed periodic Poiseuille channel (walls on both sides) under KickDriftKick.
/// The same rows and columns; each entry within f32's rounding of its row's diagonal; every
/// row's sum the host's (zero inside the fluid, or the closed box's shift) to f64's
/// rounding, so the f32 entries add no mass term; the right-hand side within f32's
/// rounding of its largest entry.
#[test]
fn the_device_ppe_assembly_matches_the_host() {
    let Some(ctx) = device() else { return };
    assembly_case::<DVec2>(&ctx, "dam_break_2d.ron", &[], 30);
    assembly_case::<DVec2>(
        &ctx,
        "dam_break_2d.ron",
        &["ppe.divergence=Renormalised"],
        30,
    );
    assembly_case::<DVec3>(&ctx, "dam_break_3d.ron", &[], 5);
    assembly_case::<DVec2>(&ctx, "taylor_green_2d.ron", &[], 3);
    // KickDriftKick's half kick scales the source and the walls' ghost pressures.
    let kdk = ["time.integrator=KickDriftKick"];
    assembly_case::<DVec2>(&ctx, "poiseuille_2d.ron", &kdk, 20);
}

fn assembly_case<V: Vector>(ctx: &Arc<GpuContext>, case: &str, overrides: &[&str], steps: u64) {
    use bevy_ecs::system::RunSystemOnce;
    use isph::systems::ppe_assembly::assemble_ppe;
    let mut sim = Simulation::new(&common::load_case(case, overrides));
    for _ in 0..steps {
        sim.step().expect("step");
    }
    // The CPU backend assembles on the host whatever gpu.ppe_assembly says.
    assert_eq!(
        sim.world.resource::<GpuOptions>().ppe_assembly,
        StagePlace::Device
    );
    sim.world
        .run_system_once(assemble_ppe::<V>)
        .expect("host assembly");
    let host = sim.world.resource::<PpeSystem>().clone();
    let dev_backend = isph::gpu::WgpuBackend::new(ctx.clone());
    sim.world
        .insert_resource(isph::gpu::Backend(Box::new(dev_backend)));
    sim.world
        .run_system_once(assemble_ppe::<V>)
        .expect("device assembly");
    assert!(
        sim.world.resource::<RunFault>().0.is_none(),
        "{case}: a fault"
    );
    let dev = sim.world.resource::<PpeSystem>();
    let (hm, dm) = (&host.matrix, &dev.matrix);
    assert_eq!(dm.row_start, hm.row_start, "{case}: row starts");
    assert_eq!(dm.col, hm.col, "{case}: columns");
    assert_eq!(dev.closed_domain, host.closed_domain);
    let (mut worst_entry, mut worst_interior_sum, mut worst_sum) = (0.0f64, 0.0f64, 0.0f64);
    let (mut interior, mut changed) = (0usize, 0usize);
    for r in 0..hm.rows {
        let ks = hm.row_start[r]..hm.row_start[r + 1];
        let diag = ks
            .clone()
            .find(|&k| hm.col[k] as usize == r)
            .map(|k| hm.val[k])
            .expect("a diagonal");
        for k in ks.clone() {
            worst_entry = worst_entry.max((dm.val[k] - hm.val[k]).abs() / diag);
            changed += (dm.val[k] != hm.val[k]) as usize;
        }
        let (hs, ds): (f64, f64) = (hm.val[ks.clone()].iter().sum(), dm.val[ks].iter().sum());
        // Inside the fluid (no free-surface neighbour) the host's row sums to zero, or to
        // the closed box's shift, up to f64's rounding of its terms.
        if (hs - host.diagonal_shift).abs() < 1e-12 * diag {
            interior += 1;
            worst_interior_sum = worst_interior_sum.max((ds - hs).abs() / diag);
        } else {
            worst_sum = worst_sum.max((ds - hs).abs() / diag);
        }
    }
    // Differences that cancel to roundoff (the channel's pressure is 1e-12 Pa) are judged
    // by what they do: a pressure difference dp kicks a particle by about dt dp / (rho0 h),
    // and a source difference db is a velocity difference of db dt h / rho0 across a
    // spacing; both against the largest speed of u*.
    let (dt, spacing, rho0, u_max) = {
        let params = sim.world.resource::<SimParams<V>>();
        let a = sim.arrays::<V>();
        let u_max = a.velocity_star.iter().fold(0.0f64, |m, u| m.max(u.norm()));
        let dt = sim.world.resource::<SimClock>().dt_s;
        (dt, params.spacing_m, params.rest_density_kg_m3, u_max)
    };
    let kick = |x: f64| x * dt / (rho0 * spacing * u_max);
    let b_scale = host.rhs.iter().fold(0.0f64, |m, b| m.max(b.abs()));
    let max_db = dev
        .rhs
        .iter()
        .zip(&host.rhs)
        .fold(0.0f64, |m, (d, h)| m.max((d - h).abs()));
    let (worst_b, b_kick) = (max_db / b_scale, kick(max_db * spacing * spacing));
    // What the differences do to the pressure: both systems solved to 1e-10.
    let solve = |a: &CsrMatrix, b: &[f64]| {
        let params = SolveParams {
            tol: 1e-10,
            max_iter: 20_000,
            record_history: false,
        };
        let mut cg = ConjugateGradient::new(params, JacobiPreconditioner::default());
        let mut x = vec![0.0; a.rows];
        cg.solve(a, b, &mut x, &CpuBackend).expect("CG");
        x
    };
    let (p_host, p_dev) = (solve(hm, &host.rhs), solve(dm, &dev.rhs));
    let p_scale = p_host.iter().fold(0.0f64, |m, p| m.max(p.abs()));
    let max_dp = p_dev
        .iter()
        .zip(&p_host)
        .fold(0.0f64, |m, (d, h)| m.max((d - h).abs()));
    let (worst_p, p_kick) = (max_dp / p_scale, kick(max_dp));
    println!(
        "{case} {overrides:?}: {} rows ({interior} inside the fluid), entries within \
         {worst_entry:.2e} of the diagonal ({changed} of {} differ); row sums within \
         {worst_interior_sum:.2e} of the diagonal inside, {worst_sum:.2e} at the surface; \
         right-hand side within {worst_b:.2e} of its largest ({b_kick:.2e} of the largest \
         speed as a velocity difference); pressures within {worst_p:.2e} of the largest \
         (a kick of {p_kick:.2e} of the largest speed)",
        hm.rows,
        hm.val.len()
    );
    assert!(
        changed > 0,
        "{case}: the device's entries are the host's: it did not run"
    );
    assert!(
        interior > hm.rows / 4,
        "{case}: {interior} rows inside the fluid"
    );
    assert!(
        worst_entry < 2e-6,
        "{case}: entries differ by {worst_entry:.2e}"
    );
    assert!(
        worst_interior_sum < 1e-12,
        "{case}: a row inside the fluid sums to {worst_interior_sum:.2e} of its diagonal"
    );
    assert!(
        worst_sum < 2e-6,
        "{case}: surface row sums differ by {worst_sum:.2e}"
    );
    // The divergence of a nearly divergence-free u* is a sum of terms that cancel: the
    // right-hand side keeps f32's 1e-7 of the terms, not of itself.
    assert!(
        b_kick < 1e-6,
        "{case}: right-hand sides differ by {b_kick:.2e} of the largest speed"
    );
    assert!(
        p_kick < 1e-6,
        "{case}: pressures differ by a kick of {p_kick:.2e} of the largest speed"
    );
}

/// The laminar viscosity on the device (kernel `viscosity`, f32 from split positions and
/// velocities) against the host's f64 (`host_viscous_accelerations`, what the CPU backend's
/// forces use): the dam break in 2D and 3D (wall particles with their own velocity), the
/// periodic Taylor-Green box (the minimum image), and Poiseuille's channel with the
/// extrapolated no-slip and the normalised Laplacian.
#[test]
fn the_device_viscosity_matches_the_host() {
    let Some(ctx) = device() else { return };
    viscosity_case::<DVec2>(&ctx, "dam_break_2d.ron", &[], 30);
    viscosity_case::<DVec3>(&ctx, "dam_break_3d.ron", &[], 5);
    viscosity_case::<DVec2>(&ctx, "taylor_green_2d.ron", &[], 3);
    let walls = ["no_slip=Extrapolated", "viscous_laplacian=Normalised"];
    viscosity_case::<DVec2>(&ctx, "poiseuille_2d.ron", &walls, 20);
}

fn viscosity_case<V: Vector>(ctx: &Arc<GpuContext>, case: &str, overrides: &[&str], steps: u64) {
    use isph::systems::forces::morris1997_viscosity::{
        backend_viscous_accelerations, host_viscous_accelerations, DeviceViscosity,
    };
    let mut sim = Simulation::new(&common::load_case(case, overrides));
    for _ in 0..steps {
        sim.step().expect("step");
    }
    let params = sim.world.resource::<SimParams<V>>();
    let list = sim.world.resource::<NeighbourList>();
    let origin_m = sim.world.resource::<GridIndex>().grid.origin_m;
    let a = sim.arrays::<V>();
    let host = host_viscous_accelerations(a, list, params);
    let mut backend = isph::gpu::WgpuBackend::new(ctx.clone());
    let mut out = DeviceViscosity::default();
    let cpu = Backend(Box::new(CpuBackend));
    let dev = backend_viscous_accelerations(&cpu, a, list, params, origin_m, &mut out);
    assert!(dev.is_none(), "the CPU backend leaves it to the host");
    let dev = {
        let b = Backend(Box::new(isph::gpu::WgpuBackend::new(ctx.clone())));
        backend_viscous_accelerations(&b, a, list, params, origin_m, &mut out)
            .expect("the GPU backend computes it")
            .expect("device viscosity");
        std::mem::take(&mut out.acceleration)
    };
    // The list split into blocks of at most 5,000 entries: the same, bit for bit, into a
    // kept array of an earlier step's values (NaN here, and one word more: every value
    // must be written, the length set).
    backend.max_block_words = Some(5000);
    out.acceleration
        .set(&vec![f32::NAN; dev.words().len() + 1], dev.per());
    let split = {
        let b = Backend(Box::new(backend));
        backend_viscous_accelerations(&b, a, list, params, origin_m, &mut out)
            .expect("computed")
            .expect("device viscosity");
        out.acceleration
    };
    assert_eq!(split.words(), dev.words(), "{case}: split neighbour index");
    let dev = spread::<V>(&dev, &a.kind, 0);
    let scale = host.iter().fold(0.0f64, |m, g| m.max(g.norm()));
    assert!(scale > 0.0, "{case}: no viscous acceleration to compare");
    let (mut worst, mut sum2, mut fluid) = (0.0f64, 0.0f64, 0usize);
    for i in 0..a.len() {
        let d = V::from_slice(&dev[i * V::DIM..]);
        if !a.kind[i].is_fluid() {
            assert_eq!(d.norm(), 0.0, "{case}: boundary particle {i} accelerates");
            continue;
        }
        fluid += 1;
        let e = (d - host[i]).norm() / scale;
        sum2 += e * e;
        worst = worst.max(e);
    }
    let rms = (sum2 / fluid as f64).sqrt();
    println!(
        "{case} {overrides:?}: {fluid} fluid particles, worst viscous acceleration error \
         {worst:.2e} of the largest ({scale:.3e} m/s^2), rms {rms:.2e}"
    );
    // Measured 1.6e-7 to 5.4e-7, and 9.3e-6 on the Taylor-Green box: there the Laplacian of
    // the smooth flow on a near-regular lattice is a small remainder of the first-order
    // terms it sums (worst where u = 0 and grad u is largest), and f32 keeps 1e-7 of those.
    assert!(
        worst < 2e-5,
        "{case}: device viscosity differs by {worst:.2e}"
    );
}

/// Particle shifting on the device (kernel `shifting`) against the host's f64
/// (`host_shifts`, what the CPU backend uses): the plain shifting of the 2D dam break (the
/// surface's tangential projection) and with the tensile term that the case carries (the
/// walls' impermeability), the same two in 3D, and the Taylor-Green box's shifting with the
/// velocity correction (periodic).
#[test]
fn the_device_shifting_matches_the_host() {
    let Some(ctx) = device() else { return };
    let plain = ["shifting=Some(Lind(coefficient: 2.0))"];
    shifting_case::<DVec2>(&ctx, "dam_break_2d.ron", &plain, 30);
    shifting_case::<DVec2>(&ctx, "dam_break_2d.ron", &[], 30);
    shifting_case::<DVec3>(&ctx, "dam_break_3d.ron", &plain, 5);
    shifting_case::<DVec3>(&ctx, "dam_break_3d.ron", &[], 5);
    shifting_case::<DVec2>(&ctx, "taylor_green_2d.ron", &[], 3);
}

fn shifting_case<V: Vector>(ctx: &Arc<GpuContext>, case: &str, overrides: &[&str], steps: u64) {
    use isph::systems::lind2012_shifting::{
        backend_shifts, host_shifts, DeviceShifts, ShiftSettings,
    };
    let mut sim = Simulation::new(&common::load_case(case, overrides));
    for _ in 0..steps {
        sim.step().expect("step");
    }
    let params = sim.world.resource::<SimParams<V>>();
    let list = sim.world.resource::<NeighbourList>();
    let origin_m = sim.world.resource::<GridIndex>().grid.origin_m;
    let dt_s = sim.world.resource::<SimClock>().dt_s;
    let a = sim.arrays::<V>();
    let st = ShiftSettings::of(a, params, dt_s).expect("the case shifts");
    let (shifts, corrected) = host_shifts(a, list, params, &st);
    let cpu = Backend(Box::new(CpuBackend));
    let mut out = DeviceShifts::default();
    assert!(backend_shifts(&cpu, a, list, params, &st, origin_m, &mut out).is_none());
    let mut run = |cap: Option<usize>| {
        let mut b = isph::gpu::WgpuBackend::new(ctx.clone());
        b.max_block_words = cap;
        backend_shifts(
            &Backend(Box::new(b)),
            a,
            list,
            params,
            &st,
            origin_m,
            &mut out,
        )
        .expect("the GPU backend computes it")
        .expect("device shifting");
        // The next call's kept array holds NaN, and three words more: each call must
        // write every value and set the length.
        let taken = std::mem::take(&mut out.shifts);
        out.shifts
            .set(&vec![f32::NAN; taken.words().len() + 3], taken.per());
        // The shift's `dim` words, and the correction's only where the case corrects the
        // velocity (no padding word, no record of zeros).
        let records = 1 + st.correct_velocity as usize;
        assert_eq!(
            taken.per(),
            records * V::DIM,
            "{case}: words per fluid particle"
        );
        let du = if st.correct_velocity {
            spread::<V>(
                &taken,
                &a.kind,
                isph::gpu::shift_correction_words(V::DIM).start,
            )
        } else {
            vec![0.0; a.len() * V::DIM]
        };
        (spread::<V>(&taken, &a.kind, 0), du)
    };
    let (dr, du) = run(None);
    // The list split into blocks of at most 5,000 entries: the same, bit for bit.
    assert_eq!(
        run(Some(5000)),
        (dr.clone(), du.clone()),
        "{case}: split list"
    );
    let host_du: Vec<V> = match &corrected {
        Some(v) => v.iter().zip(&a.velocity).map(|(c, u)| *c - *u).collect(),
        None => vec![V::zero(); a.len()],
    };
    let largest = |v: &[V]| v.iter().fold(0.0f64, |m, x| m.max(x.norm()));
    let (dr_scale, du_scale) = (largest(&shifts), largest(&host_du));
    assert!(dr_scale > 0.0, "{case}: nothing shifted");
    // The shifts are sums of first-order terms that nearly cancel in the bulk (grad C of a
    // near-regular lattice), so f32 keeps them to a few 1e-7 of those terms: measured
    // against the spacing and the largest speed, the scales they move positions and
    // velocities on.
    let speed = a.velocity.iter().fold(0.0f64, |m, u| m.max(u.norm()));
    let (mut worst_dr, mut worst_du, mut moved) = (0.0f64, 0.0f64, 0usize);
    let mut worst_dr_rel = 0.0f64;
    for i in 0..a.len() {
        let (d, u) = (
            V::from_slice(&dr[i * V::DIM..]),
            V::from_slice(&du[i * V::DIM..]),
        );
        if !a.kind[i].is_fluid() {
            assert_eq!(
                (d.norm(), u.norm()),
                (0.0, 0.0),
                "{case}: boundary particle {i}"
            );
            continue;
        }
        moved += (shifts[i] != V::zero()) as usize;
        worst_dr = worst_dr.max((d - shifts[i]).norm() / params.spacing_m);
        worst_dr_rel = worst_dr_rel.max((d - shifts[i]).norm() / dr_scale);
        worst_du = worst_du.max((u - host_du[i]).norm() / speed);
    }
    println!(
        "{case} {overrides:?}: {moved} particles shifted (largest {dr_scale:.3e} m), worst shift \
         error {worst_dr:.2e} of a spacing ({worst_dr_rel:.2e} of the largest shift), velocity \
         correction {worst_du:.2e} of the largest speed (largest correction {du_scale:.3e} m/s)"
    );
    // Measured 3e-9 to 1.6e-8 of a spacing on the dam breaks, 1.2e-7 on the Taylor-Green
    // box (its near-perfect lattice and 40 times larger coefficient D: dt 2e-3 s, A = 4).
    assert!(
        worst_dr < 1e-6,
        "{case}: device shifts differ by {worst_dr:.2e} spacings"
    );
    assert!(
        worst_du < 1e-7,
        "{case}: velocity corrections differ by {worst_du:.2e}"
    );
    assert_eq!(
        corrected.is_some(),
        du_scale > 0.0,
        "{case}: velocity correction"
    );
}

/// Appends an entry to the neighbour list's starts: the host stages still read each
/// particle's list, the device stages refuse a list that is not of the particles'.
fn break_the_list_at_step_2(mut list: ResMut<NeighbourList>, clock: Res<SimClock>) {
    if clock.step + 1 == 2 {
        let last = *list.start.last().expect("a list");
        list.start.push(last);
    }
}

/// A device stage that fails (given a neighbour list that is not of the particles', as a
/// faulty user system could leave it) stops the run with a fault that names the step, the
/// stage and the device's error, not a panic; the components keep the last good step, and
/// the simulation stays stopped. The first device stage after the force systems fails:
/// the free-surface detection's kernel sum; with it on the host, the PPE assembly's pair
/// terms; with both on the host, the corrector's gradient.
#[test]
fn a_failing_device_stage_stops_the_run_naming_the_stage() {
    if device().is_none() {
        return;
    }
    for (density, assembly, stage, what) in [
        ("Device", "Device", "free surface", "kernel-sum density"),
        ("Host", "Device", "PPE assembly", "PPE pair coefficients"),
        ("Host", "Host", "corrector", "pressure gradient"),
    ] {
        let free_surface = format!("gpu.free_surface={density}");
        let ppe_assembly = format!("gpu.ppe_assembly={assembly}");
        let case = common::load_case(
            "dam_break_2d.ron",
            &[
                "backend=Gpu",
                "spacing_m=0.00584",
                &free_surface,
                &ppe_assembly,
            ],
        );
        let mut sim = Simulation::new(&case);
        // A force system: after the viscosity, before the free surface and the corrector.
        sim.add_force_system(break_the_list_at_step_2);
        sim.step().expect("a good step");
        let fluid_positions = |sim: &mut Simulation| -> Vec<DVec2> {
            let mut q = sim.world.query::<(&ParticleKind, &Position<DVec2>)>();
            q.iter(&sim.world)
                .filter(|(k, _)| k.is_fluid())
                .map(|(_, p)| p.0)
                .collect()
        };
        let before = fluid_positions(&mut sim);
        let fault = sim.step().expect_err("the device stage refuses the list");
        assert_eq!(fault.step, 2);
        assert_eq!(fault.stage, stage);
        assert!(
            fault.message.contains(what) && fault.message.contains("neighbour list"),
            "{}",
            fault.message
        );
        assert_eq!(fluid_positions(&mut sim), before);
        assert_eq!(sim.steps(), 1);
        assert!(sim.step().is_err(), "a faulted simulation stays stopped");
    }
}

/// A device too small for the neighbour search's arrays (a context of its own, its binding
/// limit lowered to 16 KiB, as a large case meets a real device's memory) stops the run at
/// its first step with a fault that names the stage, the array and the limit, not a panic.
/// The particles keep their starting state (the last good output), and the simulation stays
/// stopped.
#[test]
fn a_device_too_small_for_the_neighbour_search_stops_the_run() {
    use isph::gpu::WgpuBackend;
    if device().is_none() {
        return;
    }
    let mut ctx = GpuContext::open().expect("a context of its own");
    ctx.limits.max_storage_buffer_binding_size = 16 << 10;
    let backend = Backend(Box::new(WgpuBackend::new(Arc::new(ctx))));
    let case = common::load_case("dam_break_2d.ron", &["backend=Gpu"]);
    let mut sim = Simulation::with_backend(&case, backend);
    let positions = |sim: &mut Simulation| -> Vec<DVec2> {
        let mut q = sim.world.query::<&Position<DVec2>>();
        q.iter(&sim.world).map(|p| p.0).collect()
    };
    let before = positions(&mut sim);
    assert!(
        4 * before.len() > 16 << 10,
        "{} particles fit the binding",
        before.len()
    );
    let fault = sim.step().expect_err("the search does not fit");
    assert_eq!((fault.step, fault.stage), (1, "neighbour search"));
    // The case's stages read the list on the device, so the search sends the records they
    // read and no coordinates of its own: the first array refused is the particles' cells.
    assert!(
        fault
            .message
            .contains("neighbour search's cell of each particle")
            && fault
                .message
                .contains(&format!("{} bytes", 4 * before.len()))
            && fault.message.contains("limit of 16384 bytes"),
        "{}",
        fault.message
    );
    assert_eq!(positions(&mut sim), before);
    assert_eq!(sim.steps(), 0);
    assert!(sim.step().is_err(), "a faulted simulation stays stopped");
}

/// A value printed after `key` in a report line (`... key 1234 ...`).
fn field(line: &str, key: &str) -> f64 {
    let rest = line
        .split_once(key)
        .unwrap_or_else(|| panic!("`{key}` in `{line}`"))
        .1;
    rest.split_whitespace()
        .next()
        .and_then(|v| v.trim_end_matches(['|', ',', ')']).parse().ok())
        .unwrap_or_else(|| panic!("a number after `{key}` in `{line}`"))
}

/// `gpu_bench`, the report a machine with a real GPU runs once (scripts/device_check.sh),
/// at a small count and at "max" on lavapipe: each row's memory figures, "max" sized from
/// the row before it by the rule its doc states (90 % of the device memory, 80 % of the
/// host's, over that row's bytes per particle), the operator comparison after the first
/// row and not at "max", and a zero exit.
#[test]
fn the_gpu_benchmark_sizes_max_from_the_row_before_it() {
    if device().is_none() {
        return;
    }
    let device_gb = 0.05;
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gpu_bench"))
        .args(["--particles", "1.2e4,max", "--steps", "1", "--warmup", "1"])
        .args(["--backends", "gpu", "--solvers", "mgcg"])
        .args(["--device-memory-gb", &device_gb.to_string()])
        .output()
        .expect("gpu_bench runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(out.status.code(), Some(0), "{text}");
    assert!(!text.contains("panicked"), "{text}");
    let lines: Vec<&str> = text.lines().collect();
    let rows: Vec<usize> = (0..lines.len())
        .filter(|&i| lines[i].starts_with("gpu mgcg"))
        .collect();
    assert_eq!(rows.len(), 2, "one row per count:\n{text}");
    let first = lines[rows[0]];
    let device_b = field(first, "device B/particle");
    let resources_b = field(first, "host B/particle");
    let rss_b = field(first, "peak RSS B/particle");
    let heap_b = field(first, "peak host heap B/particle");
    // The heap holds the resources the simulation counts, and more (the step's buffers).
    assert!(
        heap_b >= resources_b,
        "heap {heap_b} against {resources_b}:\n{first}"
    );
    assert!(device_b > 0.0 && rss_b > 0.0, "{first}");
    assert!(
        first.contains("set-up") && first.contains("warm-up"),
        "{first}"
    );
    // The operator comparison follows the first row, on its own step, and not the max row.
    let between = &lines[rows[0]..rows[1]];
    assert!(
        between
            .iter()
            .any(|l| l.contains("PPE operator on the device")),
        "{text}"
    );
    assert!(
        lines[rows[1]..]
            .iter()
            .any(|l| l.contains("operator comparison: not at max")),
        "{text}"
    );
    // "max": the smaller of the two memories' counts, from the first row's figures.
    let max_line = *between
        .iter()
        .find(|l| l.starts_with("max:"))
        .unwrap_or_else(|| panic!("a max line:\n{text}"));
    let n = field(max_line, "max:");
    let host_gb = field(max_line, "host");
    let by_device = 0.9 * device_gb * 1e9 / device_b;
    let by_host = 0.8 * host_gb * 1e9 / rss_b.max(heap_b).max(resources_b);
    let expected = by_device.min(by_host);
    // The printed figures are rounded (whole bytes, four digits of the count).
    assert!(
        (n / expected - 1.0).abs() < 2e-3,
        "max {n:.4e} against {expected:.4e} (device {by_device:.4e}, host {by_host:.4e}):\n{max_line}"
    );
    // The max row runs about that many fluid particles (the lattice rounds the spacing).
    let fluid = field(lines[rows[1]], "fluid");
    assert!(
        (fluid / n - 1.0).abs() < 0.15,
        "max row {fluid} fluid particles against {n:.4e}"
    );
}
