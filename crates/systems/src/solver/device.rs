//! The pressure solve on the GPU: the same CG and background-cell multigrid as the CPU
//! solvers, run by [`gpu::device::pcg::DevicePcg`] with every iteration on the device.
//! The hierarchy (cells, classes, Galerkin or re-discretised level operators) is built on
//! the host by [`MultigridPreconditioner::setup_with_level1`] as for the CPU solve, except
//! that the level-1 Galerkin product (`gpu.galerkin`) and D0^-1 are taken on the device
//! from its copy of the matrix where it holds one, and uploaded once per step with the
//! matrix; the V-cycle, SpMV and reductions run on the device. f32 on the device, f64
//! refinement on the host (see `pcg.rs`), or on the device where it formed the matrix and
//! has f64 (`gpu.refinement: Device`): the host then forms no matrix at all.

use super::{
    CellGeometry, CellLevelView, MultigridPreconditioner, Preconditioner, PressureSolver,
    SolveError, SolveInfo, SolveParams,
};
use gpu::device::pcg::{DevicePcg, DevicePreconditioner, DeviceSolveError};
use gpu::{ComputeBackend, GpuContext};
use sim_core::case::{CellOperator, SolverChoice};
use sim_core::linalg::{CsrMatrix, SystemMatrix};
use std::sync::Arc;

/// Which preconditioner the device CG applies.
pub enum DeviceMethod {
    Identity,
    Jacobi,
    Multigrid(Box<MultigridPreconditioner>),
}

pub struct DeviceSolver {
    pub params: SolveParams,
    pub method: DeviceMethod,
    pub pcg: DevicePcg,
    /// Refinement passes of the last solve (f64 residual on the host).
    pub last_refinement_passes: usize,
}

impl DeviceSolver {
    pub fn new(ctx: Arc<GpuContext>, params: SolveParams, method: DeviceMethod) -> Self {
        Self {
            params,
            method,
            pcg: DevicePcg::new(ctx),
            last_refinement_passes: 0,
        }
    }

    /// The device solver a case asks for (the same preconditioner as on the CPU).
    pub fn from_choice(ctx: Arc<GpuContext>, choice: &SolverChoice) -> Self {
        let method = match (choice, super::multigrid_of(choice)) {
            (_, Some(mg)) => DeviceMethod::Multigrid(Box::new(mg)),
            (SolverChoice::JacobiCg { .. }, None) => DeviceMethod::Jacobi,
            _ => DeviceMethod::Identity,
        };
        Self::new(ctx, super::solve_params_of(choice), method)
    }
}

impl PressureSolver for DeviceSolver {
    fn name(&self) -> String {
        let p = match &self.method {
            DeviceMethod::Identity => "none",
            DeviceMethod::Jacobi => "jacobi",
            DeviceMethod::Multigrid(m) => m.name(),
        };
        // The layout is named only when it is not the default, so that records of CSR runs
        // keep their solver name.
        let mut name = format!("device-cg(preconditioner={p}");
        if self.pcg.spmv_layout != gpu::device::SpmvLayout::Csr {
            name += &format!(", spmv={:?}", self.pcg.spmv_layout);
        }
        match self.pcg.resolved_operator() {
            gpu::device::DeviceOperator::Auto | gpu::device::DeviceOperator::Assembled => {}
            gpu::device::DeviceOperator::MatrixFree => name += ", operator=matrix-free",
            gpu::device::DeviceOperator::DeviceAssembled => name += ", operator=device-assembled",
        }
        // The refinement on the device (`gpu.refinement`), for the last system's domain.
        if self.solves_without_host_matrix(self.pcg.closed_domain) {
            name += ", refinement=device";
        }
        name + ")"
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
        self.solve_system(SystemMatrix::Host(a), b, x, backend)
    }

    fn solves_without_host_matrix(&self, closed_domain: bool) -> bool {
        // The Galerkin levels then need the level-1 product from the device's matrix.
        let product = match &self.method {
            DeviceMethod::Multigrid(m) => m.operator == CellOperator::Galerkin,
            _ => false,
        };
        !closed_domain
            && self.pcg.can_refine_on_device()
            && (!product || self.pcg.takes_level1_product())
    }

    fn solve_system(
        &mut self,
        a: SystemMatrix<'_>,
        b: &[f64],
        x: &mut [f64],
        _backend: &dyn ComputeBackend,
    ) -> Result<SolveInfo, SolveError> {
        let mut info = SolveInfo::default();
        let setup = std::time::Instant::now();
        let pcg = &mut self.pcg;
        pcg.forget_prepared();
        let pre = match &mut self.method {
            DeviceMethod::Identity => DevicePreconditioner::Identity,
            DeviceMethod::Jacobi => DevicePreconditioner::Jacobi,
            DeviceMethod::Multigrid(m) => {
                // The level-1 Galerkin product from the device's copy of the matrix, where
                // the device holds one (`gpu.galerkin`); the coarser levels on the host.
                let mut device_error = None;
                m.set_inverse_diagonal_on_device(pcg.inverts_diagonal() || a.host().is_none());
                m.setup_with_level1(a, &mut |parent, child_start, child, coords| {
                    match pcg.level1_galerkin(a, parent, child_start, child, coords) {
                        Ok(None) if a.host().is_none() => {
                            // No host matrix to take it from instead (not reached on the
                            // neighbour-search cells, whose particles couple to neighbour
                            // cells only).
                            device_error = Some(
                                "the device could not take the level-1 Galerkin product \
                                 (cells coupled that are not neighbours) and the host formed \
                                 no matrix: set gpu.refinement Host"
                                    .to_string(),
                            );
                            None
                        }
                        Ok(product) => product,
                        Err(e) => {
                            device_error = Some(e.to_string());
                            None
                        }
                    }
                });
                if let Some(e) = device_error {
                    return Err(SolveError::Device(e));
                }
                match m.export_device() {
                    Some(h) => DevicePreconditioner::Multigrid(h),
                    None => DevicePreconditioner::Jacobi,
                }
            }
        };
        info.preconditioner_setup_s = setup.elapsed().as_secs_f64();
        let result = self
            .pcg
            .solve(a, b, x, &pre, self.params.tol, self.params.max_iter);
        let convert = |d: gpu::device::pcg::DeviceSolveInfo, info: &mut SolveInfo| {
            info.iterations = d.iterations;
            info.relative_residual = d.relative_residual;
            info.fell_back_to_jacobi = d.fell_back_to_jacobi;
            info.device_upload_s = d.upload_s;
            info.device_iterate_s = d.device_s;
            info.host_refinement_s = d.host_s;
            info.refinement_passes = d.refinement_passes;
            info.operator_list_uploaded = d.operator_list_uploaded;
            info.operator_positions_uploaded = d.operator_positions_uploaded;
            if self.params.record_history {
                info.residual_history = d.residual_history.clone();
            }
            d.refinement_passes
        };
        match result {
            Ok(d) => {
                self.last_refinement_passes = convert(d, &mut info);
                Ok(info)
            }
            Err(DeviceSolveError::NoConvergence { info: d, tol }) => {
                self.last_refinement_passes = convert(d, &mut info);
                Err(SolveError::NoConvergence { info, tol })
            }
            Err(DeviceSolveError::Breakdown { iteration }) => Err(SolveError::Breakdown {
                iteration,
                what: "p.Ap <= 0 on the device",
            }),
            Err(DeviceSolveError::NonFinite { what }) => Err(SolveError::NonFinite { what }),
            Err(DeviceSolveError::Gpu(e)) => Err(SolveError::Device(e.to_string())),
        }
    }

    fn memory_bytes(&self) -> usize {
        match &self.method {
            DeviceMethod::Multigrid(m) => m.memory_bytes(),
            _ => 0,
        }
    }

    fn device_bytes(&self) -> usize {
        self.pcg.device_bytes()
    }

    fn hierarchy_bytes(&self) -> usize {
        match &self.method {
            DeviceMethod::Multigrid(m) => m.hierarchy_bytes(),
            _ => 0,
        }
    }

    fn device_level1_products(&self) -> usize {
        self.pcg.level1_products
    }

    fn wants_cells(&self) -> bool {
        matches!(self.method, DeviceMethod::Multigrid(_))
    }

    fn set_closed_domain(&mut self, closed: bool) {
        self.pcg.closed_domain = closed;
    }

    fn wants_particles(&self) -> bool {
        self.pcg.resolved_operator() != gpu::device::DeviceOperator::Assembled
    }

    fn set_particles(
        &mut self,
        particles: &gpu::device::operator::PpeParticles<'_>,
    ) -> Result<(), SolveError> {
        self.pcg
            .set_particles(particles)
            .map_err(|e| SolveError::Device(e.to_string()))
    }

    fn set_geometry(&mut self, geometry: CellGeometry) {
        if let DeviceMethod::Multigrid(m) = &mut self.method {
            m.set_geometry(geometry);
        }
    }

    fn cell_levels(&self) -> Vec<CellLevelView> {
        match &self.method {
            DeviceMethod::Multigrid(m) => m.cell_levels(),
            _ => Vec::new(),
        }
    }
}
