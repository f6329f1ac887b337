//! The velocity divergence on the device (kernel `velocity_divergence` in `shaders.rs`),
//! for the run's per-step diagnostic max_i |div u_i| (`src/output/mod.rs`,
//! `max_velocity_divergence`). It reads the neighbour list where the neighbour search left
//! it on the device, so a run that records the diagnostic every step does not bring the
//! list's index to the host for it: the velocities go up split (32 bytes per particle, and
//! the particles' records where no stage uploaded these positions) and one f32 per
//! particle comes back.

use super::list::{
    expand_fluid_into, pair_constants, split_f32, DeviceList, PairArrays, PairParticles, Readback,
    WallLayout,
};
use super::{GpuContext, GpuError};

/// What the divergence reads: the particles, with their velocities (the walls' own).
pub struct DivergenceQuery<'a> {
    pub particles: PairParticles<'a>,
}

/// div u_i of every particle (0 for boundary particles), into `out` (the caller's, kept
/// between steps). `resident` as for the pressure gradient.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &DivergenceQuery<'_>,
    out: &mut Vec<f64>,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<bool, GpuError> {
    let p = &q.particles;
    let dim = p.dim;
    let op = pair_constants(p, 13);
    arrays.upload_inputs(ctx, &op, p, 1, WallLayout::Velocity, None, |i, u, w| {
        for k in 0..dim {
            (u[k], w[k]) = split_f32(p.velocity_m_s[i * dim + k]);
        }
    })?;
    let used = arrays.run_reading(
        ctx,
        "velocity_divergence",
        p,
        5,
        Readback::words(1),
        resident,
        max_block_pairs,
    )?;
    expand_fluid_into(arrays.results(), p.kind, 1, 0..1, out)?;
    Ok(used)
}
