//! A neighbour list on the device, as the stages that run there read it: the particles'
//! starts and the index in blocks that fit one binding. The backend keeps the list of its
//! latest neighbour build resident ([`super::backend::WgpuBackend`]); a stage given a list
//! the backend does not hold uploads its own copy ([`DeviceList::resolve`]). Also the
//! splitting of f64 values into two f32 that the pair stages use for their differences.

use super::{DeviceArray, GpuContext, GpuError, Launch, Params, View};
use sim_core::resources::NeighbourList;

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
            b.nindex.upload(ctx, &list.index[b.k0..k1])?;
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

    pub fn bytes(&self) -> usize {
        self.nstart.bytes() + self.blocks.iter().map(|b| b.nindex.bytes()).sum::<usize>()
    }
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
    pub list: DeviceList,
}

impl Default for PairArrays {
    fn default() -> Self {
        Self {
            op: DeviceArray::new("pair stage constants"),
            xhi: DeviceArray::new("positions (hi) and a per-particle field"),
            xlo: DeviceArray::new("positions (lo) and a per-particle field"),
            uhi: DeviceArray::new("velocities (hi) and a per-particle field"),
            aux: DeviceArray::new("velocities (lo), normals and flags"),
            out: DeviceArray::new("pair stage results"),
            list: DeviceList::default(),
        }
    }
}

impl PairArrays {
    pub fn bytes(&self) -> usize {
        [
            &self.op, &self.xhi, &self.xlo, &self.uhi, &self.aux, &self.out,
        ]
        .iter()
        .map(|a| a.bytes())
        .sum::<usize>()
            + self.list.bytes()
    }

    /// Blocks of the list the last stage uploaded here (0 when it read a resident list).
    pub fn uploaded_blocks(&self) -> usize {
        self.list.block_count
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
