//! Laminar viscosity of Morris, Fox & Zhu (1997), J. Comput. Phys. 136, eq. 8:
//! a_i += sum_j m_j (mu_i + mu_j) / (rho_i rho_j) (r_ij . grad_i W_ij) / (r_ij^2 + eta^2) u_ij,
//! here with uniform nu and rest density: a_i += sum_j 2 nu V_j F_ij u_ij. Boundary particles
//! enter with their own (wall) velocity, which gives a no-slip wall. nu is the physical
//! viscosity plus the case's artificial viscosity (Monaghan 1992, in the Morris form with
//! nu_art = alpha h c / (2 (d + 2)); Monaghan 2005, sec. 4.5).

use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

pub fn apply_viscosity<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let nu = params.kinematic_viscosity_m2_s;
    let kernel = params.kernel;
    let eta2 = 0.01 * params.spacing_m * params.spacing_m;
    let a = &mut *arrays;
    let (pos, vel, vol, kind) = (&a.position, &a.velocity, &a.volume, &a.kind);
    a.acceleration
        .par_iter_mut()
        .enumerate()
        .for_each(|(i, acc)| {
            if !kind[i].is_fluid() {
                return;
            }
            let mut sum = V::zero();
            for &j in list.of(i) {
                let j = j as usize;
                let r = params.separation(pos[i], pos[j]);
                let r2 = r.norm_squared();
                // r_ij . grad_i W_ij = r^2 (dW/dr / r)
                let f = kernel.dw_dr_over_r(r2.sqrt()) * r2 / (r2 + eta2);
                sum += (vel[i] - vel[j]) * (2.0 * nu * vol[j] * f);
            }
            *acc += sum;
        });
    timers.add(Stage::Forces, start);
}
