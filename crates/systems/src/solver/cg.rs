//! Preconditioned conjugate gradient (Hestenes & Stiefel 1952; Saad 2003, Algorithm 9.1).

use super::{CellGeometry, Preconditioner, PressureSolver, SolveError, SolveInfo, SolveParams};
use gpu::ComputeBackend;
use sim_core::linalg::CsrMatrix;

/// No preconditioning: M = I.
#[derive(Clone, Copy, Debug, Default)]
pub struct IdentityPreconditioner;

impl Preconditioner for IdentityPreconditioner {
    fn name(&self) -> &'static str {
        "none"
    }
    fn setup(&mut self, _a: &CsrMatrix) {}
    fn apply(&mut self, _a: &CsrMatrix, r: &[f64], z: &mut [f64], _backend: &dyn ComputeBackend) {
        z.copy_from_slice(r);
    }
}

/// Jacobi: M = diag(A).
#[derive(Clone, Debug, Default)]
pub struct JacobiPreconditioner {
    inverse_diagonal: Vec<f64>,
}

impl Preconditioner for JacobiPreconditioner {
    fn name(&self) -> &'static str {
        "jacobi"
    }
    fn setup(&mut self, a: &CsrMatrix) {
        self.inverse_diagonal = a
            .diagonal()
            .iter()
            .map(|d| if *d > 0.0 { 1.0 / d } else { 1.0 })
            .collect();
    }
    fn apply(&mut self, _a: &CsrMatrix, r: &[f64], z: &mut [f64], backend: &dyn ComputeBackend) {
        backend.hadamard(&self.inverse_diagonal, r, z);
    }
    fn memory_bytes(&self) -> usize {
        self.inverse_diagonal.capacity() * 8
    }
}

/// Conjugate gradient with a preconditioner; scratch vectors are kept between solves.
pub struct ConjugateGradient<P: Preconditioner> {
    pub params: SolveParams,
    pub preconditioner: P,
    r: Vec<f64>,
    z: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
}

impl<P: Preconditioner> ConjugateGradient<P> {
    pub fn new(params: SolveParams, preconditioner: P) -> Self {
        Self {
            params,
            preconditioner,
            r: vec![],
            z: vec![],
            p: vec![],
            q: vec![],
        }
    }
}

impl<P: Preconditioner> PressureSolver for ConjugateGradient<P> {
    fn name(&self) -> String {
        format!("cg(preconditioner={})", self.preconditioner.name())
    }

    fn params(&self) -> &SolveParams {
        &self.params
    }

    fn solve(
        &mut self,
        a: &CsrMatrix,
        b: &[f64],
        x: &mut [f64],
        backend: &dyn ComputeBackend,
    ) -> Result<SolveInfo, SolveError> {
        let n = a.rows;
        assert_eq!(b.len(), n, "rhs length");
        assert_eq!(x.len(), n, "solution length");
        for v in [&mut self.r, &mut self.z, &mut self.p, &mut self.q] {
            v.clear();
            v.resize(n, 0.0);
        }
        let mut info = SolveInfo::default();
        let b_norm = backend.dot(b, b).sqrt();
        if !b_norm.is_finite() {
            return Err(SolveError::NonFinite {
                what: "right-hand side",
            });
        }
        if b_norm == 0.0 {
            x.iter_mut().for_each(|v| *v = 0.0);
            return Ok(info);
        }
        let setup = std::time::Instant::now();
        self.preconditioner.setup(a);
        info.preconditioner_setup_s = setup.elapsed().as_secs_f64();
        // Jacobi, used for the rest of the solve if the preconditioner turns out indefinite.
        let mut fallback: Option<JacobiPreconditioner> = None;
        let mut it = 0;
        'restart: loop {
            // r = b - A x
            backend.spmv(a, x, &mut self.r);
            backend.xpby(b, -1.0, &mut self.r);
            let mut rel = backend.dot(&self.r, &self.r).sqrt() / b_norm;
            if self.params.record_history {
                info.residual_history.push(rel);
            }
            if rel <= self.params.tol {
                info.relative_residual = rel;
                return Ok(info);
            }
            // z = M^-1 r and r.z; a non-positive r.z means M lost positive definiteness:
            // the first time, switch to Jacobi and restart from the current iterate (None);
            // with Jacobi too, a breakdown.
            let precondition = |cg: &mut Self,
                                fallback: &mut Option<JacobiPreconditioner>,
                                info: &mut SolveInfo,
                                iteration: usize|
             -> Result<Option<f64>, SolveError> {
                match fallback {
                    Some(j) => j.apply(a, &cg.r, &mut cg.z, backend),
                    None => cg.preconditioner.apply(a, &cg.r, &mut cg.z, backend),
                }
                let rz = backend.dot(&cg.r, &cg.z);
                if rz > 0.0 {
                    Ok(Some(rz))
                } else if fallback.is_none() && rz.is_finite() {
                    *fallback = Some(jacobi_for(a));
                    info.fell_back_to_jacobi = true;
                    Ok(None)
                } else {
                    Err(SolveError::Breakdown {
                        iteration,
                        what: "r.z <= 0 (preconditioner not positive definite)",
                    })
                }
            };
            let Some(mut rz) = precondition(self, &mut fallback, &mut info, it)? else {
                continue 'restart;
            };
            self.p.copy_from_slice(&self.z);
            while it < self.params.max_iter {
                it += 1;
                backend.spmv(a, &self.p, &mut self.q);
                let pq = backend.dot(&self.p, &self.q);
                if !(pq > 0.0) {
                    return Err(if pq.is_finite() {
                        SolveError::Breakdown {
                            iteration: it,
                            what: "p.Ap <= 0",
                        }
                    } else {
                        SolveError::NonFinite {
                            what: "search direction",
                        }
                    });
                }
                let alpha = rz / pq;
                backend.axpy(alpha, &self.p, x);
                backend.axpy(-alpha, &self.q, &mut self.r);
                rel = backend.dot(&self.r, &self.r).sqrt() / b_norm;
                info.iterations = it;
                if self.params.record_history {
                    info.residual_history.push(rel);
                }
                if rel <= self.params.tol {
                    info.relative_residual = rel;
                    return Ok(info);
                }
                let Some(rz_new) = precondition(self, &mut fallback, &mut info, it)? else {
                    continue 'restart;
                };
                let beta = rz_new / rz;
                rz = rz_new;
                backend.xpby(&self.z, beta, &mut self.p);
            }
            info.relative_residual = rel;
            return Err(SolveError::NoConvergence {
                info,
                tol: self.params.tol,
            });
        }
    }

    fn wants_cells(&self) -> bool {
        self.preconditioner.wants_cells()
    }

    fn set_geometry(&mut self, geometry: CellGeometry) {
        self.preconditioner.set_geometry(geometry);
    }

    fn memory_bytes(&self) -> usize {
        (self.r.capacity() + self.z.capacity() + self.p.capacity() + self.q.capacity()) * 8
            + self.preconditioner.memory_bytes()
    }

    fn hierarchy_bytes(&self) -> usize {
        self.preconditioner.hierarchy_bytes()
    }

    fn cell_levels(&self) -> Vec<super::CellLevelView> {
        self.preconditioner.cell_levels()
    }
}

fn jacobi_for(a: &CsrMatrix) -> JacobiPreconditioner {
    let mut j = JacobiPreconditioner::default();
    j.setup(a);
    j
}
