//! ECS resources: parameters, time, the packed particle arrays of the hot loops, the grid
//! index, the PPE system, solver statistics, timers, faults and probe records.

use crate::case::{
    Case, Divergence, FailurePolicy, Integrator, NoSlip, Probe, Scheme, Shifting, SolverChoice,
    ViscousLaplacian,
};
use crate::components::ParticleKind;
use crate::grid::{CellGrid, Periodic};
use crate::kernel::WendlandC2;
use crate::linalg::CsrMatrix;
use crate::vector::Vector;
use bevy_ecs::prelude::*;
use std::time::Instant;

/// Physical and numerical parameters resolved from the case.
#[derive(Resource, Clone, Debug)]
pub struct SimParams<V: Vector> {
    pub spacing_m: f64,
    pub kernel: WendlandC2,
    pub rest_density_kg_m3: f64,
    /// Physical plus artificial kinematic viscosity (see `Case::effective_viscosity_m2_s`).
    pub kinematic_viscosity_m2_s: f64,
    pub viscous_laplacian: ViscousLaplacian,
    pub no_slip: NoSlip,
    pub gravity_m_s2: V,
    /// Particle volume spacing^D in m^D.
    pub particle_volume_m: f64,
    /// Kernel-sum density of a particle deep inside a perfect lattice (fluid or boundary
    /// neighbours alike): the reference for the free-surface test and the relaxation term,
    /// so that lattice discretisation error is not read as compression.
    pub lattice_density_kg_m3: f64,
    pub tank_size_m: V,
    /// Height of the initial fluid above the floor (top of the highest block), for the
    /// gravity-wave speed sqrt(g H) of the time-step rule.
    pub initial_fluid_height_m: f64,
    pub closed_top: bool,
    pub dt_max_s: f64,
    pub cfl: f64,
    pub viscous_coefficient: f64,
    pub force_coefficient: f64,
    pub relaxation: f64,
    /// Shortest time scale of the density relaxation (`ppe.relaxation_time_s`), s.
    pub relaxation_time_s: Option<f64>,
    pub free_surface_threshold: f64,
    pub divergence: Divergence,
    /// The projection step's time integration (`time.integrator`).
    pub integrator: Integrator,
    pub solver: SolverChoice,
    pub on_solver_failure: FailurePolicy,
    pub shifting: Option<Shifting>,
    pub probes: Vec<Probe>,
    pub probe_interval_s: f64,
    pub end_time_s: f64,
    /// Periodic axes; pair loops take r_i - r_j from `periodic.separation`.
    pub periodic: Periodic,
    pub scheme: Scheme,
    /// WCSPH speed of sound c0 in m/s (0 under ISPH).
    pub sound_speed_m_s: f64,
    /// The fluid fills a closed domain: no free surface is detected.
    pub fills_closed_domain: bool,
}

impl<V: Vector> SimParams<V> {
    pub fn from_case(case: &Case) -> Self {
        let d = V::DIM;
        let spacing = case.spacing_m;
        let kernel = WendlandC2::new(case.support_radius_m(), d);
        let volume = spacing.powi(d as i32);
        let rho0 = case.fluid.density_kg_m3;
        Self {
            spacing_m: spacing,
            kernel,
            rest_density_kg_m3: rho0,
            kinematic_viscosity_m2_s: case.effective_viscosity_m2_s(),
            viscous_laplacian: case.viscous_laplacian,
            no_slip: case.no_slip,
            gravity_m_s2: V::from_slice(&case.gravity_m_s2),
            particle_volume_m: volume,
            lattice_density_kg_m3: rho0 * lattice_kernel_sum(&kernel, spacing, d) * volume,
            tank_size_m: V::from_slice(&case.tank.size_m),
            initial_fluid_height_m: case.initial_fluid_height_m(),
            closed_top: case.tank.closed_top,
            dt_max_s: case.time.dt_max_s,
            cfl: case.time.cfl,
            viscous_coefficient: case.time.viscous,
            force_coefficient: case.time.force,
            relaxation: case.ppe.relaxation,
            relaxation_time_s: case.ppe.relaxation_time_s,
            free_surface_threshold: case.ppe.free_surface_threshold,
            divergence: case.ppe.divergence,
            integrator: case.time.integrator,
            solver: case.solver.clone(),
            on_solver_failure: case.on_solver_failure,
            shifting: case.shifting.clone(),
            probes: case.probes.clone(),
            probe_interval_s: case.output.probe_interval_s,
            end_time_s: case.time.end_s,
            periodic: case.cell_grid().periodic,
            scheme: case.scheme.clone(),
            sound_speed_m_s: case.wcsph_sound_speed_m_s(),
            fills_closed_domain: case.fills_closed_domain(),
        }
    }

    /// r_i - r_j, through the nearest periodic image where an axis is periodic.
    #[inline]
    pub fn separation(&self, ri: V, rj: V) -> V {
        self.periodic.separation(ri, rj)
    }

    pub fn particle_mass_kg(&self) -> f64 {
        self.rest_density_kg_m3 * self.particle_volume_m
    }
}

/// Sum of W over a square or cubic lattice of `spacing` around a lattice point (itself included).
pub fn lattice_kernel_sum(kernel: &WendlandC2, spacing: f64, dim: usize) -> f64 {
    let n = (kernel.support_m / spacing).ceil() as i64 + 1;
    let mut sum = 0.0;
    let zr = if dim == 3 { -n..=n } else { 0..=0 };
    for z in zr {
        for y in -n..=n {
            for x in -n..=n {
                let r = spacing * ((x * x + y * y + z * z) as f64).sqrt();
                sum += kernel.w(r);
            }
        }
    }
    sum
}

/// Simulated time and step.
#[derive(Resource, Clone, Debug, Default)]
pub struct SimClock {
    pub time_s: f64,
    pub step: u64,
    /// Time step chosen for the step in progress (or the last one).
    pub dt_s: f64,
    /// Which limit chose dt: "cfl", "viscous", "force" or "max".
    pub dt_limit: &'static str,
    /// The dt the step rule chose before it was shortened to land on the end time (equal to
    /// `dt_s` on every other step): the time scale of the PPE's density relaxation.
    pub dt_rule_s: f64,
}

/// Packed, cell-sorted particle data: the hot loops' view of the particle components.
/// Index `i` is the particle's position along the Morton curve of its cell for this step.
#[derive(Resource, Clone, Debug, Default)]
pub struct ParticleArrays<V: Vector> {
    pub entity: Vec<Entity>,
    pub kind: Vec<ParticleKind>,
    pub position: Vec<V>,
    pub velocity: Vec<V>,
    /// Intermediate velocity u* of the projection method.
    pub velocity_star: Vec<V>,
    /// Non-pressure acceleration (gravity, viscosity, user forces) in m/s^2.
    pub acceleration: Vec<V>,
    pub pressure: Vec<f64>,
    pub density: Vec<f64>,
    pub volume: Vec<f64>,
    /// Boundary normal (into the fluid); zero for fluid.
    pub normal: Vec<V>,
    pub free_surface: Vec<bool>,
    /// Linear index of the particle's cell.
    pub cell: Vec<u32>,
}

impl<V: Vector> ParticleArrays<V> {
    pub fn len(&self) -> usize {
        self.position.len()
    }
    pub fn is_empty(&self) -> bool {
        self.position.is_empty()
    }
    pub fn memory_bytes(&self) -> usize {
        let v = std::mem::size_of::<V>();
        self.entity.capacity() * std::mem::size_of::<Entity>()
            + self.kind.capacity()
            + (self.position.capacity()
                + self.velocity.capacity()
                + self.velocity_star.capacity()
                + self.acceleration.capacity()
                + self.normal.capacity())
                * v
            + (self.pressure.capacity() + self.density.capacity() + self.volume.capacity()) * 8
            + self.free_surface.capacity()
            + self.cell.capacity() * 4
    }
}

/// The background-cell grid and, per cell, the range of sorted particles it holds.
#[derive(Resource, Clone, Debug)]
pub struct GridIndex {
    pub grid: CellGrid,
    /// `cell_range[c].0..cell_range[c].1` are the sorted particles of linear cell `c`
    /// (a contiguous run, since particles are sorted by the Morton code of their cell).
    pub cell_range: Vec<(u32, u32)>,
}

impl GridIndex {
    pub fn memory_bytes(&self) -> usize {
        self.cell_range.capacity() * 8
    }
}

/// Where a neighbour list's index lies until a host reader first asks for it: a GPU backend
/// builds the list on its device, and the device stages read it there, so the index comes
/// to the host only where a host stage, an output or a probe reads it
/// ([`NeighbourList::index`]).
pub trait DeferredIndex: Send + Sync {
    /// Read the index (`entries` words) into `out`, resized to fit. A device that fails to
    /// read back panics, as a readback at build time would.
    fn read_into(&self, entries: usize, out: &mut Vec<u32>);
}

/// Neighbours within the support radius (self excluded), CSR by particle: the neighbours of
/// particle i are `index()[start[i]..start[i + 1]]`. Only fluid particles have neighbours
/// listed.
///
/// The starts are always on the host. The index may be left where it was built
/// ([`NeighbourList::defer_index`]): the first read of it ([`NeighbourList::index`],
/// [`NeighbourList::of`]) then fetches it, once, so every reader sees the whole list.
#[derive(Resource, Default)]
pub struct NeighbourList {
    pub start: Vec<u32>,
    /// The index on the host, once it is there.
    index: std::sync::OnceLock<Vec<u32>>,
    /// Where the index is while `index` is unset.
    deferred: Option<Box<dyn DeferredIndex>>,
    /// The last index's allocation, kept for the next fetch or build: a fresh array of this
    /// size is faulted in page by page (tens of ms per step at 1 M particles).
    spare: std::sync::Mutex<Vec<u32>>,
    /// Whether the last build's index was deferred and dropped unread: then no reader asks
    /// for it from step to step, and the next deferral frees the allocation instead of
    /// keeping it.
    dropped_unread: bool,
    /// Which build of a GPU backend this list is, when that backend keeps the same list on
    /// its device (0: no device copy). Device stages read the resident copy only while
    /// their backend's latest build carries the same tag; a list built or changed anywhere
    /// else must leave it 0.
    pub device_tag: u64,
}

/// A copy holds the whole index on the host (it is fetched first where it was deferred).
impl Clone for NeighbourList {
    fn clone(&self) -> Self {
        Self::from_parts(self.start.clone(), self.index().to_vec()).with_tag(self.device_tag)
    }
}

impl std::fmt::Debug for NeighbourList {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NeighbourList")
            .field("particles", &self.start.len().saturating_sub(1))
            .field("entries", &self.entries())
            .field("index_on_host", &self.index_on_host())
            .field("device_tag", &self.device_tag)
            .finish()
    }
}

/// Lists are equal when their neighbours are: where a copy lives is not part of it.
impl PartialEq for NeighbourList {
    fn eq(&self, other: &Self) -> bool {
        self.start == other.start && self.index() == other.index()
    }
}

impl NeighbourList {
    /// A list held on the host.
    pub fn from_parts(start: Vec<u32>, index: Vec<u32>) -> Self {
        let list = Self {
            start,
            ..Default::default()
        };
        let _ = list.index.set(index);
        list
    }

    fn with_tag(mut self, device_tag: u64) -> Self {
        self.device_tag = device_tag;
        self
    }

    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        &self.index()[self.start[i] as usize..self.start[i + 1] as usize]
    }

    /// The whole index, fetched from where it was built on the first call after
    /// [`NeighbourList::defer_index`].
    pub fn index(&self) -> &[u32] {
        self.index.get_or_init(|| {
            let mut out = std::mem::take(&mut *lock_spare(&self.spare));
            match &self.deferred {
                Some(d) => d.read_into(self.entries(), &mut out),
                None => out.clear(),
            }
            out
        })
    }

    /// Entries of the index (its length, known from the starts without fetching it).
    pub fn entries(&self) -> usize {
        self.start.last().copied().unwrap_or(0) as usize
    }

    /// Whether the index is on the host (false while it is deferred and no reader has asked
    /// for it).
    pub fn index_on_host(&self) -> bool {
        self.index.get().is_some()
    }

    /// The index to change in place, on the host (fetched first where it was deferred).
    /// The list then differs from any device copy, so its tag is cleared.
    pub fn index_mut(&mut self) -> &mut Vec<u32> {
        self.index();
        self.deferred = None;
        self.device_tag = 0;
        self.index.get_mut().expect("fetched above")
    }

    /// The starts' and the index's arrays for a new build to write over: last build's
    /// allocations, their contents unspecified (a deferred index is dropped unread). The
    /// tag is cleared; a builder that keeps a device copy sets it again.
    pub fn rebuild_parts(&mut self) -> (&mut Vec<u32>, &mut Vec<u32>) {
        if self.deferred.take().is_some() && self.index.get().is_none() {
            self.dropped_unread = true;
        }
        if self.index.get().is_none() {
            let spare = std::mem::take(self.spare.get_mut().unwrap_or_else(|p| p.into_inner()));
            let _ = self.index.set(spare);
        }
        self.device_tag = 0;
        (&mut self.start, self.index.get_mut().expect("set above"))
    }

    /// Leave the index where `source` holds it until a reader asks for it. The host's array
    /// is kept for that fetch, unless the last build's deferred index was dropped unread:
    /// no reader asks from step to step, and the array (4 B per entry) is freed.
    pub fn defer_index(&mut self, source: Box<dyn DeferredIndex>) {
        let keep = !std::mem::take(&mut self.dropped_unread);
        let spare = self.spare.get_mut().unwrap_or_else(|p| p.into_inner());
        match self.index.take() {
            Some(v) if keep => *spare = v,
            _ => *spare = Vec::new(),
        }
        self.deferred = Some(source);
    }

    /// Host memory of the starts and of the index's array (held or kept spare).
    pub fn memory_bytes(&self) -> usize {
        let index = self.index.get().map_or(0, |v| v.capacity());
        let spare = lock_spare(&self.spare).capacity();
        (self.start.capacity() + index + spare) * 4
    }
}

/// A lock that a panicked fetch left poisoned still guards a plain array.
fn lock_spare(m: &std::sync::Mutex<Vec<u32>>) -> std::sync::MutexGuard<'_, Vec<u32>> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The assembled pressure Poisson system A p = b over the unknown (non-free-surface fluid)
/// particles, in their sorted order.
#[derive(Resource, Clone, Debug, Default)]
pub struct PpeSystem {
    /// The host's f64 matrix, where [`PpeSystem::host_matrix`] says the host formed it.
    pub matrix: CsrMatrix,
    /// The host formed `matrix` for this system. False where the GPU backend's device
    /// solve forms the matrix and takes the refinement's residual itself (`gpu.refinement:
    /// Device`): `matrix` is then empty, and `rhs` and the unknowns are the system.
    pub host_matrix: bool,
    pub rhs: Vec<f64>,
    /// Sorted particle index of each unknown.
    pub particle_of_unknown: Vec<u32>,
    /// Unknown index of each sorted particle, `u32::MAX` if not an unknown.
    pub unknown_of_particle: Vec<u32>,
    pub solution: Vec<f64>,
    /// No Dirichlet (free-surface) unknown: the pressure is fixed only up to a constant
    /// (periodic box, filled tank). The right-hand side is then made consistent and the
    /// solved pressure given zero mean.
    pub closed_domain: bool,
    /// What was added to every diagonal entry to make a closed domain's matrix definite
    /// (0 otherwise), so that an operator applied from the particles can add the same.
    pub diagonal_shift: f64,
    /// The eta^2 of the Laplacian's denominator r^2 + eta^2, m^2.
    pub eta2_m2: f64,
}

impl PpeSystem {
    pub fn memory_bytes(&self) -> usize {
        self.matrix.memory_bytes()
            + (self.rhs.capacity() + self.solution.capacity()) * 8
            + (self.particle_of_unknown.capacity() + self.unknown_of_particle.capacity()) * 4
    }
}

/// Running statistics of the pressure solves.
#[derive(Resource, Clone, Debug, Default)]
pub struct SolverStats {
    pub solves: u64,
    pub iterations_total: u64,
    pub iterations_max: u64,
    pub last_iterations: u64,
    pub last_relative_residual: f64,
    /// Solves that stopped at max_iter above tolerance (continued under `Warn`).
    pub failures: u64,
    pub unknowns_last: usize,
    /// Solves whose preconditioner lost positive definiteness and that finished with
    /// Jacobi-PCG instead.
    pub preconditioner_fallbacks: u64,
    /// Wall time spent building preconditioners (the multigrid hierarchy, every step), s.
    pub preconditioner_setup_s: f64,
    /// GPU solves only: uploads of the matrix and the hierarchy, s.
    pub device_upload_s: f64,
    /// GPU solves only: the device iterations, including the scalar readbacks, s.
    pub device_iterate_s: f64,
    /// GPU solves only: the f64 residuals and the corrections of the refinement on the
    /// host, s.
    pub host_refinement_s: f64,
    /// GPU solves only: refinement passes over all solves.
    pub refinement_passes: u64,
    /// GPU solves with the matrix-free or device-assembled operator that uploaded their own
    /// neighbour list; the others read the backend's resident copy (from the second step
    /// on).
    pub operator_list_uploads: u64,
    /// As `operator_list_uploads`, for the particles' positions: the solves whose operator
    /// found no records of them from the pair stages on the device.
    pub operator_position_uploads: u64,
}

/// The stages of a time step, in order; each owns a wall-time accumulator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stage {
    NeighbourSearch,
    Forces,
    Predictor,
    PpeAssembly,
    PressureSolve,
    Corrector,
    Output,
}

impl Stage {
    pub const ALL: [Stage; 7] = [
        Stage::NeighbourSearch,
        Stage::Forces,
        Stage::Predictor,
        Stage::PpeAssembly,
        Stage::PressureSolve,
        Stage::Corrector,
        Stage::Output,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Stage::NeighbourSearch => "neighbour_search",
            Stage::Forces => "forces",
            Stage::Predictor => "predictor",
            Stage::PpeAssembly => "ppe_assembly",
            Stage::PressureSolve => "pressure_solve",
            Stage::Corrector => "corrector",
            Stage::Output => "output",
        }
    }
}

/// Wall time per stage in s, plus the ECS bookkeeping (gather, scatter, cell-entity sync)
/// measured on its own so its share of a step can be reported.
///
/// With a GPU backend they also count what crossed the host link in each stage
/// (`link_bytes`) and how long the host spent in the device's hands (`device_wait_s`):
/// what the device counted since the previous [`StageTimers::add`] is the stage's that adds
/// now (the stages run one after another, and each ends with an add).
#[derive(Resource, Clone, Debug, Default)]
pub struct StageTimers {
    pub seconds: [f64; 7],
    pub ecs_sync_s: f64,
    /// Bytes written to the device and read back from it, per stage ([to device, to
    /// host]; zero without a device).
    pub link_bytes: [[u64; 2]; 7],
    /// Of `seconds`, the time spent inside the device's submits and readback waits, per
    /// stage (zero without a device): the rest is the host's own work, which a faster
    /// device does not shorten.
    pub device_wait_s: [f64; 7],
    device: Option<DeviceCounter>,
    device_last: DeviceCount,
}

/// What a device has counted since it opened: the bytes that crossed the host link and the
/// host's time in its submits and readback waits (the GPU backend's
/// `GpuContext::transferred` and `GpuContext::device_wait_s`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DeviceCount {
    /// [to device, to host], bytes.
    pub link_bytes: [u64; 2],
    pub wait_s: f64,
}

/// The device's running [`DeviceCount`].
#[derive(Clone)]
pub struct DeviceCounter(pub std::sync::Arc<dyn Fn() -> DeviceCount + Send + Sync>);

impl std::fmt::Debug for DeviceCounter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "DeviceCounter({:?})", (self.0)())
    }
}

impl StageTimers {
    /// Timers that also attribute the device's link traffic and waits to the stages.
    pub fn with_device(device: DeviceCounter) -> Self {
        let device_last = (device.0)();
        Self {
            device: Some(device),
            device_last,
            ..Default::default()
        }
    }

    pub fn add(&mut self, stage: Stage, since: Instant) {
        self.seconds[stage as usize] += since.elapsed().as_secs_f64();
        if let Some(device) = &self.device {
            let now = (device.0)();
            for k in 0..2 {
                self.link_bytes[stage as usize][k] +=
                    now.link_bytes[k] - self.device_last.link_bytes[k];
            }
            self.device_wait_s[stage as usize] += now.wait_s - self.device_last.wait_s;
            self.device_last = now;
        }
    }
    pub fn total_s(&self) -> f64 {
        self.seconds.iter().sum()
    }
}

/// The first fault of a run: a non-finite value or a failed solve under `Abort`.
#[derive(Clone, Debug, PartialEq)]
pub struct Fault {
    pub step: u64,
    pub stage: &'static str,
    pub message: String,
}

/// Holds the first fault; every system set is skipped once it is set.
#[derive(Resource, Clone, Debug, Default)]
pub struct RunFault(pub Option<Fault>);

/// Probe samples: one row per sample, `t` first then one column per probe.
#[derive(Resource, Clone, Debug, Default)]
pub struct ProbeLog {
    pub names: Vec<String>,
    pub rows: Vec<Vec<f64>>,
    pub next_sample_s: f64,
}

/// Counts of the wall-penetration guard (a fluid particle that would end a step inside a wall
/// is put back at the wall surface). Physics should keep this at zero; the summary reports it.
#[derive(Resource, Clone, Debug, Default)]
pub struct WallGuard {
    pub events: u64,
}

/// Kinematic summary of the last step (for progress display and summaries).
#[derive(Resource, Clone, Debug, Default)]
pub struct StepDiagnostics {
    pub max_speed_m_s: f64,
    pub kinetic_energy_j: f64,
    pub free_surface_particles: usize,
    /// Sweep passes of the last step's search for detached fluid on the device (0 where the
    /// host searched): a real GPU's order of work sets it, and its cost is a pass over the
    /// unreached particles' lists each.
    pub detached_search_passes: usize,
}

/// Per-particle fields and scalars that systems add to the outputs (Rerun recording, VTK
/// files). A system logs its own field with one call:
///
/// ```ignore
/// fields.set("vorticity_1_s", values); // one value per particle, in ParticleArrays order
/// ```
///
/// Values are indexed like [`ParticleArrays`] of the current step (every particle, fluid and
/// boundary). A field stays until it is set again; a field whose length no longer matches the
/// particle count is skipped by the writers with a warning.
#[derive(Resource, Clone, Debug, Default)]
pub struct ParticleFields {
    pub fields: Vec<(String, Vec<f64>)>,
    pub scalars: Vec<(String, f64)>,
}

impl ParticleFields {
    /// Set (or replace) the per-particle field `name`.
    pub fn set(&mut self, name: impl Into<String>, values: Vec<f64>) {
        let name = name.into();
        match self.fields.iter_mut().find(|(n, _)| *n == name) {
            Some((_, v)) => *v = values,
            None => self.fields.push((name, values)),
        }
    }
    /// Set (or replace) the scalar `name`, logged as a time series once per step.
    pub fn set_scalar(&mut self, name: impl Into<String>, value: f64) {
        let name = name.into();
        match self.scalars.iter_mut().find(|(n, _)| *n == name) {
            Some((_, v)) => *v = value,
            None => self.scalars.push((name, value)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
    use std::sync::Arc;

    /// Each stage gets what the device counted between the previous add and its own: the
    /// bytes and the waits of a stage are never another's, and none is lost.
    #[test]
    fn stage_timers_give_each_stage_the_device_counts_since_the_last_add() {
        let (bytes, wait_us) = (Arc::new(AtomicU64::new(7)), Arc::new(AtomicU64::new(3)));
        let (b, w) = (bytes.clone(), wait_us.clone());
        let mut timers = StageTimers::with_device(DeviceCounter(Arc::new(move || DeviceCount {
            link_bytes: [b.load(Relaxed), 2 * b.load(Relaxed)],
            wait_s: w.load(Relaxed) as f64 * 1e-6,
        })));
        // What was counted before the timers started (7 B, 3 µs) belongs to no stage.
        bytes.fetch_add(100, Relaxed);
        wait_us.fetch_add(40, Relaxed);
        timers.add(Stage::NeighbourSearch, Instant::now());
        timers.add(Stage::Forces, Instant::now());
        bytes.fetch_add(5, Relaxed);
        wait_us.fetch_add(2, Relaxed);
        timers.add(Stage::PressureSolve, Instant::now());
        bytes.fetch_add(1, Relaxed);
        timers.add(Stage::NeighbourSearch, Instant::now());
        let (ns, f, ps) = (
            Stage::NeighbourSearch as usize,
            Stage::Forces as usize,
            Stage::PressureSolve as usize,
        );
        assert_eq!(timers.link_bytes[ns], [101, 202]);
        assert_eq!(timers.link_bytes[f], [0, 0]);
        assert_eq!(timers.link_bytes[ps], [5, 10]);
        assert!((timers.device_wait_s[ns] - 40e-6).abs() < 1e-12);
        assert_eq!(timers.device_wait_s[f], 0.0);
        assert!((timers.device_wait_s[ps] - 2e-6).abs() < 1e-12);
        // Without a device nothing is counted.
        let mut plain = StageTimers::default();
        plain.add(Stage::PressureSolve, Instant::now());
        assert_eq!(plain.link_bytes, [[0; 2]; 7]);
        assert_eq!(plain.device_wait_s, [0.0; 7]);
    }
}
