//! Particle shifting on the device (kernel `shifting` in `shaders.rs`), as
//! `systems/src/lind2012_shifting.rs` computes it on the host (Lind et al. 2012, with the
//! tensile term and the velocity correction). The device returns each particle's shift and
//! velocity correction; the host adds them to the f64 positions and velocities.

use super::list::{
    pair_constants, split_f32, DeviceList, FluidResults, PairArrays, PairParticles, Readback,
    WallLayout,
};
use super::{GpuContext, GpuError};

/// Each particle's shift (m) and velocity correction (m/s), flattened, `dim` entries each.
pub type Shifts = (Vec<f64>, Vec<f64>);

/// The words of the velocity correction in each fluid particle's packed shifting results,
/// in `dim` dimensions (words 0..dim are the shift). They come back only where the
/// correction is wanted (`ShiftQuery::correct_velocity`).
pub fn shift_correction_words(dim: usize) -> std::ops::Range<usize> {
    dim..2 * dim
}

/// What the shifting reads: the particles, each one's coefficient and surface flag, and
/// the step's settings.
pub struct ShiftQuery<'a> {
    pub particles: PairParticles<'a>,
    /// D_i = A h max(|u_i|, u_max) dt of each fluid particle, m^2.
    pub coefficient_m2: &'a [f64],
    /// Whether each fluid particle is near the surface (tangential shift only).
    pub near_surface: &'a [bool],
    pub spacing_m: f64,
    pub max_shift_m: f64,
    /// R of the tensile weight 1 + R (W_ij / W(dx))^4 (0: none).
    pub tensile_correction: f64,
    /// Whether the velocity correction du = (dr . grad) u is wanted.
    pub correct_velocity: bool,
    /// Smallest determinant of the renormalisation matrix that is inverted.
    pub min_det: f64,
}

/// Each fluid particle's shift and velocity correction, packed: words 0..dim (the shift)
/// and [`shift_correction_words`] (the correction, only where it is wanted: `dim` or 2 dim
/// words per fluid particle) in the particles' order (a boundary particle's are zero and
/// not sent), into `out` (the caller's, kept between steps). `resident` as for the
/// pressure gradient.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &ShiftQuery<'_>,
    out: &mut FluidResults,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<bool, GpuError> {
    let p = &q.particles;
    let dim = p.dim;
    let q_dx = q.spacing_m / p.support_m;
    let t_dx = (1.0 - q_dx).max(0.0);
    let mut op = pair_constants(p, 17);
    op[2] = q.spacing_m as f32;
    op[3] = q.max_shift_m as f32;
    op[13] = q.tensile_correction as f32;
    op[14] = (t_dx.powi(4) * (1.0 + 4.0 * q_dx)) as f32;
    op[15] = q.min_det as f32;
    op[16] = if q.correct_velocity { 1.0 } else { 0.0 };
    let layout = WallLayout::VelocityAndNormal;
    arrays.upload_inputs(ctx, &op, p, 2, layout, None, |i, u, w| {
        for k in 0..dim {
            (u[k], w[k]) = split_f32(p.velocity_m_s[i * dim + k]);
        }
        u[3] = q.coefficient_m2[i] as f32;
        w[3] = if q.near_surface[i] { 1.0 } else { 0.0 };
    })?;
    // The correction's record is zero where it is not wanted, and is then not read back.
    let read = Readback::vectors(2, 1 + q.correct_velocity as usize, dim);
    arrays.run_into(ctx, "shifting", p, read, resident, max_block_pairs, out)
}
