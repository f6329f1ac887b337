//! The PPE operator applied from the particles instead of an assembled matrix (kernel
//! `ppe_matrix_free` in `shaders.rs`). It reads the neighbour list and the particles'
//! positions and volumes: 4 bytes per pair plus the particles, against 8 bytes per nonzero
//! for the assembled f32 matrix, at the cost of evaluating the kernel in every product.

use super::{DeviceArray, GpuContext, GpuError, Launch, Params, View};
use sim_core::grid::Periodic;
use sim_core::resources::NeighbourList;

/// `code` of a free-surface fluid particle (Dirichlet, p = 0).
pub const DIRICHLET: u32 = u32::MAX;
/// `code` of a wall or dummy particle (enters the right-hand side only).
pub const WALL: u32 = u32::MAX - 1;

/// What the operator needs of the particles, in the order the PPE was assembled (sorted).
pub struct PpeParticles<'a> {
    pub dim: usize,
    /// Flattened positions, `dim` per particle, m.
    pub positions_m: &'a [f64],
    pub origin_m: [f64; 3],
    pub volumes_m3: &'a [f64],
    pub is_fluid: &'a [bool],
    /// Unknown index of each particle (u32::MAX when not an unknown).
    pub unknown_of_particle: &'a [u32],
    pub particle_of_unknown: &'a [u32],
    pub neighbours: &'a NeighbourList,
    pub support_m: f64,
    /// -dW/dr / r of the kernel at r = 0 (20 alpha / R^2 for Wendland C2), 1/m^(D+2).
    pub kernel_c20: f64,
    /// eta^2 of the Laplacian's denominator, m^2.
    pub eta2_m2: f64,
    /// Closed domains: the diagonal shift of `ppe_assembly.rs`.
    pub diagonal_shift: f64,
    pub periodic: Periodic,
}

pub struct MatrixFreeOperator {
    op: DeviceArray,
    pv: DeviceArray,
    code: DeviceArray,
    part_of: DeviceArray,
    nstart: DeviceArray,
    nindex: DeviceArray,
    rows: usize,
}

impl Default for MatrixFreeOperator {
    fn default() -> Self {
        Self::new()
    }
}

impl MatrixFreeOperator {
    pub fn new() -> Self {
        Self {
            op: DeviceArray::new("operator constants"),
            pv: DeviceArray::new("positions and volumes"),
            code: DeviceArray::new("particle codes"),
            part_of: DeviceArray::new("particle of unknown"),
            nstart: DeviceArray::new("neighbour starts"),
            nindex: DeviceArray::new("neighbour index"),
            rows: 0,
        }
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn upload(&mut self, ctx: &GpuContext, p: &PpeParticles<'_>) -> Result<(), GpuError> {
        let n = p.volumes_m3.len();
        let mut op = vec![0f32; 10];
        op[0] = p.eta2_m2 as f32;
        op[1] = p.diagonal_shift as f32;
        op[2] = p.support_m as f32;
        op[3] = p.kernel_c20 as f32;
        for k in 0..3 {
            op[4 + k] = p.periodic.period_m[k] as f32;
            op[7 + k] = if p.periodic.axes[k] { 1.0 } else { 0.0 };
        }
        let mut pv = vec![0f32; 4 * n];
        for i in 0..n {
            for k in 0..p.dim {
                pv[4 * i + k] = (p.positions_m[i * p.dim + k] - p.origin_m[k]) as f32;
            }
            pv[4 * i + 3] = p.volumes_m3[i] as f32;
        }
        let code: Vec<u32> = (0..n)
            .map(|i| {
                if !p.is_fluid[i] {
                    WALL
                } else if p.unknown_of_particle[i] == u32::MAX {
                    DIRICHLET
                } else {
                    p.unknown_of_particle[i]
                }
            })
            .collect();
        self.op.upload(ctx, &op)?;
        self.pv.upload(ctx, &pv)?;
        self.code.upload(ctx, &code)?;
        self.part_of.upload(ctx, p.particle_of_unknown)?;
        self.nstart.upload(ctx, &p.neighbours.start)?;
        self.nindex.upload(ctx, &p.neighbours.index)?;
        self.rows = p.particle_of_unknown.len();
        Ok(())
    }

    /// y = A x as one launch.
    pub fn apply(&self, ctx: &GpuContext, x: View<'_>, y: View<'_>) -> (Launch, wgpu::Buffer) {
        Launch::over(
            ctx,
            "ppe_matrix_free",
            Params::n(self.rows),
            &[
                self.op.view(),
                self.pv.view(),
                self.code.view(),
                self.part_of.view(),
                self.nstart.view(),
                self.nindex.view(),
                x,
                y,
            ],
            self.rows,
        )
    }

    pub fn bytes(&self) -> usize {
        [
            &self.op,
            &self.pv,
            &self.code,
            &self.part_of,
            &self.nstart,
            &self.nindex,
        ]
        .iter()
        .map(|a| a.bytes())
        .sum()
    }
}
