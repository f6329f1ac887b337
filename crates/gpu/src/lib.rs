//! Compute backends. The scheduled systems call the heavy kernels (sparse matrix-vector
//! product, dot products and vector updates, the neighbour-list build) through the
//! [`Backend`] resource, so a device implementation plugs in without touching the physics.
//! Two implementations: [`CpuBackend`] (rayon, f64) and [`WgpuBackend`] (WGSL compute
//! kernels through wgpu, f32 on the device: Vulkan, Metal or DX12). The device backend also
//! carries the resident pressure solver ([`device::pcg::DevicePcg`]): CG with the
//! background-cell multigrid whose every iteration stays on the device.

pub mod cpu;
pub mod device;

pub use cpu::CpuBackend;
pub use device::backend::WgpuBackend;
pub use device::density::DensityQuery;
pub use device::detached::{Detached, DetachedQuery};
pub use device::divergence::DivergenceQuery;
pub use device::gradient::GradientQuery;
pub use device::list::{FluidResults, PairParticles, ParticleRecords};
pub use device::ppe::{PpeQuery, PpeTerms};
pub use device::shifting::shift_correction_words;
pub use device::shifting::{ShiftQuery, Shifts};
pub use device::viscosity::ViscosityQuery;
pub use device::{GpuContext, GpuError};

use bevy_ecs::prelude::*;
use sim_core::grid::CellGrid;
use sim_core::linalg::CsrMatrix;
use sim_core::resources::NeighbourList;

/// What a neighbour-list build reads: the cell-sorted positions (`dim` coordinates per
/// particle, flattened), each particle's cell, which particles want a list, the grid and
/// each cell's (first, end) particle range, and the radius. Where the ranges are the runs
/// of `cell_of` (each occupied cell's particles one run, as the schedule sorts them), a GPU
/// backend sends only the runs and forms both on the device (kernel `cell_runs`).
#[derive(Clone, Copy)]
pub struct NeighbourQuery<'a> {
    pub positions: &'a [f64],
    pub dim: usize,
    pub cell_of: &'a [u32],
    pub wants: &'a [bool],
    pub grid: &'a CellGrid,
    pub cell_range: &'a [(u32, u32)],
    pub radius_m: f64,
    /// The particles' volumes and kinds, where the caller has them: a GPU backend whose
    /// pair stages read the list on the device then uploads the particles' records the
    /// stages read (their split positions relative to the grid's origin, volumes and fluid
    /// flags, [`device::list::PairArrays::upload_records`]) and forms the search's
    /// cell-relative coordinates from them on the device (kernel `cell_offsets`), instead
    /// of uploading f32 coordinates of its own that no stage reads; the first stage finds
    /// the records there. `None`, or a backend whose stages are on the host: the
    /// coordinates go up (12 B per 3D particle).
    pub records: Option<SearchRecords<'a>>,
}

/// What the pair stages' records hold besides the positions, in the search's order
/// ([`NeighbourQuery::records`]).
#[derive(Clone, Copy)]
pub struct SearchRecords<'a> {
    pub volume_m3: &'a [f64],
    pub kind: &'a [sim_core::components::ParticleKind],
}

/// Words `first..first + dim` of each fluid particle's packed results, spread over every
/// particle of `p` (zeros for a boundary particle), in f64.
fn spread(
    packed: &FluidResults,
    p: &PairParticles<'_>,
    first: usize,
) -> Result<Vec<f64>, GpuError> {
    let mut out = Vec::new();
    packed.expand_into(p.kind, first..first + p.dim, &mut out)?;
    Ok(out)
}

/// Kernels a backend provides. Reductions must not depend on the thread count, so that runs
/// with 1 and N threads agree bit for bit.
pub trait ComputeBackend: Send + Sync {
    fn name(&self) -> &'static str;
    /// The concrete backend, for callers that need its own methods (tests, benchmarks).
    fn as_any(&self) -> &dyn std::any::Any;
    /// `a . b`
    fn dot(&self, a: &[f64], b: &[f64]) -> f64;
    /// `y += alpha x`
    fn axpy(&self, alpha: f64, x: &[f64], y: &mut [f64]);
    /// `y = x + beta y`
    fn xpby(&self, x: &[f64], beta: f64, y: &mut [f64]);
    /// `y = d ∘ x` (elementwise product; the Jacobi preconditioner)
    fn hadamard(&self, d: &[f64], x: &[f64], y: &mut [f64]);
    /// `y = A x`
    fn spmv(&self, a: &CsrMatrix, x: &[f64], y: &mut [f64]);
    /// Neighbours within `q.radius_m` of every particle with `q.wants[i]`. A device backend
    /// fails where the search's arrays do not fit the device (the CPU backend never fails).
    fn neighbour_list(&self, q: &NeighbourQuery<'_>) -> Result<NeighbourList, GpuError>;
    /// As [`ComputeBackend::neighbour_list`], written into `out` (last step's list). The
    /// default frees `out` before the new list is built, so two lists are never alive at
    /// once; the CPU backend also reuses its allocation. After an error `out` is an empty
    /// list: nothing half-built is left for a stage to read.
    fn neighbour_list_into(
        &self,
        q: &NeighbourQuery<'_>,
        out: &mut NeighbourList,
    ) -> Result<(), GpuError> {
        *out = NeighbourList::default();
        *out = self.neighbour_list(q)?;
        Ok(())
    }
    /// The kernel-sum density's pair sum of every particle (sum_j (1 - q_ij)^4 (1 + 4 q_ij),
    /// zero for boundary particles) computed by this backend, or `None` where the host
    /// computes the density (the CPU backend). The GPU backend computes it on the device.
    fn kernel_sums(&self, _q: &DensityQuery<'_>) -> Option<Result<Vec<f64>, GpuError>> {
        None
    }
    /// As [`ComputeBackend::kernel_sums`], into `out` (the caller's, kept between steps, so
    /// that no step maps a fresh array).
    fn kernel_sums_into(
        &self,
        q: &DensityQuery<'_>,
        out: &mut Vec<f64>,
    ) -> Option<Result<(), GpuError>> {
        Some(self.kernel_sums(q)?.map(|v| *out = v))
    }
    /// The fluid particles that no path of fluid neighbours joins to a free-surface particle
    /// (what `free_surface::anchor_detached_groups` marks on the host), found by this
    /// backend from its own copy of the list, or `None` where the host searches (the CPU
    /// backend). The GPU backend searches on the device.
    fn detached_fluid(&self, _q: &DetachedQuery<'_>) -> Option<Result<Detached, GpuError>> {
        None
    }
    /// The velocity divergence div u_i = sum_j V_j (u_j - u_i) . grad_i W_ij of every
    /// particle (zero for boundary particles) computed by this backend from its own copy of
    /// the list, or `None` where the host computes it (the CPU backend): the run's per-step
    /// diagnostic, so that recording it does not bring the list to the host.
    fn velocity_divergence(&self, _q: &DivergenceQuery<'_>) -> Option<Result<Vec<f64>, GpuError>> {
        None
    }
    /// As [`ComputeBackend::velocity_divergence`], into `out` (the caller's, kept between
    /// steps).
    fn velocity_divergence_into(
        &self,
        q: &DivergenceQuery<'_>,
        out: &mut Vec<f64>,
    ) -> Option<Result<(), GpuError>> {
        Some(self.velocity_divergence(q)?.map(|v| *out = v))
    }
    /// The PPE assembly's pair terms (every neighbour entry's Laplacian coefficient, each
    /// particle's divergence of u* and wall sum) computed by this backend into `out` (the
    /// caller's, kept between steps), or `None` where the host assembles in f64 (the CPU
    /// backend). The GPU backend computes them on the device; the host still forms the
    /// matrix's diagonal and the right-hand side in f64.
    fn ppe_terms(&self, _q: &PpeQuery<'_>, _out: &mut PpeTerms) -> Option<Result<(), GpuError>> {
        None
    }
    /// The corrector's pressure gradient of every fluid particle computed by this backend,
    /// packed into `out` (the caller's, kept between steps): words 0..dim of
    /// [`FluidResults::per`] for each fluid particle in the particles' order, read in place
    /// with [`FluidResults::for_each_fluid`]; or `None` where the backend leaves it to the
    /// host's f64 code (the CPU backend). The GPU backend computes it on the device.
    fn pressure_gradient_into(
        &self,
        _q: &GradientQuery<'_>,
        _out: &mut FluidResults,
    ) -> Option<Result<(), GpuError>> {
        None
    }
    /// As [`ComputeBackend::pressure_gradient_into`], spread over every particle (`dim`
    /// entries each, zero for boundary particles) in a fresh array.
    fn pressure_gradient(&self, q: &GradientQuery<'_>) -> Option<Result<Vec<f64>, GpuError>> {
        let mut packed = FluidResults::default();
        let ran = self.pressure_gradient_into(q, &mut packed)?;
        Some(ran.and_then(|()| spread(&packed, &q.particles, 0)))
    }
    /// The laminar viscous acceleration of every fluid particle computed by this backend,
    /// packed into `out` as [`ComputeBackend::pressure_gradient_into`]'s gradient, or `None`
    /// where the host computes it.
    fn viscous_acceleration_into(
        &self,
        _q: &ViscosityQuery<'_>,
        _out: &mut FluidResults,
    ) -> Option<Result<(), GpuError>> {
        None
    }
    /// As [`ComputeBackend::viscous_acceleration_into`], spread over every particle (`dim`
    /// entries each, zero for boundary particles) in a fresh array.
    fn viscous_acceleration(&self, q: &ViscosityQuery<'_>) -> Option<Result<Vec<f64>, GpuError>> {
        let mut packed = FluidResults::default();
        let ran = self.viscous_acceleration_into(q, &mut packed)?;
        Some(ran.and_then(|()| spread(&packed, &q.particles, 0)))
    }
    /// Each fluid particle's shift and velocity correction (particle shifting) computed by
    /// this backend, packed into `out` (words 0..dim the shift, [`shift_correction_words`]
    /// the correction where `q.correct_velocity` asks for it), or `None` where the host
    /// computes them.
    fn shift_into(
        &self,
        _q: &ShiftQuery<'_>,
        _out: &mut FluidResults,
    ) -> Option<Result<(), GpuError>> {
        None
    }
    /// As [`ComputeBackend::shift_into`], spread over every particle (`dim` entries each,
    /// zero for boundary particles) in fresh arrays; the corrections are zero where
    /// `q.correct_velocity` does not ask for them.
    fn shift(&self, q: &ShiftQuery<'_>) -> Option<Result<Shifts, GpuError>> {
        let mut packed = FluidResults::default();
        let ran = self.shift_into(q, &mut packed)?;
        Some(ran.and_then(|()| {
            let shift = spread(&packed, &q.particles, 0)?;
            let dim = q.particles.dim;
            let corrections = if q.correct_velocity {
                spread(&packed, &q.particles, shift_correction_words(dim).start)?
            } else {
                vec![0.0; shift.len()]
            };
            Ok((shift, corrections))
        }))
    }
    /// Handles on this backend's device copy of `list` (its latest neighbour build, kept on
    /// the device), for a reader on the same device that would otherwise upload the list
    /// (the solve's matrix-free operator); `None` where it holds no copy of this list. The
    /// request itself keeps the builds from now on resident, as a device stage does.
    fn resident_list(&self, _list: &NeighbourList) -> Option<device::list::DeviceList> {
        None
    }
    /// Keep every neighbour build's list on the device from now on, its index coming to the
    /// host only when a host reader asks (`NeighbourList::index`), as after the first
    /// device stage that reads it: a run whose stages read the list on the device says so
    /// at set-up, so that its first step's build is not read back whole and each stage's
    /// copy uploaded again. No effect on a backend without a device.
    fn keep_neighbour_lists(&self) {}
    /// Handles on this backend's device records of the particles `p` (the pair stages'
    /// shared `xhi`/`xlo`: the split positions with the volumes and with the fluid flags,
    /// [`device::list::PairArrays::upload_positions`]), where the last upload was of these
    /// particles, for a reader on the same device that would otherwise upload them (the
    /// solve's matrix-free or device-assembled operator); `None` otherwise.
    fn resident_records(&self, _p: &PairParticles<'_>) -> Option<[device::DeviceArray; 2]> {
        None
    }
    /// Device memory this backend holds between calls (the device stages' arrays and the resident neighbour list), bytes; the
    /// pressure solver counts its own.
    fn device_bytes(&self) -> usize {
        0
    }
    /// The device this backend runs on, if it is a GPU backend: the pressure solve uses it
    /// to keep its vectors resident.
    fn device(&self) -> Option<std::sync::Arc<GpuContext>> {
        None
    }
}

/// The backend the systems use, as an ECS resource.
#[derive(Resource)]
pub struct Backend(pub Box<dyn ComputeBackend>);

impl Backend {
    /// The backend a case or the command line asks for. `Gpu` with no adapter is an error
    /// naming the cause; `Auto` falls back to the CPU with a message on stderr.
    pub fn choose(choice: BackendChoice) -> Result<Self, GpuError> {
        match choice {
            BackendChoice::Cpu => Ok(Backend(Box::new(CpuBackend))),
            BackendChoice::Gpu => Ok(Backend(Box::new(WgpuBackend::shared()?))),
            BackendChoice::Auto => match WgpuBackend::shared() {
                Ok(b) => Ok(Backend(Box::new(b))),
                Err(e) => {
                    eprintln!("note: no GPU backend ({e}); running on the CPU");
                    Ok(Backend(Box::new(CpuBackend)))
                }
            },
        }
    }
}

pub use sim_core::case::BackendChoice;

impl Default for Backend {
    fn default() -> Self {
        Backend(Box::new(CpuBackend))
    }
}

impl std::ops::Deref for Backend {
    type Target = dyn ComputeBackend;
    fn deref(&self) -> &Self::Target {
        self.0.as_ref()
    }
}
