//! Particle shifting (Lind, Xu, Stansby & Rogers 2012, J. Comput. Phys. 231, eqs. 13-16):
//! dr_i = -D grad C_i with grad C_i = sum_j V_j grad_i W_ij, and the velocity-scaled
//! coefficient D = A h |u_i| dt of Skillen et al. (2013, eq. 21). Near the free surface only
//! the part tangential to the surface (normal from grad C) is kept, so the surface is not
//! smeared outwards. The shift is capped at a fraction of the spacing.

use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

pub fn shift_particles<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    clock: Res<SimClock>,
    mut timers: ResMut<StageTimers>,
) {
    let Some(Shifting::Lind {
        coefficient,
        max_fraction_of_spacing,
        correct_velocity,
        speed,
    }) = params.shifting.clone()
    else {
        return;
    };
    let start = Instant::now();
    let kernel = params.kernel;
    let h = 0.5 * kernel.support_m;
    let dt = clock.dt_s;
    let max_shift = max_fraction_of_spacing * params.spacing_m;
    // Particles below this density ratio are treated as near-surface (tangential shift only).
    // A fluid that fills a closed domain has no surface: every particle shifts fully (a
    // stretched lattice near a stagnation point thins the kernel sum below this ratio too).
    let near_surface = if params.fills_closed_domain {
        f64::NEG_INFINITY
    } else {
        0.98 * params.lattice_density_kg_m3
    };
    let a = &*arrays;
    let largest_speed = match speed {
        ShiftSpeed::Particle => 0.0,
        ShiftSpeed::Largest => (0..a.len())
            .into_par_iter()
            .filter(|&i| a.kind[i].is_fluid())
            .map(|i| a.velocity[i].norm())
            .reduce(|| 0.0, f64::max),
    };
    let shifts: Vec<V> = (0..a.len())
        .into_par_iter()
        .map(|i| {
            if !a.kind[i].is_fluid() {
                return V::zero();
            }
            let mut grad_c = V::zero();
            for &j in list.of(i) {
                let j = j as usize;
                let rij = params.separation(a.position[i], a.position[j]);
                grad_c += rij * (a.volume[j] * kernel.dw_dr_over_r(rij.norm()));
            }
            let d = coefficient * h * a.velocity[i].norm().max(largest_speed) * dt;
            let mut dr = grad_c * (-d);
            if a.free_surface[i] || a.density[i] < near_surface {
                let g = grad_c.norm();
                if g > 0.0 {
                    dr = dr.tangential_to(grad_c * (1.0 / g));
                }
            }
            let len = dr.norm();
            if len > max_shift {
                dr = dr * (max_shift / len);
            }
            dr
        })
        .collect();
    if correct_velocity {
        // u_i += (dr_i . grad) u_i with grad u_i = sum_j V_j (u_j - u_i) (x) grad_i W_ij.
        let corrected: Vec<V> = (0..a.len())
            .into_par_iter()
            .map(|i| {
                let dr = shifts[i];
                if !a.kind[i].is_fluid() || dr == V::zero() {
                    return a.velocity[i];
                }
                let mut du = V::zero();
                for &j in list.of(i) {
                    let j = j as usize;
                    let rij = params.separation(a.position[i], a.position[j]);
                    let dr_dot_grad_w = dr.dot(rij) * kernel.dw_dr_over_r(rij.norm());
                    du += (a.velocity[j] - a.velocity[i]) * (a.volume[j] * dr_dot_grad_w);
                }
                a.velocity[i] + du
            })
            .collect();
        arrays.velocity = corrected;
    }
    let a = &mut *arrays;
    a.position
        .par_iter_mut()
        .zip(shifts.par_iter())
        .for_each(|(x, dr)| *x += *dr);
    timers.add(Stage::Corrector, start);
}
