//! The kernel-sum density of the free-surface detection on the device (kernel
//! `kernel_density` in `shaders.rs`), as `systems/src/free_surface.rs` computes it on the
//! host: rho_i = rho0 V (W(0) + sum_j W_ij). The device returns only the neighbours' sum of
//! the Wendland C2 kernel's shape, sum_j (1 - q)^4 (1 + 4 q) with q = r_ij / R; the host
//! takes the normalisation, W(0), the density and the threshold in f64.

use super::list::{
    expand_fluid_into, pair_constants, DeviceList, PairArrays, PairParticles, Readback,
};
use super::{GpuContext, GpuError};

/// What the kernel sum reads: the particles (positions, and which are fluid).
pub struct DensityQuery<'a> {
    pub particles: PairParticles<'a>,
}

/// sum_j (1 - q_ij)^4 (1 + 4 q_ij) over each fluid particle's neighbours (0 for boundary
/// particles), one value per particle. Only the split positions go up (32 bytes per
/// particle, none when an earlier stage of the step uploaded them) and one f32 per
/// particle comes back, into `out` (the caller's, kept between steps). `resident` as for
/// the pressure gradient.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &DensityQuery<'_>,
    out: &mut Vec<f64>,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<bool, GpuError> {
    let p = &q.particles;
    let op = pair_constants(p, 13);
    arrays.upload_positions(ctx, &op, p)?;
    let used = arrays.run_reading(
        ctx,
        "kernel_density",
        p,
        3,
        Readback::words(1),
        resident,
        max_block_pairs,
    )?;
    expand_fluid_into(arrays.results(), p.kind, 1, 0..1, out)?;
    Ok(used)
}
