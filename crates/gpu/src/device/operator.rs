//! The PPE operator applied from the particles instead of an assembled matrix (kernel
//! `ppe_matrix_free` in `shaders.rs`). It reads the neighbour list and the particles'
//! positions and volumes: 4 bytes per pair plus the particles, against 8 bytes per nonzero
//! for the assembled f32 matrix, at the cost of evaluating the kernel in every product.
//! Where the backend keeps the step's neighbour list on the device
//! ([`crate::ComputeBackend::resident_list`]) the operator reads that copy and uploads no
//! list of its own.

use super::list::DeviceList;
use super::{DeviceArray, GpuContext, GpuError, Launch, Params, View};
use sim_core::grid::Periodic;
use sim_core::resources::NeighbourList;

/// `code` of a free-surface fluid particle (Dirichlet, p = 0).
pub const DIRICHLET: u32 = u32::MAX;
/// `code` of a wall or dummy particle (enters the right-hand side only).
pub const WALL: u32 = u32::MAX - 1;

/// What the operator needs of the particles, in the order the PPE was assembled (sorted).
#[derive(Clone, Copy)]
pub struct PpeParticles<'a> {
    pub dim: usize,
    /// Flattened positions, `dim` per particle, m.
    pub positions_m: &'a [f64],
    pub origin_m: [f64; 3],
    pub volumes_m3: &'a [f64],
    pub is_fluid: &'a [bool],
    /// Unknown index of each particle (u32::MAX when not an unknown).
    pub unknown_of_particle: &'a [u32],
    pub particle_of_unknown: &'a [u32],
    pub neighbours: &'a NeighbourList,
    /// The backend's device copy of `neighbours`, where it holds one: read instead of an
    /// upload (a copy that is not of `neighbours` is ignored and the list uploaded).
    pub resident_list: Option<&'a DeviceList>,
    /// The backend's records of these particles (the pair stages' split positions with the
    /// volumes, and their lo parts: [`crate::ComputeBackend::resident_records`]), where it
    /// holds them: read instead of uploading `pv` and `xlo`.
    pub resident_records: Option<&'a [DeviceArray; 2]>,
    pub support_m: f64,
    /// -dW/dr / r of the kernel at r = 0 (20 alpha / R^2 for Wendland C2), 1/m^(D+2).
    pub kernel_c20: f64,
    /// eta^2 of the Laplacian's denominator, m^2.
    pub eta2_m2: f64,
    /// Closed domains: the diagonal shift of `ppe_assembly.rs`.
    pub diagonal_shift: f64,
    /// The host formed the system's f64 matrix. Without it (the GPU backend's
    /// `gpu.refinement: Device`) the device solve takes the refinement's residual itself,
    /// and `DevicePcg::set_particles` also takes the f64 diagonal of the matrix it forms.
    pub host_matrix: bool,
    pub periodic: Periodic,
}

/// The operator's neighbour index is split into blocks of unknowns, so that no block's
/// share exceeds one storage binding (4 GiB on Vulkan: about 13 M 3D particles' pairs).
pub struct MatrixFreeOperator {
    op: DeviceArray,
    pv: DeviceArray,
    /// For the device assembly only: the constants in the pair stages' layout and the lo
    /// parts of the split positions (`pv` holds the hi parts).
    assembly_op: DeviceArray,
    xlo: DeviceArray,
    lengths: DeviceArray,
    code: DeviceArray,
    part_of: DeviceArray,
    /// Where the codes are formed on the device (kernel `unknown_codes`): the unknown and
    /// the fluid bits, the other particles' index and the workgroups' counts.
    unknown_bits: DeviceArray,
    fluid_bits: DeviceArray,
    others: DeviceArray,
    groups: DeviceArray,
    bits_host: Vec<u32>,
    /// The matrix's row starts summed on the device from `lengths` (`form_on_device`).
    starts: DeviceArray,
    nstart: DeviceArray,
    blocks: Vec<IndexBlock>,
    block_count: usize,
    /// Handles on the backend's resident list when the last upload found one, with the
    /// unknowns [u0, u1) of each of its particle blocks; the own `nstart` and `blocks` are
    /// then empty.
    resident: Option<(DeviceList, Vec<(usize, usize)>)>,
    /// Handles on the backend's particle records when the last upload was given them
    /// (read in place of `pv` and `xlo`, which are then empty).
    records: Option<[DeviceArray; 2]>,
    rows: usize,
    /// Cap on the neighbour entries of one block (default: one binding); tests lower it.
    pub max_block_pairs: Option<usize>,
    /// Form on the device what follows from what is there (the default): the particle
    /// codes and the unknowns' particles from two bits per particle where the unknowns are
    /// numbered in the particles' order, and the assembled matrix's row starts from its
    /// rows' lengths; false uploads them (for tests that compare).
    pub form_on_device: bool,
    /// Uploads whose codes were formed on the device.
    pub codes_formed: usize,
}

/// Unknowns [u0, u1) and the neighbour entries of their particles, from entry `k0` of the
/// whole list.
struct IndexBlock {
    u0: usize,
    u1: usize,
    k0: usize,
    nindex: DeviceArray,
}

impl Default for MatrixFreeOperator {
    fn default() -> Self {
        Self::new()
    }
}

impl MatrixFreeOperator {
    pub fn new() -> Self {
        Self {
            op: DeviceArray::new("operator constants"),
            pv: DeviceArray::new("positions and volumes"),
            assembly_op: DeviceArray::new("assembly constants"),
            xlo: DeviceArray::new("positions (lo)"),
            lengths: DeviceArray::new("matrix row lengths"),
            code: DeviceArray::new("particle codes"),
            part_of: DeviceArray::new("particle of unknown"),
            unknown_bits: DeviceArray::new("unknowns' bits"),
            fluid_bits: DeviceArray::new("fluid particles' bits"),
            others: DeviceArray::new("particles that are not unknowns"),
            groups: DeviceArray::new("unknowns per workgroup"),
            bits_host: Vec::new(),
            starts: DeviceArray::new("matrix row starts summed on the device"),
            nstart: DeviceArray::new("neighbour starts"),
            blocks: Vec::new(),
            block_count: 0,
            resident: None,
            records: None,
            rows: 0,
            max_block_pairs: None,
            form_on_device: true,
            codes_formed: 0,
        }
    }

    /// The particle codes and the unknowns' particles on the device, read back (tests).
    pub fn read_codes(&self, ctx: &GpuContext) -> Result<(Vec<u32>, Vec<u32>), GpuError> {
        Ok((
            ctx.read_words(self.code.buffer(), self.code.len_words)?,
            ctx.read_words(self.part_of.buffer(), self.part_of.len_words)?,
        ))
    }

    /// Each particle's code for the kernels (its unknown, `DIRICHLET` or `WALL`) and each
    /// unknown's particle. Where the unknowns are numbered in the particles' order (unknown
    /// u is the u-th particle that is one, as the PPE assembly numbers them), one bit per
    /// particle says which are unknowns and one which are fluid, and the device forms both
    /// arrays (kernels `fluid_index` over the unknowns' bits, then `unknown_codes`): 0.25 B
    /// per particle up instead of 4 B per particle and 4 B per unknown. Otherwise both go
    /// up as the host has them.
    fn upload_codes(&mut self, ctx: &GpuContext, p: &PpeParticles<'_>) -> Result<(), GpuError> {
        use rayon::prelude::*;
        let n = p.volumes_m3.len();
        let (unknown_of, part_of) = (p.unknown_of_particle, p.particle_of_unknown);
        let is_unknown = |i: usize| p.is_fluid[i] && unknown_of[i] != u32::MAX;
        let in_order = self.form_on_device
            && unknown_of.len() == n
            && p.is_fluid.len() == n
            && part_of
                .par_iter()
                .enumerate()
                .all(|(u, &i)| (i as usize) < n && unknown_of[i as usize] as usize == u)
            && part_of.par_windows(2).all(|w| w[0] < w[1])
            && (0..n).into_par_iter().filter(|&i| is_unknown(i)).count() == part_of.len();
        if !in_order {
            let code: Vec<u32> = (0..n)
                .into_par_iter()
                .map(|i| {
                    if !p.is_fluid[i] {
                        WALL
                    } else if unknown_of[i] == u32::MAX {
                        DIRICHLET
                    } else {
                        unknown_of[i]
                    }
                })
                .collect();
            self.code.upload(ctx, &code)?;
            self.part_of.upload(ctx, part_of)?;
            return Ok(());
        }
        let rows = part_of.len();
        self.bits_host.clear();
        super::pack_bits(&mut self.bits_host, n, is_unknown);
        self.unknown_bits.upload(ctx, &self.bits_host)?;
        self.bits_host.clear();
        super::pack_bits(&mut self.bits_host, n, |i| p.is_fluid[i]);
        self.fluid_bits.upload(ctx, &self.bits_host)?;
        self.code.reserve(ctx, n)?;
        self.part_of.reserve(ctx, rows)?;
        self.others.reserve(ctx, n - rows)?;
        let groups = n.div_ceil(super::shaders::WORKGROUP as usize);
        self.groups.reserve(ctx, groups)?;
        if n > 0 {
            let index_views = [
                self.unknown_bits.view(),
                self.groups.view(),
                self.part_of.view(),
                self.others.view(),
            ];
            let code_views = [
                self.part_of.view(),
                self.others.view(),
                self.fluid_bits.view(),
                self.code.view(),
            ];
            let mut launches = super::bit_index_launches(ctx, n, index_views);
            launches.push(Launch::over(
                ctx,
                "unknown_codes",
                Params::n(n).with_a(rows as u32),
                &code_views,
                n,
            ));
            submit(ctx, launches);
        }
        self.codes_formed += 1;
        Ok(())
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn block_count(&self) -> usize {
        self.block_count
    }

    /// Whether the last upload read the backend's resident neighbour list.
    pub fn reads_resident_list(&self) -> bool {
        self.resident.is_some()
    }

    /// Whether the last upload read the backend's particle records instead of its own.
    pub fn reads_resident_records(&self) -> bool {
        self.records.is_some()
    }

    /// The positions (hi) and volumes the kernels read: the backend's records or `pv`.
    fn positions(&self) -> &DeviceArray {
        self.records.as_ref().map_or(&self.pv, |r| &r[0])
    }

    /// The positions' lo parts the device assembly reads: the backend's or `xlo`.
    fn positions_lo(&self) -> &DeviceArray {
        self.records.as_ref().map_or(&self.xlo, |r| &r[1])
    }

    pub fn upload(&mut self, ctx: &GpuContext, p: &PpeParticles<'_>) -> Result<(), GpuError> {
        let n = p.volumes_m3.len();
        let mut op = vec![0f32; 10];
        op[0] = p.eta2_m2 as f32;
        op[1] = p.diagonal_shift as f32;
        op[2] = p.support_m as f32;
        op[3] = p.kernel_c20 as f32;
        for k in 0..3 {
            op[4 + k] = p.periodic.period_m[k] as f32;
            op[7 + k] = if p.periodic.axes[k] { 1.0 } else { 0.0 };
        }
        // The backend's records hold the same words as `pv` (x - origin rounded to f32, the
        // volume in w) and the lo parts: where it has them, neither goes up again.
        self.records = p
            .resident_records
            .filter(|r| r[0].len_words == 4 * n.max(1) && r[1].len_words == 4 * n.max(1))
            .map(|r| [r[0].share(), r[1].share()]);
        if self.records.is_some() {
            self.pv = DeviceArray::new("positions and volumes");
            self.xlo = DeviceArray::new("positions (lo)");
        } else {
            let mut pv = vec![0f32; 4 * n];
            for i in 0..n {
                for k in 0..p.dim {
                    pv[4 * i + k] = (p.positions_m[i * p.dim + k] - p.origin_m[k]) as f32;
                }
                pv[4 * i + 3] = p.volumes_m3[i] as f32;
            }
            self.pv.upload(ctx, &pv)?;
        }
        self.op.upload(ctx, &op)?;
        self.upload_codes(ctx, p)?;
        self.rows = p.particle_of_unknown.len();
        if let Some(list) = p.resident_list.filter(|r| r.holds(p.neighbours)) {
            // The unknowns are in particle order, so each particle block of the list holds
            // one stretch of them. No second copy of the list is kept.
            let part_of = p.particle_of_unknown;
            let ranges = list
                .blocks()
                .iter()
                .map(|b| {
                    let u0 = part_of.partition_point(|&q| (q as usize) < b.i0);
                    let u1 = part_of.partition_point(|&q| (q as usize) < b.i1);
                    (u0, u1)
                })
                .collect();
            self.resident = Some((list.share(), ranges));
            self.nstart = DeviceArray::new("neighbour starts");
            self.blocks.clear();
            self.block_count = 0;
            return Ok(());
        }
        self.resident = None;
        self.nstart.upload(ctx, &p.neighbours.start)?;
        // Blocks of unknowns whose particles' neighbour entries fit the cap. The unknowns
        // are in particle order, so each block's entries are one stretch of the list.
        let limit = (ctx.max_binding_bytes() / 4) as usize;
        let cap = self.max_block_pairs.unwrap_or(limit).min(limit).max(1);
        let (start, part_of) = (&p.neighbours.start, p.particle_of_unknown);
        let first = |u: usize| start[part_of[u] as usize] as usize;
        let end = |u: usize| start[part_of[u] as usize + 1] as usize;
        let rows = part_of.len();
        let (mut count, mut u0) = (0, 0);
        while u0 < rows || (rows == 0 && count == 0) {
            let k0 = if rows == 0 { 0 } else { first(u0) };
            let mut u1 = u0;
            while u1 < rows && end(u1) - k0 <= cap {
                u1 += 1;
            }
            if u1 == u0 && rows > 0 {
                return Err(GpuError::TooLarge {
                    what: "neighbour index of one particle",
                    bytes: ((end(u0) - k0) * 4) as u64,
                    limit: (cap * 4) as u64,
                });
            }
            let k1 = if u1 > u0 { end(u1 - 1) } else { k0 };
            if self.blocks.len() <= count {
                self.blocks.push(IndexBlock {
                    u0: 0,
                    u1: 0,
                    k0: 0,
                    nindex: DeviceArray::new("neighbour index"),
                });
            }
            let b = &mut self.blocks[count];
            (b.u0, b.u1, b.k0) = (u0, u1, k0);
            b.nindex.upload(ctx, &p.neighbours.index()[k0..k1])?;
            count += 1;
            u0 = u1;
            if rows == 0 {
                break;
            }
        }
        self.block_count = count;
        Ok(())
    }

    /// y = A x: one launch per block of unknowns.
    pub fn apply(&self, ctx: &GpuContext, x: View<'_>, y: View<'_>) -> Vec<(Launch, wgpu::Buffer)> {
        let launch = |u0: usize, u1: usize, k0: usize, nstart: View<'_>, nindex: View<'_>| {
            Launch::over(
                ctx,
                "ppe_matrix_free",
                Params::n(u1).with_b(k0 as u32).with_c(u0 as u32),
                &[
                    self.op.view(),
                    self.positions().view(),
                    self.code.view(),
                    self.part_of.view(),
                    nstart,
                    nindex,
                    x,
                    y,
                ],
                u1 - u0,
            )
        };
        match &self.resident {
            Some((list, ranges)) => list
                .blocks()
                .iter()
                .zip(ranges)
                .filter(|(_, (u0, u1))| u1 > u0)
                .map(|(b, &(u0, u1))| launch(u0, u1, b.k0, list.nstart.view(), b.nindex.view()))
                .collect(),
            None => self.blocks[..self.block_count]
                .iter()
                .map(|b| launch(b.u0, b.u1, b.k0, self.nstart.view(), b.nindex.view()))
                .collect(),
        }
    }

    /// Form the operator's matrix on the device (kernel `ppe_assemble`) into `m`, in CSR,
    /// from what the last [`MatrixFreeOperator::upload`] of `p` put there: the particles and
    /// the list (its own or the backend's resident copy). Besides what `upload` sent, only
    /// the row lengths and starts cross the host link (4 bytes per row each way: the
    /// lengths counted on the device come back, the starts go down) and the lo parts of
    /// the positions (16 bytes per particle), not the 8 bytes per nonzero of an uploaded
    /// matrix. The values are the matrix-free operator's coefficients, from split
    /// positions. With `diag64` (two words per unknown) it also writes each row's diagonal
    /// summed in f64 (kernel `ppe_assemble_f64`: f64 in shaders and 10 storage buffers),
    /// for the refinement on the device.
    pub fn assemble(
        &mut self,
        ctx: &GpuContext,
        p: &PpeParticles<'_>,
        m: &mut super::DeviceMatrix,
        diag64: Option<View<'_>>,
    ) -> Result<(), GpuError> {
        use rayon::prelude::*;
        let part_of = p.particle_of_unknown;
        let rows = part_of.len();
        if rows != self.rows {
            return Err(GpuError::Device(format!(
                "ppe_assemble: the operator holds {} unknowns, the particles {rows}",
                self.rows
            )));
        }
        if !ctx.has_kernel("ppe_assemble") {
            return Err(GpuError::Device(format!(
                "this adapter binds at most {} storage buffers per kernel and the device \
                 assembly needs {}: use gpu.operator Assembled or MatrixFree",
                ctx.limits.max_storage_buffers_per_shader_stage,
                super::shaders::PPE_ASSEMBLE.storage_buffers()
            )));
        }
        // The lo parts of the positions (pv holds their f32 roundings, the hi parts) and
        // the constants with the periods split likewise.
        if self.records.is_none() {
            let mut xlo = vec![[0f32; 4]; p.volumes_m3.len()];
            xlo.par_iter_mut().enumerate().for_each(|(i, l)| {
                for k in 0..p.dim {
                    l[k] = super::list::split_f32(p.positions_m[i * p.dim + k] - p.origin_m[k]).1;
                }
            });
            self.xlo.upload(ctx, super::list::words(&xlo))?;
        }
        let mut op = vec![0f32; 13];
        op[0] = p.support_m as f32;
        op[1] = p.kernel_c20 as f32;
        op[2] = p.eta2_m2 as f32;
        op[3] = p.diagonal_shift as f32;
        for k in 0..3 {
            (op[4 + k], op[7 + k]) = super::list::split_f32(p.periodic.period_m[k]);
            op[10 + k] = if p.periodic.axes[k] { 1.0 } else { 0.0 };
        }
        self.assembly_op.upload(ctx, &op)?;
        // Each row's length (its diagonal and one entry per unknown neighbour) counted on
        // the device; only the lengths come back, for the row starts and the blocks.
        self.lengths.reserve(ctx, rows)?;
        let form = self.form_on_device && rows > 0;
        let groups = rows.div_ceil(super::shaders::WORKGROUP as usize);
        if form {
            self.groups.reserve(ctx, groups)?;
            self.starts.reserve(ctx, rows + 1)?;
        }
        let segments = self.segments(part_of);
        let counts: Vec<(Launch, wgpu::Buffer)> = segments
            .iter()
            .map(|&(i0, i1, k0, nstart, nindex)| {
                Launch::over(
                    ctx,
                    "ppe_row_lengths",
                    Params::n(i1).with_b(k0 as u32).with_c(i0 as u32),
                    &[self.code.view(), nstart, nindex, self.lengths.view()],
                    i1 - i0,
                )
            })
            .collect();
        submit(ctx, counts);
        let too_large = |entries: u64| GpuError::TooLarge {
            what: "PPE matrix",
            bytes: 4 * entries,
            limit: 4 * u32::MAX as u64,
        };
        let row_start: Vec<u32> = if form {
            // The row starts summed on the device (kernel `prefix_sum`), copied to the
            // matrix's where it is one block, and read back for the blocks: they do not go
            // down.
            let views = [self.lengths.view(), self.groups.view(), self.starts.view()];
            submit(
                ctx,
                vec![
                    Launch::over(ctx, "prefix_sum", Params::n(rows), &views, rows),
                    Launch::groups(ctx, "scan", Params::n(groups), &[self.groups.view()], 1),
                    Launch::over(ctx, "prefix_sum", Params::n(rows).with_a(1), &views, rows),
                ],
            );
            let starts: Vec<u32> = ctx.read_words(self.starts.buffer(), rows + 1)?;
            // A sum past u32 wraps: a start below the one before.
            if let Some(w) = starts.par_windows(2).position_any(|w| w[1] < w[0]) {
                return Err(too_large(starts[w] as u64 + u32::MAX as u64));
            }
            starts
        } else {
            let lengths: Vec<u32> = ctx.read_words(self.lengths.buffer(), rows)?;
            let mut row_start = Vec::with_capacity(rows + 1);
            row_start.push(0u32);
            for l in &lengths {
                let last = *row_start.last().expect("non-empty");
                row_start.push(
                    last.checked_add(*l)
                        .ok_or_else(|| too_large(last as u64 + *l as u64))?,
                );
            }
            row_start
        };
        if diag64.is_some() && !ctx.has_kernel("ppe_assemble_f64") {
            return Err(GpuError::Device(
                "the f64 diagonal needs kernel ppe_assemble_f64 (f64 in shaders, 10 storage \
                 buffers), which this adapter lacks: set gpu.refinement Host"
                    .into(),
            ));
        }
        let blocks = m.reserve_csr_from(ctx, &row_start, form.then_some(&self.starts))?;
        let mut launches = Vec::new();
        for blk in &blocks {
            let (row0, block_rows) = (blk.row0, blk.rows);
            if block_rows == 0 {
                continue;
            }
            // The particles whose rows this matrix block holds.
            let (p0, p1) = (
                part_of[row0] as usize,
                part_of[row0 + block_rows - 1] as usize + 1,
            );
            for &(i0, i1, k0, nstart, nindex) in &segments {
                let (a, b) = (i0.max(p0), i1.min(p1));
                if a >= b {
                    continue;
                }
                let mut views = vec![
                    self.assembly_op.view(),
                    self.positions().view(),
                    self.positions_lo().view(),
                    self.code.view(),
                    nstart,
                    nindex,
                    blk.rs,
                    blk.col,
                    blk.val,
                ];
                views.extend(diag64);
                launches.push(Launch::over(
                    ctx,
                    if diag64.is_some() {
                        "ppe_assemble_f64"
                    } else {
                        "ppe_assemble"
                    },
                    Params::n(b)
                        .with_a(row0 as u32)
                        .with_b(k0 as u32)
                        .with_c(a as u32),
                    &views,
                    b - a,
                ));
            }
        }
        // Submitted, not waited for: the solve's launches follow on the same queue.
        submit(ctx, launches);
        Ok(())
    }

    /// The list's blocks, as particle ranges [i0, i1), their first entries and their
    /// views (`part_of`: the particle of each unknown).
    fn segments(&self, part_of: &[u32]) -> Vec<(usize, usize, usize, View<'_>, View<'_>)> {
        match &self.resident {
            Some((list, _)) => list
                .blocks()
                .iter()
                .map(|b| (b.i0, b.i1, b.k0, list.nstart.view(), b.nindex.view()))
                .collect(),
            None => self.blocks[..self.block_count]
                .iter()
                .filter(|b| b.u1 > b.u0)
                .map(|b| {
                    let (i0, i1) = (part_of[b.u0] as usize, part_of[b.u1 - 1] as usize + 1);
                    (i0, i1, b.k0, self.nstart.view(), b.nindex.view())
                })
                .collect(),
        }
    }

    /// Device memory of the operator's own arrays (a resident list and resident records
    /// are the backend's).
    pub fn bytes(&self) -> usize {
        [
            &self.op,
            &self.pv,
            &self.assembly_op,
            &self.xlo,
            &self.lengths,
            &self.code,
            &self.part_of,
            &self.nstart,
        ]
        .iter()
        .map(|a| a.bytes())
        .sum::<usize>()
            + self.blocks.iter().map(|b| b.nindex.bytes()).sum::<usize>()
    }
}

/// Record `launches` into one compute pass and submit it, without waiting.
fn submit(ctx: &GpuContext, launches: Vec<(Launch, wgpu::Buffer)>) {
    let (recorded, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) = launches.into_iter().unzip();
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        super::encode(ctx, &mut pass, &recorded);
    }
    ctx.submit(enc);
}
