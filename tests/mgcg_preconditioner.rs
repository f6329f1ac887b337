//! The background-cell multigrid preconditioner is symmetric positive definite on random
//! vectors (2D and 3D), and MGCG reaches the CG solution of dam-break PPE systems in far
//! fewer iterations.

mod common;
use isph::prelude::*;
use isph::sim_core::case::{CellOperator, MgCycle, MgShape};
use isph::systems::ppe_assembly::NOT_UNKNOWN;
use isph::systems::pressure_solve::{cell_geometry, GEOMETRY_CHUNK};
use isph::systems::solver::{
    CellGeometry, ConjugateGradient, IdentityPreconditioner, MultigridPreconditioner,
};

struct Frozen {
    a: CsrMatrix,
    b: Vec<f64>,
    cells: CellGeometry,
}

const VARIANTS: [(CellOperator, MgCycle, MgShape); 5] = [
    (CellOperator::Galerkin, MgCycle::Additive, MgShape::W),
    (CellOperator::Galerkin, MgCycle::Additive, MgShape::V),
    (CellOperator::Galerkin, MgCycle::Multiplicative, MgShape::W),
    (CellOperator::Rediscretised, MgCycle::Additive, MgShape::V),
    (
        CellOperator::Rediscretised,
        MgCycle::Multiplicative,
        MgShape::V,
    ),
];

fn frozen<V: Vector>(case: &str, steps: usize) -> Frozen {
    frozen_with::<V>(case, &[], steps)
}

/// The PPE system of `case` (with `overrides`) after `steps` steps.
fn frozen_with<V: Vector>(case: &str, overrides: &[&str], steps: usize) -> Frozen {
    let mut sim = Simulation::new(&common::load_case(case, overrides));
    for _ in 0..steps {
        sim.step().expect("step");
    }
    let ppe = sim.world.resource::<PpeSystem>();
    let arrays = sim.arrays::<V>();
    let grid = &sim.world.resource::<GridIndex>().grid;
    let cells = cell_geometry(arrays, ppe, grid);
    Frozen {
        a: ppe.matrix.clone(),
        b: ppe.rhs.clone(),
        cells,
    }
}

/// Relative tolerance 1e-8, the cases' default.
fn params() -> SolveParams {
    SolveParams {
        tol: 1e-8,
        max_iter: 5000,
        record_history: false,
    }
}

fn random_vector(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
        .collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn check_spd(f: &Frozen, levels: usize, (op, cycle, shape): (CellOperator, MgCycle, MgShape)) {
    let mut mg = MultigridPreconditioner::new(levels, 2, 2)
        .with_operator(op)
        .with_cycle(cycle)
        .with_shape(shape);
    mg.set_geometry(f.cells.clone());
    mg.setup(&f.a);
    assert!(mg.built_levels() >= 1);
    let n = f.a.rows;
    for seed in 0..4u64 {
        let x = random_vector(n, 2 * seed + 1);
        let y = random_vector(n, 2 * seed + 2);
        let (mut mx, mut my) = (vec![0.0; n], vec![0.0; n]);
        mg.apply(&f.a, &x, &mut mx, &CpuBackend);
        mg.apply(&f.a, &y, &mut my, &CpuBackend);
        let (xmy, ymx) = (dot(&x, &my), dot(&y, &mx));
        assert!(
            (xmy - ymx).abs() <= 1e-10 * xmy.abs().max(ymx.abs()),
            "{op:?} {cycle:?} {shape:?} {levels} levels: x.My = {xmy}, y.Mx = {ymx}"
        );
        assert!(dot(&x, &mx) > 0.0, "x.Mx must be positive");
    }
}

fn solve_both(f: &Frozen, (op, cycle, shape): (CellOperator, MgCycle, MgShape)) -> (usize, usize) {
    let params = params();
    let mut x_cg = vec![0.0; f.a.rows];
    let cg = ConjugateGradient::new(params.clone(), IdentityPreconditioner)
        .solve(&f.a, &f.b, &mut x_cg, &CpuBackend)
        .expect("cg");
    let mut mgcg = ConjugateGradient::new(
        params,
        MultigridPreconditioner::new(3, 2, 2)
            .with_operator(op)
            .with_cycle(cycle)
            .with_shape(shape),
    );
    mgcg.set_geometry(f.cells.clone());
    let mut x_mg = vec![0.0; f.a.rows];
    let mg = mgcg
        .solve(&f.a, &f.b, &mut x_mg, &CpuBackend)
        .expect("mgcg");
    let scale = x_cg.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let diff = x_cg
        .iter()
        .zip(&x_mg)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        diff <= 1e-5 * scale,
        "solutions differ by {diff} (scale {scale})"
    );
    (cg.iterations, mg.iterations)
}

#[test]
fn mgcg_preconditioner_is_spd_2d() {
    let f = frozen::<DVec2>("dam_break_2d.ron", 5);
    for v in VARIANTS {
        for levels in [1, 2, 3, 6] {
            check_spd(&f, levels, v);
        }
    }
}

#[test]
fn mgcg_preconditioner_is_spd_3d() {
    let f = frozen::<DVec3>("dam_break_3d.ron", 3);
    for v in VARIANTS {
        for levels in [1, 3] {
            check_spd(&f, levels, v);
        }
    }
}

#[test]
fn mgcg_matches_cg_in_fewer_iterations() {
    let f2 = frozen::<DVec2>("dam_break_2d.ron", 5);
    let f3 = frozen::<DVec3>("dam_break_3d.ron", 3);
    for v in VARIANTS {
        let (cg, mg) = solve_both(&f2, v);
        println!(
            "dam break 2D PPE ({} unknowns): CG {cg} iterations, MGCG {v:?} (3 levels) {mg}",
            f2.a.rows
        );
        assert!(mg * 4 <= cg, "{v:?}: MGCG {mg} vs CG {cg}");
        let (cg, mg) = solve_both(&f3, v);
        println!(
            "dam break 3D PPE ({} unknowns): CG {cg} iterations, MGCG {v:?} (3 levels) {mg}",
            f3.a.rows
        );
        assert!(mg * 2 <= cg, "{v:?}: MGCG {mg} vs CG {cg}");
    }
}

/// A 2D tank corner on a synthetic cell grid (one particle per cell volume, so every fluid
/// cell is full): fluid cells x 1..=4, y 1..=3; walls in column x = 0 and row y = 0;
/// free-surface particles in the cells above x 1..=3; nothing to the right (x = 5) or above
/// x = 4. Checks the class of every kind of neighbour and the re-discretised 5-point rows:
/// wall faces carry nothing, fluid faces -c off the diagonal, Dirichlet faces c on it.
#[test]
fn cell_classification_at_walls_corners_and_free_surface() {
    let h = 0.01;
    let mut g = CellGeometry {
        dimension: 2,
        cell_size_m: h,
        particle_volume_m3: h * h,
        ..Default::default()
    };
    for y in 1..=3 {
        for x in 1..=4 {
            g.cell_of_unknown.push([x, y, 0]);
        }
    }
    for k in 0..=6 {
        g.wall_cells.push(([0, k, 0], 1));
        g.wall_cells.push(([k, 0, 0], 1));
    }
    for x in 1..=3 {
        g.free_surface_cells.push(([x, 4, 0], 1));
    }
    let n = g.cell_of_unknown.len();
    let identity = CsrMatrix {
        rows: n,
        row_start: (0..=n).collect(),
        col: (0..n as u32).collect(),
        val: vec![1.0; n],
        diagonal_at: vec![],
    };
    let mut mg = MultigridPreconditioner::new(2, 1, 1).with_operator(CellOperator::Rediscretised);
    mg.direct_solve_max = 0; // coarsen this small grid too
    mg.set_geometry(g.clone());
    mg.setup(&identity);
    use isph::systems::solver::CellClass::*;
    let class = |c: [i32; 3]| mg.level_class(0, c);
    assert_eq!(class([2, 2, 0]), Fluid);
    assert_eq!(class([0, 2, 0]), Wall);
    assert_eq!(class([2, 0, 0]), Wall);
    assert_eq!(class([2, 4, 0]), FreeSurface);
    assert_eq!(class([5, 2, 0]), Empty);
    assert_eq!(class([4, 4, 0]), Empty);
    let a = mg.level_operator(0);
    let cells = mg.level_cells(0);
    let c = 1.0 / (h * h); // face coefficient h^(d-2) / V_p in 2D
    let row = |cell: [i32; 3]| {
        let r = cells.iter().position(|x| *x == cell).expect("fluid cell");
        let mut diag = 0.0;
        let mut off = vec![];
        for k in a.row_start[r]..a.row_start[r + 1] {
            if a.col[k] as usize == r {
                diag = a.val[k];
            } else {
                off.push(a.val[k]);
            }
        }
        (diag / c, off.iter().map(|v| v / c).collect::<Vec<_>>())
    };
    let close = |x: f64, y: f64| (x - y).abs() < 1e-9;
    // Corner (1, 1): walls left and below, fluid right and above.
    let (d, off) = row([1, 1, 0]);
    assert!(
        close(d, 2.0) && off.len() == 2 && off.iter().all(|v| close(*v, -1.0)),
        "corner {d} {off:?}"
    );
    // Wall side (1, 2): wall left, fluid on three faces.
    let (d, off) = row([1, 2, 0]);
    assert!(close(d, 3.0) && off.len() == 3, "wall side {d} {off:?}");
    // Under the free surface (2, 3): Dirichlet above, fluid on three faces.
    let (d, off) = row([2, 3, 0]);
    assert!(close(d, 4.0) && off.len() == 3, "free surface {d} {off:?}");
    // Top right (4, 3): empty to the right and above (both Dirichlet), fluid left and below.
    let (d, off) = row([4, 3, 0]);
    assert!(close(d, 4.0) && off.len() == 2, "open corner {d} {off:?}");
    // Level 2: the corner cell (0, 0) holds one fluid and three wall cells: full, so fluid.
    assert_eq!(mg.level_class(1, [0, 0, 0]), Fluid);
    // (0, 2) holds wall (0, 4) and free surface (1, 4): Dirichlet wins.
    assert_eq!(mg.level_class(1, [0, 2, 0]), FreeSurface);
    // (3, 1) lies right of the fluid with no particles: empty.
    assert_eq!(mg.level_class(1, [3, 1, 0]), Empty);
}

/// The Galerkin set-up builds no cell classes (R A R^T needs none) and finds them only when
/// asked: they are the classes that the re-discretised set-up builds for the same cells
/// (with `min_fill` 0 it keeps every cell, as Galerkin does), at every level, in 2D and 3D.
#[test]
fn galerkin_levels_find_the_same_cell_classes_on_demand() {
    use isph::systems::solver::Preconditioner;
    let states = [
        frozen::<DVec2>("dam_break_2d.ron", 3),
        frozen::<DVec3>("dam_break_3d.ron", 2),
    ];
    for (d, f) in states.iter().enumerate() {
        let build = |op: CellOperator| {
            let mut mg = MultigridPreconditioner::new(6, 1, 1).with_operator(op);
            mg.min_fill = 0.0;
            mg.set_geometry(f.cells.clone());
            mg.setup(&f.a);
            mg
        };
        let (galerkin, rediscretised) = (
            build(CellOperator::Galerkin),
            build(CellOperator::Rediscretised),
        );
        let levels = galerkin.built_levels();
        assert!(levels >= 3, "{}D: {levels} levels", d + 2);
        assert_eq!(levels, rediscretised.built_levels());
        let (lazy, eager) = (galerkin.cell_levels(), rediscretised.cell_levels());
        let mut bordering = 0;
        for k in 0..levels {
            assert_eq!(galerkin.level_cells(k), rediscretised.level_cells(k));
            assert_eq!(lazy[k].cell_size_m, eager[k].cell_size_m);
            assert_eq!(lazy[k].cells, eager[k].cells, "{}D level {}", d + 2, k + 1);
            bordering += lazy[k]
                .cells
                .iter()
                .filter(|(_, c)| *c != isph::systems::solver::CellClass::Fluid)
                .count();
            // One lookup agrees too.
            let (c, class) = *lazy[k].cells.last().expect("cells");
            assert_eq!(galerkin.level_class(k, c), class);
        }
        assert!(bordering > 20, "{}D: {bordering} bordering cells", d + 2);
    }
}

/// A preconditioner that is negative definite: r.z < 0 from the first application.
struct Negated;

impl isph::systems::solver::Preconditioner for Negated {
    fn name(&self) -> &'static str {
        "negated"
    }
    fn setup(&mut self, _a: &CsrMatrix) {}
    fn apply(&mut self, _a: &CsrMatrix, r: &[f64], z: &mut [f64], _b: &dyn ComputeBackend) {
        for (z, r) in z.iter_mut().zip(r) {
            *z = -r;
        }
    }
}

/// A preconditioner that loses positive definiteness is detected, the step finishes with
/// Jacobi-PCG to the same solution, and the run counts it.
#[test]
fn indefinite_preconditioner_falls_back_to_jacobi_and_is_counted() {
    let f = frozen::<DVec2>("dam_break_2d.ron", 5);
    let params = params();
    let mut x = vec![0.0; f.a.rows];
    let info = ConjugateGradient::new(params.clone(), Negated)
        .solve(&f.a, &f.b, &mut x, &CpuBackend)
        .expect("falls back and converges");
    assert!(info.fell_back_to_jacobi);
    assert!(info.relative_residual <= 1e-8);
    let mut y = vec![0.0; f.a.rows];
    ConjugateGradient::new(params.clone(), IdentityPreconditioner)
        .solve(&f.a, &f.b, &mut y, &CpuBackend)
        .expect("cg");
    let scale = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let diff = x
        .iter()
        .zip(&y)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    assert!(diff <= 1e-5 * scale, "fallback solution differs by {diff}");

    // In a run: every step falls back, the run goes on, and the summary counts it.
    let mut sim = Simulation::new(&common::load_case("dam_break_2d.ron", &[]));
    sim.world
        .insert_resource(isph::systems::pressure_solve::PressureSolverRes(Box::new(
            ConjugateGradient::new(params, Negated),
        )));
    for _ in 0..3 {
        sim.step().expect("step with fallback");
    }
    let stats = sim.world.resource::<SolverStats>();
    assert_eq!(stats.preconditioner_fallbacks, 3);
    assert_eq!(stats.failures, 0);
}

/// The level kernels go parallel above 8,192 rows; on a 64k-particle system one application
/// of every variant is bit-identical on 1 and 2 threads (row-wise work, no reductions).
#[test]
fn mgcg_apply_is_identical_on_one_and_two_threads() {
    let big = frozen_with::<DVec2>("dam_break_2d.ron", &["spacing_m=0.000811"], 1);
    assert!(big.a.rows > 60_000, "{} unknowns", big.a.rows);
    let r = random_vector(big.a.rows, 7);
    for v in VARIANTS {
        let apply = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            pool.install(|| {
                let mut mg = MultigridPreconditioner::new(6, 2, 2)
                    .with_operator(v.0)
                    .with_cycle(v.1)
                    .with_shape(v.2);
                mg.set_geometry(big.cells.clone());
                mg.setup(&big.a);
                let mut z = vec![0.0; big.a.rows];
                mg.apply(&big.a, &r, &mut z, &CpuBackend);
                z
            })
        };
        let (z1, z2) = (apply(1), apply(2));
        assert!(
            z1.iter().zip(&z2).all(|(a, b)| a.to_bits() == b.to_bits()),
            "{v:?}: 1 and 2 threads differ"
        );
    }
}

/// The cell geometry, built on all threads in tasks with run-length wall and free-surface
/// lists, is each particle's own cell in the particles' order, and the same to the bit on
/// one and on two threads.
#[test]
fn the_cell_geometry_is_each_particles_cell_on_any_thread_count() {
    let mut sim = Simulation::new(&common::load_case(
        "dam_break_2d.ron",
        &["spacing_m=0.000811"],
    ));
    sim.step().expect("step");
    let ppe = sim.world.resource::<PpeSystem>();
    let a = sim.arrays::<DVec2>();
    let grid = &sim.world.resource::<GridIndex>().grid;
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        pool.install(|| cell_geometry(a, ppe, grid))
    };
    let (g1, g2) = (on(1), on(2));
    assert_eq!(g1, g2, "1 and 2 threads differ");
    assert_eq!(
        g1.particle_volume_m3.to_bits(),
        g2.particle_volume_m3.to_bits()
    );

    // The reference: one serial pass over the particles.
    let cell = |i: usize| grid.coord_of_linear(a.cell[i] as usize);
    let unknowns = &ppe.particle_of_unknown;
    assert!(unknowns.len() > 60_000, "{} unknowns", unknowns.len());
    let expected: Vec<[i32; 3]> = unknowns.iter().map(|&i| cell(i as usize)).collect();
    assert_eq!(g1.cell_of_unknown, expected);
    let volume =
        unknowns.iter().map(|&i| a.volume[i as usize]).sum::<f64>() / unknowns.len() as f64;
    assert!((g1.particle_volume_m3 - volume).abs() <= 1e-12 * volume);
    let outside = |fluid: bool| -> Vec<[i32; 3]> {
        (0..a.len())
            .filter(|&i| ppe.unknown_of_particle[i] == NOT_UNKNOWN && a.kind[i].is_fluid() == fluid)
            .map(cell)
            .collect()
    };
    let expand = |runs: &[([i32; 3], u32)]| -> Vec<[i32; 3]> {
        assert!(runs.iter().all(|r| r.1 > 0), "an empty run");
        runs.iter()
            .flat_map(|&(c, n)| std::iter::repeat_n(c, n as usize))
            .collect()
    };
    let (walls, free) = (outside(false), outside(true));
    assert!(walls.len() > 5_000 && !free.is_empty());
    assert_eq!(expand(&g1.wall_cells), walls);
    assert_eq!(expand(&g1.free_surface_cells), free);
    // One entry per cell, or two where a task's boundary splits one.
    let distinct = |cells: &[[i32; 3]]| cells.chunk_by(|p, q| p == q).count();
    let tasks = a.len().div_ceil(GEOMETRY_CHUNK);
    assert!(g1.wall_cells.len() <= distinct(&walls) + tasks);
    assert!(g1.free_surface_cells.len() <= distinct(&free) + tasks);
    assert!(g1.wall_cells.len() * 4 < walls.len());
}
