//! What the pair stages on the device (the kernel-sum density, the corrector's gradient,
//! the viscosity, the shifting) have in common: the neighbour list on the device (the
//! particles' starts and the index in blocks that fit one binding; the backend keeps its
//! latest build resident, [`super::backend::WgpuBackend`], and a stage given a list the
//! backend does not hold uploads its own copy, [`resolve`]), the one set of arrays they
//! share ([`PairArrays`]; the particles' records in it, split positions, volumes and fluid
//! flags, go up only when they changed since the last stage,
//! [`PairArrays::upload_positions`]), their constants' layout, and the splitting of f64
//! values into two f32 that they use for their differences.

use super::{DeviceArray, GpuContext, GpuError, Launch, Params, View};
use sim_core::components::ParticleKind;
use sim_core::grid::Periodic;
use sim_core::resources::NeighbourList;

/// Words per fluid particle of the largest pair stage's results (the shifting's shift and
/// velocity correction, two four-word records): the packed readback's array is sized for it.
const PACKED_WORDS: usize = 8;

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

/// The arrays a pair stage uploads (constants, four per-particle inputs) and its output,
/// and the list it uploads when the backend holds none. The stages run one after another,
/// so the backend keeps one set for all of them: the device holds the largest stage's
/// arrays, not their sum.
pub struct PairArrays {
    pub op: DeviceArray,
    pub xhi: DeviceArray,
    pub xlo: DeviceArray,
    pub uhi: DeviceArray,
    pub aux: DeviceArray,
    pub out: DeviceArray,
    /// Per-neighbour-entry results, one array per block of the list (the PPE's pair
    /// coefficients: 4 bytes per entry).
    pub entry_out: Vec<DeviceArray>,
    /// The search for detached fluid's per-pass counters ([`super::detached`]; its labels
    /// and the particles it finds are in `uhi` and `out`, which every stage that reads them
    /// fills in the same call).
    pub counts: DeviceArray,
    pub list: DeviceList,
    /// The fluid particles' index (rank to particle) of the records on the device, built
    /// there from their fluid flags ([`super::shaders::FLUID_INDEX`]) on the first readback
    /// after the records went up, with the workgroups' counts it is built from.
    fluid_index: DeviceArray,
    fluid_groups: DeviceArray,
    /// How many fluid particles `fluid_index` holds; `None` until it is built for the
    /// records now on the device.
    fluid_count: Option<usize>,
    /// The fluid particles' results, packed for the readback
    /// ([`super::shaders::GATHER_FLUID`]).
    packed: DeviceArray,
    /// The host's packed records of the four inputs, kept between calls: arrays of 16-80 B
    /// per particle allocated afresh every call were mapped and faulted in page by page
    /// each time (at 1 M particles, tens of ms per stage).
    staging: Staging,
    /// What `xhi`/`xlo` hold on the device, kept on the host to compare the next stage's
    /// particles with.
    uploaded: UploadedParticles,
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
    fn holds(&self, p: &PairParticles<'_>) -> bool {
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

    fn set(&mut self, p: &PairParticles<'_>) {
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

/// Host staging of [`PairArrays`]'s inputs (`aux` holds `aux_per` records per particle).
#[derive(Default)]
struct Staging {
    xhi: Vec<[f32; 4]>,
    xlo: Vec<[f32; 4]>,
    uhi: Vec<[f32; 4]>,
    aux: Vec<[f32; 4]>,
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
            fluid_index: DeviceArray::new("fluid particles' index"),
            fluid_groups: DeviceArray::new("fluid particles per workgroup"),
            fluid_count: None,
            packed: DeviceArray::new("pair stage results of the fluid particles"),
            staging: Staging::default(),
            uploaded: UploadedParticles::default(),
        }
    }
}

impl PairArrays {
    /// Pack and upload one stage's inputs: `op` (its constants; see [`pair_constants`]), the
    /// particles' records `xhi`/`xlo` ([`PairArrays::upload_positions`]: uploaded only when
    /// they changed since the last stage), and what `fill(i, uhi, aux)` sets of particle i's
    /// own records (`uhi`, and `aux_per` records of `aux`).
    pub fn upload_inputs(
        &mut self,
        ctx: &GpuContext,
        op: &[f32],
        p: &PairParticles<'_>,
        aux_per: usize,
        fill: impl Fn(usize, &mut [f32; 4], &mut [[f32; 4]]) + Sync,
    ) -> Result<(), GpuError> {
        use rayon::prelude::*;
        self.upload_positions(ctx, op, p)?;
        let n = p.kind.len();
        let per = aux_per.max(1);
        let st = &mut self.staging;
        st.uhi.resize(n, [0.0; 4]);
        st.aux.resize(per * n, [0.0; 4]);
        (&mut st.uhi, st.aux.par_chunks_mut(per))
            .into_par_iter()
            .enumerate()
            .for_each(|(i, (u, w))| {
                // The records hold the last stage's values: every slot is set or zeroed.
                *u = [0.0; 4];
                w.fill([0.0; 4]);
                fill(i, u, w);
            });
        self.uhi.upload(ctx, words(&st.uhi))?;
        self.aux.upload(ctx, words(&st.aux))?;
        Ok(())
    }

    /// Upload `op` and the records every pair kernel reads of the particles: `xhi` (the
    /// position relative to the origin, its f32 rounding, and the volume in w) and `xlo`
    /// (the position's remainder, and 1 for fluid, 0 for boundary in w). They go up only
    /// when the positions, the origin, the volumes or the kinds differ from the last upload
    /// (compared on the host, bit for bit): the kernel sum, the viscosity, the PPE's pair
    /// terms and the corrector's gradient all read the positions of one neighbour search,
    /// so a step uploads them once, and again after the position update for the shifting.
    /// 32 of the 64-80 bytes per particle of each later stage's upload are saved.
    pub fn upload_positions(
        &mut self,
        ctx: &GpuContext,
        op: &[f32],
        p: &PairParticles<'_>,
    ) -> Result<(), GpuError> {
        use rayon::prelude::*;
        self.op.upload(ctx, op)?;
        if self.holds_records(p) {
            return Ok(());
        }
        let (dim, positions_m, origin_m) = (p.dim, p.positions_m, p.origin_m);
        let n = p.kind.len();
        let st = &mut self.staging;
        st.xhi.resize(n, [0.0; 4]);
        st.xlo.resize(n, [0.0; 4]);
        (&mut st.xhi, &mut st.xlo)
            .into_par_iter()
            .enumerate()
            .for_each(|(i, (h, l))| {
                (*h, *l) = ([0.0; 4], [0.0; 4]);
                for k in 0..dim {
                    (h[k], l[k]) = split_f32(positions_m[i * dim + k] - origin_m[k]);
                }
                h[3] = p.volume_m3[i] as f32;
                l[3] = if p.kind[i].is_fluid() { 1.0 } else { 0.0 };
            });
        // Forgotten first: a failed upload leaves no key that claims the device holds them.
        self.uploaded.clear();
        self.fluid_count = None;
        self.xhi.upload(ctx, words(&st.xhi))?;
        self.xlo.upload(ctx, words(&st.xlo))?;
        self.uploaded.set(p);
        Ok(())
    }

    /// Whether the particles' records (`xhi`, `xlo`) on the device were made from `p`.
    fn holds_records(&self, p: &PairParticles<'_>) -> bool {
        self.uploaded.holds(p) && self.xhi.len_words == 4 * p.kind.len().max(1)
    }

    /// Handles on the particles' records where they were made from `p`.
    pub fn records_of(&self, p: &PairParticles<'_>) -> Option<[DeviceArray; 2]> {
        self.holds_records(p)
            .then(|| [self.xhi.share(), self.xlo.share()])
    }

    /// Launch pair kernel `kernel` over every block of the list (the resident copy where it
    /// holds `list`, else an upload into `self.list`) and read back `out_per` four-word
    /// records per fluid particle, in the particles' order (see
    /// [`PairArrays::run_reading`]); the flag says whether the resident copy was read.
    pub fn run(
        &mut self,
        ctx: &GpuContext,
        kernel: &'static str,
        p: &PairParticles<'_>,
        out_per: usize,
        resident: Option<&DeviceList>,
        max_block_pairs: Option<usize>,
    ) -> Result<(Vec<f32>, bool), GpuError> {
        self.run_reading(ctx, kernel, p, 5, 4 * out_per, resident, max_block_pairs)
    }

    /// As [`PairArrays::run`] for a kernel that binds the first `inputs` of `op`, `xhi`,
    /// `xlo`, `uhi`, `aux` (3: a stage of [`PairArrays::upload_positions`]) and writes
    /// `out_words` words per particle. Only the fluid particles' words come back, packed in
    /// their order (every pair stage's result is zero for a boundary particle; walls were
    /// 0.48 of the particles of the 1 M dam break and 0.75 at 28,830): [`expand_fluid`]
    /// spreads them over the particles. The packing runs on the device, from an index it
    /// builds there once per upload of the records.
    #[allow(clippy::too_many_arguments)]
    pub fn run_reading(
        &mut self,
        ctx: &GpuContext,
        kernel: &'static str,
        p: &PairParticles<'_>,
        inputs: usize,
        out_words: usize,
        resident: Option<&DeviceList>,
        max_block_pairs: Option<usize>,
    ) -> Result<(Vec<f32>, bool), GpuError> {
        let (dim, list) = (p.dim, p.neighbours);
        let n = p.kind.len();
        check_list(kernel, list, n)?;
        self.out.reserve(ctx, out_words * n)?;
        let (dl, used) = resolve(ctx, &mut self.list, resident, list, max_block_pairs)?;
        let views: Vec<View<'_>> = [&self.op, &self.xhi, &self.xlo, &self.uhi, &self.aux][..inputs]
            .iter()
            .map(|a| a.view())
            .collect();
        let (launches, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) =
            launch_blocks(ctx, kernel, dim, dl, &views, &[self.out.view()])
                .into_iter()
                .unzip();
        let fluid = self.fluid_launches(ctx, p)?;
        let (nf, (index_launches, _index_uniforms)) = fluid;
        // Room for the largest stage's results at once (the shifting's two records), so
        // the array is not grown stage by stage, by half again each time.
        self.packed.reserve(ctx, PACKED_WORDS.max(out_words) * nf)?;
        let (gather, _gather_uniform) = Launch::over(
            ctx,
            "gather_fluid",
            Params::n(nf).with_a(out_words as u32),
            &[self.fluid_index.view(), self.out.view(), self.packed.view()],
            nf,
        );
        let all: Vec<Launch> = index_launches
            .into_iter()
            .chain(launches)
            .chain([gather])
            .collect();
        super::time_launches(ctx, &all, 1)?;
        self.fluid_count = Some(nf);
        if nf == 0 {
            return Ok((Vec::new(), used));
        }
        Ok((ctx.read_words(self.packed.buffer(), out_words * nf)?, used))
    }

    /// The fluid particles' count, and the launches that build their index on the device
    /// where it is not built for these records yet (none where it is).
    #[allow(clippy::type_complexity)]
    fn fluid_launches(
        &mut self,
        ctx: &GpuContext,
        p: &PairParticles<'_>,
    ) -> Result<(usize, (Vec<Launch>, Vec<wgpu::Buffer>)), GpuError> {
        use rayon::prelude::*;
        if let Some(nf) = self.fluid_count {
            return Ok((nf, (Vec::new(), Vec::new())));
        }
        let n = p.kind.len();
        let nf = p.kind.par_iter().filter(|k| k.is_fluid()).count();
        let groups = n.div_ceil(super::shaders::WORKGROUP as usize);
        self.fluid_groups.reserve(ctx, groups)?;
        self.fluid_index.reserve(ctx, nf)?;
        let views = [
            self.xlo.view(),
            self.fluid_groups.view(),
            self.fluid_index.view(),
        ];
        let launches = vec![
            Launch::over(ctx, "fluid_index", Params::n(n), &views, n),
            Launch::groups(
                ctx,
                "scan",
                Params::n(groups),
                &[self.fluid_groups.view()],
                1,
            ),
            Launch::over(ctx, "fluid_index", Params::n(n).with_a(1), &views, n),
        ];
        // Counted as built (`fluid_count`) by the caller once its launches ran.
        Ok((nf, launches.into_iter().unzip()))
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
            &self.fluid_index,
            &self.fluid_groups,
            &self.packed,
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

/// Every particle's values from the fluid particles' packed results `packed` ([`PairArrays::run_reading`]:
/// `per` words per fluid particle, in the particles' order): words `take` of each fluid
/// particle's, and zeros for a boundary particle, `take.len()` values per particle. An
/// error where `packed` does not hold `per` words for each fluid particle of `kind`.
pub fn expand_fluid<T>(
    packed: &[f32],
    kind: &[ParticleKind],
    per: usize,
    take: std::ops::Range<usize>,
) -> Result<Vec<T>, GpuError>
where
    T: From<f32> + Copy + Default + Send + Sync,
{
    use rayon::prelude::*;
    // Particles per parallel chunk; each chunk's first fluid rank from a serial sum of the
    // chunks' counts (n / 4096 of them).
    const CHUNK: usize = 4096;
    let m = take.len();
    let mut first_rank: Vec<usize> = kind
        .par_chunks(CHUNK)
        .map(|c| c.iter().filter(|k| k.is_fluid()).count())
        .collect();
    let mut run = 0;
    for r in &mut first_rank {
        (*r, run) = (run, run + *r);
    }
    if run * per != packed.len() || take.end > per {
        return Err(GpuError::Device(format!(
            "{} words of packed results for {run} fluid particles of {per} words (words {take:?} taken)",
            packed.len()
        )));
    }
    let mut out = vec![T::default(); kind.len() * m];
    if m == 0 {
        return Ok(out);
    }
    out.par_chunks_mut(CHUNK * m)
        .zip(kind.par_chunks(CHUNK))
        .zip(first_rank)
        .for_each(|((o, kinds), mut r)| {
            for (o, k) in o.chunks_mut(m).zip(kinds) {
                if k.is_fluid() {
                    let w = &packed[r * per + take.start..r * per + take.end];
                    for (o, &w) in o.iter_mut().zip(w) {
                        *o = T::from(w);
                    }
                    r += 1;
                }
            }
        });
    Ok(out)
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
