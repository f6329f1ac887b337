//! Particle shifting on the device (kernel `shifting` in `shaders.rs`), as
//! `systems/src/lind2012_shifting.rs` computes it on the host (Lind et al. 2012, with the
//! tensile term and the velocity correction). The device returns each particle's shift and
//! velocity correction; the host adds them to the f64 positions and velocities.

use super::list::{launch_blocks, resolve, split_f32, words, DeviceList, PairArrays};
use super::{GpuContext, GpuError, Launch};
use rayon::prelude::*;
use sim_core::components::ParticleKind;
use sim_core::grid::Periodic;
use sim_core::resources::NeighbourList;

/// Each particle's shift (m) and velocity correction (m/s), flattened, `dim` entries each.
pub type Shifts = (Vec<f64>, Vec<f64>);

/// What the shifting reads of the particles (all of them, in the neighbour list's order).
/// Vectors are flattened, `dim` entries per particle.
pub struct ShiftQuery<'a> {
    pub dim: usize,
    pub positions_m: &'a [f64],
    /// Subtracted from the positions before the split (the grid origin).
    pub origin_m: [f64; 3],
    pub velocity_m_s: &'a [f64],
    pub volume_m3: &'a [f64],
    pub kind: &'a [ParticleKind],
    /// The walls' normals (read for boundary particles, with the tensile term).
    pub normal: &'a [f64],
    /// D_i = A h max(|u_i|, u_max) dt of each fluid particle, m^2.
    pub coefficient_m2: &'a [f64],
    /// Whether each fluid particle is near the surface (tangential shift only).
    pub near_surface: &'a [bool],
    pub neighbours: &'a NeighbourList,
    pub support_m: f64,
    /// -dW/dr / r of the kernel at r = 0 (20 alpha / R^2 for Wendland C2), 1/m^(D+2).
    pub kernel_c20: f64,
    pub spacing_m: f64,
    pub max_shift_m: f64,
    /// R of the tensile weight 1 + R (W_ij / W(dx))^4 (0: none).
    pub tensile_correction: f64,
    /// Whether the velocity correction du = (dr . grad) u is wanted.
    pub correct_velocity: bool,
    /// Smallest determinant of the renormalisation matrix that is inverted.
    pub min_det: f64,
    pub periodic: Periodic,
}

/// Each particle's shift and velocity correction, `dim` entries each (zero for boundary
/// particles, and the correction zero when it is not wanted). `resident` as for the
/// pressure gradient.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &ShiftQuery<'_>,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<(Shifts, bool), GpuError> {
    let n = q.kind.len();
    let dim = q.dim;
    let list = q.neighbours;
    if list.start.len() != n + 1 {
        return Err(GpuError::Device(format!(
            "shifting: a neighbour list of {} particles for {n}",
            list.start.len().saturating_sub(1)
        )));
    }
    let q_dx = q.spacing_m / q.support_m;
    let t_dx = (1.0 - q_dx).max(0.0);
    let mut op = [0f32; 17];
    op[0] = q.support_m as f32;
    op[1] = q.kernel_c20 as f32;
    op[2] = q.spacing_m as f32;
    op[3] = q.max_shift_m as f32;
    for k in 0..3 {
        let (hi, lo) = split_f32(q.periodic.period_m[k]);
        op[4 + k] = hi;
        op[7 + k] = lo;
        op[10 + k] = if q.periodic.axes[k] { 1.0 } else { 0.0 };
    }
    op[13] = q.tensile_correction as f32;
    op[14] = (t_dx.powi(4) * (1.0 + 4.0 * q_dx)) as f32;
    op[15] = q.min_det as f32;
    op[16] = if q.correct_velocity { 1.0 } else { 0.0 };
    let mut xhi = vec![[0f32; 4]; n];
    let mut xlo = vec![[0f32; 4]; n];
    let mut uhi = vec![[0f32; 4]; n];
    let mut aux = vec![[0f32; 4]; 2 * n];
    (&mut xhi, &mut xlo, &mut uhi, aux.par_chunks_mut(2))
        .into_par_iter()
        .enumerate()
        .for_each(|(i, (h, l, u, w))| {
            for k in 0..dim {
                (h[k], l[k]) = split_f32(q.positions_m[i * dim + k] - q.origin_m[k]);
                (u[k], w[0][k]) = split_f32(q.velocity_m_s[i * dim + k]);
            }
            h[3] = q.volume_m3[i] as f32;
            let fluid = q.kind[i].is_fluid();
            l[3] = if fluid { 1.0 } else { 0.0 };
            if fluid {
                u[3] = q.coefficient_m2[i] as f32;
                w[0][3] = if q.near_surface[i] { 1.0 } else { 0.0 };
            } else {
                for k in 0..dim {
                    w[1][k] = q.normal[i * dim + k] as f32;
                }
            }
        });
    arrays.op.upload(ctx, &op)?;
    arrays.xhi.upload(ctx, words(&xhi))?;
    arrays.xlo.upload(ctx, words(&xlo))?;
    arrays.uhi.upload(ctx, words(&uhi))?;
    arrays.aux.upload(ctx, words(&aux))?;
    drop((xhi, xlo, uhi, aux));
    arrays.out.reserve(ctx, 8 * n)?;
    let (dl, used) = resolve(ctx, &mut arrays.list, resident, list, max_block_pairs)?;
    let (launches, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) = launch_blocks(
        ctx,
        "shifting",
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
    let v: Vec<f32> = ctx.read_words(arrays.out.buffer(), 8 * n)?;
    let mut dr = vec![0.0; dim * n];
    let mut du = vec![0.0; dim * n];
    (
        dr.par_chunks_mut(dim),
        du.par_chunks_mut(dim),
        v.par_chunks(8),
    )
        .into_par_iter()
        .for_each(|(r, u, w)| {
            for k in 0..dim {
                r[k] = w[k] as f64;
                u[k] = w[4 + k] as f64;
            }
        });
    Ok(((dr, du), used))
}
