//! Corrector of the projection method (Cummins & Rudman 1999, eq. 11):
//! u^{n+1} = u* - dt / rho0 grad p, x^{n+1} = x^n + dt u^{n+1}.
//! Under `time.integrator: KickDriftKick` it is the second half kick, u^{n+1} = u^{n+1/2} -
//! dt / (2 rho0) grad p at the drifted positions, with no position update (see
//! `kick_drift_kick`); it then sets the carried pressure.
//! The gradient is the difference form sum_j V_j (p_j - p_i) grad_i W_ij with the kernel-gradient
//! renormalisation of Bonet & Lok (1999, eq. 36), so it is exact for linear pressure fields also
//! where the support is truncated (free surface). Boundary neighbours carry ghost pressures: the
//! wall-normal part from the Neumann condition of the PPE (see `ppe_assembly`), the tangential
//! part from a first, fluid-only estimate of the gradient, so that a side wall sees the vertical
//! pressure variation of the water next to it.

use crate::fault::{first_non_finite_vector, report};
use crate::kick_drift_kick::CarriedPressure;
use crate::ppe_assembly::{kick_fraction, wall_ghost_jump};
use bevy_ecs::prelude::*;
use gpu::Backend;
use rayon::prelude::*;
use sim_core::case::{GpuOptions, StagePlace};
use sim_core::grid::Periodic;
use sim_core::prelude::*;
use std::time::Instant;

/// Smallest determinant of the renormalisation matrix that is inverted; below it (a splash
/// particle with few neighbours) the plain sum is used.
pub fn min_renormalisation_det(dim: usize) -> f64 {
    if dim == 2 {
        0.1
    } else {
        0.03
    }
}

/// Renormalised difference-form gradient of particle i; `jump(j, r_ij)` gives p_j - p_i and
/// `use_j(j)` selects the neighbours.
#[inline]
pub(crate) fn renormalised_gradient<V: Vector>(
    a: &ParticleArrays<V>,
    kernel: &WendlandC2,
    periodic: &Periodic,
    neighbours: &[u32],
    i: usize,
    use_j: impl Fn(usize) -> bool,
    jump: impl Fn(usize, V) -> f64,
) -> V {
    let mut grad = V::zero();
    let mut m = [0.0f64; 9];
    for &j in neighbours {
        let j = j as usize;
        if !use_j(j) {
            continue;
        }
        let rij = periodic.separation(a.position[i], a.position[j]);
        let grad_w = rij * (a.volume[j] * kernel.dw_dr_over_r(rij.norm()));
        // M = sum_j V_j grad_i W_ij (x) (r_j - r_i); M grad p = sum_j V_j (p_j - p_i) grad_i W_ij.
        grad_w.add_outer(-rij, 1.0, &mut m);
        grad += grad_w * jump(j, rij);
    }
    solve_small(&m, grad, min_renormalisation_det(V::DIM)).unwrap_or(grad)
}

/// The ISPH pressure gradient of fluid particle i from `a.pressure`: the renormalised
/// difference form, with the walls' ghost pressures where it has wall neighbours (the
/// wall-normal jump of the Neumann condition for the kick of `rho0_over_dt`, from
/// `a.velocity_star`; the tangential part from a fluid-only estimate).
pub(crate) fn isph_pressure_gradient<V: Vector>(
    a: &ParticleArrays<V>,
    kernel: &WendlandC2,
    periodic: &Periodic,
    nbrs: &[u32],
    i: usize,
    rho0_over_dt: f64,
) -> V {
    let (pi, usi) = (a.pressure[i], a.velocity_star[i]);
    let fluid_jump = |j: usize, _r: V| a.pressure[j] - pi;
    let near_wall = nbrs.iter().any(|&j| !a.kind[j as usize].is_fluid());
    if !near_wall {
        return renormalised_gradient(a, kernel, periodic, nbrs, i, |_| true, fluid_jump);
    }
    let fluid_only = renormalised_gradient(
        a,
        kernel,
        periodic,
        nbrs,
        i,
        |j| a.kind[j].is_fluid(),
        fluid_jump,
    );
    renormalised_gradient(
        a,
        kernel,
        periodic,
        nbrs,
        i,
        |_| true,
        |j, rij| {
            if a.kind[j].is_fluid() {
                return a.pressure[j] - pi;
            }
            let (n, d) = (a.normal[j], -rij);
            let tangential = fluid_only.dot(d.tangential_to(n));
            wall_ghost_jump(rho0_over_dt, usi, a.velocity[j], n, d) + tangential
        },
    )
}

/// The pressure gradient of every fluid particle on the host, in f64 (zero for boundary
/// particles): the renormalised ISPH form with the walls' ghost pressures, or WCSPH's
/// symmetric form.
pub fn host_pressure_gradients<V: Vector>(
    a: &ParticleArrays<V>,
    list: &NeighbourList,
    params: &SimParams<V>,
    rho0_over_dt: f64,
) -> Vec<V> {
    let kernel = params.kernel;
    let periodic = params.periodic;
    // WCSPH pairs the continuity equation's difference-form divergence with the symmetric
    // pressure gradient sum_j V_j (p_i + p_j) grad_i W_ij, its negative adjoint, so that the
    // explicit acoustic exchange conserves energy (Monaghan 1992, eq. 3.3; Price 2012, J.
    // Comput. Phys. 231, sec. 3.2.1). The renormalised difference form of ISPH is not
    // adjoint to that divergence and lets acoustic modes grow (measured: still water blew
    // up within 0.1 s).
    let symmetric = matches!(params.scheme, Scheme::Wcsph { .. });
    (0..a.len())
        .into_par_iter()
        .map(|i| {
            if !a.kind[i].is_fluid() {
                return V::zero();
            }
            if !symmetric {
                return isph_pressure_gradient(a, &kernel, &periodic, list.of(i), i, rho0_over_dt);
            }
            let (pi, usi) = (a.pressure[i], a.velocity_star[i]);
            let nbrs = list.of(i);
            let near_wall = nbrs.iter().any(|&j| !a.kind[j as usize].is_fluid());
            let fluid_jump = |j: usize, _r: V| a.pressure[j] - pi;
            let fluid_only = if near_wall {
                renormalised_gradient(
                    a,
                    &kernel,
                    &periodic,
                    nbrs,
                    i,
                    |j| a.kind[j].is_fluid(),
                    fluid_jump,
                )
            } else {
                V::zero()
            };
            let mut sum = V::zero();
            for &j in nbrs {
                let j = j as usize;
                let rij = periodic.separation(a.position[i], a.position[j]);
                let pj = if a.kind[j].is_fluid() {
                    a.pressure[j]
                } else {
                    // The wall sees the same ghost pressure as under ISPH: the fluid
                    // pressure extended by the normal gradient that stops the normal
                    // velocity relative to the wall (its non-pressure acceleration, the
                    // hydrostatic part, included). Measured on still water: the wall
                    // pressure of Adami et al. (2012, eq. 27) without the velocity term
                    // let the floor currents grow faster (0.078 against 0.053 m/s at 0.3 s).
                    let (n, d) = (a.normal[j], -rij);
                    let tangential = fluid_only.dot(d.tangential_to(n));
                    pi + wall_ghost_jump(rho0_over_dt, usi, a.velocity[j], n, d) + tangential
                };
                sum += rij * (a.volume[j] * (pi + pj) * kernel.dw_dr_over_r(rij.norm()));
            }
            sum
        })
        .collect()
}

/// What the backend's gradient reads (see [`backend_pressure_gradients`]).
pub fn gradient_query<'a, V: Vector>(
    a: &'a ParticleArrays<V>,
    list: &'a NeighbourList,
    params: &SimParams<V>,
    origin_m: [f64; 3],
    rho0_over_dt: f64,
) -> gpu::GradientQuery<'a> {
    gpu::GradientQuery {
        particles: crate::device_stages::pair_particles(a, list, params, origin_m),
        pressure_pa: &a.pressure,
        velocity_star_m_s: V::flatten(&a.velocity_star),
        rho0_over_dt,
        min_det: min_renormalisation_det(V::DIM),
    }
}

/// The ISPH pressure gradient of every fluid particle from the backend where it computes it
/// (the GPU backend: kernel `pressure_gradient`, in f32 from split positions and
/// pressures), packed, words 0..DIM of each fluid particle's, into `out` (the caller's,
/// kept between steps); `None` leaves it to the host.
pub fn backend_pressure_gradients<V: Vector>(
    backend: &Backend,
    a: &ParticleArrays<V>,
    list: &NeighbourList,
    params: &SimParams<V>,
    origin_m: [f64; 3],
    rho0_over_dt: f64,
    out: &mut gpu::FluidResults,
) -> Option<Result<(), gpu::GpuError>> {
    backend.pressure_gradient_into(
        &gradient_query(a, list, params, origin_m, rho0_over_dt),
        out,
    )
}

/// rho0 / dt of the corrector's kick: dt halved under KickDriftKick. The walls' ghost
/// pressures are those of that kick.
pub fn kick_rho0_over_dt<V: Vector>(params: &SimParams<V>, dt_s: f64) -> f64 {
    params.rest_density_kg_m3 / (kick_fraction(params) * dt_s)
}

#[allow(clippy::too_many_arguments)]
pub fn correct_velocity_and_position<V: Vector>(
    carried: Res<CarriedPressure>,
    mut arrays: ResMut<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    clock: Res<SimClock>,
    backend: Res<Backend>,
    gpu_options: Res<GpuOptions>,
    grid: Res<GridIndex>,
    mut fault: ResMut<RunFault>,
    mut timers: ResMut<StageTimers>,
    mut device_gradient: Local<gpu::FluidResults>,
) {
    let start = Instant::now();
    let dt = clock.dt_s;
    let rho0 = params.rest_density_kg_m3;
    // The fraction of the pressure kick this corrector applies (1, or 1/2 for KickDriftKick).
    let kick = kick_fraction(&params);
    let split = kick < 1.0;
    let rho0_over_dt = kick_rho0_over_dt(&params, dt);
    let a = &mut *arrays;
    // The GPU backend computes the ISPH gradient on the device (`gpu.corrector`); WCSPH's
    // symmetric form stays on the host.
    let isph = !matches!(params.scheme, Scheme::Wcsph { .. });
    let from_device = if isph && gpu_options.corrector == StagePlace::Device {
        backend_pressure_gradients(
            &backend,
            a,
            &list,
            &params,
            grid.grid.origin_m,
            rho0_over_dt,
            &mut device_gradient,
        )
    } else {
        None
    };
    // u^{n+1} = u* - dt / rho0 grad p, in f64 on either backend.
    let scale = kick * dt / rho0;
    let (vs, kind) = (&a.velocity_star, &a.kind);
    // The device's gradient is read packed, in place: the fluid particles' alone.
    let from_device = from_device.map(|ran| {
        ran.and_then(|()| {
            device_gradient.for_each_fluid(kind, 0..V::DIM, &mut a.velocity, |i, u, g| {
                *u = vs[i] - V::from_f32_slice(g) * scale;
            })
        })
    });
    match from_device {
        Some(Ok(())) => {}
        Some(Err(e)) => {
            crate::fault::report_device(&mut fault, &clock, "corrector", "pressure gradient", &e);
            timers.add(Stage::Corrector, start);
            return;
        }
        None => {
            let g = host_pressure_gradients(a, &list, &params, rho0_over_dt);
            let (vs, kind) = (&a.velocity_star, &a.kind);
            a.velocity.par_iter_mut().enumerate().for_each(|(i, u)| {
                if kind[i].is_fluid() {
                    *u = vs[i] - g[i] * scale;
                }
            });
        }
    }
    if split {
        // The carried pressure p_c = (p^{n+1} + p_c_previous) / 2. With the solve's pressure
        // itself, the alternating mode that the approximate projection leaves (its discrete
        // divergence of the gradient is not its Laplacian) flips sign and grows from step to
        // step (measured: Taylor-Green 100^2, CFL 0.1, no relaxation, blew up at step 150,
        // t = 0.15 s); the mean halves it every step, and lags the smooth pressure by half a step,
        // which changes the kick's energy balance at third order per step only. It is
        // also the pressure the outputs show. A free-surface particle carries its Dirichlet
        // p = 0, not half its old pressure (measured, with the free-surface check of the
        // case lifted: the a/50 dam break then completes, where it blew up at step 1,520).
        let surface = &a.free_surface;
        a.pressure
            .par_iter_mut()
            .zip(carried.0.par_iter())
            .enumerate()
            .for_each(|(i, (p, c))| *p = if surface[i] { 0.0 } else { 0.5 * (*p + c) });
    } else {
        let (vel, kind) = (&a.velocity, &a.kind);
        a.position.par_iter_mut().enumerate().for_each(|(i, x)| {
            if kind[i].is_fluid() {
                *x += vel[i] * dt;
            }
        });
    }
    if let Some(i) =
        first_non_finite_vector(&a.velocity).or_else(|| first_non_finite_vector(&a.position))
    {
        report(
            &mut fault,
            &clock,
            "corrector",
            a,
            i,
            "velocity or position",
        );
    }
    timers.add(Stage::Corrector, start);
}

/// Wall-penetration guard: a fluid particle whose centre ends a step beyond a tank face is put
/// back on the face and loses its outward velocity. On a periodic axis there is no face: the
/// particle is moved into [0, period) instead. It is a safety net, counted in
/// [`WallGuard`] and reported in the summary; the tests require it never to fire.
pub fn guard_walls<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    params: Res<SimParams<V>>,
    mut guard: ResMut<WallGuard>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let size = params.tank_size_m;
    let closed_top = params.closed_top;
    let periodic = params.periodic;
    let a = &mut *arrays;
    // On all threads: a serial pass over every particle cost 14 ms per step at 1 M.
    let events: u64 = a
        .position
        .par_iter_mut()
        .zip(a.velocity.par_iter_mut())
        .zip(a.kind.par_iter())
        .map(|((x, u), kind)| {
            if !kind.is_fluid() {
                return 0;
            }
            let mut hit = false;
            if periodic.any() {
                *x = periodic.wrap(*x);
            }
            for k in 0..V::DIM {
                if periodic.axes[k] {
                    continue;
                }
                let xk = x.axis(k);
                if xk < 0.0 {
                    x.set_axis(k, 0.0);
                    if u.axis(k) < 0.0 {
                        u.set_axis(k, 0.0);
                    }
                    hit = true;
                }
                let top_open = k == 1 && !closed_top;
                if !top_open && xk > size.axis(k) {
                    x.set_axis(k, size.axis(k));
                    if u.axis(k) > 0.0 {
                        u.set_axis(k, 0.0);
                    }
                    hit = true;
                }
            }
            hit as u64
        })
        .sum();
    guard.events += events;
    timers.add(Stage::Corrector, start);
}
