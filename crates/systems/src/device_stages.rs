//! What the systems whose pair loops can run on the device (the corrector's gradient, the
//! viscosity, the shifting) hand their backend of the particles. Each system keeps its
//! host code; under the GPU backend it asks the backend first (`gpu.corrector`,
//! `gpu.viscosity`, `gpu.shifting`) and applies the device's result in f64.

use sim_core::prelude::*;

/// The particles as every pair stage reads them, from the sorted arrays, their neighbour
/// list and the grid's origin.
pub fn pair_particles<'a, V: Vector>(
    a: &'a ParticleArrays<V>,
    list: &'a NeighbourList,
    params: &SimParams<V>,
    origin_m: [f64; 3],
) -> gpu::PairParticles<'a> {
    gpu::PairParticles {
        dim: V::DIM,
        positions_m: V::flatten(&a.position),
        origin_m,
        velocity_m_s: V::flatten(&a.velocity),
        volume_m3: &a.volume,
        kind: &a.kind,
        normal: V::flatten(&a.normal),
        neighbours: list,
        support_m: params.kernel.support_m,
        kernel_c20: -params.kernel.dw_dr_over_r(0.0),
        periodic: params.periodic,
    }
}
