//! The corrector's pressure gradient on the device (kernel `pressure_gradient` in
//! `shaders.rs`): the renormalised difference form with the walls' ghost pressures, as
//! `systems/src/corrector.rs` computes it on the host for ISPH. The host keeps the velocity
//! and position update in f64 (u = u* - dt/rho0 grad p): the device returns only the
//! gradient, so u* and the positions never lose digits to f32.
//!
//! Positions and pressures are uploaded split into two f32 each (`hi` + `lo`), so that the
//! kernel's pair differences keep f64's digits where they matter (see the kernel's comment).

use super::list::{launch_blocks, resolve, split_f32, words, DeviceList, PairArrays};
use super::{GpuContext, GpuError, Launch};
use rayon::prelude::*;
use sim_core::components::ParticleKind;
use sim_core::grid::Periodic;
use sim_core::resources::NeighbourList;

/// What the gradient reads of the particles (all of them, in the neighbour list's order).
/// Vectors are flattened, `dim` entries per particle.
pub struct GradientQuery<'a> {
    pub dim: usize,
    pub positions_m: &'a [f64],
    /// Subtracted from the positions before the split (the grid origin), so that a tank far
    /// from the origin keeps its digits.
    pub origin_m: [f64; 3],
    pub pressure_pa: &'a [f64],
    pub volume_m3: &'a [f64],
    pub kind: &'a [ParticleKind],
    /// u* of the fluid particles (the velocity the kick corrects), m/s.
    pub velocity_star_m_s: &'a [f64],
    /// The walls' velocity, m/s (read for boundary particles only).
    pub velocity_m_s: &'a [f64],
    /// The walls' normals into the fluid (read for boundary particles only).
    pub normal: &'a [f64],
    pub neighbours: &'a NeighbourList,
    pub support_m: f64,
    /// -dW/dr / r of the kernel at r = 0 (20 alpha / R^2 for Wendland C2), 1/m^(D+2).
    pub kernel_c20: f64,
    /// rho0 / dt of the kick (dt halved under KickDriftKick), kg/(m^3 s).
    pub rho0_over_dt: f64,
    /// Smallest determinant of the renormalisation matrix that is inverted.
    pub min_det: f64,
    pub periodic: Periodic,
}

/// The gradient of every particle, `dim` entries each (zero for boundary particles).
/// `resident` is the backend's device copy of the neighbour list: it is read when it holds
/// `q.neighbours`, and otherwise the list is uploaded into `arrays.list` in blocks of at
/// most `max_block_pairs` entries; the flag says whether the resident copy was read.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &GradientQuery<'_>,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<(Vec<f64>, bool), GpuError> {
    let n = q.kind.len();
    let dim = q.dim;
    let list = q.neighbours;
    if list.start.len() != n + 1 {
        return Err(GpuError::Device(format!(
            "pressure gradient: a neighbour list of {} particles for {n}",
            list.start.len().saturating_sub(1)
        )));
    }
    let mut op = [0f32; 13];
    op[0] = q.support_m as f32;
    op[1] = q.kernel_c20 as f32;
    op[2] = q.rho0_over_dt as f32;
    op[3] = q.min_det as f32;
    for k in 0..3 {
        let (hi, lo) = split_f32(q.periodic.period_m[k]);
        op[4 + k] = hi;
        op[7 + k] = lo;
        op[10 + k] = if q.periodic.axes[k] { 1.0 } else { 0.0 };
    }
    let mut xhi = vec![[0f32; 4]; n];
    let mut xlo = vec![[0f32; 4]; n];
    let mut uv = vec![[0f32; 4]; n];
    let mut nrm = vec![[0f32; 4]; n];
    (&mut xhi, &mut xlo, &mut uv, &mut nrm)
        .into_par_iter()
        .enumerate()
        .for_each(|(i, (h, l, u, m))| {
            for k in 0..dim {
                (h[k], l[k]) = split_f32(q.positions_m[i * dim + k] - q.origin_m[k]);
            }
            (h[3], l[3]) = split_f32(q.pressure_pa[i]);
            let fluid = q.kind[i].is_fluid();
            let v = if fluid {
                q.velocity_star_m_s
            } else {
                q.velocity_m_s
            };
            for k in 0..dim {
                u[k] = v[i * dim + k] as f32;
                if !fluid {
                    m[k] = q.normal[i * dim + k] as f32;
                }
            }
            u[3] = q.volume_m3[i] as f32;
            m[3] = if fluid { 1.0 } else { 0.0 };
        });
    arrays.op.upload(ctx, &op)?;
    arrays.xhi.upload(ctx, words(&xhi))?;
    arrays.xlo.upload(ctx, words(&xlo))?;
    arrays.uhi.upload(ctx, words(&uv))?;
    arrays.aux.upload(ctx, words(&nrm))?;
    drop((xhi, xlo, uv, nrm));
    arrays.out.reserve(ctx, 4 * n)?;
    let (dl, used) = resolve(ctx, &mut arrays.list, resident, list, max_block_pairs)?;
    let (launches, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) = launch_blocks(
        ctx,
        "pressure_gradient",
        dim,
        dl,
        &[
            arrays.op.view(),
            arrays.xhi.view(),
            arrays.xlo.view(),
            arrays.uhi.view(),
            arrays.aux.view(),
        ],
        &[arrays.out.view()],
    )
    .into_iter()
    .unzip();
    super::time_launches(ctx, &launches, 1)?;
    let g: Vec<f32> = ctx.read_words(arrays.out.buffer(), 4 * n)?;
    let mut out = vec![0.0; dim * n];
    out.par_chunks_mut(dim)
        .zip(g.par_chunks(4))
        .for_each(|(o, v)| {
            for k in 0..dim {
                o[k] = v[k] as f64;
            }
        });
    Ok((out, used))
}
