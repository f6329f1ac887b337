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
    pub support_m: f64,
    /// -dW/dr / r of the kernel at r = 0 (20 alpha / R^2 for Wendland C2), 1/m^(D+2).
    pub kernel_c20: f64,
    /// eta^2 of the Laplacian's denominator, m^2.
    pub eta2_m2: f64,
    /// Closed domains: the diagonal shift of `ppe_assembly.rs`.
    pub diagonal_shift: f64,
    pub periodic: Periodic,
}

/// The operator's neighbour index is split into blocks of unknowns, so that no block's
/// share exceeds one storage binding (4 GiB on Vulkan: about 13 M 3D particles' pairs).
pub struct MatrixFreeOperator {
    op: DeviceArray,
    pv: DeviceArray,
    code: DeviceArray,
    part_of: DeviceArray,
    nstart: DeviceArray,
    blocks: Vec<IndexBlock>,
    block_count: usize,
    /// Handles on the backend's resident list when the last upload found one, with the
    /// unknowns [u0, u1) of each of its particle blocks; the own `nstart` and `blocks` are
    /// then empty.
    resident: Option<(DeviceList, Vec<(usize, usize)>)>,
    rows: usize,
    /// Cap on the neighbour entries of one block (default: one binding); tests lower it.
    pub max_block_pairs: Option<usize>,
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
            code: DeviceArray::new("particle codes"),
            part_of: DeviceArray::new("particle of unknown"),
            nstart: DeviceArray::new("neighbour starts"),
            blocks: Vec::new(),
            block_count: 0,
            resident: None,
            rows: 0,
            max_block_pairs: None,
        }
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
        let mut pv = vec![0f32; 4 * n];
        for i in 0..n {
            for k in 0..p.dim {
                pv[4 * i + k] = (p.positions_m[i * p.dim + k] - p.origin_m[k]) as f32;
            }
            pv[4 * i + 3] = p.volumes_m3[i] as f32;
        }
        let code: Vec<u32> = (0..n)
            .map(|i| {
                if !p.is_fluid[i] {
                    WALL
                } else if p.unknown_of_particle[i] == u32::MAX {
                    DIRICHLET
                } else {
                    p.unknown_of_particle[i]
                }
            })
            .collect();
        self.op.upload(ctx, &op)?;
        self.pv.upload(ctx, &pv)?;
        self.code.upload(ctx, &code)?;
        self.part_of.upload(ctx, p.particle_of_unknown)?;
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
            b.nindex.upload(ctx, &p.neighbours.index[k0..k1])?;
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
                    self.pv.view(),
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

    /// Device memory of the operator's own arrays (a resident list is the backend's).
    pub fn bytes(&self) -> usize {
        [&self.op, &self.pv, &self.code, &self.part_of, &self.nstart]
            .iter()
            .map(|a| a.bytes())
            .sum::<usize>()
            + self.blocks.iter().map(|b| b.nindex.bytes()).sum::<usize>()
    }
}
