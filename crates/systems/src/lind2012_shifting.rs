//! Particle shifting (Lind, Xu, Stansby & Rogers 2012, J. Comput. Phys. 231, eqs. 13-16):
//! dr_i = -D grad C_i with grad C_i = sum_j V_j grad_i W_ij, and the velocity-scaled
//! coefficient D = A h |u_i| dt of Skillen et al. (2013, eq. 21). Near the free surface
//! (kernel sum below 0.98 of the lattice's) only the part tangential to the surface is kept,
//! the normal being grad C's direction, so the surface is not smeared outwards. The part of
//! -D grad C tangential to grad C is zero: without the tensile term, particles near the
//! surface are not shifted at all. The shift is capped at a fraction of the spacing.
//! With `tensile_correction: R` > 0 each neighbour's share of the shift's gradient carries
//! Lind et al.'s tensile weight 1 + R (W_ij / W(dx))^4 (eqs. 21-24), which pushes close
//! pairs apart; near the surface that part alone shifts a particle, along the surface. With
//! the term the shift is also kept out of the walls: within one spacing of a boundary
//! particle, no part of it points against the wall's normal.

use crate::corrector::min_renormalisation_det;
use bevy_ecs::prelude::*;
use gpu::Backend;
use rayon::prelude::*;
use sim_core::case::{GpuOptions, StagePlace};
use sim_core::prelude::*;
use std::time::Instant;

/// The shifting's settings for one step: the case's `Shifting::Lind` and the step's dt.
pub struct ShiftSettings {
    pub coefficient: f64,
    pub h_m: f64,
    pub dt_s: f64,
    pub max_shift_m: f64,
    pub tensile_correction: f64,
    pub correct_velocity: bool,
    /// Density below which a particle is treated as near-surface (tangential shift only).
    pub near_surface_kg_m3: f64,
    /// The largest fluid speed (`speed: Largest`) or 0 (`Particle`).
    pub largest_speed_m_s: f64,
}

impl ShiftSettings {
    /// `None` when the case has no shifting.
    pub fn of<V: Vector>(a: &ParticleArrays<V>, params: &SimParams<V>, dt_s: f64) -> Option<Self> {
        let Some(Shifting::Lind {
            coefficient,
            max_fraction_of_spacing,
            correct_velocity,
            speed,
            tensile_correction,
        }) = params.shifting.clone()
        else {
            return None;
        };
        // Particles below this density ratio are treated as near-surface (tangential shift
        // only). A fluid that fills a closed domain has no surface: every particle shifts
        // fully (a stretched lattice near a stagnation point thins the kernel sum below this
        // ratio too).
        let near_surface_kg_m3 = if params.fills_closed_domain {
            f64::NEG_INFINITY
        } else {
            0.98 * params.lattice_density_kg_m3
        };
        let largest_speed_m_s = match speed {
            ShiftSpeed::Particle => 0.0,
            ShiftSpeed::Largest => (0..a.len())
                .into_par_iter()
                .filter(|&i| a.kind[i].is_fluid())
                .map(|i| a.velocity[i].norm())
                .reduce(|| 0.0, f64::max),
        };
        Some(Self {
            coefficient,
            h_m: 0.5 * params.kernel.support_m,
            dt_s,
            max_shift_m: max_fraction_of_spacing * params.spacing_m,
            tensile_correction,
            correct_velocity,
            near_surface_kg_m3,
            largest_speed_m_s,
        })
    }

    /// D_i = A h max(|u_i|, u_max) dt (Skillen et al. 2013, eq. 21).
    #[inline]
    pub fn coefficient_of<V: Vector>(&self, a: &ParticleArrays<V>, i: usize) -> f64 {
        self.coefficient * self.h_m * a.velocity[i].norm().max(self.largest_speed_m_s) * self.dt_s
    }

    #[inline]
    pub fn near_surface<V: Vector>(&self, a: &ParticleArrays<V>, i: usize) -> bool {
        a.free_surface[i] || a.density[i] < self.near_surface_kg_m3
    }
}

/// Each particle's shift and, with the velocity correction, its corrected velocity, on the
/// host in f64 (zero shift for boundary particles).
pub fn host_shifts<V: Vector>(
    a: &ParticleArrays<V>,
    list: &NeighbourList,
    params: &SimParams<V>,
    st: &ShiftSettings,
) -> (Vec<V>, Option<Vec<V>>) {
    let kernel = params.kernel;
    let max_shift = st.max_shift_m;
    let tensile_correction = st.tensile_correction;
    // Lind et al. 2012, eqs. 21-24: grad C_i = sum_j V_j (1 + R (W_ij / W(dx))^4) grad_i W_ij.
    let w_at_spacing = kernel.w(params.spacing_m);
    let tensile_weight = |r_m: f64| {
        if tensile_correction > 0.0 {
            1.0 + tensile_correction * (kernel.w(r_m) / w_at_spacing).powi(4)
        } else {
            1.0
        }
    };
    let shifts: Vec<V> = (0..a.len())
        .into_par_iter()
        .map(|i| {
            if !a.kind[i].is_fluid() {
                return V::zero();
            }
            // grad C, whose direction is the surface normal, and the shift's gradient, which
            // carries the tensile weight. Near the surface the tangential part of -D grad C
            // is zero by construction, so there only the tensile part shifts a particle,
            // along the surface.
            let mut grad_c = V::zero();
            let mut grad_shift = V::zero();
            for &j in list.of(i) {
                let j = j as usize;
                let rij = params.separation(a.position[i], a.position[j]);
                let r = rij.norm();
                let g = rij * (a.volume[j] * kernel.dw_dr_over_r(r));
                grad_c += g;
                grad_shift += g * tensile_weight(r);
            }
            let d = st.coefficient_of(a, i);
            let mut dr = grad_shift * (-d);
            if st.near_surface(a, i) {
                let g = grad_c.norm();
                if g > 0.0 {
                    dr = dr.tangential_to(grad_c * (1.0 / g));
                }
            }
            // The wall is impermeable to the shift too: with the tensile term, within one
            // spacing of a boundary particle the part of the shift against its normal is
            // dropped. Near the surface the tangent above can point into the wall at the
            // contact line, and the tensile part then drives a particle against the wall's
            // face, where its pressure row is nearly singular (the a/100 gated dam break and
            // the a/200 one blew up so). The plain shifting is left as published: it pushes
            // into a wall rarely, but applied there this changes the default case's run
            // (1,168 steps at a/50 instead of 1,152), and every figure recorded with it.
            if tensile_correction > 0.0 {
                for &j in list.of(i) {
                    let j = j as usize;
                    if a.kind[j].is_fluid() {
                        continue;
                    }
                    let r = params.separation(a.position[i], a.position[j]).norm();
                    let into_wall = dr.dot(a.normal[j]);
                    if r < params.spacing_m && into_wall < 0.0 {
                        dr -= a.normal[j] * into_wall;
                    }
                }
            }
            let len = dr.norm();
            if len > max_shift {
                dr = dr * (max_shift / len);
            }
            dr
        })
        .collect();
    let corrected = st.correct_velocity.then(|| {
        // u_i += (dr_i . grad) u_i, with grad u_i the renormalised difference form of the
        // corrector (Bonet & Lok 1999): column c solves M g_c = sum_j V_j (u_j - u_i)_c
        // grad_i W_ij, M = sum_j V_j grad_i W_ij (x) (r_j - r_i). The plain sum's error on
        // the disordered particles that shifting acts on is of the order of the disorder.
        let min_det = min_renormalisation_det(V::DIM);
        (0..a.len())
            .into_par_iter()
            .map(|i| {
                let dr = shifts[i];
                if !a.kind[i].is_fluid() || dr == V::zero() {
                    return a.velocity[i];
                }
                let mut m = [0.0f64; 9];
                let mut columns = [V::zero(); 3];
                for &j in list.of(i) {
                    let j = j as usize;
                    let rij = params.separation(a.position[i], a.position[j]);
                    let grad_w = rij * (a.volume[j] * kernel.dw_dr_over_r(rij.norm()));
                    grad_w.add_outer(-rij, 1.0, &mut m);
                    let du = a.velocity[j] - a.velocity[i];
                    for (c, column) in columns.iter_mut().enumerate().take(V::DIM) {
                        *column += grad_w * du.axis(c);
                    }
                }
                let mut du = [0.0f64; 3];
                for c in 0..V::DIM {
                    let g = solve_small(&m, columns[c], min_det).unwrap_or(columns[c]);
                    du[c] = dr.dot(g);
                }
                a.velocity[i] + V::from_slice(&du[..V::DIM])
            })
            .collect()
    });
    (shifts, corrected)
}

/// What [`backend_shifts`] fills: each particle's coefficient and surface flag it sends,
/// and the shifts and velocity corrections it reads back, kept by the caller between steps.
#[derive(Default)]
pub struct DeviceShifts {
    /// Each fluid particle's shift (m, words 0..DIM) and velocity correction (m/s, words
    /// `gpu::shift_correction_words`, where the settings correct the velocity), packed in
    /// the particles' order.
    pub shifts: gpu::FluidResults,
    pub coefficient_m2: Vec<f64>,
    pub near_surface: Vec<bool>,
}

/// The shifts and velocity corrections from the backend where it computes them (the GPU
/// backend, kernel `shifting`), packed for the fluid particles, into `out.shifts`; `None`
/// leaves them to the host.
pub fn backend_shifts<V: Vector>(
    backend: &Backend,
    a: &ParticleArrays<V>,
    list: &NeighbourList,
    params: &SimParams<V>,
    st: &ShiftSettings,
    origin_m: [f64; 3],
    out: &mut DeviceShifts,
) -> Option<Result<(), gpu::GpuError>> {
    let n = a.len();
    out.coefficient_m2.resize(n, 0.0);
    out.near_surface.resize(n, false);
    out.coefficient_m2
        .par_iter_mut()
        .zip(out.near_surface.par_iter_mut())
        .enumerate()
        .for_each(|(i, (c, near))| {
            (*c, *near) = if a.kind[i].is_fluid() {
                (st.coefficient_of(a, i), st.near_surface(a, i))
            } else {
                (0.0, false)
            };
        });
    let q = gpu::ShiftQuery {
        particles: crate::device_stages::pair_particles(a, list, params, origin_m),
        coefficient_m2: &out.coefficient_m2,
        near_surface: &out.near_surface,
        spacing_m: params.spacing_m,
        max_shift_m: st.max_shift_m,
        tensile_correction: st.tensile_correction,
        correct_velocity: st.correct_velocity,
        min_det: min_renormalisation_det(V::DIM),
    };
    backend.shift_into(&q, &mut out.shifts)
}

#[allow(clippy::too_many_arguments)]
pub fn shift_particles<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    clock: Res<SimClock>,
    backend: Res<Backend>,
    gpu_options: Res<GpuOptions>,
    grid: Res<GridIndex>,
    mut fault: ResMut<RunFault>,
    mut timers: ResMut<StageTimers>,
    mut device: Local<DeviceShifts>,
) {
    // Timed from here: the settings take the fluid's largest speed with `speed: Largest`.
    let start = Instant::now();
    let Some(st) = ShiftSettings::of(&arrays, &params, clock.dt_s) else {
        return;
    };
    let from_device = if gpu_options.shifting == StagePlace::Device {
        let origin_m = grid.grid.origin_m;
        backend_shifts(
            &backend,
            &arrays,
            &list,
            &params,
            &st,
            origin_m,
            &mut device,
        )
    } else {
        None
    };
    let a = &mut *arrays;
    // The f64 positions and velocities take the device's f32 shifts and corrections, read
    // packed, in place: the fluid particles' alone.
    let from_device = from_device.map(|ran| {
        ran.and_then(|()| {
            let (packed, kind) = (&device.shifts, &a.kind);
            if st.correct_velocity {
                let du = gpu::shift_correction_words(V::DIM);
                packed.for_each_fluid(kind, du, &mut a.velocity, |_, u, du| {
                    *u += V::from_f32_slice(du);
                })?;
            }
            packed.for_each_fluid(kind, 0..V::DIM, &mut a.position, |_, x, dr| {
                *x += V::from_f32_slice(dr);
            })
        })
    });
    match from_device {
        Some(Ok(())) => {}
        Some(Err(e)) => {
            crate::fault::report_device(&mut fault, &clock, "shifting", "shifting", &e);
        }
        None => {
            let (shifts, corrected) = host_shifts(a, &list, &params, &st);
            if let Some(v) = corrected {
                a.velocity = v;
            }
            a.position
                .par_iter_mut()
                .zip(shifts.par_iter())
                .for_each(|(x, dr)| *x += *dr);
        }
    }
    timers.add(Stage::Corrector, start);
}
