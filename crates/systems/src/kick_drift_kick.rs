//! `time.integrator: KickDriftKick`: velocity Verlet for the projection step, with the
//! pressure kick split in halves (the RATTLE order of constrained dynamics: Andersen 1983,
//! J. Comput. Phys. 52; Leimkuhler & Skeel 1994, J. Comput. Phys. 112):
//!   u^{n+1/2} = u^n + dt a^n - (dt / 2 rho0) grad p_c        at x^n (this file)
//!   x^{n+1}   = x^n + dt u^{n+1/2}                           (this file)
//!   neighbour search at x^{n+1}                              (this file, then the usual systems)
//!   u^{n+1}   = u^{n+1/2} - (dt / 2 rho0) grad p^{n+1}       at x^{n+1} (ppe_assembly, corrector)
//! with p^{n+1} the pressure that makes u^{n+1} divergence-free at x^{n+1}, and p_c the
//! carried pressure (see `corrector`).
//!
//! Why: the semi-implicit Euler step projects a velocity that the drift has made divergent,
//! and the projection removes its gradient part, dt grad p / rho0, with its kinetic energy:
//! dt^2 |grad p / rho0|^2 per step, a first-order decay error. Measured on the Taylor-Green
//! vortex (50^2, t = 0.5, CFL 0.1, no density relaxation): the fitted amplitude is 0.73 %
//! low; dt^2 |grad p / rho0|^2 summed over the steps predicts 0.8 % (a spatial error of about
//! +0.1 % makes up the rest; tests/analytic_cases.rs checks the time part). Split in halves, the
//! first half's energy gain (the kick at x^n, where u^n is divergence-free) cancels the
//! second half's loss to second order: the amplitude error is +0.07 % on the same run.

use crate::corrector::isph_pressure_gradient;
use crate::neighbour_search::index_cell_ranges;
use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

/// The pressure carried into the next step's first half kick, in the sorted order of the
/// current step (filled after the re-sort at x^{n+1}, read by the corrector).
#[derive(Resource, Clone, Debug, Default)]
pub struct CarriedPressure(pub Vec<f64>);

/// First half kick with the carried pressure at x^n, then the drift to x^{n+1}. The
/// gradient is the corrector's (`isph_pressure_gradient`): renormalised, with the walls'
/// ghost pressures of the Neumann condition for this half kick, so that the half-kicked
/// velocity has the wall's normal component, as after the corrector's half (a wall is a
/// constraint of both halves in RATTLE). Measured on still water (hydrostatic_2d, 2 s): the
/// fluid-only gradient instead let the largest speed grow to 1.1e-2 m/s, the ghost
/// pressures to 3.0e-3 m/s (4.5e-5 m/s with semi-implicit Euler).
pub fn half_kick_and_drift<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    clock: Res<SimClock>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let half_dt_over_rho0 = 0.5 * clock.dt_s / params.rest_density_kg_m3;
    let (kernel, periodic) = (params.kernel, params.periodic);
    let a = &*arrays;
    let kicked: Vec<V> = (0..a.len())
        .into_par_iter()
        .map(|i| {
            if !a.kind[i].is_fluid() {
                return a.velocity_star[i];
            }
            let grad = isph_pressure_gradient(
                a,
                &kernel,
                &periodic,
                list.of(i),
                i,
                params.rest_density_kg_m3 / (0.5 * clock.dt_s),
            );
            a.velocity_star[i] - grad * half_dt_over_rho0
        })
        .collect();
    let a = &mut *arrays;
    a.velocity_star = kicked;
    let dt = clock.dt_s;
    let (vel, kind) = (&a.velocity_star, &a.kind);
    a.position.par_iter_mut().enumerate().for_each(|(i, x)| {
        if kind[i].is_fluid() {
            *x = periodic.wrap(*x + vel[i] * dt);
        }
    });
    timers.add(Stage::Predictor, start);
}

/// Re-bin and re-sort the particles after the drift, so that the neighbour search that
/// follows (the same systems as at the start of the step) sees x^{n+1}. The order is the
/// gather's: Morton code of the cell, then the entity.
pub fn resort_after_drift<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    mut grid_index: ResMut<GridIndex>,
    mut carried: ResMut<CarriedPressure>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let grid = grid_index.grid.clone();
    let a = &mut *arrays;
    let mut keys: Vec<(u64, u64, u32, u32)> = a
        .position
        .par_iter()
        .zip(a.entity.par_iter())
        .enumerate()
        .map(|(i, (x, e))| {
            let c = grid.cell_of(*x);
            (grid.morton(c), e.to_bits(), i as u32, grid.linear(c) as u32)
        })
        .collect();
    keys.par_sort_unstable();
    let order: Vec<usize> = keys.iter().map(|k| k.2 as usize).collect();
    fn permute<T: Copy + Send + Sync>(v: &mut Vec<T>, order: &[usize]) {
        let permuted: Vec<T> = order.par_iter().map(|&i| v[i]).collect();
        *v = permuted;
    }
    permute(&mut a.entity, &order);
    permute(&mut a.kind, &order);
    permute(&mut a.position, &order);
    permute(&mut a.velocity, &order);
    permute(&mut a.velocity_star, &order);
    permute(&mut a.acceleration, &order);
    permute(&mut a.pressure, &order);
    permute(&mut a.density, &order);
    permute(&mut a.volume, &order);
    permute(&mut a.normal, &order);
    permute(&mut a.free_surface, &order);
    a.cell.clear();
    a.cell.extend(keys.iter().map(|k| k.3));
    index_cell_ranges(&mut grid_index.cell_range, &a.cell);
    carried.0.clear();
    carried.0.extend_from_slice(&a.pressure);
    timers.add(Stage::NeighbourSearch, start);
}
