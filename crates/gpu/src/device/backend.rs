//! [`WgpuBackend`]: the [`ComputeBackend`] kernels on the device. Each call uploads its
//! inputs and reads its result back, so it serves the neighbour-list build (one call per
//! step) and tests; the pressure solve keeps its vectors resident instead ([`super::pcg`]).
//! The counting sort by cell ([`WgpuBackend::sort_by_cell`]) is the binning step of a
//! device-resident neighbour search.

use super::list::{DeviceList, PairArrays};
use super::{DeviceArray, GpuContext, GpuError, Launch, Params, View};
use crate::{ComputeBackend, NeighbourQuery};
use rayon::prelude::*;
use sim_core::linalg::CsrMatrix;
use sim_core::resources::NeighbourList;
use std::num::NonZeroU64;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use wgpu::util::DeviceExt;

/// The particles listed cell by cell, and each cell's (first, end) range in that list.
pub type CellOrder = (Vec<u32>, Vec<(u32, u32)>);

pub struct WgpuBackend {
    ctx: Arc<GpuContext>,
    /// Cap on the words of one output or matrix block (default: one binding); tests lower it
    /// to exercise the splitting that large systems need.
    pub max_block_words: Option<usize>,
    /// Layout of the matrix in [`ComputeBackend::spmv`] (the solve has its own setting).
    pub spmv_layout: super::SpmvLayout,
    /// The pair stages' device arrays (the kernel-sum density, the corrector's gradient,
    /// the viscosity, the shifting: one set for all, kept between steps).
    pair_arrays: Mutex<PairArrays>,
    /// Whether the last gradient, viscosity, shifting, kernel sum, PPE terms, search for
    /// detached fluid and velocity divergence read the resident list.
    read_resident: [AtomicBool; 7],
    /// The last neighbour list this backend built, kept on the device for the stages that
    /// run there (the corrector's gradient reads it instead of an upload).
    resident_list: Arc<Mutex<DeviceList>>,
    /// The index of the latest build, where the host list it was built into left it here
    /// ([`NeighbourList::defer_index`]): read into that list before the next build
    /// overwrites the resident list, if the list still lives and has not fetched it.
    deferred: Mutex<std::sync::Weak<ResidentIndex>>,
    /// Set at set-up where the case's stages read the list on the device
    /// (`ComputeBackend::keep_neighbour_lists`), else by the first device stage that reads
    /// it: until then (a run whose stages are all on the host) the build's device arrays
    /// are freed after each build and its index read back.
    keep_list: AtomicBool,
    /// The neighbour build's inputs and counts on the device, and their host staging, kept
    /// between builds (see [`SearchArrays`]).
    search_arrays: Mutex<SearchArrays>,
}

/// What a neighbour build uploads and counts in, kept between builds: fresh buffers made
/// from fresh host arrays every step were allocated, filled and faulted in page by page
/// (at 1 M 3D fluid particles, 1.9 M particles: 23 MB of positions, 7.6 MB of cells, 0.2 MB
/// of wants, the cells' ranges, 7.6 MB of counts).
struct SearchArrays {
    positions: DeviceArray,
    cells: DeviceArray,
    wants: DeviceArray,
    ranges: DeviceArray,
    grid: DeviceArray,
    /// Each axis's cell corners, split in two f32, where the coordinates are formed from the
    /// pair stages' records (kernel `cell_offsets`).
    corners: DeviceArray,
    counts: DeviceArray,
    group_sums: DeviceArray,
    /// The count pass's stand-in for the starts, which it does not bind.
    unused: DeviceArray,
    /// Each occupied cell's run of particles (the cell, the run's end), from which the
    /// device forms `cells` and `ranges` (kernel `cell_runs`).
    runs: DeviceArray,
    /// Host staging: the cell-relative f32 coordinates, the wants' bits, the cells' ranges
    /// (where they go up as they are), the runs, and the corners on the device.
    relative_m: Vec<f32>,
    wants_bits: Vec<u32>,
    ranges_host: Vec<u32>,
    runs_host: Vec<[u32; 2]>,
    corners_host: Vec<[f32; 2]>,
}

impl Default for SearchArrays {
    fn default() -> Self {
        Self {
            positions: DeviceArray::new("neighbour search's cell-relative positions"),
            cells: DeviceArray::new("neighbour search's cell of each particle"),
            wants: DeviceArray::new("neighbour search's particles that want a list"),
            ranges: DeviceArray::new("neighbour search's cell ranges"),
            grid: DeviceArray::new("neighbour search's grid"),
            corners: DeviceArray::new("neighbour search's cell corners"),
            counts: DeviceArray::new("neighbour counts"),
            group_sums: DeviceArray::new("neighbour counts per workgroup"),
            unused: DeviceArray::new("neighbour search's stand-in"),
            runs: DeviceArray::new("neighbour search's runs of particles by cell"),
            relative_m: Vec::new(),
            wants_bits: Vec::new(),
            ranges_host: Vec::new(),
            runs_host: Vec::new(),
            corners_host: Vec::new(),
        }
    }
}

impl SearchArrays {
    fn bytes(&self) -> usize {
        [
            &self.positions,
            &self.cells,
            &self.wants,
            &self.ranges,
            &self.grid,
            &self.corners,
            &self.counts,
            &self.group_sums,
            &self.unused,
            &self.runs,
        ]
        .iter()
        .map(|a| a.bytes())
        .sum()
    }
}

/// Each occupied cell's run of the particles, (the cell, the run's end) in the particles'
/// order, into `runs`, and whether they are exactly what `cell_range` says: each run's cell's
/// range is that run, and no other cell holds a particle. Then the ranges and every
/// particle's cell follow from the runs (kernel `cell_runs`). Not where a cell's particles
/// are not one run (particles not sorted by cell) or the ranges do not hold the particles
/// of `cell_of` (a caller's own ranges): the search then uploads both as given.
fn cell_runs_into(runs: &mut Vec<[u32; 2]>, cell_of: &[u32], cell_range: &[(u32, u32)]) -> bool {
    let n = cell_of.len();
    runs.clear();
    // A run ends at i where the next particle's cell differs (or none follows); rayon's
    // indexed extend keeps the particles' order.
    runs.par_extend(
        (0..n)
            .into_par_iter()
            .filter(|&i| i + 1 == n || cell_of[i + 1] != cell_of[i])
            .map(|i| [cell_of[i], (i + 1) as u32]),
    );
    let runs = &runs[..];
    let each_run_is_its_range = (0..runs.len()).into_par_iter().all(|k| {
        let first = if k == 0 { 0 } else { runs[k - 1][1] };
        let [c, end] = runs[k];
        cell_range.get(c as usize) == Some(&(first, end))
    });
    each_run_is_its_range && cell_range.par_iter().filter(|r| r.0 < r.1).count() == runs.len()
}

/// Tags of device-resident neighbour lists, unique in the process.
static NEXT_LIST_TAG: AtomicU64 = AtomicU64::new(1);

/// A lock that a panicked holder left poisoned still guards plain device arrays.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The index of one neighbour build, left in the backend's resident list for the device
/// stages, and fetched from it by the host list's first reader.
struct ResidentIndex {
    ctx: Arc<GpuContext>,
    resident: Arc<Mutex<DeviceList>>,
    tag: u64,
    /// Words of the index.
    entries: usize,
    /// The index, read before the resident list was rebuilt ([`ResidentIndex::rescue`]).
    rescued: Mutex<Option<Vec<u32>>>,
}

impl ResidentIndex {
    /// Read the index from the resident list, which still holds this build.
    fn read(&self, out: &mut Vec<u32>) {
        out.resize(self.entries, 0);
        if self.entries == 0 {
            // Nothing to read (no particles, or none with neighbours): the resident list is
            // not locked, so a stage that holds it may take this list's empty index.
            return;
        }
        let resident = lock(&self.resident);
        assert_eq!(
            resident.tag, self.tag,
            "a deferred neighbour index outlived its device list (the backend rescues it first)"
        );
        let blocks = resident.blocks();
        for (k, b) in blocks.iter().enumerate() {
            let k1 = blocks.get(k + 1).map_or(self.entries, |next| next.k0);
            if k1 > b.k0 {
                self.ctx
                    .read_words_into(b.nindex.buffer(), &mut out[b.k0..k1])
                    .expect("device readback");
            }
        }
    }

    /// Read the index to the host now: the resident list is about to be rebuilt while a
    /// host list still defers to it.
    fn rescue(&self) {
        let mut rescued = lock(&self.rescued);
        if rescued.is_none() {
            let mut v = Vec::new();
            self.read(&mut v);
            *rescued = Some(v);
        }
    }
}

/// The host list's handle on a [`ResidentIndex`].
struct DeferredHandle(Arc<ResidentIndex>);

impl sim_core::resources::DeferredIndex for DeferredHandle {
    fn read_into(&self, entries: usize, out: &mut Vec<u32>) {
        debug_assert_eq!(entries, self.0.entries);
        match lock(&self.0.rescued).take() {
            Some(v) => *out = v,
            None => self.0.read(out),
        }
    }
}

/// A buffer made for one call.
struct Temp {
    buffer: wgpu::Buffer,
    words: usize,
}

impl Temp {
    fn view(&self) -> View<'_> {
        View {
            buffer: &self.buffer,
            size: NonZeroU64::new((self.words.max(1) * 4) as u64).expect("non-zero"),
        }
    }
}

impl WgpuBackend {
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Self {
            ctx,
            max_block_words: None,
            spmv_layout: super::SpmvLayout::Csr,
            pair_arrays: Default::default(),
            read_resident: Default::default(),
            resident_list: Default::default(),
            deferred: Default::default(),
            keep_list: AtomicBool::new(false),
            search_arrays: Default::default(),
        }
    }

    /// The process's shared device (see [`GpuContext::shared`]).
    pub fn shared() -> Result<Self, GpuError> {
        Ok(Self::new(GpuContext::shared()?))
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Whether the last pressure gradient read this backend's resident neighbour list (the
    /// list of its latest build) instead of uploading one.
    pub fn gradient_read_resident_list(&self) -> bool {
        self.read_resident[0].load(Ordering::Relaxed)
    }

    /// As [`WgpuBackend::gradient_read_resident_list`], for the last viscosity.
    pub fn viscosity_read_resident_list(&self) -> bool {
        self.read_resident[1].load(Ordering::Relaxed)
    }

    /// As [`WgpuBackend::gradient_read_resident_list`], for the last shifting.
    pub fn shifting_read_resident_list(&self) -> bool {
        self.read_resident[2].load(Ordering::Relaxed)
    }

    /// As [`WgpuBackend::gradient_read_resident_list`], for the last kernel-sum density.
    pub fn density_read_resident_list(&self) -> bool {
        self.read_resident[3].load(Ordering::Relaxed)
    }

    /// As [`WgpuBackend::gradient_read_resident_list`], for the last PPE pair terms.
    pub fn ppe_read_resident_list(&self) -> bool {
        self.read_resident[4].load(Ordering::Relaxed)
    }

    /// As [`WgpuBackend::gradient_read_resident_list`], for the last search for detached
    /// fluid.
    pub fn detached_read_resident_list(&self) -> bool {
        self.read_resident[5].load(Ordering::Relaxed)
    }

    /// As [`WgpuBackend::gradient_read_resident_list`], for the last velocity divergence.
    pub fn divergence_read_resident_list(&self) -> bool {
        self.read_resident[6].load(Ordering::Relaxed)
    }

    /// Run pair stage `k` (0 gradient, 1 viscosity, 2 shifting, 3 kernel sum, 4 PPE
    /// terms, 5 detached fluid, 6 velocity divergence) on the shared
    /// arrays with the resident list; from the first call on, neighbour builds stay on the
    /// device.
    /// `list` is the stage's list: where the resident copy is not it, the stage uploads it
    /// from the host, so a deferred index is fetched first, before the resident list is
    /// locked (a fetch of this backend's own build locks it).
    fn pair_stage<T>(
        &self,
        k: usize,
        list: &NeighbourList,
        run: impl FnOnce(&mut PairArrays, &DeviceList, Option<usize>) -> Result<(T, bool), GpuError>,
    ) -> Result<T, GpuError> {
        self.keep_list.store(true, Ordering::Relaxed);
        if !list.index_on_host() && !lock(&self.resident_list).holds(list) {
            list.index();
        }
        let resident = lock(&self.resident_list);
        let mut arrays = lock(&self.pair_arrays);
        let (out, used) = run(&mut arrays, &resident, self.max_block_words)?;
        self.read_resident[k].store(used, Ordering::Relaxed);
        Ok(out)
    }

    fn temp<T: bytemuck::Pod>(&self, what: &'static str, data: &[T]) -> Temp {
        let words = data.len();
        let limit = self.ctx.max_binding_bytes();
        assert!(
            (words * 4) as u64 <= limit,
            "{what}: {} bytes exceed the device's binding limit of {limit}",
            words * 4
        );
        let buffer = if words == 0 {
            self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(what),
                size: 4,
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_SRC
                    | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        } else {
            self.ctx.count_upload(std::mem::size_of_val(data));
            self.ctx
                .device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(what),
                    contents: bytemuck::cast_slice(data),
                    usage: wgpu::BufferUsages::STORAGE
                        | wgpu::BufferUsages::COPY_SRC
                        | wgpu::BufferUsages::COPY_DST,
                })
        };
        Temp { buffer, words }
    }

    fn f32s(&self, what: &'static str, x: &[f64]) -> Temp {
        let v: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        self.temp(what, &v)
    }

    fn run(&self, launches: &[Launch]) {
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            super::encode(&self.ctx, &mut pass, launches);
        }
        self.ctx.submit(enc);
    }

    fn read_f64(&self, t: &Temp, out: &mut [f64]) {
        let v: Vec<f32> = self
            .ctx
            .read_words(&t.buffer, out.len())
            .expect("device readback");
        for (o, x) in out.iter_mut().zip(v) {
            *o = x as f64;
        }
    }

    /// Counting sort of particles by a cell key (`key[i]` < `cells`): the permutation that
    /// lists particles cell by cell, and each cell's (first, end) range. Counts come from
    /// atomics, the offsets from a prefix sum, the scatter from atomics again; each cell's run
    /// is then ordered by particle index on the host, so the result is deterministic.
    /// Callers that want Morton order pass the Morton rank of each cell as the key.
    pub fn sort_by_cell(&self, key: &[u32], cells: usize) -> Result<CellOrder, GpuError> {
        let n = key.len();
        let ctx = &*self.ctx;
        let k = self.temp("cell keys", key);
        let counts = self.temp("cell counts", &vec![0u32; cells]);
        let order = self.temp("sorted order", &vec![0u32; n]);
        let (c1, _u1) = Launch::over(
            ctx,
            "cell_count",
            Params::n(n),
            &[k.view(), counts.view()],
            n,
        );
        let (c2, _u2) = Launch::groups(ctx, "scan", Params::n(cells), &[counts.view()], 1);
        self.run(&[c1, c2]);
        let starts: Vec<u32> = ctx.read_words(&counts.buffer, cells)?;
        let (c3, _u3) = Launch::over(
            ctx,
            "cell_scatter",
            Params::n(n),
            &[k.view(), counts.view(), order.view()],
            n,
        );
        self.run(&[c3]);
        let mut order: Vec<u32> = ctx.read_words(&order.buffer, n)?;
        let mut ranges = Vec::with_capacity(cells);
        for c in 0..cells {
            let first = starts[c];
            let end = if c + 1 < cells {
                starts[c + 1]
            } else {
                n as u32
            };
            order[first as usize..end as usize].sort_unstable();
            ranges.push((first, end));
        }
        Ok((order, ranges))
    }
}

impl ComputeBackend for WgpuBackend {
    fn name(&self) -> &'static str {
        "gpu"
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }

    fn device(&self) -> Option<Arc<GpuContext>> {
        Some(self.ctx.clone())
    }

    fn keep_neighbour_lists(&self) {
        self.keep_list.store(true, Ordering::Relaxed);
    }

    fn resident_list(&self, list: &NeighbourList) -> Option<DeviceList> {
        self.keep_list.store(true, Ordering::Relaxed);
        let resident = lock(&self.resident_list);
        resident.holds(list).then(|| resident.share())
    }

    fn resident_records(&self, p: &crate::PairParticles<'_>) -> Option<[super::DeviceArray; 2]> {
        lock(&self.pair_arrays).records_of(p)
    }

    fn device_bytes(&self) -> usize {
        // One lock at a time: the neighbour search holds its own while it takes the pair
        // stages' (to upload their records), so no one may hold those in the other order.
        let pair = lock(&self.pair_arrays).bytes();
        let list = lock(&self.resident_list).bytes();
        let search = lock(&self.search_arrays).bytes();
        pair + list + search
    }

    fn viscous_acceleration_into(
        &self,
        q: &crate::ViscosityQuery<'_>,
        out: &mut crate::FluidResults,
    ) -> Option<Result<(), GpuError>> {
        Some(self.pair_stage(1, q.particles.neighbours, |a, r, cap| {
            super::viscosity::compute(&self.ctx, a, q, out, Some(r), cap).map(|used| ((), used))
        }))
    }

    fn ppe_terms(
        &self,
        q: &crate::PpeQuery<'_>,
        out: &mut crate::PpeTerms,
    ) -> Option<Result<(), GpuError>> {
        Some(self.pair_stage(4, q.particles.neighbours, |a, r, cap| {
            super::ppe::compute(&self.ctx, a, q, out, Some(r), cap).map(|used| ((), used))
        }))
    }

    fn detached_fluid(
        &self,
        q: &crate::DetachedQuery<'_>,
    ) -> Option<Result<crate::Detached, GpuError>> {
        Some(self.pair_stage(5, q.neighbours, |a, r, cap| {
            super::detached::compute(&self.ctx, a, q, Some(r), cap)
        }))
    }

    fn velocity_divergence(
        &self,
        q: &crate::DivergenceQuery<'_>,
    ) -> Option<Result<Vec<f64>, GpuError>> {
        let mut out = Vec::new();
        Some(self.velocity_divergence_into(q, &mut out)?.map(|()| out))
    }

    fn velocity_divergence_into(
        &self,
        q: &crate::DivergenceQuery<'_>,
        out: &mut Vec<f64>,
    ) -> Option<Result<(), GpuError>> {
        Some(self.pair_stage(6, q.particles.neighbours, |a, r, cap| {
            super::divergence::compute(&self.ctx, a, q, out, Some(r), cap).map(|used| ((), used))
        }))
    }

    fn kernel_sums(&self, q: &crate::DensityQuery<'_>) -> Option<Result<Vec<f64>, GpuError>> {
        let mut out = Vec::new();
        Some(self.kernel_sums_into(q, &mut out)?.map(|()| out))
    }

    fn kernel_sums_into(
        &self,
        q: &crate::DensityQuery<'_>,
        out: &mut Vec<f64>,
    ) -> Option<Result<(), GpuError>> {
        Some(self.pair_stage(3, q.particles.neighbours, |a, r, cap| {
            super::density::compute(&self.ctx, a, q, out, Some(r), cap).map(|used| ((), used))
        }))
    }

    fn shift_into(
        &self,
        q: &crate::ShiftQuery<'_>,
        out: &mut crate::FluidResults,
    ) -> Option<Result<(), GpuError>> {
        Some(self.pair_stage(2, q.particles.neighbours, |a, r, cap| {
            super::shifting::compute(&self.ctx, a, q, out, Some(r), cap).map(|used| ((), used))
        }))
    }

    fn pressure_gradient_into(
        &self,
        q: &crate::GradientQuery<'_>,
        out: &mut crate::FluidResults,
    ) -> Option<Result<(), GpuError>> {
        Some(self.pair_stage(0, q.particles.neighbours, |a, r, cap| {
            super::gradient::compute(&self.ctx, a, q, out, Some(r), cap).map(|used| ((), used))
        }))
    }

    fn dot(&self, a: &[f64], b: &[f64]) -> f64 {
        let ctx = &*self.ctx;
        let (ta, tb) = (self.f32s("dot a", a), self.f32s("dot b", b));
        let parts = self.temp("partials", &[0f32; 256]);
        let sc = self.temp("scalars", &[0f32; 8]);
        let (l1, _u1) = Launch::groups(
            ctx,
            "dot_partial",
            Params::n(a.len()).with_a(256 * 256),
            &[ta.view(), tb.view(), parts.view()],
            256,
        );
        let (l2, _u2) = Launch::groups(
            ctx,
            "dot_final",
            Params::n(256),
            &[parts.view(), sc.view()],
            1,
        );
        self.run(&[l1, l2]);
        let v: Vec<f32> = ctx.read_words(&sc.buffer, 1).expect("device readback");
        v[0] as f64
    }

    fn axpy(&self, alpha: f64, x: &[f64], y: &mut [f64]) {
        let (tx, ty) = (self.f32s("x", x), self.f32s("y", y));
        let (l, _u) = Launch::over(
            &self.ctx,
            "axpy",
            Params::n(y.len()).with_f0(alpha as f32),
            &[tx.view(), ty.view()],
            y.len(),
        );
        self.run(&[l]);
        self.read_f64(&ty, y);
    }

    fn xpby(&self, x: &[f64], beta: f64, y: &mut [f64]) {
        let (tx, ty) = (self.f32s("x", x), self.f32s("y", y));
        let (l, _u) = Launch::over(
            &self.ctx,
            "axpy",
            Params::n(y.len()).with_a(1).with_f0(beta as f32),
            &[tx.view(), ty.view()],
            y.len(),
        );
        self.run(&[l]);
        self.read_f64(&ty, y);
    }

    fn hadamard(&self, d: &[f64], x: &[f64], y: &mut [f64]) {
        let (td, tx, ty) = (self.f32s("d", d), self.f32s("x", x), self.f32s("y", y));
        let (l, _u) = Launch::over(
            &self.ctx,
            "scale",
            Params::n(y.len()).with_f0(1.0),
            &[td.view(), tx.view(), ty.view()],
            y.len(),
        );
        self.run(&[l]);
        self.read_f64(&ty, y);
    }

    fn spmv(&self, a: &CsrMatrix, x: &[f64], y: &mut [f64]) {
        let mut m = super::DeviceMatrix::with_layout(self.spmv_layout);
        m.max_block_nonzeros = self.max_block_words;
        m.upload(&self.ctx, a).expect("matrix fits the device");
        let (tx, ty) = (self.f32s("x", x), self.f32s("y", y));
        let (launches, _u): (Vec<Launch>, Vec<wgpu::Buffer>) =
            m.spmv(&self.ctx, tx.view(), ty.view()).into_iter().unzip();
        self.run(&launches);
        self.read_f64(&ty, y);
    }

    fn neighbour_list(&self, q: &NeighbourQuery<'_>) -> Result<NeighbourList, GpuError> {
        let mut out = NeighbourList::default();
        self.neighbour_list_into(q, &mut out)?;
        Ok(out)
    }

    /// The count and fill passes on the device; the counts and the list are read back into
    /// `out`'s arrays (last step's, so no step allocates the list afresh). Where an array
    /// does not fit the device, `out` is left an empty list and the search's device arrays
    /// are freed (the run stops with the error: it is not retried).
    fn neighbour_list_into(
        &self,
        q: &NeighbourQuery<'_>,
        out: &mut NeighbourList,
    ) -> Result<(), GpuError> {
        let built = self.search_on_device(q, out);
        if built.is_err() {
            let (start, index) = out.rebuild_parts();
            start.clear();
            index.clear();
            *lock(&self.resident_list) = DeviceList::default();
            *lock(&self.search_arrays) = SearchArrays::default();
        }
        built
    }
}

impl WgpuBackend {
    /// [`ComputeBackend::neighbour_list_into`]'s passes; an error leaves `out` and the
    /// device arrays part-written.
    fn search_on_device(
        &self,
        q: &NeighbourQuery<'_>,
        out: &mut NeighbourList,
    ) -> Result<(), GpuError> {
        let NeighbourQuery {
            positions,
            dim,
            cell_of,
            wants,
            grid,
            cell_range,
            radius_m,
            records,
        } = *q;
        let ctx = &*self.ctx;
        let n = wants.len();
        // Last build's index is dropped from `out` (unread, if it was deferred), and one that
        // another host list still defers to is read to the host before it is overwritten.
        out.rebuild_parts();
        if let Some(other) = lock(&self.deferred).upgrade() {
            other.rescue();
        }
        // Coordinates relative to the lower corner of each particle's own cell: the kernel
        // takes a pair's separation as the corners' difference (-1, 0 or 1 cell) plus the
        // offsets' difference, so f32 keeps about 1e-7 of a cell. Coordinates relative to the
        // grid origin kept 1e-7 of the grid: at 1,000 cells a pair within 1e-4 of the radius
        // of it could be classed differently from the CPU's f64.
        let cell_m = grid.cell_size_m;
        let (dx, dy) = (grid.dims[0].max(1), grid.dims[1].max(1));
        let keep = self.keep_list.load(Ordering::Relaxed);
        if let Some(r) = records {
            if r.volume_m3.len() != n || r.kind.len() != n || positions.len() != dim * n {
                return Err(GpuError::Device(format!(
                    "neighbour search: records of {} volumes and {} kinds for {n} particles \
                     of {} coordinates",
                    r.volume_m3.len(),
                    r.kind.len(),
                    positions.len()
                )));
            }
        }
        // The pair stages on the device read the particles' records: uploaded here, they
        // give the search its coordinates too (kernel `cell_offsets`), and the first stage
        // finds them on the device. Where the stages are on the host, no one else reads
        // them, and the search's own f32 coordinates (12 B per 3D particle) are less.
        let from_records = records.filter(|_| keep);
        let mut search = lock(&self.search_arrays);
        let SearchArrays {
            positions: tp,
            cells: tcell,
            wants: tw,
            ranges: tr,
            grid: tg,
            corners,
            counts,
            group_sums,
            unused,
            relative_m,
            wants_bits,
            runs,
            ranges_host,
            runs_host,
            corners_host,
        } = &mut *search;
        if from_records.is_none() {
            relative_m.resize(positions.len(), 0.0);
            // One particle's axes at a time: its cell's coordinates take two 32-bit
            // divisions. Six 64-bit divisions per axis entry took 7.2 ms of host work per
            // step at 376 k particles on two threads; this takes 2.3 (BENCHMARKS.md).
            let (dx, dy) = (dx as u32, dy as u32);
            relative_m
                .par_chunks_mut(dim)
                .zip(positions.par_chunks(dim))
                .zip(cell_of.par_iter())
                .for_each(|((r, x), &lin)| {
                    let (row, z) = (lin / dx, lin / (dx * dy));
                    let c = [lin - row * dx, row - z * dy, z];
                    for k in 0..dim {
                        r[k] = (x[k] - grid.origin_m[k] - f64::from(c[k]) * cell_m) as f32;
                    }
                });
            tp.upload(ctx, relative_m)?;
        }
        // The cells and their ranges: formed on the device from the occupied cells' runs
        // where those are what the ranges say (the particles sorted by cell, as the schedule
        // sorts them), else uploaded as they are.
        tcell.reserve(ctx, n)?;
        if cell_of.len() == n && cell_runs_into(runs_host, cell_of, cell_range) {
            tr.zero(ctx, 2 * cell_range.len())?;
            runs.upload(ctx, bytemuck::cast_slice::<[u32; 2], u32>(runs_host))?;
            if !runs_host.is_empty() {
                let (l, _u) = Launch::over(
                    ctx,
                    "cell_runs",
                    Params::n(runs_host.len()),
                    &[runs.view(), tr.view(), tcell.view()],
                    runs_host.len(),
                );
                self.run(&[l]);
            }
        } else {
            tcell.upload(ctx, cell_of)?;
            ranges_host.resize(2 * cell_range.len(), 0);
            ranges_host
                .par_chunks_mut(2)
                .zip(cell_range.par_iter())
                .for_each(|(r, &(a, b))| (r[0], r[1]) = (a, b));
            tr.upload(ctx, ranges_host)?;
        }
        // One bit per particle: the kernel tests bit i.
        wants_bits.clear();
        super::pack_bits(wants_bits, n, |i| wants[i]);
        tw.upload(ctx, wants_bits)?;
        let per = grid.periodic;
        let g: [u32; 10] = [
            grid.dims[0] as u32,
            grid.dims[1] as u32,
            grid.dims[2] as u32,
            per.axes[0] as u32,
            per.axes[1] as u32,
            per.axes[2] as u32,
            (per.period_m[0] as f32).to_bits(),
            (per.period_m[1] as f32).to_bits(),
            (per.period_m[2] as f32).to_bits(),
            (cell_m as f32).to_bits(),
        ];
        tg.upload(ctx, &g)?;
        if let Some(r) = from_records {
            // The host's coordinates of a build before the stages kept the list: not
            // needed again.
            *relative_m = Vec::new();
            // Each axis's cell corners relative to the origin, split as the records are
            // (a few kB; sent again only when the grid changes).
            let table: Vec<[f32; 2]> = (0..3)
                .flat_map(|k| 0..grid.dims[k].max(1))
                .map(|c| {
                    let (hi, lo) = super::list::split_f32(c as f64 * cell_m);
                    [hi, lo]
                })
                .collect();
            if *corners_host != table || corners.len_words != 2 * table.len() {
                corners.upload(ctx, bytemuck::cast_slice::<[f32; 2], f32>(&table))?;
                *corners_host = table;
            }
            tp.reserve(ctx, dim * n)?;
            let particles = super::list::ParticleRecords {
                dim,
                positions_m: positions,
                origin_m: grid.origin_m,
                volume_m3: r.volume_m3,
                kind: r.kind,
            };
            // The pair stages' lock alone, released before the resident list's is taken
            // (the stages take that one first).
            let mut arrays = lock(&self.pair_arrays);
            arrays.upload_records(ctx, &particles)?;
            let (l, _u) = Launch::over(
                ctx,
                "cell_offsets",
                Params::n(n).with_b(dim as u32),
                &[
                    arrays.xhi.view(),
                    arrays.xlo.view(),
                    tcell.view(),
                    tg.view(),
                    corners.view(),
                    tp.view(),
                ],
                n,
            );
            self.run(&[l]);
        }
        // Every count is written by the count pass (and every workgroup's sum by the first
        // prefix pass below): neither is zeroed, and nothing crosses the link for them.
        counts.reserve(ctx, n)?;
        let r2 = (radius_m * radius_m) as f32;
        let prm = Params::n(n).with_b(dim as u32).with_f0(r2);
        // Count pass: the start buffer is unused, a one-word stand-in is bound.
        unused.reserve(ctx, 1)?;
        let (l, _u) = Launch::over(
            ctx,
            "neighbours",
            prm,
            &[
                tp.view(),
                tcell.view(),
                tw.view(),
                tr.view(),
                tg.view(),
                unused.view(),
                counts.view(),
            ],
            n,
        );
        // The starts formed on the device, into the resident list's (kernel `prefix_sum`),
        // and read back: nothing goes up for them.
        let mut resident = lock(&self.resident_list);
        // Its starts are overwritten here: it is no longer the copy of the list it was.
        resident.tag = 0;
        resident.nstart.reserve(ctx, n + 1)?;
        let groups = n.div_ceil(super::shaders::WORKGROUP as usize);
        group_sums.reserve(ctx, groups)?;
        let sum_views = [counts.view(), group_sums.view(), resident.nstart.view()];
        let (p1, _u1) = Launch::over(ctx, "prefix_sum", Params::n(n), &sum_views, n);
        let (p2, _u2) = Launch::groups(ctx, "scan", Params::n(groups), &[group_sums.view()], 1);
        let (p3, _u3) = Launch::over(ctx, "prefix_sum", Params::n(n).with_a(1), &sum_views, n);
        self.run(&[l, p1, p2, p3]);
        let (start, index) = out.rebuild_parts();
        start.resize(n + 1, 0);
        ctx.read_words_into(resident.nstart.buffer(), &mut start[..])?;
        let total = start[n] as usize;
        // Fill in particle blocks whose lists fit one binding (a 30 M-particle 3D list is
        // about 9 GB; Vulkan binds at most 4 GiB), into the device list that stays resident
        // for the stages on the device.
        let cap = self
            .max_block_words
            .unwrap_or(usize::MAX)
            .min((ctx.max_binding_bytes() / 4) as usize)
            .max(1);
        resident.plan(ctx, start, cap)?;
        if keep {
            index.clear();
        } else {
            index.resize(total, 0);
        }
        for b in resident.blocks() {
            let words = (start[b.i1] - start[b.i0]) as usize;
            if words == 0 {
                continue;
            }
            let (l, _u) = Launch::over(
                ctx,
                "neighbours",
                Params::n(b.i1 - b.i0)
                    .with_a(1)
                    .with_b(dim as u32)
                    .with_c(b.i0 as u32)
                    .with_f0(r2),
                &[
                    tp.view(),
                    tcell.view(),
                    tw.view(),
                    tr.view(),
                    tg.view(),
                    resident.nstart.view(),
                    b.nindex.view(),
                ],
                b.i1 - b.i0,
            );
            self.run(&[l]);
            if !keep {
                let first = start[b.i0] as usize;
                ctx.read_words_into(b.nindex.buffer(), &mut index[first..first + words])?;
            }
        }
        if !keep {
            // No stage on the device reads it: its memory is not held between steps (nor
            // the search's inputs), and the index was read back above.
            *resident = DeviceList::default();
            *search = SearchArrays::default();
            return Ok(());
        }
        // The device stages read the list here; the index comes to the host only when a
        // host reader asks for it (`NeighbourList::index`).
        let device_tag = NEXT_LIST_TAG.fetch_add(1, Ordering::Relaxed);
        resident.tag = device_tag;
        out.device_tag = device_tag;
        let slot = Arc::new(ResidentIndex {
            ctx: self.ctx.clone(),
            resident: self.resident_list.clone(),
            tag: device_tag,
            entries: total,
            rescued: Mutex::new(None),
        });
        *lock(&self.deferred) = Arc::downgrade(&slot);
        out.defer_index(Box::new(DeferredHandle(slot)));
        Ok(())
    }
}
