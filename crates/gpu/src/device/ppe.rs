//! The PPE assembly's pair loops on the device (kernels `ppe_coefficients` and
//! `ppe_source` in `shaders.rs`), as `systems/src/ppe_assembly.rs` computes them on the
//! host: the Laplacian's pair coefficient F_ij of every neighbour entry, and each fluid
//! particle's divergence of u* and wall (Neumann ghost-pressure) sum. Where the host forms
//! the matrix (not under the device refinement, which reads no F_ij back) it keeps it in
//! f64: it takes -F_ij as the off-diagonal entries and sums each diagonal from the same F_ij
//! in f64, so every row sums exactly to its free-surface neighbours' part
//! (zero inside the fluid) and the f32 rounding adds no mass term; it forms the right-hand
//! side from the two sums and the density in f64.

use super::list::{
    expand_fluid_into, pair_constants, split_f32, DeviceList, PairArrays, PairParticles, Readback,
    WallLayout,
};
use super::{GpuContext, GpuError};

/// What the PPE's pair loops read: the particles (the walls' velocities and normals), u*,
/// and the Laplacian's and divergence's settings.
pub struct PpeQuery<'a> {
    pub particles: PairParticles<'a>,
    /// u* of the fluid particles, m/s (flattened, `dim` per particle).
    pub velocity_star_m_s: &'a [f64],
    /// eta^2 of the Laplacian's denominator, m^2.
    pub eta2_m2: f64,
    /// The renormalised divergence (`ppe.divergence: Renormalised`).
    pub renormalised: bool,
    /// Smallest determinant of the renormalisation matrix that is inverted.
    pub min_det: f64,
    /// Compute and read back the coefficients F_ij (for the host's matrix rows); false
    /// leaves `PpeTerms::coefficients` empty (the device solve forms its own matrix).
    pub coefficients: bool,
}

/// The device's pair sums of the PPE. The caller keeps it between steps, so its arrays are
/// reused (the coefficients are 4 bytes per neighbour entry: 400 MB at 1 M 3D particles).
#[derive(Default)]
pub struct PpeTerms {
    /// F_ij of every neighbour entry, in the list's order (0 past the support; 0 for the
    /// entries of boundary particles, which own no row).
    pub coefficients: Vec<f32>,
    /// Two words per particle: the divergence of u* and the wall sum (zero for boundary
    /// particles; see the kernel `ppe_source`).
    pub source: Vec<f32>,
}

/// The PPE's pair terms of every particle, into `out`: the inputs go up once (32 bytes per
/// fluid particle, and the particles' records, 32, where no earlier stage left them on the
/// device) and both kernels read them; 4 bytes per neighbour entry (where `coefficients`
/// asks for them) and 8 per particle come back. `resident` as for the pressure gradient;
/// the flag says whether it was read.
pub fn compute(
    ctx: &GpuContext,
    arrays: &mut PairArrays,
    q: &PpeQuery<'_>,
    out: &mut PpeTerms,
    resident: Option<&DeviceList>,
    max_block_pairs: Option<usize>,
) -> Result<bool, GpuError> {
    let p = &q.particles;
    let dim = p.dim;
    let mut op = pair_constants(p, 14);
    op[2] = q.eta2_m2 as f32;
    op[3] = q.min_det as f32;
    op[13] = if q.renormalised { 1.0 } else { 0.0 };
    // The walls enter with their own velocity and their normal.
    let layout = WallLayout::VelocityAndNormal;
    arrays.upload_inputs(ctx, &op, p, 2, layout, None, |i, u, w| {
        for k in 0..dim {
            (u[k], w[k]) = split_f32(q.velocity_star_m_s[i * dim + k]);
        }
    })?;
    let used = if q.coefficients {
        Some(arrays.run_per_entry(
            ctx,
            "ppe_coefficients",
            p,
            3,
            &mut out.coefficients,
            resident,
            max_block_pairs,
        )?)
    } else {
        // Released, not kept, on the host and on the device: 4 bytes per neighbour entry
        // each (300 MB at 1 M 3D particles).
        out.coefficients = Vec::new();
        arrays.entry_out.clear();
        None
    };
    let used_source = arrays.run_reading(
        ctx,
        "ppe_source",
        p,
        5,
        Readback::words(2),
        resident,
        max_block_pairs,
    )?;
    expand_fluid_into(arrays.results(), p.kind, 2, 0..2, &mut out.source)?;
    Ok(used.unwrap_or(used_source))
}
