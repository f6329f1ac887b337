//! The search for detached fluid on the device (kernels `anchor_sweep` and `anchor_collect`
//! in `shaders.rs`): the fluid particles that no path of fluid neighbours joins to a
//! free-surface particle, which `systems/src/free_surface.rs` marks free surface (p = 0) so
//! that a drop cut off from the surface does not leave the PPE singular. The host's
//! `anchor_detached_groups` finds the same set from the host's neighbour list; here the
//! device reads its own list, so the list's index need not come to the host for it.
//!
//! The set is the closure of the free surface under "a fluid neighbour is reached", so a
//! label sweep repeated until a pass reaches nothing finds it in any order. The passes go in
//! batches, as CG's iterations do: one submission of `batch` passes, then the batch's
//! counters (one word per pass) come back; a batch whose last pass reached nothing is done.
//! The batch's last launch collects the particles still unreached, so the finished batch's
//! readback also says how many there are, and only they come back. What crosses: two bits
//! per particle up (fluid; free surface; kernel `anchor_labels` forms the labels from them),
//! the counters and the detached particles' numbers back.

use super::list::{resolve, DeviceList, PairArrays};
use super::{encode, pack_bits, GpuContext, GpuError, Launch, Params};
use sim_core::components::ParticleKind;
use sim_core::resources::NeighbourList;

/// Passes in the first batch; each later batch doubles, up to [`MAX_BATCH`]. On lavapipe a
/// 2D or 3D dam break's first pass leaves little for the second.
pub const FIRST_BATCH: usize = 4;
pub const MAX_BATCH: usize = 64;

/// What the search reads: which particles are fluid, which are on the free surface, and the
/// neighbour list.
pub struct DetachedQuery<'a> {
    pub kind: &'a [ParticleKind],
    pub free_surface: &'a [bool],
    pub neighbours: &'a NeighbourList,
}

/// The search's result.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Detached {
    /// The fluid particles not joined to the free surface, in ascending order.
    pub particles: Vec<u32>,
    /// Sweep passes run (the last batch's included).
    pub passes: usize,
    /// Batches (submissions, each with one readback).
    pub batches: usize,
}

/// The detached fluid of `q`. `resident` as for the pressure gradient: the backend's device
/// copy of the list, read when it holds `q.neighbours`; else the list goes up into
/// `arrays.list` in blocks of at most `max_block_pairs` entries. The flag says whether the
/// resident copy was read.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &DetachedQuery<'_>,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<(Detached, bool), GpuError> {
    use rayon::prelude::*;
    let n = q.kind.len();
    if q.free_surface.len() != n || q.neighbours.start.len() != n + 1 {
        return Err(GpuError::Device(format!(
            "detached fluid: {n} particles, {} free-surface flags and a neighbour list of {}",
            q.free_surface.len(),
            q.neighbours.start.len().saturating_sub(1)
        )));
    }
    if n == 0 {
        return Ok((Detached::default(), false));
    }
    // Two bits per particle go up (fluid; on the free surface), 32 particles a word, and
    // the device forms the labels from them (kernel `anchor_labels`): 0.25 B per particle
    // where the labels were 4. The bits pass through `out`, which the collect overwrites
    // with the particles found; the labels are in `uhi`: the stages' per-call arrays,
    // already as large as these for the kernel sum that ran before.
    let words = n.div_ceil(32);
    let mut masks = Vec::with_capacity(2 * words);
    pack_bits(&mut masks, n, |i| q.kind[i].is_fluid());
    pack_bits(&mut masks, n, |i| q.free_surface[i]);
    arrays.out.reserve(ctx, n.max(2 * words))?;
    ctx.write(arrays.out.buffer(), &masks);
    arrays.reserve_labels(ctx, n)?;
    let (l, _uniform) = Launch::over(
        ctx,
        "anchor_labels",
        Params::n(n).with_a(words as u32),
        &[arrays.out.view(), arrays.uhi.view()],
        n,
    );
    super::submit_launches(ctx, &[l]);
    arrays.counts.reserve(ctx, MAX_BATCH + 1)?;
    arrays.out.reserve(ctx, n.max(2 * words))?;
    let (dl, used) = resolve(
        ctx,
        &mut arrays.list,
        resident,
        q.neighbours,
        max_block_pairs,
    )?;
    let (labels, counts, marked) = (&arrays.uhi, &arrays.counts, &arrays.out);
    let mut batch = FIRST_BATCH;
    let mut out = Detached::default();
    let found = loop {
        let mut launches = Vec::with_capacity(batch * dl.blocks().len() + 1);
        let mut uniforms = Vec::with_capacity(launches.capacity());
        for pass in 0..batch {
            for b in dl.blocks().iter().rev() {
                let (l, u) = Launch::over(
                    ctx,
                    "anchor_sweep",
                    Params::n(b.i1)
                        .with_a(b.k0 as u32)
                        .with_b(pass as u32)
                        .with_c(b.i0 as u32),
                    &[
                        labels.view(),
                        dl.nstart.view(),
                        b.nindex.view(),
                        counts.view(),
                    ],
                    b.i1 - b.i0,
                );
                launches.push(l);
                uniforms.push(u);
            }
        }
        let (l, u) = Launch::over(
            ctx,
            "anchor_collect",
            Params::n(n).with_b(batch as u32),
            &[labels.view(), counts.view(), marked.view()],
            n,
        );
        launches.push(l);
        uniforms.push(u);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(counts.buffer(), 0, None);
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            encode(ctx, &mut pass, &launches);
        }
        ctx.submit(enc);
        let c: Vec<u32> = ctx.read_words(counts.buffer(), batch + 1)?;
        out.passes += batch;
        out.batches += 1;
        if c[batch - 1] == 0 {
            break c[batch] as usize;
        }
        // Each pass that is not the last reaches at least one particle.
        if out.passes > n + 1 {
            return Err(GpuError::Device(format!(
                "detached fluid: {} passes over {n} particles did not settle",
                out.passes
            )));
        }
        batch = (2 * batch).min(MAX_BATCH);
    };
    if found > 0 {
        out.particles = ctx.read_words(marked.buffer(), found)?;
        out.particles.par_sort_unstable();
    }
    Ok((out, used))
}
