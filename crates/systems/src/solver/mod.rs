//! Linear solvers for the pressure Poisson equation. A solver takes the assembled matrix,
//! the right-hand side and an initial guess, and calls the compute backend for every vector
//! kernel. Preconditioners are a separate trait, so the background-cell multigrid is just
//! another [`Preconditioner`].

pub mod cg;
pub mod device;
pub mod mgcg;

pub use cg::{ConjugateGradient, IdentityPreconditioner, JacobiPreconditioner};
pub use mgcg::{CellClass, Level1Product, MultigridPreconditioner};

use gpu::ComputeBackend;
use sim_core::case::SolverChoice;
use sim_core::linalg::{CsrMatrix, SystemMatrix};
use thiserror::Error;

/// Stopping rule and options of an iterative solve.
#[derive(Clone, Debug, PartialEq)]
pub struct SolveParams {
    /// Stop when ||b - A x|| <= tol ||b||.
    pub tol: f64,
    pub max_iter: usize,
    /// Record ||r_k|| / ||b|| at every iteration in [`SolveInfo::residual_history`].
    pub record_history: bool,
}

impl Default for SolveParams {
    fn default() -> Self {
        Self {
            tol: 1e-8,
            max_iter: 2000,
            record_history: false,
        }
    }
}

/// What a solve did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SolveInfo {
    pub iterations: usize,
    /// Final ||b - A x|| / ||b|| (0 for b = 0).
    pub relative_residual: f64,
    pub residual_history: Vec<f64>,
    /// Wall time of the preconditioner setup (the multigrid hierarchy build), s.
    pub preconditioner_setup_s: f64,
    /// The preconditioner lost positive definiteness (r.z <= 0) and the solve finished with
    /// Jacobi-PCG from the last iterate.
    pub fell_back_to_jacobi: bool,
    /// GPU solves only (0 on the CPU): upload, device iteration and host refinement times,
    /// s, and the refinement passes.
    pub device_upload_s: f64,
    pub device_iterate_s: f64,
    pub host_refinement_s: f64,
    pub refinement_passes: usize,
    /// GPU solves with the matrix-free operator: it uploaded its own neighbour list (no
    /// resident copy of the step's list was on the device).
    pub operator_list_uploaded: bool,
    /// As `operator_list_uploaded`, for the particles' positions: no records of them were
    /// on the device from the pair stages.
    pub operator_positions_uploaded: bool,
}

/// What the background-cell multigrid needs to know of the particles: the level-1
/// (neighbour-search) cell of every unknown, and which other cells hold free-surface fluid
/// (Dirichlet) or boundary particles (Neumann).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CellGeometry {
    pub dimension: usize,
    pub cell_size_m: f64,
    /// Mean volume of the unknown particles, m^d (scales the re-discretised operator).
    pub particle_volume_m3: f64,
    pub cell_of_unknown: Vec<[i32; 3]>,
    /// Cells holding fluid particles on the free surface (p = 0), as (cell, particles) for
    /// each run of such particles in one cell; a cell may hold more than one run.
    pub free_surface_cells: Vec<([i32; 3], u32)>,
    /// Cells holding wall or dummy particles, as (cell, particles) for each run of them in
    /// one cell; a cell may hold more than one run. (One entry per particle was 12 B per
    /// wall particle, about 0.9 M of them at 1 M fluid, only to be merged by cell again.)
    pub wall_cells: Vec<([i32; 3], u32)>,
}

impl CellGeometry {
    pub fn memory_bytes(&self) -> usize {
        self.cell_of_unknown.capacity() * 12
            + (self.free_surface_cells.capacity() + self.wall_cells.capacity()) * 16
    }
}

#[derive(Clone, Debug, Error, PartialEq)]
pub enum SolveError {
    #[error("no convergence: relative residual {} after {} iterations (tolerance {tol})", .info.relative_residual, .info.iterations)]
    NoConvergence { info: SolveInfo, tol: f64 },
    #[error("breakdown at iteration {iteration}: {what} (the matrix is not symmetric positive definite)")]
    Breakdown {
        iteration: usize,
        what: &'static str,
    },
    #[error("non-finite value in the {what}")]
    NonFinite { what: &'static str },
    #[error("GPU device: {0}")]
    Device(String),
}

/// A solver for A x = b with A symmetric positive definite. `x` holds the initial guess on
/// entry and the solution on exit (the last iterate on `NoConvergence`).
pub trait PressureSolver: Send + Sync {
    fn name(&self) -> String;
    fn params(&self) -> &SolveParams;
    fn solve(
        &mut self,
        a: &CsrMatrix,
        b: &[f64],
        x: &mut [f64],
        backend: &dyn ComputeBackend,
    ) -> Result<SolveInfo, SolveError>;
    /// As [`PressureSolver::solve`] for a system given as a [`SystemMatrix`]: a solver that
    /// [`PressureSolver::solves_without_host_matrix`] also takes one whose matrix only the
    /// device holds; the others need the host's.
    fn solve_system(
        &mut self,
        a: SystemMatrix<'_>,
        b: &[f64],
        x: &mut [f64],
        backend: &dyn ComputeBackend,
    ) -> Result<SolveInfo, SolveError> {
        match a {
            SystemMatrix::Host(a) => self.solve(a, b, x, backend),
            SystemMatrix::OnDevice { .. } => Err(SolveError::Device(format!(
                "{} needs the host's PPE matrix, and the host formed none",
                self.name()
            ))),
        }
    }
    /// Whether the next system can be solved with no host matrix (the GPU backend's device
    /// solve forming the matrix and taking the refinement's residual itself,
    /// `gpu.refinement: Device`), so that the PPE assembly need not form its rows. Asked
    /// before the assembly; `closed_domain` is the next system's.
    fn solves_without_host_matrix(&self, _closed_domain: bool) -> bool {
        false
    }
    /// Bytes of scratch memory the solver holds.
    fn memory_bytes(&self) -> usize;
    /// Bytes the solver holds on a GPU device (0 for host solvers).
    fn device_bytes(&self) -> usize {
        0
    }
    /// Bytes of that held by a multigrid hierarchy (0 without one).
    fn hierarchy_bytes(&self) -> usize {
        0
    }
    /// Solves whose multigrid took its level-1 Galerkin product on the device (0 for host
    /// solvers; see `gpu.galerkin`).
    fn device_level1_products(&self) -> usize {
        0
    }
    /// Whether the solver uses the background cells (geometric multigrid).
    fn wants_cells(&self) -> bool {
        false
    }
    /// The cell geometry of the unknowns, before `solve`.
    fn set_geometry(&mut self, _geometry: CellGeometry) {}
    /// Whether the next system is a closed domain's (no free surface: singular up to a
    /// constant, see `ppe_assembly`), before `solve`.
    fn set_closed_domain(&mut self, _closed: bool) {}
    /// Whether the solver applies the PPE from the particles (the device's matrix-free
    /// operator) and so needs [`PressureSolver::set_particles`] before each `solve`.
    fn wants_particles(&self) -> bool {
        false
    }
    /// The particles, neighbour list and unknowns the next system was assembled from.
    fn set_particles(
        &mut self,
        _particles: &gpu::device::operator::PpeParticles<'_>,
    ) -> Result<(), SolveError> {
        Ok(())
    }
    /// The multigrid levels of the last solve, finest first (empty without a multigrid).
    fn cell_levels(&self) -> Vec<CellLevelView> {
        Vec::new()
    }
}

/// The cells of one multigrid level and their classes, for visual debugging: coordinates in
/// this level's cell units (a level-k cell spans 2^(k-1) neighbour-search cells per axis).
#[derive(Clone, Debug, Default)]
pub struct CellLevelView {
    pub cell_size_m: f64,
    pub cells: Vec<([i32; 3], mgcg::CellClass)>,
}

/// M^-1 applied as `z = M^-1 r`; must be symmetric positive definite for CG.
pub trait Preconditioner: Send + Sync {
    fn name(&self) -> &'static str;
    /// Called once per matrix, before the iterations.
    fn setup(&mut self, a: &CsrMatrix);
    /// z = M^-1 r for the matrix `a` given to the last `setup`.
    fn apply(&mut self, a: &CsrMatrix, r: &[f64], z: &mut [f64], backend: &dyn ComputeBackend);
    fn memory_bytes(&self) -> usize {
        0
    }
    /// See [`PressureSolver::hierarchy_bytes`].
    fn hierarchy_bytes(&self) -> usize {
        0
    }
    /// See [`PressureSolver::wants_cells`].
    fn wants_cells(&self) -> bool {
        false
    }
    fn set_geometry(&mut self, _geometry: CellGeometry) {}
    /// See [`PressureSolver::cell_levels`].
    fn cell_levels(&self) -> Vec<CellLevelView> {
        Vec::new()
    }
}

/// The stopping rule of the solver a case asks for.
pub fn solve_params_of(choice: &SolverChoice) -> SolveParams {
    let (tol, max_iter) = match choice {
        SolverChoice::Cg { tol, max_iter }
        | SolverChoice::JacobiCg { tol, max_iter }
        | SolverChoice::Mgcg { tol, max_iter, .. } => (*tol, *max_iter),
    };
    SolveParams {
        tol,
        max_iter,
        record_history: false,
    }
}

/// The background-cell multigrid a `Mgcg` choice asks for (None for the other solvers).
pub fn multigrid_of(choice: &SolverChoice) -> Option<MultigridPreconditioner> {
    match choice {
        SolverChoice::Mgcg {
            levels,
            pre_smooth,
            post_smooth,
            damping,
            cell_operator,
            cycle,
            shape,
            ..
        } => Some(
            MultigridPreconditioner::new(*levels, *pre_smooth, *post_smooth)
                .with_damping(*damping)
                .with_operator(*cell_operator)
                .with_cycle(*cycle)
                .with_shape(*shape),
        ),
        _ => None,
    }
}

/// The solver a case asks for.
pub fn solver_from_choice(choice: &SolverChoice) -> Box<dyn PressureSolver> {
    let params = solve_params_of(choice);
    match (choice, multigrid_of(choice)) {
        (_, Some(mg)) => Box::new(ConjugateGradient::new(params, mg)),
        (SolverChoice::JacobiCg { .. }, None) => Box::new(ConjugateGradient::new(
            params,
            JacobiPreconditioner::default(),
        )),
        _ => Box::new(ConjugateGradient::new(params, IdentityPreconditioner)),
    }
}
