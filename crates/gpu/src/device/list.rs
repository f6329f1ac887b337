//! What the pair stages on the device (the kernel-sum density, the corrector's gradient,
//! the viscosity, the shifting) have in common: the neighbour list on the device (the
//! particles' starts and the index in blocks that fit one binding; the backend keeps its
//! latest build resident, [`super::backend::WgpuBackend`], and a stage given a list the
//! backend does not hold uploads its own copy, [`resolve`]), the one set of arrays they
//! share ([`PairArrays`]; the particles' records in it, split positions, volumes and fluid
//! flags, go up only when they changed since the last stage,
//! [`PairArrays::upload_positions`], and the neighbour search sends them where these stages
//! read its list, forming its own cell-relative coordinates from them on the device,
//! [`crate::SearchRecords`]), their constants' layout, and the splitting of f64
//! values into two f32 that they use for their differences.

use super::{DeviceArray, GpuContext, GpuError, Launch, Params, View};
use sim_core::components::ParticleKind;
use sim_core::grid::Periodic;
use sim_core::resources::NeighbourList;
use std::sync::atomic::{AtomicBool, Ordering::Relaxed};

/// A value split into its f32 rounding and the f32 of the remainder: hi + lo carries about
/// 48 bits.
#[inline]
pub fn split_f32(x: f64) -> (f32, f32) {
    let hi = x as f32;
    (hi, (x - hi as f64) as f32)
}

/// Four-word records as the 32-bit words that a device upload counts.
pub fn words(v: &[[f32; 4]]) -> &[f32] {
    bytemuck::cast_slice(v)
}

/// Particles [i0, i1) and their neighbour entries, from entry `k0` of the whole list.
pub struct ListBlock {
    pub i0: usize,
    pub i1: usize,
    pub k0: usize,
    pub nindex: DeviceArray,
}

/// A neighbour list on the device: the particles' starts and the index in blocks of
/// particles whose entries fit one binding (a 30 M-particle 3D list is about 9 GB; Vulkan
/// binds at most 4 GiB). The blocks cover every particle, an empty block included.
pub struct DeviceList {
    pub nstart: DeviceArray,
    pub blocks: Vec<ListBlock>,
    pub block_count: usize,
    /// The [`NeighbourList::device_tag`] of the host list this equals (0: none).
    pub tag: u64,
}

impl Default for DeviceList {
    fn default() -> Self {
        Self {
            nstart: DeviceArray::new("neighbour starts"),
            blocks: Vec::new(),
            block_count: 0,
            tag: 0,
        }
    }
}

impl DeviceList {
    /// Split particles [0, n) into blocks of at most `cap` entries (`start` of n + 1
    /// entries; a particle with more is a block alone) and reserve each block's index: the
    /// block boundaries, without data.
    pub fn plan(&mut self, ctx: &GpuContext, start: &[u32], cap: usize) -> Result<(), GpuError> {
        let n = start.len().saturating_sub(1);
        let (mut count, mut i0) = (0, 0);
        self.tag = 0;
        while i0 < n {
            let k0 = start[i0] as usize;
            let mut i1 = i0;
            while i1 < n && start[i1 + 1] as usize - k0 <= cap {
                i1 += 1;
            }
            if i1 == i0 {
                // One particle over the cap: alone in its block, if its list fits a binding.
                let limit = (ctx.max_binding_bytes() / 4) as usize;
                if start[i0 + 1] as usize - k0 > limit {
                    return Err(GpuError::TooLarge {
                        what: "neighbour index of one particle",
                        bytes: ((start[i0 + 1] as usize - k0) * 4) as u64,
                        limit: (limit * 4) as u64,
                    });
                }
                i1 = i0 + 1;
            }
            if self.blocks.len() <= count {
                self.blocks.push(ListBlock {
                    i0: 0,
                    i1: 0,
                    k0: 0,
                    nindex: DeviceArray::new("neighbour index"),
                });
            }
            let b = &mut self.blocks[count];
            (b.i0, b.i1, b.k0) = (i0, i1, k0);
            b.nindex.reserve(ctx, start[i1] as usize - k0)?;
            count += 1;
            i0 = i1;
        }
        self.block_count = count;
        Ok(())
    }

    /// Upload a host list whole.
    pub fn upload_list(
        &mut self,
        ctx: &GpuContext,
        list: &NeighbourList,
        cap: usize,
    ) -> Result<(), GpuError> {
        self.nstart.upload(ctx, &list.start)?;
        self.plan(ctx, &list.start, cap)?;
        for b in &mut self.blocks[..self.block_count] {
            let k1 = list.start[b.i1] as usize;
            b.nindex.upload(ctx, &list.index()[b.k0..k1])?;
        }
        self.tag = list.device_tag;
        Ok(())
    }

    /// Whether this is the device copy of `list`.
    pub fn holds(&self, list: &NeighbourList) -> bool {
        self.tag != 0
            && self.tag == list.device_tag
            && self.nstart.len_words == list.start.len().max(1)
            && self.block_count > 0
            && self.blocks[self.block_count - 1].i1 + 1 == list.start.len()
    }

    pub fn blocks(&self) -> &[ListBlock] {
        &self.blocks[..self.block_count]
    }

    /// Handles on the same device arrays ([`DeviceArray::share`]): the list is not copied.
    pub fn share(&self) -> DeviceList {
        DeviceList {
            nstart: self.nstart.share(),
            blocks: self
                .blocks()
                .iter()
                .map(|b| ListBlock {
                    i0: b.i0,
                    i1: b.i1,
                    k0: b.k0,
                    nindex: b.nindex.share(),
                })
                .collect(),
            block_count: self.block_count,
            tag: self.tag,
        }
    }

    pub fn bytes(&self) -> usize {
        self.nstart.bytes() + self.blocks.iter().map(|b| b.nindex.bytes()).sum::<usize>()
    }
}

/// What every pair stage reads of the particles (all of them, in the neighbour list's
/// order). Vectors are flattened, `dim` entries per particle.
#[derive(Clone, Copy)]
pub struct PairParticles<'a> {
    pub dim: usize,
    pub positions_m: &'a [f64],
    /// Subtracted from the positions before the split (the grid origin), so that a tank far
    /// from the origin keeps its digits.
    pub origin_m: [f64; 3],
    /// Velocities, m/s: the walls' own for boundary particles.
    pub velocity_m_s: &'a [f64],
    pub volume_m3: &'a [f64],
    pub kind: &'a [ParticleKind],
    /// The walls' normals into the fluid (read for boundary particles only).
    pub normal: &'a [f64],
    pub neighbours: &'a NeighbourList,
    pub support_m: f64,
    /// -dW/dr / r of the kernel at r = 0 (20 alpha / R^2 for Wendland C2), 1/m^(D+2).
    pub kernel_c20: f64,
    pub periodic: Periodic,
}

impl<'a> PairParticles<'a> {
    /// What the particles' records on the device are made of.
    pub fn records(&self) -> ParticleRecords<'a> {
        ParticleRecords {
            dim: self.dim,
            positions_m: self.positions_m,
            origin_m: self.origin_m,
            volume_m3: self.volume_m3,
            kind: self.kind,
        }
    }
}

/// What the particles' records on the device (`xhi`, `xlo`: the split positions relative
/// to `origin_m`, the volumes and the fluid flags) are made of, in the neighbour list's
/// order: what [`PairArrays::upload_records`] sends, from a pair stage or from the
/// neighbour search that comes before them all.
#[derive(Clone, Copy)]
pub struct ParticleRecords<'a> {
    pub dim: usize,
    pub positions_m: &'a [f64],
    pub origin_m: [f64; 3],
    pub volume_m3: &'a [f64],
    pub kind: &'a [ParticleKind],
}

/// The arrays a pair stage uploads (constants, four per-particle inputs) and its output,
/// and the list it uploads when the backend holds none. The stages run one after another,
/// so the backend keeps one set for all of them: the device holds the largest stage's
/// arrays, not their sum.
///
/// Only the fluid particles' data goes up every step: the boundary particles' (their
/// records, velocities, normals and depths) are kept on the device in their own order
/// (`WallStore`) and go up only when they change, and kernels on the device place both in
/// the particles' order ([`super::shaders::SCATTER_RECORDS`],
/// [`super::shaders::SCATTER_INPUTS`]) from one bit per particle that says which is which.
/// Likewise only the fluid particles' results come back ([`PairArrays::run_reading`]).
pub struct PairArrays {
    pub op: DeviceArray,
    pub xhi: DeviceArray,
    pub xlo: DeviceArray,
    /// A stage's own inputs (`PairArrays::upload_inputs`); not public, so that every writer
    /// of them forgets `held_inputs` (the search for detached fluid reserves `uhi` for its
    /// labels through [`PairArrays::reserve_labels`]).
    pub(super) uhi: DeviceArray,
    aux: DeviceArray,
    pub out: DeviceArray,
    /// Per-neighbour-entry results, one array per block of the list (the PPE's pair
    /// coefficients: 4 bytes per entry).
    pub entry_out: Vec<DeviceArray>,
    /// The search for detached fluid's per-pass counters ([`super::detached`]; its labels
    /// and the particles it finds are in `uhi` and `out`, which every stage that reads them
    /// fills in the same call).
    pub counts: DeviceArray,
    pub list: DeviceList,
    /// One bit per particle of the records on the device: 1 fluid, 0 boundary.
    kinds: DeviceArray,
    /// The fluid and the boundary particles' indices (rank to particle) of the records on
    /// the device, built there from `kinds` ([`super::shaders::FLUID_INDEX`]) with each
    /// upload of the records, and the workgroups' counts they are built from.
    fluid_index: DeviceArray,
    wall_index: DeviceArray,
    fluid_groups: DeviceArray,
    /// How many fluid particles `fluid_index` holds; `None` until the records are up.
    fluid_count: Option<usize>,
    /// The fluid particles' inputs on their way up, and their results on the way back
    /// ([`super::shaders::GATHER_FLUID`]): one array, as a stage uses it for one, then the
    /// other.
    packed: DeviceArray,
    walls: WallStore,
    /// The host's packed records, kept between calls: arrays of 16-80 B per particle
    /// allocated afresh every call were mapped and faulted in page by page each time (at
    /// 1 M particles, tens of ms per stage).
    staging: Staging,
    /// What `xhi`/`xlo` hold on the device, kept on the host to compare the next stage's
    /// particles with.
    uploaded: UploadedParticles,
    /// What `uhi` and `aux` hold where the last [`PairArrays::upload_inputs`] left them:
    /// its records of `aux` per particle and its walls' layout (the fluid particles' records
    /// are `staging.fluid`). `None` once anything else may have written them.
    held_inputs: Option<(usize, WallLayout)>,
}

/// Records per fluid particle of a stage's packed inputs: `uhi` and the first `aux` record
/// ([`PairArrays::upload_inputs`]).
const FLUID_INPUTS: usize = 2;

/// What a pair stage's kernel writes per particle (`written` words) and which of it comes
/// back for each fluid particle: the first `record_words` of each of the first `records`
/// four-word records (or, for [`Readback::words`], all the words). A vector result's
/// fourth word is padding, and 2D uses two of the four: each came back as zeros before
/// (2026-12-24), with the shifting's velocity correction where the case does not correct
/// the velocity.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Readback {
    pub written: usize,
    pub record_words: usize,
    pub records: usize,
}

impl Readback {
    /// All of the `words` words each particle's kernel writes (a scalar stage's).
    pub fn words(words: usize) -> Self {
        Self {
            written: words,
            record_words: words,
            records: 1,
        }
    }

    /// The first `dim` words of each of the first `records` of the `written` four-word
    /// records each particle's kernel writes (a vector stage's).
    pub fn vectors(written: usize, records: usize, dim: usize) -> Self {
        Self {
            written: 4 * written,
            record_words: dim,
            records: records.min(written),
        }
    }

    /// Words per fluid particle that come back.
    pub fn per(&self) -> usize {
        self.record_words * self.records
    }
}

/// Words per fluid particle of `packed`: the largest of a stage's inputs
/// ([`FLUID_INPUTS`] records: 8 words), the records (8) and the results (the shifting's
/// shift and velocity correction, 8).
const PACKED_WORDS: usize = 8;

/// Reserve `packed` for `nf` fluid particles' `words` words (at least the largest stage's,
/// [`PACKED_WORDS`], so that it is not grown stage by stage, and one record: the kernels bind
/// it as records).
fn reserve_packed(
    ctx: &GpuContext,
    packed: &mut DeviceArray,
    words: usize,
    nf: usize,
) -> Result<(), GpuError> {
    packed.reserve(ctx, (PACKED_WORDS.max(words) * nf).max(4))
}

/// Reserve `packed` for `nf` fluid particles ([`reserve_packed`]) and write their `records`
/// at its start.
fn upload_packed(
    ctx: &GpuContext,
    packed: &mut DeviceArray,
    records: &[[f32; 4]],
    nf: usize,
) -> Result<(), GpuError> {
    reserve_packed(ctx, packed, 4 * records.len() / nf.max(1), nf)?;
    if !records.is_empty() {
        ctx.write(packed.buffer(), words(records));
    }
    Ok(())
}

/// Where a stage's kernel reads a boundary particle's data in `uhi` and `aux`
/// ([`super::shaders::SCATTER_INPUTS`]); `uhi` holds the velocity's f32 rounding in each.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WallLayout {
    /// The velocity's remainder in the first `aux` record (the velocity divergence).
    Velocity = 0,
    /// The remainder in the first, the normal and the depth outside the tank in the second
    /// (the viscosity, the PPE's pair terms, the corrector's gradient, the shifting).
    VelocityAndNormal = 1,
}

/// The boundary particles' data on the device, in their order among the boundary particles
/// (the particles' order with the fluid left out), with the host's copy of what it holds.
/// A tank's walls do not move, and their order among themselves stays from step to step
/// while the fluid's changes, so their data goes up once instead of with every upload of
/// the records and every stage. A wall that moves goes up again with its change.
struct WallStore {
    /// Two records per wall: the position's f32 rounding (relative to the origin) and the
    /// volume; the remainder and 0 (the fluid flag).
    records: DeviceArray,
    /// Three records per wall: the velocity's rounding, its remainder, and the normal with
    /// the depth outside the tank (the last depth a stage gave, 0 before any did).
    inputs: DeviceArray,
    records_kept: Vec<[f32; 4]>,
    inputs_kept: Vec<[f32; 4]>,
    staged: Vec<[f32; 4]>,
}

impl Default for WallStore {
    fn default() -> Self {
        Self {
            records: DeviceArray::new("walls' positions and volumes"),
            inputs: DeviceArray::new("walls' velocities, normals and depths"),
            records_kept: Vec::new(),
            inputs_kept: Vec::new(),
            staged: Vec::new(),
        }
    }
}

/// Whether the boundary particles' records, `W` per wall, are those the device holds
/// (`kept`, what went up last), bit for bit (the f32 values the device would get; a NaN's
/// bits match): each wall's are checked where they are formed, in the fluid particles'
/// pass of [`for_each_ranked`], and staged and uploaded only where one differs. Walls that
/// did not move (every step of most scenes) are then neither written to a staging array
/// nor read from it: staged and compared, a stage's inputs took 7.3-9.9 ms of host work per
/// call at 240 k fluid particles on two threads, checked where they are formed 5.3-9.3 (a
/// temporary lap in this function; the `gpu_bench` command and its stage figures are in
/// BENCHMARKS.md, "The walls' records checked where they are formed").
struct WallCheck<'a, const W: usize> {
    kept: &'a [[f32; 4]],
    same: AtomicBool,
}

impl<'a, const W: usize> WallCheck<'a, W> {
    fn new(device: &DeviceArray, kept: &'a [[f32; 4]], walls: usize) -> Self {
        Self {
            kept,
            same: (device.buffer.is_some() && kept.len() == W * walls).into(),
        }
    }

    /// Wall `rank`'s records as formed now.
    fn check(&self, rank: usize, records: &[[f32; 4]; W]) {
        let bits = |r: [f32; 4]| -> [u32; 4] { bytemuck::cast(r) };
        // Once one differs (or the device holds none), nothing more is compared.
        if !self.same.load(Relaxed) {
            return;
        }
        let kept = &self.kept[W * rank..W * rank + W];
        if (0..W).any(|k| bits(records[k]) != bits(kept[k])) {
            self.same.store(false, Relaxed);
        }
    }

    fn unchanged(self) -> bool {
        self.same.into_inner()
    }
}

/// Form every wall's records (`record(i, rank)`) into `staged`, on all threads.
fn stage_walls<const W: usize>(
    kind: &[ParticleKind],
    staged: &mut Vec<[f32; 4]>,
    walls: usize,
    record: impl Fn(usize, usize) -> [[f32; 4]; W] + Sync,
) {
    staged.resize(W * walls, [0.0; 4]);
    let no_fluid: &mut [[f32; 4]] = &mut [];
    for_each_ranked(
        kind,
        no_fluid,
        0,
        staged,
        W,
        |_, _| {},
        |i, rank, r| r.copy_from_slice(&record(i, rank)),
    );
}

/// Upload `staged` into `device`; `staged` is then what `kept` holds.
fn upload_walls(
    ctx: &GpuContext,
    device: &mut DeviceArray,
    kept: &mut Vec<[f32; 4]>,
    staged: &mut Vec<[f32; 4]>,
) -> Result<(), GpuError> {
    // Forgotten first: a failed upload leaves nothing that claims the device holds them.
    kept.clear();
    // One record at least: a kernel binds the array as records (16 bytes) with no walls too.
    device.reserve(ctx, (4 * staged.len()).max(4))?;
    if !staged.is_empty() {
        ctx.write(device.buffer(), words(staged));
    }
    std::mem::swap(kept, staged);
    Ok(())
}

/// Particles per chunk of the parallel passes that need each particle's rank among its
/// kind (fluid or boundary).
const RANK_CHUNK: usize = 4096;

/// Call `on_fluid(i, records)` for each fluid particle i with its `fluid_per` records of
/// `fluid` (in the fluid particles' order), and `on_wall(i, rank, records)` for each
/// boundary particle with its rank among them and its `wall_per` records of `walls`, on all
/// threads. `fluid` and `walls` hold exactly that many records.
fn for_each_ranked<R: Send>(
    kind: &[ParticleKind],
    fluid: &mut [R],
    fluid_per: usize,
    walls: &mut [R],
    wall_per: usize,
    on_fluid: impl Fn(usize, &mut [R]) + Sync,
    on_wall: impl Fn(usize, usize, &mut [R]) + Sync,
) {
    use rayon::prelude::*;
    let counts: Vec<usize> = kind
        .par_chunks(RANK_CHUNK)
        .map(|c| c.iter().filter(|k| k.is_fluid()).count())
        .collect();
    let mut parts = Vec::with_capacity(counts.len());
    let (mut f, mut w, mut wall_rank) = (fluid, walls, 0);
    for (c, &nf) in counts.iter().enumerate() {
        let nw = kind[c * RANK_CHUNK..].len().min(RANK_CHUNK) - nf;
        let (fa, fb) = std::mem::take(&mut f).split_at_mut(nf * fluid_per);
        let (wa, wb) = std::mem::take(&mut w).split_at_mut(nw * wall_per);
        (f, w) = (fb, wb);
        parts.push((fa, wa, wall_rank));
        wall_rank += nw;
    }
    parts
        .into_par_iter()
        .enumerate()
        .for_each(|(c, (mut fa, mut wa, mut rank))| {
            let first = c * RANK_CHUNK;
            for (i, k) in (first..).zip(&kind[first..(first + RANK_CHUNK).min(kind.len())]) {
                if k.is_fluid() {
                    let (a, b) = std::mem::take(&mut fa).split_at_mut(fluid_per);
                    on_fluid(i, a);
                    fa = b;
                } else {
                    let (a, b) = std::mem::take(&mut wa).split_at_mut(wall_per);
                    on_wall(i, rank, a);
                    (wa, rank) = (b, rank + 1);
                }
            }
        });
}

/// Whether two records' first `words` words are the same, bit for bit.
fn same_words(a: &[f32; 4], b: &[f32; 4], words: usize) -> bool {
    (0..words).all(|k| a[k].to_bits() == b[k].to_bits())
}

/// The host's copy of what the particles' records on the device were made from.
#[derive(Default)]
struct UploadedParticles {
    valid: bool,
    dim: usize,
    origin_m: [f64; 3],
    positions_m: Vec<f64>,
    volume_m3: Vec<f64>,
    fluid: Vec<bool>,
}

impl UploadedParticles {
    /// Whether the records were made from exactly these particles (bit for bit; a NaN
    /// never matches, so it is uploaded again).
    fn holds(&self, p: &ParticleRecords<'_>) -> bool {
        use rayon::prelude::*;
        self.valid
            && self.dim == p.dim
            && self.origin_m == p.origin_m
            && self.positions_m.len() == p.positions_m.len()
            && self.volume_m3.len() == p.volume_m3.len()
            && self.fluid.len() == p.kind.len()
            && self
                .positions_m
                .par_iter()
                .zip(p.positions_m)
                .all(|(a, b)| a == b)
            && self
                .volume_m3
                .par_iter()
                .zip(p.volume_m3)
                .all(|(a, b)| a == b)
            && self
                .fluid
                .par_iter()
                .zip(p.kind)
                .all(|(&a, b)| a == b.is_fluid())
    }

    fn clear(&mut self) {
        self.valid = false;
    }

    fn set(&mut self, p: &ParticleRecords<'_>) {
        use rayon::prelude::*;
        self.dim = p.dim;
        self.origin_m = p.origin_m;
        self.positions_m.clear();
        self.positions_m
            .par_extend(p.positions_m.par_iter().copied());
        self.volume_m3.clear();
        self.volume_m3.par_extend(p.volume_m3.par_iter().copied());
        self.fluid.clear();
        self.fluid
            .par_extend(p.kind.par_iter().map(|k| k.is_fluid()));
        self.valid = true;
    }
}

/// Host staging of [`PairArrays`]'s uploads: the fluid particles' packed records, and the
/// particles' kind bits.
#[derive(Default)]
struct Staging {
    fluid: Vec<[f32; 4]>,
    /// The fluid particles' fourth words of their two input records, where only they go up
    /// ([`PairArrays::upload_inputs`]).
    fourth: Vec<f32>,
    kinds: Vec<u32>,
    /// The fluid particles' packed results of the last `run_reading`, read back here.
    results: Vec<f32>,
}

impl Default for PairArrays {
    fn default() -> Self {
        Self {
            op: DeviceArray::new("pair stage constants"),
            xhi: DeviceArray::new("positions (hi) and volumes"),
            xlo: DeviceArray::new("positions (lo) and fluid flags"),
            uhi: DeviceArray::new("velocities (hi) and a per-particle field"),
            aux: DeviceArray::new("velocities (lo), normals and flags"),
            out: DeviceArray::new("pair stage results"),
            entry_out: Vec::new(),
            counts: DeviceArray::new("detached-fluid pass counters"),
            list: DeviceList::default(),
            kinds: DeviceArray::new("particles' kind bits"),
            fluid_index: DeviceArray::new("fluid particles' index"),
            wall_index: DeviceArray::new("boundary particles' index"),
            fluid_groups: DeviceArray::new("fluid particles per workgroup"),
            fluid_count: None,
            packed: DeviceArray::new("pair stage inputs and results of the fluid particles"),
            walls: WallStore::default(),
            staging: Staging::default(),
            uploaded: UploadedParticles::default(),
            held_inputs: None,
        }
    }
}

/// The split position (relative to `origin_m`) and volume of particle i, as its two
/// records `xhi`, `xlo` (the fluid flag, w of the second, left 0).
fn particle_records(p: &ParticleRecords<'_>, i: usize, r: &mut [[f32; 4]]) {
    (r[0], r[1]) = ([0.0; 4], [0.0; 4]);
    for k in 0..p.dim {
        (r[0][k], r[1][k]) = split_f32(p.positions_m[i * p.dim + k] - p.origin_m[k]);
    }
    r[0][3] = p.volume_m3[i] as f32;
}

impl PairArrays {
    /// Pack and upload one stage's inputs: `op` (its constants; see [`pair_constants`]), the
    /// particles' records `xhi`/`xlo` ([`PairArrays::upload_positions`]: uploaded only when
    /// they changed since the last stage), and what `fill(i, uhi, aux)` sets of fluid
    /// particle i's own records (`uhi` and the first of its `aux_per` records of `aux`; zero
    /// on entry). A fluid particle's further records of `aux` are zero: every kernel reads the
    /// second record only of a boundary particle (its normal and depth), so they are cleared
    /// on the device, not sent (16 B per fluid particle and stage that went up as zeros). A
    /// boundary particle's records are its velocity, normal and `wall_depth_m` (kept by the
    /// last stage that gave one) in the stage's `layout`, from the data kept on the device,
    /// which goes up only where it changed.
    ///
    /// Where the last stage's inputs are still on the device in the same layout and the
    /// fluid's records differ from them only in their fourth words (the corrector's
    /// gradient after the PPE's pair terms: the same u*, now with the pressure), only
    /// those words go up, 8 B per fluid particle instead of 32 ([`super::shaders::SCATTER_W`]).
    pub fn upload_inputs(
        &mut self,
        ctx: &GpuContext,
        op: &[f32],
        p: &PairParticles<'_>,
        aux_per: usize,
        layout: WallLayout,
        wall_depth_m: Option<&[f64]>,
        fill: impl Fn(usize, &mut [f32; 4], &mut [f32; 4]) + Sync,
    ) -> Result<(), GpuError> {
        self.upload_positions(ctx, op, p)?;
        let nf = self.fluid_count.ok_or_else(|| {
            GpuError::Device("the fluid particles' index was not built with the records".into())
        })?;
        let (dim, n) = (p.dim, p.kind.len());
        let per = aux_per.max(1);
        // Forgotten until this upload is done: a failed one leaves nothing claimed.
        let held = self.held_inputs.take();
        let (st, walls) = (&mut self.staging, &mut self.walls);
        let reuse = held == Some((per, layout)) && st.fluid.len() == FLUID_INPUTS * nf;
        st.fluid.resize(FLUID_INPUTS * nf, [0.0; 4]);
        let kept = &walls.inputs_kept;
        let kept_depth = |rank: usize| kept.get(3 * rank + 2).map_or(0.0, |r| r[3]);
        let wall_inputs = |i: usize, rank: usize| {
            let mut r = [[0.0f32; 4]; 3];
            for k in 0..dim {
                (r[0][k], r[1][k]) = split_f32(p.velocity_m_s[i * dim + k]);
                r[2][k] = p.normal[i * dim + k] as f32;
            }
            r[2][3] = wall_depth_m.map_or_else(|| kept_depth(rank), |d| d[i] as f32);
            r
        };
        let check = WallCheck::<3>::new(&walls.inputs, kept, n - nf);
        // Whether every fluid record's first three words, and all four, are those on the
        // device, bit for bit (checked where they are formed, as the walls' are).
        let (same_xyz, same_all) = (AtomicBool::new(reuse), AtomicBool::new(reuse));
        let no_walls: &mut [[f32; 4]] = &mut [];
        for_each_ranked(
            p.kind,
            &mut st.fluid,
            FLUID_INPUTS,
            no_walls,
            0,
            |i, r| {
                let (mut u, mut a) = ([0.0f32; 4], [0.0f32; 4]);
                fill(i, &mut u, &mut a);
                if same_xyz.load(Relaxed) {
                    if !(same_words(&u, &r[0], 3) && same_words(&a, &r[1], 3)) {
                        same_xyz.store(false, Relaxed);
                        same_all.store(false, Relaxed);
                    } else if same_all.load(Relaxed)
                        && !(same_words(&u, &r[0], 4) && same_words(&a, &r[1], 4))
                    {
                        same_all.store(false, Relaxed);
                    }
                }
                (r[0], r[1]) = (u, a);
            },
            |i, rank, _| check.check(rank, &wall_inputs(i, rank)),
        );
        let walls_same = check.unchanged();
        if walls_same && same_all.into_inner() {
            // All of it is on the device already (a stage run again on the same inputs).
            self.held_inputs = Some((per, layout));
            return Ok(());
        }
        if walls_same && same_xyz.into_inner() {
            use rayon::prelude::*;
            st.fourth.resize(2 * nf, 0.0);
            st.fourth
                .par_chunks_mut(2)
                .zip(st.fluid.par_chunks(FLUID_INPUTS))
                .for_each(|(w, r)| (w[0], w[1]) = (r[0][3], r[1][3]));
            reserve_packed(ctx, &mut self.packed, 2, nf)?;
            if nf > 0 {
                ctx.write(self.packed.buffer(), &st.fourth);
            }
            let prm = Params::n(nf).with_b(per as u32);
            let views = [
                self.fluid_index.view(),
                self.packed.view(),
                self.uhi.view(),
                self.aux.view(),
            ];
            let (l, _uniform) = Launch::over(ctx, "scatter_w", prm, &views, nf);
            super::submit_launches(ctx, &[l]);
            self.held_inputs = Some((per, layout));
            return Ok(());
        }
        if !walls_same {
            stage_walls(p.kind, &mut walls.staged, n - nf, wall_inputs);
            upload_walls(
                ctx,
                &mut walls.inputs,
                &mut walls.inputs_kept,
                &mut walls.staged,
            )?;
        }
        upload_packed(ctx, &mut self.packed, &st.fluid, nf)?;
        self.uhi.reserve(ctx, 4 * n.max(1))?;
        self.aux.reserve(ctx, 4 * per * n.max(1))?;
        let prm = Params::n(n)
            .with_a(nf as u32)
            .with_b(per as u32)
            .with_c(layout as u32);
        let views = [
            self.fluid_index.view(),
            self.wall_index.view(),
            self.packed.view(),
            self.walls.inputs.view(),
            self.uhi.view(),
            self.aux.view(),
        ];
        let (l, _uniform) = Launch::over(ctx, "scatter_inputs", prm, &views, n);
        super::submit_launches(ctx, &[l]);
        self.held_inputs = Some((per, layout));
        Ok(())
    }

    /// Reserve `uhi` for `n` words, as the search for detached fluid's labels
    /// ([`super::detached`], which writes them after this call): the stages' inputs there
    /// are forgotten.
    pub fn reserve_labels(&mut self, ctx: &GpuContext, n: usize) -> Result<(), GpuError> {
        self.held_inputs = None;
        self.uhi.reserve(ctx, n)
    }

    /// Upload `op` (a stage's constants) and the records every pair kernel reads of the
    /// particles ([`PairArrays::upload_records`]).
    pub fn upload_positions(
        &mut self,
        ctx: &GpuContext,
        op: &[f32],
        p: &PairParticles<'_>,
    ) -> Result<(), GpuError> {
        self.op.upload(ctx, op)?;
        self.upload_records(ctx, &p.records())
    }

    /// Upload the records every pair kernel reads of the particles: `xhi` (the
    /// position relative to the origin, its f32 rounding, and the volume in w) and `xlo`
    /// (the position's remainder, and 1 for fluid, 0 for boundary in w). They go up only
    /// when the positions, the origin, the volumes or the kinds differ from the last upload
    /// (compared on the host, bit for bit): the kernel sum, the viscosity, the PPE's pair
    /// terms and the corrector's gradient all read the positions of one neighbour search
    /// (which uploads them itself where the stages read its list on the device,
    /// [`crate::SearchRecords`]), so a step uploads them once, and again after the
    /// position update for the shifting.
    /// 32 of the 64 bytes per fluid particle of each later stage's upload are saved. Of those
    /// that go up, the boundary particles' go only where they differ from the walls' records
    /// kept on the device (`WallStore`); one bit per particle says which is which, and the
    /// device builds the fluid and boundary particles' indices from it.
    pub fn upload_records(
        &mut self,
        ctx: &GpuContext,
        p: &ParticleRecords<'_>,
    ) -> Result<(), GpuError> {
        use rayon::prelude::*;
        if self.holds_records(p) {
            return Ok(());
        }
        // Forgotten first: a failed upload leaves no key that claims the device holds them.
        // The stages' inputs are laid out by the fluid index that this upload builds again.
        self.uploaded.clear();
        self.held_inputs = None;
        self.fluid_count = None;
        let n = p.kind.len();
        let nf = p.kind.par_iter().filter(|k| k.is_fluid()).count();
        let (st, walls) = (&mut self.staging, &mut self.walls);
        st.kinds.clear();
        super::pack_bits(&mut st.kinds, n, |i| p.kind[i].is_fluid());
        st.fluid.resize(2 * nf, [0.0; 4]);
        let wall_records = |i: usize, _: usize| {
            let mut r = [[0.0f32; 4]; 2];
            particle_records(p, i, &mut r);
            r
        };
        let check = WallCheck::<2>::new(&walls.records, &walls.records_kept, n - nf);
        let no_walls: &mut [[f32; 4]] = &mut [];
        for_each_ranked(
            p.kind,
            &mut st.fluid,
            2,
            no_walls,
            0,
            |i, r| {
                particle_records(p, i, r);
                r[1][3] = 1.0;
            },
            |i, rank, _| check.check(rank, &wall_records(i, rank)),
        );
        if !check.unchanged() {
            stage_walls(p.kind, &mut walls.staged, n - nf, wall_records);
            upload_walls(
                ctx,
                &mut walls.records,
                &mut walls.records_kept,
                &mut walls.staged,
            )?;
        }
        self.kinds.upload(ctx, &st.kinds)?;
        upload_packed(ctx, &mut self.packed, &st.fluid, nf)?;
        let groups = n.div_ceil(super::shaders::WORKGROUP as usize);
        self.fluid_groups.reserve(ctx, groups)?;
        self.fluid_index.reserve(ctx, nf)?;
        self.wall_index.reserve(ctx, n - nf)?;
        self.xhi.reserve(ctx, 4 * n.max(1))?;
        self.xlo.reserve(ctx, 4 * n.max(1))?;
        let index_views = [
            self.kinds.view(),
            self.fluid_groups.view(),
            self.fluid_index.view(),
            self.wall_index.view(),
        ];
        let scatter_views = [
            self.fluid_index.view(),
            self.wall_index.view(),
            self.packed.view(),
            self.walls.records.view(),
            self.xhi.view(),
            self.xlo.view(),
        ];
        let mut launches = super::bit_index_launches(ctx, n, index_views);
        launches.push(Launch::over(
            ctx,
            "scatter_records",
            Params::n(n).with_a(nf as u32),
            &scatter_views,
            n,
        ));
        let (launches, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) = launches.into_iter().unzip();
        super::submit_launches(ctx, &launches);
        self.fluid_count = Some(nf);
        self.uploaded.set(p);
        Ok(())
    }

    /// Whether the particles' records (`xhi`, `xlo`) on the device were made from `p`.
    fn holds_records(&self, p: &ParticleRecords<'_>) -> bool {
        self.uploaded.holds(p) && self.xhi.len_words == 4 * p.kind.len().max(1)
    }

    /// Handles on the particles' records where they were made from `p`.
    pub fn records_of(&self, p: &PairParticles<'_>) -> Option<[DeviceArray; 2]> {
        self.holds_records(&p.records())
            .then(|| [self.xhi.share(), self.xlo.share()])
    }

    /// Launch pair kernel `kernel` over every block of the list (the resident copy where it
    /// holds `list`, else an upload into `self.list`) and read back what `out` names of
    /// each fluid particle's results, in the particles' order, into
    /// [`PairArrays::results`] (see [`PairArrays::run_reading`]); the flag says whether the
    /// resident copy was read.
    pub fn run(
        &mut self,
        ctx: &GpuContext,
        kernel: &'static str,
        p: &PairParticles<'_>,
        out: Readback,
        resident: Option<&DeviceList>,
        max_block_pairs: Option<usize>,
    ) -> Result<bool, GpuError> {
        self.run_reading(ctx, kernel, p, 5, out, resident, max_block_pairs)
    }

    /// The fluid particles' packed results of the last [`PairArrays::run_reading`] (or
    /// [`PairArrays::run`]), [`Readback::per`] words per fluid particle in the particles'
    /// order.
    pub fn results(&self) -> &[f32] {
        &self.staging.results
    }

    /// As [`PairArrays::run`] for a kernel that binds the first `inputs` of `op`, `xhi`,
    /// `xlo`, `uhi`, `aux` (3: a stage of [`PairArrays::upload_positions`]) and writes
    /// `out.written` words per particle. Only the fluid particles' words that `out` names
    /// come back (a vector's `dim` words of each four-word record: no padding word, nor a
    /// record the stage does not want), packed in
    /// their order (every pair stage's result is zero for a boundary particle; walls were
    /// 0.48 of the particles of the 1 M dam break and 0.75 at 28,830): [`expand_fluid_into`]
    /// spreads them over the particles. The packing runs on the device, from an index it
    /// builds there once per upload of the records. They come back into
    /// [`PairArrays::results`], kept between calls: a fresh array of 16 B per fluid particle
    /// was faulted in page by page every call.
    #[allow(clippy::too_many_arguments)]
    pub fn run_reading(
        &mut self,
        ctx: &GpuContext,
        kernel: &'static str,
        p: &PairParticles<'_>,
        inputs: usize,
        out: Readback,
        resident: Option<&DeviceList>,
        max_block_pairs: Option<usize>,
    ) -> Result<bool, GpuError> {
        let (dim, list) = (p.dim, p.neighbours);
        let n = p.kind.len();
        check_list(kernel, list, n)?;
        self.out.reserve(ctx, out.written * n)?;
        let (dl, used) = resolve(ctx, &mut self.list, resident, list, max_block_pairs)?;
        let views: Vec<View<'_>> = [&self.op, &self.xhi, &self.xlo, &self.uhi, &self.aux][..inputs]
            .iter()
            .map(|a| a.view())
            .collect();
        let (launches, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) =
            launch_blocks(ctx, kernel, dim, dl, &views, &[self.out.view()])
                .into_iter()
                .unzip();
        let nf = self.fluid_count.ok_or_else(|| {
            GpuError::Device(format!(
                "{kernel}: the particles' records are not on the device"
            ))
        })?;
        reserve_packed(ctx, &mut self.packed, out.per(), nf)?;
        let (gather, _gather_uniform) = Launch::over(
            ctx,
            "gather_fluid",
            Params::n(nf)
                .with_a(out.written as u32)
                .with_b(out.record_words as u32)
                .with_c(out.records as u32),
            &[self.fluid_index.view(), self.out.view(), self.packed.view()],
            nf,
        );
        let all: Vec<Launch> = launches.into_iter().chain([gather]).collect();
        super::time_launches(ctx, &all, 1)?;
        let results = &mut self.staging.results;
        // Every word is read back below: only growth is zeroed.
        results.resize(out.per() * nf, 0.0);
        if nf > 0 {
            ctx.read_words_into(self.packed.buffer(), results)?;
        }
        Ok(used)
    }

    /// As [`PairArrays::run`], the packed results read back into `out` (the caller's, kept
    /// between steps) instead of [`PairArrays::results`]: a stage that reads them in place
    /// holds no second copy.
    #[allow(clippy::too_many_arguments)]
    pub fn run_into(
        &mut self,
        ctx: &GpuContext,
        kernel: &'static str,
        p: &PairParticles<'_>,
        read: Readback,
        resident: Option<&DeviceList>,
        max_block_pairs: Option<usize>,
        out: &mut FluidResults,
    ) -> Result<bool, GpuError> {
        // The kept staging array gives its place to the caller's for the readback.
        let own = std::mem::replace(&mut self.staging.results, std::mem::take(&mut out.words));
        let ran = self.run(ctx, kernel, p, read, resident, max_block_pairs);
        out.words = std::mem::replace(&mut self.staging.results, own);
        let used = ran?;
        out.per = read.per();
        Ok(used)
    }

    /// As [`PairArrays::run_reading`] for a kernel that writes one word per neighbour entry
    /// (into the block's own array, entry k at k - the block's first), read back into `out`
    /// in the list's order (`p.neighbours.entries()` words). `out` is the caller's, kept
    /// between steps: a fresh array's first touch cost more than the copy (0.14 against
    /// 0.03 s for 120 MB on lavapipe, `readback_probe`). The flag says whether the resident
    /// list was read.
    #[allow(clippy::too_many_arguments)]
    pub fn run_per_entry(
        &mut self,
        ctx: &GpuContext,
        kernel: &'static str,
        p: &PairParticles<'_>,
        inputs: usize,
        out: &mut Vec<f32>,
        resident: Option<&DeviceList>,
        max_block_pairs: Option<usize>,
    ) -> Result<bool, GpuError> {
        let (dim, list) = (p.dim, p.neighbours);
        check_list(kernel, list, p.kind.len())?;
        let (dl, used) = resolve(ctx, &mut self.list, resident, list, max_block_pairs)?;
        let blocks = dl.blocks();
        while self.entry_out.len() < blocks.len() {
            self.entry_out
                .push(DeviceArray::new("pair stage results per neighbour"));
        }
        let entries = |b: &ListBlock| list.start[b.i1] as usize - b.k0;
        for (b, out) in blocks.iter().zip(&mut self.entry_out) {
            out.reserve(ctx, entries(b).max(1))?;
        }
        let views: Vec<View<'_>> = [&self.op, &self.xhi, &self.xlo, &self.uhi, &self.aux][..inputs]
            .iter()
            .map(|a| a.view())
            .collect();
        let (launches, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) = blocks
            .iter()
            .zip(&self.entry_out)
            .map(|(b, out)| {
                let mut v = views.clone();
                v.extend([dl.nstart.view(), b.nindex.view(), out.view()]);
                let prm = Params::n(b.i1)
                    .with_a(b.k0 as u32)
                    .with_b(dim as u32)
                    .with_c(b.i0 as u32);
                Launch::over(ctx, kernel, prm, &v, b.i1 - b.i0)
            })
            .unzip();
        super::time_launches(ctx, &launches, 1)?;
        // Every entry is written below (the blocks cover the list): only growth is zeroed.
        out.resize(list.entries(), 0.0);
        for (b, arr) in blocks.iter().zip(&self.entry_out) {
            if entries(b) > 0 {
                ctx.read_words_into(arr.buffer(), &mut out[b.k0..b.k0 + entries(b)])?;
            }
        }
        Ok(used)
    }

    pub fn bytes(&self) -> usize {
        [
            &self.op,
            &self.xhi,
            &self.xlo,
            &self.uhi,
            &self.aux,
            &self.out,
            &self.counts,
            &self.kinds,
            &self.fluid_index,
            &self.wall_index,
            &self.fluid_groups,
            &self.packed,
            &self.walls.records,
            &self.walls.inputs,
        ]
        .iter()
        .map(|a| a.bytes())
        .sum::<usize>()
            + self.entry_out.iter().map(|a| a.bytes()).sum::<usize>()
            + self.list.bytes()
    }

    /// Blocks of the list the last stage uploaded here (0 when it read a resident list).
    pub fn uploaded_blocks(&self) -> usize {
        self.list.block_count
    }
}

/// A pair kernel's constants: the support radius, -dW/dr / r at 0, two of the stage's
/// own, the periods split hi (4..7) and lo (7..10) and the periodic flags (10..13), then
/// `len - 13` of the stage's own, zero until the caller sets them.
pub fn pair_constants(p: &PairParticles<'_>, len: usize) -> Vec<f32> {
    let mut op = vec![0f32; len.max(13)];
    op[0] = p.support_m as f32;
    op[1] = p.kernel_c20 as f32;
    let periodic = &p.periodic;
    for k in 0..3 {
        let (hi, lo) = split_f32(periodic.period_m[k]);
        op[4 + k] = hi;
        op[7 + k] = lo;
        op[10 + k] = if periodic.axes[k] { 1.0 } else { 0.0 };
    }
    op
}

/// An error unless `list` is a list of `n` particles' neighbours.
fn check_list(stage: &str, list: &NeighbourList, n: usize) -> Result<(), GpuError> {
    if list.start.len() != n + 1 {
        return Err(GpuError::Device(format!(
            "{stage}: a neighbour list of {} particles for {n}",
            list.start.len().saturating_sub(1)
        )));
    }
    Ok(())
}

/// Particles per parallel chunk of the walks over the fluid particles' packed results;
/// each chunk's first fluid rank comes from a serial sum of the chunks' counts (n / 4096).
const FLUID_CHUNK: usize = 4096;

/// The rank among the fluid particles of each chunk's first fluid particle (chunks of
/// [`FLUID_CHUNK`] particles of `kind`), and the fluid count.
fn chunk_first_ranks(kind: &[ParticleKind]) -> (Vec<usize>, usize) {
    use rayon::prelude::*;
    let mut first_rank: Vec<usize> = kind
        .par_chunks(FLUID_CHUNK)
        .map(|c| c.iter().filter(|k| k.is_fluid()).count())
        .collect();
    let mut run = 0;
    for r in &mut first_rank {
        (*r, run) = (run, run + *r);
    }
    (first_rank, run)
}

fn check_packed(
    packed: usize,
    fluid: usize,
    per: usize,
    take: &std::ops::Range<usize>,
) -> Result<(), GpuError> {
    if fluid * per != packed || take.end > per {
        return Err(GpuError::Device(format!(
            "{packed} words of packed results for {fluid} fluid particles of {per} words (words {take:?} taken)"
        )));
    }
    Ok(())
}

/// Every particle's values from the fluid particles' packed results `packed` ([`PairArrays::run_reading`]:
/// `per` words per fluid particle, in the particles' order): words `take` of each fluid
/// particle's, and zeros for a boundary particle, `take.len()` values per particle, into
/// `out` (the caller's, kept between steps: at 1 M 3D fluid
/// particles one f64 vector field over all the particles is 46 MB, which glibc maps afresh
/// for every allocation of 32 MB or more, so each step faulted its pages in again). Every
/// value is written, the boundary particles' zeros included. An error where `packed` does
/// not hold `per` words for each fluid particle of `kind`. The schedule's stages read the
/// packed results in place instead ([`FluidResults::for_each_fluid`]); this serves the
/// backends' `Vec`-returning methods (tests, benchmarks).
pub fn expand_fluid_into<T>(
    packed: &[f32],
    kind: &[ParticleKind],
    per: usize,
    take: std::ops::Range<usize>,
    out: &mut Vec<T>,
) -> Result<(), GpuError>
where
    T: From<f32> + Copy + Default + Send + Sync,
{
    use rayon::prelude::*;
    let m = take.len();
    let (first_rank, fluid) = chunk_first_ranks(kind);
    check_packed(packed.len(), fluid, per, &take)?;
    // Only growth is filled here; every value is written below.
    out.resize(kind.len() * m, T::default());
    if m == 0 {
        return Ok(());
    }
    out.par_chunks_mut(FLUID_CHUNK * m)
        .zip(kind.par_chunks(FLUID_CHUNK))
        .zip(first_rank)
        .for_each(|((o, kinds), mut r)| {
            for (o, k) in o.chunks_mut(m).zip(kinds) {
                if k.is_fluid() {
                    let w = &packed[r * per + take.start..r * per + take.end];
                    for (o, &w) in o.iter_mut().zip(w) {
                        *o = T::from(w);
                    }
                    r += 1;
                } else {
                    o.fill(T::default());
                }
            }
        });
    Ok(())
}

/// A pair stage's results for the fluid particles alone, `per` f32 words each, in the
/// particles' order, as the device packed them (kernel `gather_fluid`; every pair stage's
/// result is zero for a boundary particle). The caller keeps it between steps and reads it
/// in place ([`FluidResults::for_each_fluid`]): spread over every particle in f64 (what
/// the stages took until 2026-12-24) the gradient, the viscosity and the shift with its
/// correction held 96 B per particle of every kind, about 180 B per fluid particle of
/// the 1 M dam break, and each was written and read again in a pass over all particles.
#[derive(Default, Debug, Clone)]
pub struct FluidResults {
    words: Vec<f32>,
    per: usize,
}

impl FluidResults {
    /// Words per fluid particle.
    pub fn per(&self) -> usize {
        self.per
    }

    /// The packed words, `per` for each fluid particle in the particles' order.
    pub fn words(&self) -> &[f32] {
        &self.words
    }

    /// `words` (`per` for each fluid particle) as the results, into the kept array.
    pub fn set(&mut self, words: &[f32], per: usize) {
        self.words.clear();
        self.words.extend_from_slice(words);
        self.per = per;
    }

    /// `f(i, &mut target[i], words)` for every fluid particle i of `kind`, with its words
    /// `take` of the `per`, on all threads; `target` has one entry per particle. An error
    /// where the results do not hold `per` words for each fluid particle of `kind`, or
    /// `target` is not one per particle.
    pub fn for_each_fluid<T: Send>(
        &self,
        kind: &[ParticleKind],
        take: std::ops::Range<usize>,
        target: &mut [T],
        f: impl Fn(usize, &mut T, &[f32]) + Sync + Send,
    ) -> Result<(), GpuError> {
        use rayon::prelude::*;
        let (first_rank, fluid) = chunk_first_ranks(kind);
        check_packed(self.words.len(), fluid, self.per, &take)?;
        if target.len() != kind.len() {
            return Err(GpuError::Device(format!(
                "{} targets for the results of {} particles",
                target.len(),
                kind.len()
            )));
        }
        let (per, words) = (self.per, &self.words);
        target
            .par_chunks_mut(FLUID_CHUNK)
            .zip(kind.par_chunks(FLUID_CHUNK))
            .zip(first_rank)
            .enumerate()
            .for_each(|(c, ((t, kinds), mut r))| {
                for (k, (t, kind)) in t.iter_mut().zip(kinds).enumerate() {
                    if kind.is_fluid() {
                        let w = &words[r * per + take.start..r * per + take.end];
                        f(c * FLUID_CHUNK + k, t, w);
                        r += 1;
                    }
                }
            });
        Ok(())
    }

    /// Every particle's words `take` (zeros for a boundary particle), into `out`
    /// ([`expand_fluid_into`]).
    pub fn expand_into<T>(
        &self,
        kind: &[ParticleKind],
        take: std::ops::Range<usize>,
        out: &mut Vec<T>,
    ) -> Result<(), GpuError>
    where
        T: From<f32> + Copy + Default + Send + Sync,
    {
        expand_fluid_into(&self.words, kind, self.per, take, out)
    }
}

/// The list a pair stage reads: `resident` where it holds `list`, else `own` with `list`
/// uploaded into blocks of at most `max_block_pairs` entries (default: one binding). The
/// flag says whether the resident copy was read. `own` is freed when the resident copy
/// serves, so a stage holds no second copy from an earlier step.
pub fn resolve<'a>(
    ctx: &GpuContext,
    own: &'a mut DeviceList,
    resident: Option<&'a DeviceList>,
    list: &NeighbourList,
    max_block_pairs: Option<usize>,
) -> Result<(&'a DeviceList, bool), GpuError> {
    match resident.filter(|r| r.holds(list)) {
        Some(r) => {
            if own.block_count > 0 {
                *own = DeviceList::default();
            }
            Ok((r, true))
        }
        None => {
            let limit = (ctx.max_binding_bytes() / 4) as usize;
            let cap = max_block_pairs.unwrap_or(limit).min(limit).max(1);
            own.upload_list(ctx, list, cap)?;
            Ok((&*own, false))
        }
    }
}

/// One launch of a pair kernel per block of `dl`: `prm.n` the block's end particle,
/// `prm.c` its first, `prm.a` its first entry, `prm.b` the dimension; the bindings are
/// `before`, then the list's starts and the block's index, then `after`.
pub fn launch_blocks(
    ctx: &GpuContext,
    kernel: &'static str,
    dim: usize,
    dl: &DeviceList,
    before: &[View<'_>],
    after: &[View<'_>],
) -> Vec<(Launch, wgpu::Buffer)> {
    dl.blocks()
        .iter()
        .map(|b| {
            let mut views: Vec<View<'_>> = before.to_vec();
            views.push(dl.nstart.view());
            views.push(b.nindex.view());
            views.extend_from_slice(after);
            Launch::over(
                ctx,
                kernel,
                Params::n(b.i1)
                    .with_a(b.k0 as u32)
                    .with_b(dim as u32)
                    .with_c(b.i0 as u32),
                &views,
                b.i1 - b.i0,
            )
        })
        .collect()
}
