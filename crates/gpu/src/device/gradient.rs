//! The corrector's pressure gradient on the device (kernel `pressure_gradient` in
//! `shaders.rs`): the renormalised difference form with the walls' ghost pressures, as
//! `systems/src/corrector.rs` computes it on the host for ISPH. The host keeps the velocity
//! and position update in f64 (u = u* - dt/rho0 grad p): the device returns only the
//! gradient, so u* and the positions never lose digits to f32.
//!
//! Positions and pressures are uploaded split into two f32 each (`hi` + `lo`), so that the
//! kernel's pair differences keep f64's digits where they matter (see the kernel's comment).

use super::{DeviceArray, GpuContext, GpuError, Launch, Params};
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

/// A value split into its f32 rounding and the f32 of the remainder: hi + lo carries about
/// 48 bits.
#[inline]
pub fn split_f32(x: f64) -> (f32, f32) {
    let hi = x as f32;
    (hi, (x - hi as f64) as f32)
}

/// Four-word records as the 32-bit words that a device upload counts.
fn words(v: &[[f32; 4]]) -> &[f32] {
    bytemuck::cast_slice(v)
}

/// Particles [i0, i1) and their neighbour entries, from entry `k0` of the whole list.
struct IndexBlock {
    i0: usize,
    i1: usize,
    k0: usize,
    nindex: DeviceArray,
}

/// The device arrays of the gradient, kept between steps (they grow by half again when a
/// step needs more).
pub struct PressureGradient {
    op: DeviceArray,
    xhi: DeviceArray,
    xlo: DeviceArray,
    uv: DeviceArray,
    nrm: DeviceArray,
    nstart: DeviceArray,
    grad: DeviceArray,
    blocks: Vec<IndexBlock>,
    block_count: usize,
    /// Cap on the neighbour entries of one block (default: one binding); tests lower it.
    pub max_block_pairs: Option<usize>,
}

impl Default for PressureGradient {
    fn default() -> Self {
        Self::new()
    }
}

impl PressureGradient {
    pub fn new() -> Self {
        Self {
            op: DeviceArray::new("gradient constants"),
            xhi: DeviceArray::new("positions and pressures (hi)"),
            xlo: DeviceArray::new("positions and pressures (lo)"),
            uv: DeviceArray::new("velocities and volumes"),
            nrm: DeviceArray::new("normals and kinds"),
            nstart: DeviceArray::new("neighbour starts"),
            grad: DeviceArray::new("pressure gradients"),
            blocks: Vec::new(),
            block_count: 0,
            max_block_pairs: None,
        }
    }

    pub fn block_count(&self) -> usize {
        self.block_count
    }

    pub fn bytes(&self) -> usize {
        [
            &self.op,
            &self.xhi,
            &self.xlo,
            &self.uv,
            &self.nrm,
            &self.nstart,
            &self.grad,
        ]
        .iter()
        .map(|a| a.bytes())
        .sum::<usize>()
            + self.blocks.iter().map(|b| b.nindex.bytes()).sum::<usize>()
    }

    /// The gradient of every particle, `dim` entries each (zero for boundary particles).
    pub fn compute(
        &mut self,
        ctx: &GpuContext,
        q: &GradientQuery<'_>,
    ) -> Result<Vec<f64>, GpuError> {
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
        self.op.upload(ctx, &op)?;
        self.xhi.upload(ctx, words(&xhi))?;
        self.xlo.upload(ctx, words(&xlo))?;
        self.uv.upload(ctx, words(&uv))?;
        self.nrm.upload(ctx, words(&nrm))?;
        drop((xhi, xlo, uv, nrm));
        self.nstart.upload(ctx, &list.start)?;
        self.grad.reserve(ctx, 4 * n)?;
        // Blocks of particles whose neighbour entries fit one binding (a 30 M-particle 3D
        // list is about 9 GB; Vulkan binds at most 4 GiB).
        let limit = (ctx.max_binding_bytes() / 4) as usize;
        let cap = self.max_block_pairs.unwrap_or(limit).min(limit).max(1);
        let start = &list.start;
        let (mut count, mut i0) = (0, 0);
        while i0 < n {
            let k0 = start[i0] as usize;
            let mut i1 = i0;
            while i1 < n && start[i1 + 1] as usize - k0 <= cap {
                i1 += 1;
            }
            if i1 == i0 {
                return Err(GpuError::TooLarge {
                    what: "neighbour index of one particle",
                    bytes: ((start[i0 + 1] as usize - k0) * 4) as u64,
                    limit: (cap * 4) as u64,
                });
            }
            if self.blocks.len() <= count {
                self.blocks.push(IndexBlock {
                    i0: 0,
                    i1: 0,
                    k0: 0,
                    nindex: DeviceArray::new("neighbour index"),
                });
            }
            let b = &mut self.blocks[count];
            (b.i0, b.i1, b.k0) = (i0, i1, k0);
            b.nindex.upload(ctx, &list.index[k0..start[i1] as usize])?;
            count += 1;
            i0 = i1;
        }
        self.block_count = count;
        let (launches, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) = self.blocks[..count]
            .iter()
            .map(|b| {
                Launch::over(
                    ctx,
                    "pressure_gradient",
                    Params::n(b.i1)
                        .with_a(b.k0 as u32)
                        .with_b(dim as u32)
                        .with_c(b.i0 as u32),
                    &[
                        self.op.view(),
                        self.xhi.view(),
                        self.xlo.view(),
                        self.uv.view(),
                        self.nrm.view(),
                        self.nstart.view(),
                        b.nindex.view(),
                        self.grad.view(),
                    ],
                    b.i1 - b.i0,
                )
            })
            .unzip();
        super::time_launches(ctx, &launches, 1)?;
        let g: Vec<f32> = ctx.read_words(self.grad.buffer(), 4 * n)?;
        let mut out = vec![0.0; dim * n];
        out.par_chunks_mut(dim)
            .zip(g.par_chunks(4))
            .for_each(|(o, v)| {
                for k in 0..dim {
                    o[k] = v[k] as f64;
                }
            });
        Ok(out)
    }
}
