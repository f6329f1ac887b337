//! The corrector's pressure gradient on the device (kernel `pressure_gradient` in
//! `shaders.rs`): the renormalised difference form with the walls' ghost pressures, as
//! `systems/src/corrector.rs` computes it on the host for ISPH. The host keeps the velocity
//! and position update in f64 (u = u* - dt/rho0 grad p): the device returns only the
//! gradient, so u* and the positions never lose digits to f32.
//!
//! Positions and pressures are uploaded split into two f32 each (`hi` + `lo`), so that the
//! kernel's pair differences keep f64's digits where they matter (see the kernel's comment).

use super::list::{
    pair_constants, split_f32, DeviceList, FluidResults, PairArrays, PairParticles, Readback,
    WallLayout,
};
use super::{GpuContext, GpuError};

/// What the gradient reads: the particles, and the pressure and u* of the kick.
pub struct GradientQuery<'a> {
    pub particles: PairParticles<'a>,
    pub pressure_pa: &'a [f64],
    /// u* of the fluid particles (the velocity the kick corrects), m/s.
    pub velocity_star_m_s: &'a [f64],
    /// rho0 / dt of the kick (dt halved under KickDriftKick), kg/(m^3 s).
    pub rho0_over_dt: f64,
    /// Smallest determinant of the renormalisation matrix that is inverted.
    pub min_det: f64,
}

/// The gradient of every fluid particle, packed: `dim` words per fluid particle in the
/// particles' order (a boundary particle's is zero and not sent), into `out` (the
/// caller's, kept between steps).
/// `resident` is the backend's device copy of the neighbour list: it is read when it holds
/// `q.neighbours`, and otherwise the list is uploaded into `arrays.list` in blocks of at
/// most `max_block_pairs` entries; the flag says whether the resident copy was read.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &GradientQuery<'_>,
    out: &mut FluidResults,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<bool, GpuError> {
    let p = &q.particles;
    let dim = p.dim;
    let mut op = pair_constants(p, 13);
    op[2] = q.rho0_over_dt as f32;
    op[3] = q.min_det as f32;
    // The PPE's pair terms' layout and records, with the pressure split in the fourth
    // words: where u* is the one they sent, only the pressures go up. A wall's u is its own
    // velocity and its second record of `aux` its normal; the kernel reads no wall's
    // pressure (its ghost pressure jump is formed from u* and the normal).
    let layout = WallLayout::VelocityAndNormal;
    arrays.upload_inputs(ctx, &op, p, 2, layout, None, |i, u, w| {
        (u[3], w[3]) = split_f32(q.pressure_pa[i]);
        for k in 0..dim {
            (u[k], w[k]) = split_f32(q.velocity_star_m_s[i * dim + k]);
        }
    })?;
    arrays.run_into(
        ctx,
        "pressure_gradient",
        p,
        Readback::vectors(1, 1, dim),
        resident,
        max_block_pairs,
        out,
    )
}
