//! A manufactured Poisson problem on particles: -lap p = 2 pi^2 sin(pi x) sin(pi y) on the
//! unit square, p = sin(pi x) sin(pi y) given on three particle layers around it, assembled
//! with the PPE's own symmetric SPH Laplacian (ppe_assembly.rs). MGCG's iteration count must
//! stay flat from 32^2 to 128^2 particles while plain CG's grows, and the solution must
//! match the closed form to within the operator's lattice error (the SPH Laplacian at a
//! fixed support of 2.6 spacings carries a resolution-independent error of a few percent on
//! a lattice; about 3.5 % here).

use isph::prelude::*;
use isph::systems::solver::{
    CellGeometry, ConjugateGradient, IdentityPreconditioner, MultigridPreconditioner,
};
use std::f64::consts::PI;

struct Problem {
    a: CsrMatrix,
    b: Vec<f64>,
    exact: Vec<f64>,
    geometry: CellGeometry,
}

fn exact(x: f64, y: f64) -> f64 {
    (PI * x).sin() * (PI * y).sin()
}

fn problem(n: usize) -> Problem {
    let dx = 1.0 / n as f64;
    let support = 2.6 * dx;
    let kernel = WendlandC2::new(support, 2);
    let volume = dx * dx;
    let eta2 = 0.01 * dx * dx;
    let layers = 3i64;
    let side = n as i64 + 2 * layers;
    let pos = |i: i64, j: i64| {
        DVec2::new(
            (i - layers) as f64 * dx + 0.5 * dx,
            (j - layers) as f64 * dx + 0.5 * dx,
        )
    };
    let inside = |i: i64, j: i64| {
        (layers..layers + n as i64).contains(&i) && (layers..layers + n as i64).contains(&j)
    };
    // Unknown numbering in cell-major (Morton-like) order is not required; row order is.
    let mut unknown = vec![u32::MAX; (side * side) as usize];
    let mut count = 0u32;
    for j in 0..side {
        for i in 0..side {
            if inside(i, j) {
                unknown[(j * side + i) as usize] = count;
                count += 1;
            }
        }
    }
    let origin = -(layers as f64) * dx;
    let cell = |p: DVec2| {
        [
            ((p.x - origin) / support).floor() as i32,
            ((p.y - origin) / support).floor() as i32,
            0,
        ]
    };
    let mut a = CsrMatrix {
        rows: count as usize,
        row_start: vec![0],
        ..Default::default()
    };
    let (mut b, mut ex) = (vec![], vec![]);
    let mut geometry = CellGeometry {
        dimension: 2,
        cell_size_m: support,
        particle_volume_m3: volume,
        ..Default::default()
    };
    let reach = 3i64;
    for j in 0..side {
        for i in 0..side {
            let pi = pos(i, j);
            if !inside(i, j) {
                geometry.free_surface_cells.push((cell(pi), 1));
                continue;
            }
            let u = unknown[(j * side + i) as usize];
            let mut row: Vec<(u32, f64)> = vec![];
            let (mut diag, mut rhs) = (0.0, 2.0 * PI * PI * exact(pi.x, pi.y));
            for jj in (j - reach).max(0)..(j + reach + 1).min(side) {
                for ii in (i - reach).max(0)..(i + reach + 1).min(side) {
                    if ii == i && jj == j {
                        continue;
                    }
                    let pj = pos(ii, jj);
                    let rij = pi - pj;
                    let r2 = rij.length_squared();
                    if r2 >= support * support {
                        continue;
                    }
                    // The PPE's coefficient: -(V_i + V_j) (dW/dr / r) r^2 / (r^2 + eta^2).
                    let coeff = -(2.0 * volume) * kernel.dw_dr_over_r(r2.sqrt()) * r2 / (r2 + eta2);
                    diag += coeff;
                    match unknown[(jj * side + ii) as usize] {
                        u32::MAX => rhs += coeff * exact(pj.x, pj.y),
                        uj => row.push((uj, -coeff)),
                    }
                }
            }
            row.push((u, diag));
            row.sort_by_key(|e| e.0);
            for (c, v) in row {
                a.col.push(c);
                a.val.push(v);
            }
            a.row_start.push(a.col.len());
            b.push(rhs);
            ex.push(exact(pi.x, pi.y));
            geometry.cell_of_unknown.push(cell(pi));
        }
    }
    Problem {
        a,
        b,
        exact: ex,
        geometry,
    }
}

fn params() -> SolveParams {
    SolveParams {
        tol: 1e-8,
        max_iter: 5000,
        record_history: false,
    }
}

#[test]
fn mgcg_iterations_do_not_grow_with_resolution() {
    let mut mg_iters = vec![];
    let mut cg_iters = vec![];
    let mut errors = vec![];
    for n in [32, 64, 128] {
        let p = problem(n);
        let mut x = vec![0.0; p.a.rows];
        let mut mgcg = ConjugateGradient::new(params(), MultigridPreconditioner::new(8, 2, 2));
        mgcg.set_geometry(p.geometry.clone());
        let info = mgcg.solve(&p.a, &p.b, &mut x, &CpuBackend).expect("mgcg");
        let err = x
            .iter()
            .zip(&p.exact)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        let mut y = vec![0.0; p.a.rows];
        let cg = ConjugateGradient::new(params(), IdentityPreconditioner)
            .solve(&p.a, &p.b, &mut y, &CpuBackend)
            .expect("cg");
        println!(
            "{n}^2 particles: MGCG {} iterations ({} levels), CG {}; max |p - p_exact| = {err:.2e}",
            info.iterations,
            mgcg.preconditioner.built_levels(),
            cg.iterations
        );
        mg_iters.push(info.iterations);
        cg_iters.push(cg.iterations);
        errors.push(err);
    }
    // CG grows about 2x per doubling (condition number ~ n^2); the test discriminates.
    assert!(cg_iters[2] >= 3 * cg_iters[0], "CG {cg_iters:?}");
    // MGCG: at most 1.5x growth over a 16x increase in unknowns, and a fixed bound.
    assert!(
        mg_iters[2] * 2 <= mg_iters[0] * 3 && mg_iters.iter().all(|&k| k <= 40),
        "MGCG iterations {mg_iters:?} grow with resolution"
    );
    // The solve reaches the discrete solution of the SPH Laplacian, which is within a few
    // percent of the closed form (amplitude 1) at every resolution.
    assert!(errors.iter().all(|&e| e < 0.05), "errors {errors:?}");
}
