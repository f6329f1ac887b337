//! The background-cell multigrid preconditioner is symmetric positive definite on random
//! vectors (2D and 3D), and MGCG reaches the CG solution of dam-break PPE systems in far
//! fewer iterations.

mod common;
use isph::prelude::*;
use isph::systems::solver::{ConjugateGradient, IdentityPreconditioner, MultigridPreconditioner};

struct Frozen {
    a: CsrMatrix,
    b: Vec<f64>,
    cells: Vec<[i32; 3]>,
}

fn frozen<V: Vector>(case: &str, steps: usize) -> Frozen {
    let mut sim = Simulation::new(&common::load_case(case, &[]));
    for _ in 0..steps {
        sim.step().expect("step");
    }
    let ppe = sim.world.resource::<PpeSystem>();
    let arrays = sim.arrays::<V>();
    let grid = &sim.world.resource::<GridIndex>().grid;
    let cells = ppe
        .particle_of_unknown
        .iter()
        .map(|&i| grid.coord_of_linear(arrays.cell[i as usize] as usize))
        .collect();
    Frozen {
        a: ppe.matrix.clone(),
        b: ppe.rhs.clone(),
        cells,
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

fn check_spd(f: &Frozen, levels: usize) {
    let mut mg = MultigridPreconditioner::new(levels, 2, 2);
    mg.set_cells(f.cells.clone());
    mg.setup(&f.a);
    assert!(mg.built_levels() >= 1);
    let n = f.a.rows;
    for seed in 0..4u64 {
        let x = random_vector(n, 2 * seed + 1);
        let y = random_vector(n, 2 * seed + 2);
        let (mut mx, mut my) = (vec![0.0; n], vec![0.0; n]);
        mg.apply(&x, &mut mx, &CpuBackend);
        mg.apply(&y, &mut my, &CpuBackend);
        let (xmy, ymx) = (dot(&x, &my), dot(&y, &mx));
        assert!(
            (xmy - ymx).abs() <= 1e-10 * xmy.abs().max(ymx.abs()),
            "x.My = {xmy}, y.Mx = {ymx}"
        );
        assert!(dot(&x, &mx) > 0.0, "x.Mx must be positive");
    }
}

fn solve_both(f: &Frozen) -> (usize, usize) {
    let params = SolveParams {
        tol: 1e-8,
        max_iter: 5000,
        record_history: false,
    };
    let mut x_cg = vec![0.0; f.a.rows];
    let cg = ConjugateGradient::new(params.clone(), IdentityPreconditioner)
        .solve(&f.a, &f.b, &mut x_cg, &CpuBackend)
        .expect("cg");
    let mut mgcg = ConjugateGradient::new(params, MultigridPreconditioner::new(3, 2, 2));
    mgcg.set_cells(f.cells.clone());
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
    for levels in [1, 2, 3, 8] {
        check_spd(&f, levels);
    }
}

#[test]
fn mgcg_preconditioner_is_spd_3d() {
    let f = frozen::<DVec3>("dam_break_3d.ron", 3);
    for levels in [1, 3] {
        check_spd(&f, levels);
    }
}

#[test]
fn mgcg_matches_cg_in_fewer_iterations() {
    let f = frozen::<DVec2>("dam_break_2d.ron", 5);
    let (cg, mg) = solve_both(&f);
    println!(
        "dam break 2D PPE ({} unknowns): CG {cg} iterations, MGCG(3 levels) {mg}",
        f.a.rows
    );
    assert!(mg * 4 <= cg, "MGCG {mg} vs CG {cg}");
    let f = frozen::<DVec3>("dam_break_3d.ron", 3);
    let (cg, mg) = solve_both(&f);
    println!(
        "dam break 3D PPE ({} unknowns): CG {cg} iterations, MGCG(3 levels) {mg}",
        f.a.rows
    );
    assert!(mg < cg, "MGCG {mg} vs CG {cg}");
}
