//! Laminar viscosity of Morris, Fox & Zhu (1997), J. Comput. Phys. 136, eq. 8:
//! a_i += sum_j m_j (mu_i + mu_j) / (rho_i rho_j) (r_ij . grad_i W_ij) / (r_ij^2 + eta^2) u_ij,
//! here with uniform nu and rest density: a_i += sum_j 2 nu V_j F_ij u_ij. Boundary particles
//! enter with their own (wall) velocity, which gives a no-slip wall. nu is the physical
//! viscosity plus the case's artificial viscosity (Monaghan 1992, in the Morris form with
//! nu_art = alpha h c / (2 (d + 2)); Monaghan 2005, sec. 4.5).
//! With `no_slip: Extrapolated` a tank-wall particle b enters with u_w - (d_b / d_a)(u_a - u_w)
//! (Morris et al. 1997), so u_ab = beta (u_a - u_w) with beta = min(1 + d_b / d_a, 2).
//! With `viscous_laplacian: Normalised` the sum is divided by the particle's second kernel
//! moment s_i = -(1/d) sum_j V_j F_ij r_ij^2 (see `ViscousLaplacian`).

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
    let normalised = params.viscous_laplacian == ViscousLaplacian::Normalised;
    let dim = V::DIM as f64;
    let extrapolate = params.no_slip == NoSlip::Extrapolated;
    let (size, periodic, closed_top) = (params.tank_size_m, params.periodic, params.closed_top);
    // Distance of a point outside the tank interior to it (0 inside): the wall depth d_b.
    let depth_outside = |x: V| -> f64 {
        let mut d2 = 0.0;
        for k in 0..V::DIM {
            if periodic.axes[k] {
                continue;
            }
            let xk = x.axis(k);
            let top_open = k == 1 && !closed_top;
            let out = if xk < 0.0 {
                -xk
            } else if !top_open && xk > size.axis(k) {
                xk - size.axis(k)
            } else {
                0.0
            };
            d2 += out * out;
        }
        d2.sqrt()
    };
    let a = &mut *arrays;
    let (pos, vel, vol, kind, a_normal) = (&a.position, &a.velocity, &a.volume, &a.kind, &a.normal);
    a.acceleration
        .par_iter_mut()
        .enumerate()
        .for_each(|(i, acc)| {
            if !kind[i].is_fluid() {
                return;
            }
            let mut sum = V::zero();
            let mut moment = 0.0;
            for &j in list.of(i) {
                let j = j as usize;
                let r = params.separation(pos[i], pos[j]);
                let r2 = r.norm_squared();
                // r_ij . grad_i W_ij = r^2 (dW/dr / r)
                let f = kernel.dw_dr_over_r(r2.sqrt()) * r2 / (r2 + eta2);
                let mut uij = vel[i] - vel[j];
                if extrapolate && !kind[j].is_fluid() {
                    let d_b = depth_outside(pos[j]);
                    if d_b > 0.0 {
                        // d_a: the fluid particle's distance to the face, along the wall normal.
                        let d_a = (-r).dot(a_normal[j]).abs() - d_b;
                        let beta = if d_a > 0.0 {
                            (1.0 + d_b / d_a).min(2.0)
                        } else {
                            2.0
                        };
                        uij = uij * beta;
                    }
                }
                sum += uij * (2.0 * nu * vol[j] * f);
                moment -= vol[j] * f * r2;
            }
            if normalised {
                // The Laplacian of |x|^2 by the sum above is 2 d s_i; the continuum's is 2 d.
                sum = sum * (1.0 / (moment / dim).max(0.5));
            }
            *acc += sum;
        });
    timers.add(Stage::Forces, start);
}
