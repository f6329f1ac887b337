//! The assembled PPE matrix is symmetric with a positive diagonal, and CG solves a
//! manufactured system b = A x for a known x to the requested tolerance.

mod common;
use isph::prelude::*;
use isph::systems::solver::{ConjugateGradient, IdentityPreconditioner, JacobiPreconditioner};

fn ppe_after_steps(case: &str, steps: usize, overrides: &[&str]) -> PpeSystem {
    let case = common::load_case(case, overrides);
    let mut sim = Simulation::new(&case);
    for _ in 0..steps {
        sim.step().expect("step");
    }
    sim.world.resource::<PpeSystem>().clone()
}

fn check_symmetric_positive_diagonal(a: &CsrMatrix) {
    assert!(a.rows > 100);
    for r in 0..a.rows {
        let mut off = 0.0;
        for k in a.row_start[r]..a.row_start[r + 1] {
            let c = a.col[k] as usize;
            if c == r {
                continue;
            }
            assert_eq!(a.val[k], a.get(c, r), "A[{r},{c}] != A[{c},{r}]");
            assert!(a.val[k] <= 0.0, "off-diagonal entries are non-positive");
            off += a.val[k].abs();
        }
        let d = a.get(r, r);
        assert!(d > 0.0, "diagonal of row {r} is {d}");
        assert!(d >= off * (1.0 - 1e-12), "row {r} is diagonally dominant");
        // The assembly's diagonal hint points at this very entry (the solvers' diagonal
        // reads it there without a search).
        assert_eq!(a.diagonal_at.len(), a.rows, "a hint for every row");
        let at = a.row_start[r] + a.diagonal_at[r] as usize;
        assert_eq!(a.col[at] as usize, r, "row {r}'s diagonal hint");
    }
}

fn manufactured_solve(a: &CsrMatrix, jacobi: bool) -> usize {
    let backend = CpuBackend;
    let x_known: Vec<f64> = (0..a.rows)
        .map(|i| ((i as f64) * 0.37).sin() * 1e3 + 50.0)
        .collect();
    let mut b = vec![0.0; a.rows];
    backend.spmv(a, &x_known, &mut b);
    let mut x = vec![0.0; a.rows];
    let params = SolveParams {
        tol: 1e-10,
        max_iter: 5000,
        record_history: true,
    };
    let info = if jacobi {
        ConjugateGradient::new(params, JacobiPreconditioner::default())
            .solve(a, &b, &mut x, &backend)
    } else {
        ConjugateGradient::new(params, IdentityPreconditioner).solve(a, &b, &mut x, &backend)
    }
    .expect("converges");
    assert!(info.relative_residual <= 1e-10);
    assert_eq!(info.residual_history.len(), info.iterations + 1);
    let err = x
        .iter()
        .zip(&x_known)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(err < 1e-4 * 1e3, "max error {err}");
    info.iterations
}

#[test]
fn ppe_matrix_is_symmetric_with_positive_diagonal_2d() {
    let ppe = ppe_after_steps("dam_break_2d.ron", 5, &[]);
    check_symmetric_positive_diagonal(&ppe.matrix);
    let plain = manufactured_solve(&ppe.matrix, false);
    let jacobi = manufactured_solve(&ppe.matrix, true);
    println!("manufactured 2D system: CG {plain} iterations, Jacobi-PCG {jacobi}");
}

#[test]
fn ppe_matrix_is_symmetric_with_positive_diagonal_3d() {
    let ppe = ppe_after_steps("dam_break_3d.ron", 3, &[]);
    check_symmetric_positive_diagonal(&ppe.matrix);
    manufactured_solve(&ppe.matrix, false);
}

/// A solve capped below what it needs reports NoConvergence with its figures.
#[test]
fn cg_reports_no_convergence() {
    let ppe = ppe_after_steps("dam_break_2d.ron", 2, &[]);
    let mut x = vec![0.0; ppe.matrix.rows];
    let mut cg = ConjugateGradient::new(
        SolveParams {
            tol: 1e-12,
            max_iter: 3,
            record_history: false,
        },
        IdentityPreconditioner,
    );
    match cg.solve(&ppe.matrix, &ppe.rhs, &mut x, &CpuBackend) {
        Err(SolveError::NoConvergence { info, .. }) => {
            assert_eq!(info.iterations, 3);
            assert!(info.relative_residual > 1e-12);
        }
        other => panic!("expected NoConvergence, got {other:?}"),
    }
}
