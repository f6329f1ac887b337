//! The laminar viscosity of Morris et al. (1997) on the device (kernel `viscosity` in
//! `shaders.rs`), as `systems/src/forces/morris1997_viscosity.rs` computes it on the host
//! for the `Morris` and `Normalised` Laplacians. The device returns the viscous
//! acceleration only; the host adds it to the particles' f64 accelerations.

use super::list::{launch_blocks, resolve, split_f32, words, DeviceList, PairArrays};
use super::{GpuContext, GpuError, Launch};
use rayon::prelude::*;
use sim_core::components::ParticleKind;
use sim_core::grid::Periodic;
use sim_core::resources::NeighbourList;

/// What the viscosity reads of the particles (all of them, in the neighbour list's order).
/// Vectors are flattened, `dim` entries per particle.
pub struct ViscosityQuery<'a> {
    pub dim: usize,
    pub positions_m: &'a [f64],
    /// Subtracted from the positions before the split (the grid origin).
    pub origin_m: [f64; 3],
    /// Velocities of fluid and boundary particles (the walls' own), m/s.
    pub velocity_m_s: &'a [f64],
    pub volume_m3: &'a [f64],
    pub kind: &'a [ParticleKind],
    pub neighbours: &'a NeighbourList,
    pub support_m: f64,
    /// -dW/dr / r of the kernel at r = 0 (20 alpha / R^2 for Wendland C2), 1/m^(D+2).
    pub kernel_c20: f64,
    /// eta^2 of the Laplacian's denominator, m^2.
    pub eta2_m2: f64,
    /// Kinematic viscosity (physical plus artificial), m^2/s.
    pub nu_m2_s: f64,
    /// The normalised Laplacian (divided by the second kernel moment).
    pub normalised: bool,
    /// The extrapolated no-slip: each boundary particle's wall normal and its depth outside
    /// the tank (0 inside), m. `None`: walls enter with their own velocity.
    pub extrapolated_walls: Option<(&'a [f64], &'a [f64])>,
    pub periodic: Periodic,
}

/// The viscous acceleration of every particle, `dim` entries each (zero for boundary
/// particles). `resident` as for the pressure gradient.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &ViscosityQuery<'_>,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<(Vec<f64>, bool), GpuError> {
    let n = q.kind.len();
    let dim = q.dim;
    let list = q.neighbours;
    if list.start.len() != n + 1 {
        return Err(GpuError::Device(format!(
            "viscosity: a neighbour list of {} particles for {n}",
            list.start.len().saturating_sub(1)
        )));
    }
    let mut op = [0f32; 15];
    op[0] = q.support_m as f32;
    op[1] = q.kernel_c20 as f32;
    op[2] = q.eta2_m2 as f32;
    op[3] = (2.0 * q.nu_m2_s) as f32;
    for k in 0..3 {
        let (hi, lo) = split_f32(q.periodic.period_m[k]);
        op[4 + k] = hi;
        op[7 + k] = lo;
        op[10 + k] = if q.periodic.axes[k] { 1.0 } else { 0.0 };
    }
    op[13] = if q.extrapolated_walls.is_some() {
        1.0
    } else {
        0.0
    };
    op[14] = if q.normalised { 1.0 } else { 0.0 };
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
            if let (false, Some((normal, depth))) = (fluid, q.extrapolated_walls) {
                for k in 0..dim {
                    w[1][k] = normal[i * dim + k] as f32;
                }
                w[1][3] = depth[i] as f32;
            }
        });
    arrays.op.upload(ctx, &op)?;
    arrays.xhi.upload(ctx, words(&xhi))?;
    arrays.xlo.upload(ctx, words(&xlo))?;
    arrays.uhi.upload(ctx, words(&uhi))?;
    arrays.aux.upload(ctx, words(&aux))?;
    drop((xhi, xlo, uhi, aux));
    arrays.out.reserve(ctx, 4 * n)?;
    let (dl, used) = resolve(ctx, &mut arrays.list, resident, list, max_block_pairs)?;
    let (launches, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) = launch_blocks(
        ctx,
        "viscosity",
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
    let a: Vec<f32> = ctx.read_words(arrays.out.buffer(), 4 * n)?;
    let mut out = vec![0.0; dim * n];
    out.par_chunks_mut(dim)
        .zip(a.par_chunks(4))
        .for_each(|(o, v)| {
            for k in 0..dim {
                o[k] = v[k] as f64;
            }
        });
    Ok((out, used))
}
