//! The case format: one RON file describes a scene, its physics and its outputs.
//! Every key is documented in `docs/case_reference.md`; unknown keys are errors.

use crate::error::CaseError;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The case-format version this build reads.
pub const CASE_VERSION: u32 = 1;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Case {
    /// Format version; must equal [`CASE_VERSION`].
    pub version: u32,
    /// Free-text name, used in outputs.
    #[serde(default)]
    pub name: String,
    /// Number of spatial dimensions: 2 or 3.
    pub dimension: usize,
    /// Initial particle spacing in m (fluid and walls alike).
    pub spacing_m: f64,
    /// Kernel support radius over spacing; the support radius is also the background-cell size.
    #[serde(default = "default_support_over_spacing")]
    pub support_over_spacing: f64,
    pub fluid: Fluid,
    /// Gravity vector in m/s^2, `dimension` entries.
    pub gravity_m_s2: Vec<f64>,
    pub tank: Tank,
    /// Boxes filled with fluid particles on a lattice of `spacing_m`.
    pub fluid_blocks: Vec<FluidBlock>,
    pub time: TimeControl,
    /// The time-integration scheme: `Isph` (projection method, the `ppe` and `solver` keys)
    /// or `Wcsph(..)` (weakly compressible, explicit).
    #[serde(default)]
    pub scheme: Scheme,
    /// Initial velocity of the fluid; default at rest.
    #[serde(default)]
    pub initial_velocity: Option<InitialVelocity>,
    #[serde(default)]
    pub ppe: PpeParams,
    #[serde(default)]
    pub solver: SolverChoice,
    /// Where the heavy kernels run: `Cpu` (default), `Gpu` (wgpu; an error without an
    /// adapter) or `Auto` (the GPU when one is found, else the CPU with a message).
    /// `--backend` on the command line overrides it.
    #[serde(default)]
    pub backend: BackendChoice,
    /// Settings of the GPU backend (ignored on the CPU): the sparse-matrix layout of the
    /// device solve and its particle operator, `gpu: (spmv: SlicedEll, operator: MatrixFree)`.
    #[serde(default)]
    pub gpu: GpuOptions,
    /// What a non-converged pressure solve does.
    #[serde(default)]
    pub on_solver_failure: FailurePolicy,
    /// Particle shifting; `None` disables it.
    #[serde(default)]
    pub shifting: Option<Shifting>,
    /// Include laminar viscosity (Morris et al. 1997). `false` drops the system from the schedule.
    #[serde(default = "default_true")]
    pub viscosity: bool,
    /// The particle Laplacian of the viscosity system: `Morris` (default), `Normalised`
    /// (Morris's sum divided by the particle's own second kernel moment; for flows with no
    /// free surface) or `Corrected` (the LSMPS least-squares Laplacian).
    #[serde(default)]
    pub viscous_laplacian: ViscousLaplacian,
    /// What velocity a tank-wall particle shows the viscosity system: `WallParticles`
    /// (default, the wall's own: the no-slip plane then lies near the first wall layer, half
    /// a spacing outside the face) or `Extrapolated` (Morris et al. 1997: the fluid velocity
    /// mirrored through the tank face, so the no-slip plane is the face).
    #[serde(default)]
    pub no_slip: NoSlip,
    /// Artificial viscosity coefficient alpha (Monaghan 1992): adds
    /// nu_art = alpha h c_ref / (2 (d + 2)) to nu in the viscosity system, with h half the
    /// support radius and c_ref = 10 sqrt(|g| H) (H the initial fluid height), the numerical
    /// sound speed a weakly compressible run of the scene would use. 0 disables it.
    #[serde(default = "default_artificial_viscosity")]
    pub artificial_viscosity_alpha: f64,
    #[serde(default)]
    pub output: OutputParams,
    #[serde(default)]
    pub probes: Vec<Probe>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Fluid {
    /// Rest density in kg/m^3.
    pub density_kg_m3: f64,
    /// Kinematic viscosity in m^2/s.
    pub kinematic_viscosity_m2_s: f64,
}

/// A rectangular tank `[0, size_m]` with walls of boundary particles outside it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Tank {
    /// Interior extent in m, `dimension` entries; the interior starts at the origin.
    pub size_m: Vec<f64>,
    /// Boundary-particle layers; default: enough to cover one support radius.
    #[serde(default)]
    pub wall_layers: Option<usize>,
    /// Put a lid on the tank (a wall at the top); default open.
    #[serde(default)]
    pub closed_top: bool,
    /// Periodic axes, `dimension` entries (default none): no walls on such an axis, and a
    /// particle leaving at `size_m` re-enters at 0.
    #[serde(default)]
    pub periodic: Vec<bool>,
}

/// The time-integration scheme. Both share the neighbour search, forces, predictor,
/// corrector, shifting, probes and outputs; they differ in where the pressure comes from.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub enum Scheme {
    /// Incompressible SPH by the projection method: the pressure solves the PPE (`ppe` and
    /// `solver` keys).
    #[default]
    Isph,
    /// Weakly compressible SPH: density by the continuity equation with delta-SPH density
    /// diffusion (Molteni & Colagrossi 2009; hydrostatic part removed as in Fourtakas et al.
    /// 2019), pressure by the Tait equation of state (Monaghan 1994), and the acoustic
    /// time-step limit.
    Wcsph {
        /// Numerical speed of sound c0 in m/s; default `speed_factor` times the reference
        /// speed max(sqrt(2 g H), largest initial speed).
        #[serde(default)]
        sound_speed_m_s: Option<f64>,
        #[serde(default = "default_speed_factor")]
        speed_factor: f64,
        /// Tait exponent gamma.
        #[serde(default = "default_tait_gamma")]
        gamma: f64,
        /// Density-diffusion coefficient delta (0 disables it).
        #[serde(default = "default_density_diffusion")]
        density_diffusion: f64,
        /// Acoustic limit: dt <= acoustic_cfl * spacing / (c0 + u_max).
        #[serde(default = "default_acoustic_cfl")]
        acoustic_cfl: f64,
    },
}

impl Scheme {
    pub fn name(&self) -> &'static str {
        match self {
            Scheme::Isph => "isph",
            Scheme::Wcsph { .. } => "wcsph",
        }
    }
}

/// A prescribed initial velocity field of the fluid.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub enum InitialVelocity {
    /// The same velocity everywhere, `dimension` entries in m/s.
    Uniform(Vec<f64>),
    /// The 2D Taylor-Green vortex (Taylor & Green 1937): u = -U cos(2 pi x / L) sin(2 pi y / L),
    /// v = U sin(2 pi x / L) cos(2 pi y / L), with its pressure
    /// p = -rho U^2 (cos(4 pi x / L) + cos(4 pi y / L)) / 4.
    TaylorGreen { speed_m_s: f64, wavelength_m: f64 },
}

impl InitialVelocity {
    /// Velocity and pressure (over density) at `x`.
    pub fn at(&self, x: &[f64]) -> (Vec<f64>, f64) {
        match self {
            InitialVelocity::Uniform(u) => (u.clone(), 0.0),
            InitialVelocity::TaylorGreen {
                speed_m_s: u,
                wavelength_m: l,
            } => {
                let k = 2.0 * std::f64::consts::PI / l;
                let (sx, cx) = (k * x[0]).sin_cos();
                let (sy, cy) = (k * x[1]).sin_cos();
                let p = -u * u * ((2.0 * k * x[0]).cos() + (2.0 * k * x[1]).cos()) / 4.0;
                (vec![-u * cx * sy, u * sx * cy], p)
            }
        }
    }
    /// Largest initial speed in m/s.
    pub fn max_speed_m_s(&self) -> f64 {
        match self {
            InitialVelocity::Uniform(u) => u.iter().map(|x| x * x).sum::<f64>().sqrt(),
            InitialVelocity::TaylorGreen { speed_m_s, .. } => speed_m_s.abs(),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FluidBlock {
    pub min_m: Vec<f64>,
    pub max_m: Vec<f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TimeControl {
    /// Simulated end time in s.
    pub end_s: f64,
    /// Largest time step in s.
    #[serde(default = "default_dt_max")]
    pub dt_max_s: f64,
    /// Velocity CFL number: dt <= cfl * spacing / u_max.
    #[serde(default = "default_cfl")]
    pub cfl: f64,
    /// Viscous limit: dt <= viscous * spacing^2 / nu.
    #[serde(default = "default_viscous")]
    pub viscous: f64,
    /// Body-force limit: dt <= force * sqrt(spacing / |a|max).
    #[serde(default = "default_force")]
    pub force: f64,
    /// How ISPH's projection step advances in time: `SemiImplicitEuler` (default, as
    /// published) or `KickDriftKick`.
    #[serde(default)]
    pub integrator: Integrator,
}

/// The time integration of the projection step (ISPH only).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum Integrator {
    /// Cummins & Rudman (1999, eqs. 10-11): the whole pressure kick at x^n,
    /// u^{n+1} = P(u^n + dt a), then x^{n+1} = x^n + dt u^{n+1}. The projection removes the
    /// part of the velocity that the motion made divergent, so every step loses the kinetic
    /// energy dt^2 |grad p / rho|^2: a first-order decay error (a vortex decays too fast).
    #[default]
    SemiImplicitEuler,
    /// Velocity Verlet with the pressure kick split in halves (the RATTLE order of
    /// constrained dynamics, Andersen 1983): half a kick with the carried pressure at x^n,
    /// the drift to x^{n+1}, a neighbour search there, and half a kick with the pressure
    /// that makes u^{n+1} divergence-free at x^{n+1}. The two halves' energy changes cancel
    /// to second order. The carried pressure is the mean of the new solve and the previous
    /// carried value, which damps the alternating pressure mode that the approximate
    /// projection otherwise lets grow. One more neighbour search per step.
    KickDriftKick,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PpeParams {
    /// Density-invariance relaxation coefficient alpha of stabilised ISPH
    /// (Asai et al. 2012): source += alpha (rho - rho0) / dt^2. 0 gives pure divergence-free ISPH.
    #[serde(default = "default_relaxation")]
    pub relaxation: f64,
    /// Shortest time scale of that relaxation, s: the source becomes
    /// alpha (rho - rho0) / (dt max(dt, relaxation_time_s)). Without it the time scale is the
    /// step, so halving dt (a finer resolution or a smaller CFL) makes the relaxation four
    /// times stiffer; at 80,000 particles the dam break blows up through it (BENCHMARKS.md).
    /// None: the step (Asai et al. 2012 as published).
    #[serde(default)]
    pub relaxation_time_s: Option<f64>,
    /// A fluid particle whose kernel-sum density is below this fraction of the lattice
    /// reference density is on the free surface (Dirichlet p = 0).
    #[serde(default = "default_free_surface_threshold")]
    pub free_surface_threshold: f64,
    /// The discrete divergence of u* in the source: `Difference` (default) or `Renormalised`.
    #[serde(default)]
    pub divergence: Divergence,
}

/// The discrete divergence of the PPE source.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum Divergence {
    /// sum_j V_j (u*_j - u*_i) . grad_i W_ij (Cummins & Rudman 1999): exact for linear fields
    /// only on a neighbourhood whose first kernel moment is the continuum's.
    #[default]
    Difference,
    /// The trace of the velocity gradient with the kernel-gradient renormalisation of Bonet &
    /// Lok (1999), the corrector's gradient: exact for linear fields on any neighbourhood.
    /// A divergence-free field sampled on disordered particles then has a discrete
    /// divergence of second order, not of the order of the disorder, so the projection does
    /// not alter it every step. Particles with wall neighbours keep the difference form,
    /// which the walls' ghost pressure is built for.
    Renormalised,
}

impl Default for PpeParams {
    fn default() -> Self {
        Self {
            relaxation: default_relaxation(),
            relaxation_time_s: None,
            free_surface_threshold: default_free_surface_threshold(),
            divergence: Divergence::Difference,
        }
    }
}

/// The pressure solver and its stopping rule.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub enum SolverChoice {
    /// Conjugate gradient, no preconditioner.
    Cg {
        #[serde(default = "default_tol")]
        tol: f64,
        #[serde(default = "default_max_iter")]
        max_iter: usize,
    },
    /// Conjugate gradient preconditioned by the matrix diagonal.
    JacobiCg {
        #[serde(default = "default_tol")]
        tol: f64,
        #[serde(default = "default_max_iter")]
        max_iter: usize,
    },
    /// Conjugate gradient preconditioned by the background-cell multigrid (additive form
    /// M = D^-1 + P V R; `levels` cell levels, the first being the neighbour-search cells).
    Mgcg {
        #[serde(default = "default_tol")]
        tol: f64,
        #[serde(default = "default_max_iter")]
        max_iter: usize,
        #[serde(default = "default_mg_levels")]
        levels: usize,
        #[serde(default = "default_smooth")]
        pre_smooth: usize,
        #[serde(default = "default_smooth")]
        post_smooth: usize,
        /// Damped-Jacobi weight of the smoother, in (0, 1].
        #[serde(default = "default_damping")]
        damping: f64,
        /// How the cell-level operators are built.
        #[serde(default)]
        cell_operator: CellOperator,
        /// How the cell cycle enters the preconditioner.
        #[serde(default)]
        cycle: MgCycle,
        /// V- or W-cycle over the cell levels.
        #[serde(default)]
        shape: MgShape,
    },
}

/// Cell-level operator of the background-cell multigrid.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum CellOperator {
    /// Finite-difference Laplacian (5-point in 2D, 7-point in 3D) re-discretised on every
    /// level from the cell classification (fluid unknown, Dirichlet free surface, Neumann wall),
    /// scaled to the particle operator, as in the source research.
    Rediscretised,
    /// Galerkin projection A_{k+1} = R A_k R^T with piecewise-constant R. The default: with
    /// the W-cycle its iteration count stays nearly flat from 16k to 1M particles, where the
    /// re-discretised levels over-correct (BENCHMARKS.md, level study).
    #[default]
    Galerkin,
}

/// Cycle shape over the cell levels: how often each level corrects from the next coarser.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum MgShape {
    /// One coarse correction per level.
    V,
    /// Two coarse corrections per level (cheap here: the cell levels are small next to the
    /// particle matrix).
    #[default]
    W,
}

impl MgShape {
    /// Coarse corrections per level and cycle (the cycle index gamma).
    pub fn cycle_index(self) -> usize {
        match self {
            MgShape::V => 1,
            MgShape::W => 2,
        }
    }
}

/// Where the compute kernels run (the `backend` key).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum BackendChoice {
    /// rayon on the host, f64.
    #[default]
    Cpu,
    /// wgpu compute shaders, f32 on the device (the pressure solve refines in f64).
    Gpu,
    /// The GPU if an adapter is found, else the CPU.
    Auto,
}

/// Settings of the GPU backend (the `gpu` key). A resource of the world, so that the
/// systems that can run on the device read where they run.
#[derive(
    Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq, bevy_ecs::prelude::Resource,
)]
#[serde(deny_unknown_fields)]
pub struct GpuOptions {
    /// How the device stores the PPE matrix and each multigrid level's operator.
    #[serde(default)]
    pub spmv: SpmvLayout,
    /// How the device solve applies the particle-level PPE operator.
    #[serde(default)]
    pub operator: DeviceOperator,
    /// Where the corrector's pressure gradient is computed under the GPU backend (ISPH; the
    /// WCSPH corrector stays on the host).
    #[serde(default)]
    pub corrector: StagePlace,
    /// Where the laminar viscosity (Morris et al. 1997; the `Morris` and `Normalised`
    /// Laplacians) is computed under the GPU backend; `Corrected` stays on the host.
    #[serde(default)]
    pub viscosity: StagePlace,
    /// Where the particle shifting (Lind et al. 2012) is computed under the GPU backend.
    #[serde(default)]
    pub shifting: StagePlace,
    /// Where the kernel-sum density of the free-surface detection and the search for
    /// detached fluid run under the GPU backend. On the device: the pair sum, and the
    /// search (kernels `anchor_sweep`, `anchor_collect`: the same particles as the host's
    /// search, from the device's list, so the list's index does not come to the host for
    /// it); the density and the threshold stay on the host in f64.
    #[serde(default)]
    pub free_surface: StagePlace,
    /// Where the PPE assembly's pair loops (the Laplacian's pair coefficients, the
    /// divergence of u*, the walls' ghost-pressure terms) run under the GPU backend. On the
    /// device, where the host forms the matrix (see `refinement`), it keeps it in f64: each
    /// diagonal is summed from the device's coefficients, so every row keeps its exact row
    /// sum; the right-hand side is formed from the device's sums and the density.
    #[serde(default)]
    pub ppe_assembly: StagePlace,
    /// Where the multigrid set-up takes its level-1 Galerkin product R A R^T (the largest
    /// part of the set-up) under the GPU backend: on the device from its f32 copy of the
    /// matrix (kernel `galerkin_level1`; summed in f32 in the host's order), or on the host
    /// in f64. The coarser levels' products stay on the host. The device needs a CSR matrix
    /// of its own: with `operator: MatrixFree` or `spmv: SlicedEll` the host takes it.
    #[serde(default)]
    pub galerkin: StagePlace,
    /// Where the pressure solve's f64 refinement takes its residual r = b - A x under the
    /// GPU backend: on the device (kernels `ppe_assemble_f64`, `residual_f64`; the f64
    /// diagonal summed from the device's f32 coefficients in the host's order, so the
    /// operator is the host's matrix), where the device forms the matrix (`operator`
    /// `DeviceAssembled`, `Auto`'s choice), the adapter has f64 in shaders and the domain
    /// is not closed; the host then forms no PPE rows and reads back no coefficients. Or on
    /// the host with its f64 matrix (always so elsewhere).
    #[serde(default)]
    pub refinement: StagePlace,
}

impl GpuOptions {
    /// Whether a stage or the solve's operator reads the neighbour list on the device: the
    /// pair stages placed there, or an operator formed from the particles (every choice but
    /// `Assembled`).
    pub fn reads_list_on_device(&self) -> bool {
        [
            self.corrector,
            self.viscosity,
            self.shifting,
            self.free_surface,
            self.ppe_assembly,
        ]
        .contains(&StagePlace::Device)
            || self.operator != DeviceOperator::Assembled
    }
}

/// Where a stage runs under the GPU backend (`gpu.corrector`, `gpu.viscosity`,
/// `gpu.shifting`, `gpu.free_surface`, `gpu.ppe_assembly`, `gpu.galerkin`,
/// `gpu.refinement`).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum StagePlace {
    /// On the device, in f32 with positions and the differenced fields split into two f32
    /// (kernels `pressure_gradient`, `viscosity`, `shifting`, `kernel_density`,
    /// `ppe_coefficients` and `ppe_source`); the host
    /// applies the result in f64.
    #[default]
    Device,
    /// On the host in f64, as under the CPU backend.
    Host,
}

/// The particle-level operator of the device solve (`gpu.operator`).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum DeviceOperator {
    /// The default: `DeviceAssembled` where it can run (`gpu.spmv` `Csr` or `VectorCsr`,
    /// and an adapter that binds the 9 storage buffers of its kernel), `Assembled`
    /// otherwise. Forming the matrix on the device takes the solve's uploads from 554 to
    /// 63 bytes per fluid particle-step on the 3D dam break at 28,830 particles (the
    /// step's from 1,666 to 1,176), and spares the host the matrix's f32 copy;
    /// BENCHMARKS.md, "The matrix formed on the device by default".
    #[default]
    Auto,
    /// The host's assembled matrix, converted to f32 and uploaded every step (in the layout
    /// of `gpu.spmv`).
    Assembled,
    /// No matrix on the device: every product evaluates the PPE's pair coefficients from
    /// the particles' positions and volumes and the neighbour list (kernel
    /// `ppe_matrix_free`). The multigrid levels and the host's f64 refinement still use the
    /// assembled matrix.
    MatrixFree,
    /// The matrix of `MatrixFree`'s operator formed on the device (kernel `ppe_assemble`,
    /// CSR) from the particles and the neighbour list the backend keeps there: the
    /// assembled product without the matrix's upload (8 bytes per nonzero). Needs
    /// `gpu.spmv` `Csr` or `VectorCsr`.
    DeviceAssembled,
}

impl DeviceOperator {
    /// The operator this choice stands for on a device laying its matrices out in `spmv`
    /// where `can_assemble` says whether the adapter has the device assembly's kernel
    /// (`Auto` resolved; the others are themselves).
    pub fn resolved(self, spmv: SpmvLayout, can_assemble: bool) -> DeviceOperator {
        match self {
            DeviceOperator::Auto if can_assemble && spmv != SpmvLayout::SlicedEll => {
                DeviceOperator::DeviceAssembled
            }
            DeviceOperator::Auto => DeviceOperator::Assembled,
            other => other,
        }
    }
}

/// Device storage of a sparse matrix, and so the kernel of its product (`gpu.spmv`).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum SpmvLayout {
    /// Compressed rows, one thread per row ("scalar CSR"): neighbouring threads read
    /// entries a whole row apart.
    #[default]
    Csr,
    /// Sliced ELLPACK with slices of 32 rows (SELL-32-1; Kreutzer et al. 2014, SIAM J. Sci.
    /// Comput. 36(5) C401): each slice is padded to its longest row and stored column-major,
    /// so the 32 threads of a slice read 32 consecutive words at every step. Rows are in cell
    /// order, so the rows of a slice are neighbouring particles of similar neighbour counts.
    SlicedEll,
    /// Compressed rows with 8 threads per row ("vector CSR"; Bell & Garland 2009, SC'09):
    /// the threads of a row read consecutive entries and sum in workgroup memory.
    VectorCsr,
}

/// Where the cell cycle sits in the preconditioner.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum MgCycle {
    /// M^-1 = D^-1 + P V R (the research's form): one diagonal scaling plus a cell V-cycle.
    #[default]
    Additive,
    /// A V-cycle whose finest level is the particles: Jacobi on the particle matrix before
    /// and after the cell correction.
    Multiplicative,
}

impl Default for SolverChoice {
    fn default() -> Self {
        SolverChoice::Cg {
            tol: default_tol(),
            max_iter: default_max_iter(),
        }
    }
}

impl SolverChoice {
    pub fn tolerance(&self) -> f64 {
        match self {
            SolverChoice::Cg { tol, .. }
            | SolverChoice::JacobiCg { tol, .. }
            | SolverChoice::Mgcg { tol, .. } => *tol,
        }
    }
    pub fn max_iterations(&self) -> usize {
        match self {
            SolverChoice::Cg { max_iter, .. }
            | SolverChoice::JacobiCg { max_iter, .. }
            | SolverChoice::Mgcg { max_iter, .. } => *max_iter,
        }
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum FailurePolicy {
    /// Stop the run with an error naming the step.
    #[default]
    Abort,
    /// Keep the last iterate, warn, and count the failure in the summary.
    Warn,
}

/// Particle shifting schemes.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub enum Shifting {
    /// Fickian shifting (Lind et al. 2012, J. Comput. Phys. 231, eq. 13) with the
    /// velocity-scaled diffusion coefficient D = coefficient * h * |u| * dt of
    /// Skillen et al. 2013; at the free surface only the tangential part is kept.
    Lind {
        #[serde(default = "default_shift_coefficient")]
        coefficient: f64,
        /// Largest shift per step, as a fraction of the spacing.
        #[serde(default = "default_shift_max")]
        max_fraction_of_spacing: f64,
        /// Correct the velocity of a shifted particle to its new position by the Taylor
        /// expansion u' = u + (dr . grad) u (Lind et al. 2012, eq. 14; Xu et al. 2009).
        #[serde(default)]
        correct_velocity: bool,
        /// The speed in D = coefficient h |u| dt: the particle's own (Skillen et al. 2013) or
        /// the largest fluid speed of the step, which keeps shifting active at stagnation
        /// points, where the strain of a vortex flow disorders the particles most.
        #[serde(default)]
        speed: ShiftSpeed,
        /// R of the tensile term of Lind et al. (2012, eqs. 21-24), after Monaghan (2000):
        /// each neighbour's share of grad C is weighted by 1 + R (W_ij / W(dx))^4. The kernel
        /// gradient vanishes as two particles meet, so without the term a close pair barely
        /// pushes itself apart; with R = 0.2 (Lind et al.'s value) a pair at a twentieth of
        /// a spacing repels about twice as strongly as a neighbour one spacing away
        /// (Wendland C2, 2.6 spacings of support). With the term the shift also loses its
        /// part into a wall within one spacing of it. In the dam break to T = 3.5 it keeps
        /// the closest pair at 0.65-0.71 spacings from a/25 to a/200 (0.022-0.106 without
        /// it) and lowers the front error (BENCHMARKS.md, "The tensile term"); without it a
        /// pair that collapses at small steps blows the dam break up. 0 (the key's default,
        /// Lind's shifting without the term) unless set; the shipped dam-break cases set
        /// 0.2.
        #[serde(default)]
        tensile_correction: f64,
    },
}

/// The particle Laplacian of the viscosity system.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum ViscousLaplacian {
    /// Morris, Fox & Zhu (1997, eq. 8) as published: exact for quadratic fields only where
    /// the neighbourhood's second kernel moment is that of the continuum (the viscous
    /// acceleration of the Taylor-Green field on a perfect lattice is 3.4-3.6 % off at 2.6
    /// spacings of support, 1.1-1.5 % at 3.2; `tests/consistent_operators.rs`).
    #[default]
    Morris,
    /// Morris's sum divided by s_i = -(1/d) sum_j V_j F_ij r_ij^2, the particle's own second
    /// moment (1 in the continuum), so that the Laplacian of |x|^2 is exactly 2d on any
    /// neighbourhood (and of any quadratic field where the second-moment tensor is
    /// isotropic; on a strained lattice only its trace is corrected): the corrective normalisation of CSPM (Chen, Beraun & Carney 1999, Int.
    /// J. Numer. Methods Eng. 46) in its scalar form. A truncated support (free surface)
    /// would be amplified, so s_i is not taken below one half.
    Normalised,
    /// The least-squares Laplacian of LSMPS (Tamai & Koshizuka 2014, Comput. Part. Mech. 1):
    /// the gradient and Hessian of each velocity component fitted to the neighbours by
    /// kernel-weighted least squares on the quadratic Taylor polynomial, and the Laplacian
    /// the Hessian's trace. Exact for quadratic fields on any neighbourhood that determines
    /// them, an anisotropic (strained) one included, which the scalar normalisation is not.
    /// Not pairwise antisymmetric, so momentum is not conserved to round-off. Where the fit
    /// is singular (fewer than 5 or 9 well-placed neighbours) the normalised sum is used.
    Corrected,
}

/// The no-slip condition of the viscosity system at the tank walls.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum NoSlip {
    /// Wall particles enter with the wall's velocity.
    #[default]
    WallParticles,
    /// Wall particle b seen from fluid particle a enters with u_w - (d_b / d_a)(u_a - u_w),
    /// d the distances to the tank face (Morris, Fox & Zhu 1997), so that the
    /// interpolated velocity vanishes on the face. The factor 1 + d_b / d_a is capped at 2
    /// (the first wall layer mirrors the first fluid layer exactly; Adami, Hu & Adams 2012
    /// cap it at 1.5: on the Poiseuille case at t = 0.225 s, 3.6 % high against 2.5 % at 2
    /// with the Morris Laplacian, and 0.09 % at 2 with the normalised one) so that a fluid particle close to the face
    /// does not see a stiff wall. Wall particles inside the tank (a gate) keep their own
    /// velocity.
    Extrapolated,
}

/// Which speed scales the shifting coefficient.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum ShiftSpeed {
    #[default]
    Particle,
    Largest,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OutputParams {
    /// Probe sampling interval in s; 0 samples every step.
    #[serde(default = "default_probe_interval")]
    pub probe_interval_s: f64,
    /// Interval in s between particle frames (Rerun recording and VTK files); the initial
    /// and the final state are always written.
    #[serde(default = "default_frame_interval")]
    pub frame_interval_s: f64,
    /// The field that colours the particles in the Rerun recording and the PNG snapshot.
    #[serde(default)]
    pub color_by: ColorField,
    /// Write `recording.rrd` (Rerun).
    #[serde(default = "default_true")]
    pub rerun: bool,
    /// Write VTK files (`frames/*.vtu` and `particles.pvd`) for ParaView.
    #[serde(default = "default_true")]
    pub vtk: bool,
    /// Write `snapshot.png` and one `probe_<name>.png` per probe at the end of the run.
    #[serde(default = "default_true")]
    pub pictures: bool,
    /// Measured or analytic data drawn beside a probe in its chart.
    #[serde(default)]
    pub probe_references: Vec<ProbeReference>,
}

impl Default for OutputParams {
    fn default() -> Self {
        Self {
            probe_interval_s: default_probe_interval(),
            frame_interval_s: default_frame_interval(),
            color_by: ColorField::default(),
            rerun: true,
            vtk: true,
            pictures: true,
            probe_references: Vec::new(),
        }
    }
}

/// A per-particle field that can colour the particles.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
pub enum ColorField {
    /// Pressure in Pa.
    #[default]
    Pressure,
    /// Speed |u| in m/s.
    Speed,
    /// Particle kind: fluid, wall or dummy.
    Kind,
    /// Free-surface flag of the last step.
    FreeSurface,
    /// Number of neighbours within the support radius.
    Neighbours,
}

impl ColorField {
    pub const ALL: [ColorField; 5] = [
        ColorField::Pressure,
        ColorField::Speed,
        ColorField::Kind,
        ColorField::FreeSurface,
        ColorField::Neighbours,
    ];
    /// The field's name in the outputs (Rerun components, VTK arrays, `--color-by`).
    pub fn name(self) -> &'static str {
        match self {
            ColorField::Pressure => "pressure_pa",
            ColorField::Speed => "speed_m_s",
            ColorField::Kind => "kind",
            ColorField::FreeSurface => "free_surface",
            ColorField::Neighbours => "neighbours",
        }
    }
    pub fn from_name(name: &str) -> Option<ColorField> {
        Self::ALL
            .into_iter()
            .find(|f| f.name() == name || format!("{f:?}").eq_ignore_ascii_case(name))
    }
}

/// Reference data for one probe, read from a CSV file: `time_column` times `time_unit_s` is
/// the time in s, `value_column` times `value_unit` the probe's value in SI units. Rows whose
/// `filter_column` does not equal `filter_value` are skipped (when a filter is given).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ProbeReference {
    /// The probe's name.
    pub probe: String,
    /// CSV file; a relative path is relative to the case file.
    pub file: String,
    pub time_column: String,
    pub value_column: String,
    #[serde(default = "default_one")]
    pub time_unit_s: f64,
    #[serde(default = "default_one")]
    pub value_unit: f64,
    #[serde(default)]
    pub filter_column: Option<String>,
    #[serde(default)]
    pub filter_value: Option<String>,
    /// Legend label.
    pub label: String,
}

/// A measurement written to `probes.csv` as one column.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub enum Probe {
    /// Pressure in Pa at a point. `on_wall: false`: Shepard-normalised SPH interpolation of the
    /// fluid pressure. `on_wall: true`: the wall-pressure estimate of Adami et al. 2012
    /// (J. Comput. Phys. 231, eq. 27), which adds the hydrostatic part between the fluid
    /// particles and the wall point, as a pressure sensor in the wall would read.
    Pressure {
        name: String,
        at_m: Vec<f64>,
        #[serde(default)]
        on_wall: bool,
    },
    /// Water height in m above the floor at horizontal position `x_m`: the top of the highest
    /// fluid particle within one spacing of x.
    WaterHeight { name: String, x_m: f64 },
    /// Surge front in m from the back wall (x = 0): the largest x of fluid particle centres
    /// less than two spacings above the floor, plus half a spacing.
    Front { name: String },
    /// One velocity component (`axis`: 0 = x, 1 = y, 2 = z) in m/s at a point: the
    /// Shepard-normalised SPH interpolation of the fluid velocity.
    Velocity {
        name: String,
        at_m: Vec<f64>,
        axis: usize,
    },
}

impl Probe {
    pub fn name(&self) -> &str {
        match self {
            Probe::Pressure { name, .. }
            | Probe::WaterHeight { name, .. }
            | Probe::Front { name }
            | Probe::Velocity { name, .. } => name,
        }
    }
}

fn default_true() -> bool {
    true
}
fn default_speed_factor() -> f64 {
    // Density fluctuations scale as (u / c)^2: c = 10 u keeps them near 1 % (Monaghan 1994).
    10.0
}
fn default_tait_gamma() -> f64 {
    7.0
}
fn default_density_diffusion() -> f64 {
    // The usual delta-SPH value (Antuono et al. 2010; Marrone et al. 2011).
    0.1
}
fn default_acoustic_cfl() -> f64 {
    // Monaghan 1992 and most WCSPH codes use about 0.25 h / c; with h = 1.3 dx here that is
    // about 0.3 dx / c.
    0.3
}
fn default_artificial_viscosity() -> f64 {
    // Measured: still water 0.4 m deep at dx = 5 mm develops a growing mode at the wall
    // contact lines with water's nu = 1e-6 alone, and stays at rest with nu_art ~ 1e-4 or more;
    // alpha = 0.02 gives 3e-4 there and 1.6e-4 m^2/s in the default dam break.
    0.02
}
fn default_support_over_spacing() -> f64 {
    // 2.6 spacings (h = 1.3 dx in the usual h notation): about 21 neighbours in 2D,
    // enough for a stable Laplacian without paying for a wider support.
    2.6
}
fn default_dt_max() -> f64 {
    1e-3
}
fn default_cfl() -> f64 {
    // ISPH has no acoustic limit; 0.2 keeps the shift per step well under a spacing.
    0.2
}
fn default_viscous() -> f64 {
    0.125
}
fn default_force() -> f64 {
    0.25
}
fn default_relaxation() -> f64 {
    // Small: enough to stop density drift without the pressure noise of density-only ISPH.
    0.01
}
fn default_free_surface_threshold() -> f64 {
    // Flags the outermost particle layer (density ratio about 0.6-0.8) and not the second
    // (about 0.97 or more), for the default support of 2.6 spacings.
    0.9
}
fn default_mg_levels() -> usize {
    3
}
fn default_smooth() -> usize {
    2
}
fn default_damping() -> f64 {
    // The classic weight for Jacobi on the 5-point Laplacian (smooths the upper half of the
    // spectrum by a factor 1/3 or better; Briggs et al. 2000, sec. 2.5).
    2.0 / 3.0
}
fn default_tol() -> f64 {
    1e-8
}
fn default_max_iter() -> usize {
    2000
}
fn default_shift_coefficient() -> f64 {
    2.0
}
fn default_shift_max() -> f64 {
    0.2
}
fn default_probe_interval() -> f64 {
    0.0
}

impl Case {
    /// Read, parse and validate a case file. Errors name the file and the line and column
    /// (syntax, unknown key, wrong type) or the key (inconsistent values).
    pub fn load(path: &Path) -> Result<Case, CaseError> {
        Self::load_with_overrides(path, &[])
    }

    /// As [`Case::load`], then apply `KEY=VALUE` overrides (dotted path, RON value).
    pub fn load_with_overrides(path: &Path, overrides: &[String]) -> Result<Case, CaseError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| CaseError::Io {
            file: file.clone(),
            message: e.to_string(),
        })?;
        let mut case = Self::parse(&text, &file)?;
        // Reference files are named relative to the case file; keep them absolute so the
        // resolved case (case.ron, checkpoints) still finds them from anywhere.
        let case_dir = path.parent().unwrap_or(Path::new("."));
        for reference in &mut case.output.probe_references {
            let joined = case_dir.join(&reference.file);
            let absolute = std::path::absolute(&joined).unwrap_or(joined);
            reference.file = absolute.display().to_string();
        }
        for item in overrides {
            case = crate::overrides::apply(&case, item).map_err(|message| CaseError::Override {
                file: file.clone(),
                item: item.clone(),
                message,
            })?;
        }
        case.validated(&file)
    }

    /// Parse and validate RON text; errors name `file` (a case file, or where the text came
    /// from, such as a checkpoint).
    pub fn from_text(text: &str, file: &str) -> Result<Case, CaseError> {
        Self::parse(text, file)?.validated(file)
    }

    fn validated(self, file: &str) -> Result<Case, CaseError> {
        self.validate()
            .map_err(|(key, message)| CaseError::Invalid {
                file: file.to_string(),
                key,
                message,
            })?;
        Ok(self)
    }

    /// Parse RON text (not yet validated).
    pub fn parse(text: &str, file: &str) -> Result<Case, CaseError> {
        ron::from_str::<Case>(text).map_err(|e| CaseError::Syntax {
            file: file.to_string(),
            line: e.span.start.line,
            column: e.span.start.col,
            message: e.code.to_string(),
        })
    }

    /// Check values for consistency. Returns the offending key and why.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |key: &str, msg: String| Err((key.to_string(), msg));
        if self.version != CASE_VERSION {
            return bad(
                "version",
                format!(
                    "this build reads case version {CASE_VERSION}, the file says {}",
                    self.version
                ),
            );
        }
        if self.dimension != 2 && self.dimension != 3 {
            return bad(
                "dimension",
                format!("must be 2 or 3, got {}", self.dimension),
            );
        }
        if self.gpu.operator == DeviceOperator::DeviceAssembled
            && self.gpu.spmv == SpmvLayout::SlicedEll
        {
            return bad(
                "gpu.operator",
                "DeviceAssembled forms a CSR matrix on the device: it needs gpu.spmv Csr or \
                 VectorCsr, not SlicedEll (the sliced layout is built on the host)"
                    .into(),
            );
        }
        let d = self.dimension;
        if !(self.spacing_m.is_finite() && self.spacing_m > 0.0) {
            return bad(
                "spacing_m",
                format!("must be a positive length in m, got {}", self.spacing_m),
            );
        }
        if !(self.support_over_spacing.is_finite()
            && self.support_over_spacing >= 1.5
            && self.support_over_spacing <= 4.0)
        {
            return bad(
                "support_over_spacing",
                format!(
                    "must lie in [1.5, 4] spacings, got {}",
                    self.support_over_spacing
                ),
            );
        }
        if !(self.fluid.density_kg_m3 > 0.0 && self.fluid.density_kg_m3.is_finite()) {
            return bad(
                "fluid.density_kg_m3",
                format!("must be positive, got {}", self.fluid.density_kg_m3),
            );
        }
        if !(self.fluid.kinematic_viscosity_m2_s >= 0.0
            && self.fluid.kinematic_viscosity_m2_s.is_finite())
        {
            return bad(
                "fluid.kinematic_viscosity_m2_s",
                format!(
                    "must be zero or positive, got {}",
                    self.fluid.kinematic_viscosity_m2_s
                ),
            );
        }
        if !(self.artificial_viscosity_alpha >= 0.0 && self.artificial_viscosity_alpha.is_finite())
        {
            return bad(
                "artificial_viscosity_alpha",
                format!(
                    "must be zero or positive, got {}",
                    self.artificial_viscosity_alpha
                ),
            );
        }
        check_len("gravity_m_s2", &self.gravity_m_s2, d)?;
        check_len("tank.size_m", &self.tank.size_m, d)?;
        for (k, s) in self.tank.size_m.iter().enumerate() {
            if !(s.is_finite() && *s > 0.0) {
                return bad(
                    "tank.size_m",
                    format!("entry {k} must be positive, got {s}"),
                );
            }
        }
        let support = self.spacing_m * self.support_over_spacing;
        if let Some(k) = self.tank.size_m.iter().position(|s| *s < 2.0 * support) {
            return bad(
                "tank.size_m",
                format!(
                    "entry {k} ({} m) is smaller than two support radii ({} m): the support radius does not fit the cell grid",
                    self.tank.size_m[k],
                    2.0 * support
                ),
            );
        }
        let cells: f64 = self.tank.size_m.iter().map(|s| s / support + 8.0).product();
        if cells > 5e8 {
            return bad(
                "spacing_m",
                format!("the cell grid would need {cells:.3e} cells; use a larger spacing"),
            );
        }
        if let Some(layers) = self.tank.wall_layers {
            if (layers as f64) * self.spacing_m < support * 0.999 {
                return bad(
                    "tank.wall_layers",
                    format!("{layers} layers do not cover one support radius ({support} m)"),
                );
            }
        }
        if self.fluid_blocks.is_empty() {
            return bad("fluid_blocks", "no fluid: give at least one block".into());
        }
        for (b, block) in self.fluid_blocks.iter().enumerate() {
            let key = format!("fluid_blocks[{b}]");
            check_len(&format!("{key}.min_m"), &block.min_m, d)?;
            check_len(&format!("{key}.max_m"), &block.max_m, d)?;
            for k in 0..d {
                if !(block.min_m[k] < block.max_m[k]) {
                    return bad(&key, format!("min_m[{k}] must be below max_m[{k}]"));
                }
                if block.min_m[k] < -1e-12 || block.max_m[k] > self.tank.size_m[k] + 1e-12 {
                    return bad(
                        &key,
                        format!(
                            "fluid outside the tank on axis {k}: [{}, {}] m is not inside [0, {}] m",
                            block.min_m[k], block.max_m[k], self.tank.size_m[k]
                        ),
                    );
                }
                if block.max_m[k] - block.min_m[k] < self.spacing_m {
                    return bad(
                        &key,
                        format!("thinner than one spacing on axis {k}: no fluid particles"),
                    );
                }
            }
        }
        let t = &self.time;
        for (key, v) in [
            ("time.end_s", t.end_s),
            ("time.dt_max_s", t.dt_max_s),
            ("time.cfl", t.cfl),
            ("time.viscous", t.viscous),
            ("time.force", t.force),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(key, format!("must be positive, got {v}"));
            }
        }
        if !(self.ppe.relaxation >= 0.0 && self.ppe.relaxation.is_finite()) {
            return bad(
                "ppe.relaxation",
                format!("must be zero or positive, got {}", self.ppe.relaxation),
            );
        }
        if let Some(t) = self.ppe.relaxation_time_s {
            if !(t.is_finite() && t > 0.0) {
                return bad(
                    "ppe.relaxation_time_s",
                    format!("must be a positive time in s, got {t}"),
                );
            }
        }
        if !(self.ppe.free_surface_threshold > 0.0 && self.ppe.free_surface_threshold < 1.0) {
            return bad(
                "ppe.free_surface_threshold",
                format!(
                    "must lie in (0, 1), got {}",
                    self.ppe.free_surface_threshold
                ),
            );
        }
        let (tol, max_iter) = (self.solver.tolerance(), self.solver.max_iterations());
        if !(tol > 0.0 && tol < 1.0) {
            return bad("solver.tol", format!("must lie in (0, 1), got {tol}"));
        }
        if max_iter == 0 {
            return bad("solver.max_iter", "must be at least 1".into());
        }
        if let SolverChoice::Mgcg {
            levels,
            pre_smooth,
            post_smooth,
            damping,
            ..
        } = &self.solver
        {
            let grid = self.cell_grid();
            let most = grid.supported_levels();
            if *levels == 0 || *levels > most {
                return bad(
                    "solver.levels",
                    format!(
                        "must lie in 1..={most} for this case's {} background cells (each level merges 2 cells per axis until one cell is left), got {levels}",
                        grid.dims[..self.dimension]
                            .iter()
                            .map(|d| d.to_string())
                            .collect::<Vec<_>>()
                            .join(" x ")
                    ),
                );
            }
            if !(*damping > 0.0 && *damping <= 1.0) {
                return bad(
                    "solver.damping",
                    format!("must lie in (0, 1] (damped Jacobi), got {damping}"),
                );
            }
            if pre_smooth != post_smooth || *pre_smooth == 0 {
                return bad(
                    "solver.pre_smooth",
                    "pre_smooth and post_smooth must be equal and at least 1 (a symmetric V-cycle keeps the preconditioner SPD)".into(),
                );
            }
        }
        if !self.tank.periodic.is_empty() && self.tank.periodic.len() != d {
            return bad(
                "tank.periodic",
                format!(
                    "needs {d} entries (dimension {d}), got {}",
                    self.tank.periodic.len()
                ),
            );
        }
        let axes = self.periodic_axes();
        for k in (0..d).filter(|&k| axes[k]) {
            let length = self.tank.size_m[k];
            let per_spacing = length / self.spacing_m;
            if (per_spacing - per_spacing.round()).abs() > 1e-6 * per_spacing.max(1.0) {
                return bad(
                    "tank.periodic",
                    format!(
                        "periodic axis {k}: the length {length} m must be a whole number of spacings ({per_spacing:.4} spacings of {} m), so the lattice tiles the period",
                        self.spacing_m
                    ),
                );
            }
            if length / support < 3.0 {
                return bad(
                    "tank.periodic",
                    format!(
                        "periodic axis {k}: the length {length} m must hold at least three support radii ({} m)",
                        3.0 * support
                    ),
                );
            }
        }
        if axes.iter().any(|a| *a) {
            let grid = self.cell_grid();
            for k in (0..d).filter(|&k| axes[k]) {
                let cells = self.tank.size_m[k] / grid.cell_size_m;
                if (cells - cells.round()).abs() > 1e-6 * cells {
                    return bad(
                        "tank.periodic",
                        format!(
                            "periodic lengths must be whole multiples of one cell size: axis {k} holds {cells:.4} cells of {} m",
                            grid.cell_size_m
                        ),
                    );
                }
            }
            if let SolverChoice::Mgcg {
                cell_operator: CellOperator::Rediscretised,
                ..
            } = &self.solver
            {
                return bad(
                    "solver.cell_operator",
                    "Rediscretised cell levels do not wrap around periodic axes; use Galerkin"
                        .into(),
                );
            }
        }
        if self.time.integrator == Integrator::KickDriftKick {
            if matches!(self.scheme, Scheme::Wcsph { .. }) {
                return bad(
                    "time.integrator",
                    "KickDriftKick splits the kick of ISPH's pressure solve; WCSPH has none (use SemiImplicitEuler)"
                        .into(),
                );
            }
            if !self.fills_closed_domain() {
                return bad(
                    "time.integrator",
                    "KickDriftKick is for a fluid that fills a closed domain (periodic or walled on every side); \
                     with a free surface it is not stable (measured: the 2D dam break at a/100 blows up before \
                     T = 3.5, BENCHMARKS.md); use SemiImplicitEuler"
                        .into(),
                );
            }
        }
        if let Scheme::Wcsph {
            sound_speed_m_s,
            speed_factor,
            gamma,
            density_diffusion,
            acoustic_cfl,
        } = &self.scheme
        {
            if let Some(c) = sound_speed_m_s {
                if !(c.is_finite() && *c > 0.0) {
                    return bad(
                        "scheme.sound_speed_m_s",
                        format!("must be a positive speed in m/s, got {c}"),
                    );
                }
            }
            for (key, v) in [
                ("scheme.speed_factor", *speed_factor),
                ("scheme.gamma", *gamma),
                ("scheme.acoustic_cfl", *acoustic_cfl),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return bad(key, format!("must be positive, got {v}"));
                }
            }
            if !(density_diffusion.is_finite() && *density_diffusion >= 0.0) {
                return bad(
                    "scheme.density_diffusion",
                    format!("must be zero or positive, got {density_diffusion}"),
                );
            }
            if self.wcsph_sound_speed_m_s() <= 0.0 {
                return bad(
                    "scheme.sound_speed_m_s",
                    "no reference speed (no gravity and no initial velocity): give sound_speed_m_s"
                        .into(),
                );
            }
        }
        match &self.initial_velocity {
            Some(InitialVelocity::Uniform(u)) => check_len("initial_velocity", u, d)?,
            Some(InitialVelocity::TaylorGreen {
                speed_m_s,
                wavelength_m,
            }) => {
                if d != 2 {
                    return bad("initial_velocity", "TaylorGreen is a 2D field".into());
                }
                if !(speed_m_s.is_finite() && wavelength_m.is_finite() && *wavelength_m > 0.0) {
                    return bad(
                        "initial_velocity",
                        "TaylorGreen needs a finite speed_m_s and a positive wavelength_m".into(),
                    );
                }
            }
            None => {}
        }
        if let Some(Shifting::Lind {
            coefficient,
            max_fraction_of_spacing,
            tensile_correction,
            ..
        }) = &self.shifting
        {
            if !(*tensile_correction >= 0.0 && tensile_correction.is_finite()) {
                return bad(
                    "shifting.tensile_correction",
                    format!("must be zero or positive, got {tensile_correction}"),
                );
            }
            if !(*coefficient >= 0.0 && coefficient.is_finite()) {
                return bad(
                    "shifting.coefficient",
                    format!("must be zero or positive, got {coefficient}"),
                );
            }
            if !(*max_fraction_of_spacing > 0.0 && *max_fraction_of_spacing <= 1.0) {
                return bad(
                    "shifting.max_fraction_of_spacing",
                    format!("must lie in (0, 1], got {max_fraction_of_spacing}"),
                );
            }
        }
        if !(self.output.probe_interval_s >= 0.0 && self.output.probe_interval_s.is_finite()) {
            return bad("output.probe_interval_s", "must be zero or positive".into());
        }
        if !(self.output.frame_interval_s > 0.0 && self.output.frame_interval_s.is_finite()) {
            return bad(
                "output.frame_interval_s",
                "must be a positive time in s".into(),
            );
        }
        for (r, reference) in self.output.probe_references.iter().enumerate() {
            let key = format!("output.probe_references[{r}]");
            if !self.probes.iter().any(|p| p.name() == reference.probe) {
                return bad(
                    &format!("{key}.probe"),
                    format!("names no probe of this case: {:?}", reference.probe),
                );
            }
            if !(reference.time_unit_s.is_finite() && reference.value_unit.is_finite()) {
                return bad(&key, "time_unit_s and value_unit must be finite".into());
            }
            if reference.filter_column.is_some() != reference.filter_value.is_some() {
                return bad(&key, "filter_column and filter_value go together".into());
            }
        }
        let mut names = std::collections::HashSet::new();
        for (p, probe) in self.probes.iter().enumerate() {
            let key = format!("probes[{p}]");
            if probe.name().is_empty() || probe.name().contains(',') || probe.name() == "t" {
                return bad(
                    &key,
                    format!(
                        "name {:?} must be non-empty, without commas, and not \"t\"",
                        probe.name()
                    ),
                );
            }
            if !names.insert(probe.name().to_string()) {
                return bad(&key, format!("probe name {:?} is used twice", probe.name()));
            }
            if let Probe::Pressure { at_m, .. } = probe {
                check_len(&format!("{key}.at_m"), at_m, d)?;
            }
            if let Probe::Velocity { at_m, axis, .. } = probe {
                check_len(&format!("{key}.at_m"), at_m, d)?;
                if *axis >= d {
                    return bad(
                        &format!("{key}.axis"),
                        format!("must be below the dimension {d}, got {axis}"),
                    );
                }
            }
        }
        Ok(())
    }

    /// Kinematic viscosity of the viscosity system: physical plus artificial, in m^2/s.
    pub fn effective_viscosity_m2_s(&self) -> f64 {
        let h = 0.5 * self.support_radius_m();
        let (g, height) = (self.gravity_norm_m_s2(), self.initial_fluid_height_m());
        let c_ref = 10.0 * (g * height).sqrt();
        self.fluid.kinematic_viscosity_m2_s
            + self.artificial_viscosity_alpha * h * c_ref / (2.0 * (self.dimension as f64 + 2.0))
    }

    /// |g| in m/s^2.
    pub fn gravity_norm_m_s2(&self) -> f64 {
        self.gravity_m_s2.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    /// Height of the initial fluid above the floor (top of the highest block), in m.
    pub fn initial_fluid_height_m(&self) -> f64 {
        self.fluid_blocks
            .iter()
            .map(|b| b.max_m.get(1).copied().unwrap_or(0.0))
            .fold(0.0, f64::max)
    }

    /// Which axes are periodic (`tank.periodic`, false where not given).
    pub fn periodic_axes(&self) -> [bool; 3] {
        let mut axes = [false; 3];
        for (k, p) in self.tank.periodic.iter().enumerate().take(3) {
            axes[k] = *p;
        }
        axes
    }

    /// The fluid fills a closed domain (every axis periodic or walled on both sides, and the
    /// blocks cover the whole tank): there is no free surface, so none is detected even where
    /// particle disorder thins the kernel sum (a periodic vortex's stagnation points).
    pub fn fills_closed_domain(&self) -> bool {
        let d = self.dimension;
        let axes = self.periodic_axes();
        let closed = (0..d).all(|k| axes[k] || k != 1 || self.tank.closed_top);
        let tank: f64 = self.tank.size_m.iter().product();
        let fluid: f64 = self
            .fluid_blocks
            .iter()
            .map(|b| (0..d).map(|k| b.max_m[k] - b.min_m[k]).product::<f64>())
            .sum();
        closed && fluid >= tank * (1.0 - 1e-9)
    }

    /// Reference speed of the scene: max(sqrt(2 g H), largest initial speed), in m/s.
    pub fn reference_speed_m_s(&self) -> f64 {
        let (g, height) = (self.gravity_norm_m_s2(), self.initial_fluid_height_m());
        let free_fall = if self.periodic_axes()[1] {
            0.0
        } else {
            (2.0 * g * height).sqrt()
        };
        free_fall.max(
            self.initial_velocity
                .as_ref()
                .map_or(0.0, |v| v.max_speed_m_s()),
        )
    }

    /// The WCSPH speed of sound c0 in m/s (0 for ISPH).
    pub fn wcsph_sound_speed_m_s(&self) -> f64 {
        match &self.scheme {
            Scheme::Isph => 0.0,
            Scheme::Wcsph {
                sound_speed_m_s,
                speed_factor,
                ..
            } => sound_speed_m_s.unwrap_or(speed_factor * self.reference_speed_m_s()),
        }
    }

    pub fn support_radius_m(&self) -> f64 {
        self.spacing_m * self.support_over_spacing
    }

    /// The background-cell grid: covers the tank and its walls, with head room above an open
    /// tank (particles beyond the grid are clamped into its edge cells). Its cells are the
    /// neighbour-search cells and level 1 of the multigrid.
    pub fn cell_grid(&self) -> crate::grid::CellGrid {
        let d = self.dimension;
        let dx = self.spacing_m;
        let pad = self.wall_layers() as f64 * dx;
        let axes = self.periodic_axes();
        let support = self.support_radius_m();
        // On a periodic axis the grid spans exactly one period, in whole cells no smaller
        // than the support radius.
        let cell_size = match (0..d).find(|&k| axes[k]) {
            Some(k) => {
                let length = self.tank.size_m[k];
                length / (length / support).floor().max(1.0)
            }
            None => support,
        };
        let min: Vec<f64> = (0..d).map(|k| if axes[k] { 0.0 } else { -pad }).collect();
        let max: Vec<f64> = (0..d)
            .map(|k| {
                if axes[k] {
                    return self.tank.size_m[k];
                }
                let extra = if k == 1 && !self.tank.closed_top {
                    self.tank.size_m[1] * 0.5
                } else {
                    0.0
                };
                self.tank.size_m[k] + pad + extra
            })
            .collect();
        let mut grid = crate::grid::CellGrid::new(d, &min, &max, cell_size);
        for k in (0..d).filter(|&k| axes[k]) {
            grid.dims[k] = ((self.tank.size_m[k] / cell_size).round() as usize).max(1);
        }
        if axes.iter().any(|a| *a) && (0..d).all(|k| !axes[k] || grid.dims[k] >= 3) {
            grid = grid.with_periodic(axes);
        }
        grid
    }

    /// Boundary-particle layers: the case's value or enough to cover one support radius.
    pub fn wall_layers(&self) -> usize {
        self.tank
            .wall_layers
            .unwrap_or_else(|| (self.support_over_spacing - 1e-9).ceil() as usize)
    }
}

fn default_frame_interval() -> f64 {
    0.01
}

fn default_one() -> f64 {
    1.0
}

fn check_len(key: &str, v: &[f64], d: usize) -> Result<(), (String, String)> {
    if v.len() != d {
        return Err((
            key.to_string(),
            format!("needs {d} entries (dimension {d}), got {}", v.len()),
        ));
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err((
            key.to_string(),
            "entries must be finite numbers".to_string(),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `gpu.operator: Auto` forms the matrix on the device where the layout is CSR and the
    /// adapter has the kernel, and uploads the host's otherwise; a named operator is kept.
    #[test]
    fn the_default_device_operator_resolves_by_layout_and_adapter() {
        use DeviceOperator::*;
        assert_eq!(GpuOptions::default().operator, Auto);
        assert_eq!(Auto.resolved(SpmvLayout::Csr, true), DeviceAssembled);
        assert_eq!(Auto.resolved(SpmvLayout::VectorCsr, true), DeviceAssembled);
        assert_eq!(Auto.resolved(SpmvLayout::SlicedEll, true), Assembled);
        assert_eq!(Auto.resolved(SpmvLayout::Csr, false), Assembled);
        for op in [Assembled, MatrixFree, DeviceAssembled] {
            assert_eq!(op.resolved(SpmvLayout::SlicedEll, false), op);
        }
    }
}
