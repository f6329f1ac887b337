//! The laminar viscosity of Morris et al. (1997) on the device (kernel `viscosity` in
//! `shaders.rs`), as `systems/src/forces/morris1997_viscosity.rs` computes it on the host
//! for the `Morris` and `Normalised` Laplacians. The device returns the viscous
//! acceleration only; the host adds it to the particles' f64 accelerations.

use super::list::{
    pair_constants, split_f32, DeviceList, FluidResults, PairArrays, PairParticles, Readback,
    WallLayout,
};
use super::{GpuContext, GpuError};

/// What the viscosity reads: the particles and the Laplacian's settings.
pub struct ViscosityQuery<'a> {
    pub particles: PairParticles<'a>,
    /// eta^2 of the Laplacian's denominator, m^2.
    pub eta2_m2: f64,
    /// Kinematic viscosity (physical plus artificial), m^2/s.
    pub nu_m2_s: f64,
    /// The normalised Laplacian (divided by the second kernel moment).
    pub normalised: bool,
    /// The extrapolated no-slip: each boundary particle's depth outside the tank (0
    /// inside), m, read with its normal. `None`: walls enter with their own velocity.
    pub wall_depth_m: Option<&'a [f64]>,
}

/// The viscous acceleration of every fluid particle, packed: `dim` words per fluid
/// particle in the particles' order (a boundary particle's is zero and not sent), into
/// `out` (the caller's, kept between steps). `resident` as for the
/// pressure gradient.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &ViscosityQuery<'_>,
    out: &mut FluidResults,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<bool, GpuError> {
    let p = &q.particles;
    let dim = p.dim;
    let mut op = pair_constants(p, 15);
    op[2] = q.eta2_m2 as f32;
    op[3] = (2.0 * q.nu_m2_s) as f32;
    op[13] = if q.wall_depth_m.is_some() { 1.0 } else { 0.0 };
    op[14] = if q.normalised { 1.0 } else { 0.0 };
    // The walls' normals and depths are read only with the extrapolated no-slip.
    let layout = WallLayout::VelocityAndNormal;
    arrays.upload_inputs(ctx, &op, p, 2, layout, q.wall_depth_m, |i, u, w| {
        for k in 0..dim {
            (u[k], w[k]) = split_f32(p.velocity_m_s[i * dim + k]);
        }
    })?;
    let read = Readback::vectors(1, 1, dim);
    arrays.run_into(ctx, "viscosity", p, read, resident, max_block_pairs, out)
}
