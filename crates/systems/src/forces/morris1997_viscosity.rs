//! Laminar viscosity of Morris, Fox & Zhu (1997), J. Comput. Phys. 136, eq. 8:
//! a_i += sum_j m_j (mu_i + mu_j) / (rho_i rho_j) (r_ij . grad_i W_ij) / (r_ij^2 + eta^2) u_ij,
//! here with uniform nu and rest density: a_i += sum_j 2 nu V_j F_ij u_ij. Boundary particles
//! enter with their own (wall) velocity, which gives a no-slip wall. nu is the physical
//! viscosity plus the case's artificial viscosity (Monaghan 1992, in the Morris form with
//! nu_art = alpha h c / (2 (d + 2)); Monaghan 2005, sec. 4.5).
//! With `no_slip: Extrapolated` a tank-wall particle b enters with u_w - (d_b / d_a)(u_a - u_w)
//! (Morris et al. 1997), so u_ab = beta (u_a - u_w) with beta = min(1 + d_b / d_a, 2).
//! With `viscous_laplacian: Normalised` the sum is divided by the particle's second kernel
//! moment s_i = -(1/d) sum_j V_j F_ij r_ij^2; with `Corrected` it is the trace of the
//! least-squares Hessian of LSMPS (Tamai & Koshizuka 2014) (see `ViscousLaplacian`).

use bevy_ecs::prelude::*;
use gpu::Backend;
use rayon::prelude::*;
use sim_core::case::{GpuOptions, StagePlace};
use sim_core::prelude::*;
use std::time::Instant;

/// Distance of a point outside the tank interior to it (0 inside): the wall depth d_b of
/// the extrapolated no-slip.
#[inline]
pub fn depth_outside<V: Vector>(params: &SimParams<V>, x: V) -> f64 {
    let (size, periodic, closed_top) = (params.tank_size_m, params.periodic, params.closed_top);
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
}

/// The viscous acceleration of one fluid particle on the host, in f64, from the arrays it
/// reads.
pub struct ViscosityTerms<'a, V: Vector> {
    pos: &'a [V],
    vel: &'a [V],
    vol: &'a [f64],
    kind: &'a [ParticleKind],
    normal: &'a [V],
    list: &'a NeighbourList,
    params: &'a SimParams<V>,
}

impl<'a, V: Vector> ViscosityTerms<'a, V> {
    pub fn new(
        a: &'a ParticleArrays<V>,
        list: &'a NeighbourList,
        params: &'a SimParams<V>,
    ) -> Self {
        Self {
            pos: &a.position,
            vel: &a.velocity,
            vol: &a.volume,
            kind: &a.kind,
            normal: &a.normal,
            list,
            params,
        }
    }

    /// a_i of fluid particle i.
    #[inline]
    pub fn of(&self, i: usize) -> V {
        let (pos, vel, vol, kind, a_normal) =
            (self.pos, self.vel, self.vol, self.kind, self.normal);
        let params = self.params;
        let nu = params.kinematic_viscosity_m2_s;
        let kernel = params.kernel;
        let eta2 = 0.01 * params.spacing_m * params.spacing_m;
        let normalised = params.viscous_laplacian != ViscousLaplacian::Morris;
        let corrected = params.viscous_laplacian == ViscousLaplacian::Corrected;
        let h = 0.5 * kernel.support_m;
        let dim = V::DIM as f64;
        let extrapolate = params.no_slip == NoSlip::Extrapolated;
        let mut sum = V::zero();
        let mut moment = 0.0;
        let mut fit = corrected.then(|| QuadraticFit::new(V::DIM));
        for &j in self.list.of(i) {
            let j = j as usize;
            let r = params.separation(pos[i], pos[j]);
            let r2 = r.norm_squared();
            // r_ij . grad_i W_ij = r^2 (dW/dr / r)
            let f = kernel.dw_dr_over_r(r2.sqrt()) * r2 / (r2 + eta2);
            let mut uij = vel[i] - vel[j];
            if extrapolate && !kind[j].is_fluid() {
                let d_b = depth_outside(params, pos[j]);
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
            if let Some(fit) = fit.as_mut() {
                // r_j - r_i over h, and u_j - u_i (the mirrored wall velocity included).
                fit.add(-r * (1.0 / h), vol[j] * kernel.w(r2.sqrt()), -uij);
            }
        }
        if let Some(laplacian) = fit.and_then(|fit| fit.laplacian::<V>()) {
            return laplacian * (nu / (h * h));
        }
        if normalised {
            // The Laplacian of |x|^2 by the sum above is 2 d s_i; the continuum's is 2 d.
            sum = sum * (1.0 / (moment / dim).max(0.5));
        }
        sum
    }
}

/// The viscous acceleration of every particle on the host (zero for boundary particles).
pub fn host_viscous_accelerations<V: Vector>(
    a: &ParticleArrays<V>,
    list: &NeighbourList,
    params: &SimParams<V>,
) -> Vec<V> {
    let terms = ViscosityTerms::new(a, list, params);
    (0..a.len())
        .into_par_iter()
        .map(|i| {
            if a.kind[i].is_fluid() {
                terms.of(i)
            } else {
                V::zero()
            }
        })
        .collect()
}

/// The viscous acceleration of every particle from the backend where it computes it (the
/// GPU backend, kernel `viscosity`; not the `Corrected` Laplacian), flattened, into
/// `out.acceleration`; `None` leaves it to the host. The walls' depths outside the tank are
/// taken here, in f64, into `out.wall_depth_m`. `out` is the caller's, kept between steps.
pub fn backend_viscous_accelerations<V: Vector>(
    backend: &Backend,
    a: &ParticleArrays<V>,
    list: &NeighbourList,
    params: &SimParams<V>,
    origin_m: [f64; 3],
    out: &mut DeviceViscosity,
) -> Option<Result<(), gpu::GpuError>> {
    if params.viscous_laplacian == ViscousLaplacian::Corrected {
        return None;
    }
    let extrapolated = params.no_slip == NoSlip::Extrapolated;
    let depth = &mut out.wall_depth_m;
    if extrapolated {
        depth.resize(a.len(), 0.0);
        depth.par_iter_mut().enumerate().for_each(|(i, d)| {
            *d = if a.kind[i].is_fluid() {
                0.0
            } else {
                depth_outside(params, a.position[i])
            };
        });
    }
    let q = gpu::ViscosityQuery {
        particles: crate::device_stages::pair_particles(a, list, params, origin_m),
        eta2_m2: 0.01 * params.spacing_m * params.spacing_m,
        nu_m2_s: params.kinematic_viscosity_m2_s,
        normalised: params.viscous_laplacian == ViscousLaplacian::Normalised,
        wall_depth_m: extrapolated.then_some(depth.as_slice()),
    };
    backend.viscous_acceleration_into(&q, &mut out.acceleration)
}

/// What [`backend_viscous_accelerations`] fills: the walls' depths it sends and the
/// accelerations it reads back, kept by the caller between steps.
#[derive(Default)]
pub struct DeviceViscosity {
    /// Each fluid particle's viscous acceleration, m/s^2, packed (words 0..DIM of each
    /// fluid particle's, in the particles' order).
    pub acceleration: gpu::FluidResults,
    /// Each boundary particle's depth outside the tank (0 for fluid), m; empty unless the
    /// no-slip is extrapolated.
    pub wall_depth_m: Vec<f64>,
}

#[allow(clippy::too_many_arguments)]
pub fn apply_viscosity<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    backend: Res<Backend>,
    gpu_options: Res<GpuOptions>,
    grid: Res<GridIndex>,
    clock: Res<SimClock>,
    mut fault: ResMut<RunFault>,
    mut timers: ResMut<StageTimers>,
    mut device: Local<DeviceViscosity>,
) {
    let start = Instant::now();
    let a = &mut *arrays;
    let from_device = if gpu_options.viscosity == StagePlace::Device {
        let origin_m = grid.grid.origin_m;
        backend_viscous_accelerations(&backend, a, &list, &params, origin_m, &mut device)
    } else {
        None
    };
    // The device's accelerations are read packed, in place: the fluid particles' alone.
    let from_device = from_device.map(|ran| {
        ran.and_then(|()| {
            let acc = &mut a.acceleration;
            device
                .acceleration
                .for_each_fluid(&a.kind, 0..V::DIM, acc, |_, acc, v| {
                    *acc += V::from_f32_slice(v);
                })
        })
    });
    match from_device {
        Some(Ok(())) => {}
        Some(Err(e)) => {
            crate::fault::report_device(&mut fault, &clock, "forces", "viscosity", &e);
        }
        None => {
            // The accelerations are taken out while the terms borrow the other arrays.
            let mut acceleration = std::mem::take(&mut a.acceleration);
            let terms = ViscosityTerms::new(a, &list, &params);
            acceleration
                .par_iter_mut()
                .enumerate()
                .for_each(|(i, acc)| {
                    if a.kind[i].is_fluid() {
                        *acc += terms.of(i);
                    }
                });
            a.acceleration = acceleration;
        }
    }
    timers.add(Stage::Forces, start);
}

/// Kernel-weighted least-squares fit of the quadratic Taylor polynomial
///   u_j - u_i = s . g + sum_{a <= b} c_ab s_a s_b H_ab,  s = (r_j - r_i) / h,
/// c_aa = 1/2, c_ab = 1 (a < b), for each velocity component: the normal equations of LSMPS
/// (Tamai & Koshizuka 2014), with d + d(d+1)/2 unknowns (5 in 2D, 9 in 3D). The
/// Laplacian is the trace of H, in units of 1/h^2.
struct QuadraticFit {
    dim: usize,
    n: usize,
    /// Normal matrix sum_j w_j p_j p_j^T (row-major, n x n, n <= 9).
    a: [f64; 81],
    /// Right-hand sides sum_j w_j p_j (u_j - u_i)_c, one column per component c.
    b: [[f64; 9]; 3],
}

impl QuadraticFit {
    fn new(dim: usize) -> Self {
        Self {
            dim,
            n: dim + dim * (dim + 1) / 2,
            a: [0.0; 81],
            b: [[0.0; 9]; 3],
        }
    }

    /// The basis p(s): s_a, then c_ab s_a s_b for a <= b in row order of the upper triangle.
    fn basis<V: Vector>(&self, s: V, p: &mut [f64; 9]) {
        let d = self.dim;
        for (a, pa) in p.iter_mut().enumerate().take(d) {
            *pa = s.axis(a);
        }
        let mut k = d;
        for a in 0..d {
            for b in a..d {
                p[k] = s.axis(a) * s.axis(b) * if a == b { 0.5 } else { 1.0 };
                k += 1;
            }
        }
    }

    fn add<V: Vector>(&mut self, s: V, weight: f64, du: V) {
        let mut p = [0.0; 9];
        self.basis(s, &mut p);
        let n = self.n;
        for r in 0..n {
            let wp = weight * p[r];
            for c in 0..n {
                self.a[r * 9 + c] += wp * p[c];
            }
            for comp in 0..self.dim {
                self.b[comp][r] += wp * du.axis(comp);
            }
        }
    }

    /// sum_a H_aa per component (the Laplacian times h^2), or None where the fit is singular.
    fn laplacian<V: Vector>(mut self) -> Option<V> {
        let n = self.n;
        let scale = (0..n).map(|r| self.a[r * 9 + r]).fold(0.0, f64::max);
        if !(scale > 0.0) {
            return None;
        }
        // Gaussian elimination with partial pivoting on [A | B].
        for col in 0..n {
            let pivot = (col..n)
                .max_by(|&x, &y| {
                    self.a[x * 9 + col]
                        .abs()
                        .total_cmp(&self.a[y * 9 + col].abs())
                })
                .expect("non-empty");
            if !(self.a[pivot * 9 + col].abs() > 1e-8 * scale) {
                return None;
            }
            if pivot != col {
                for c in 0..n {
                    self.a.swap(pivot * 9 + c, col * 9 + c);
                }
                for comp in 0..self.dim {
                    self.b[comp].swap(pivot, col);
                }
            }
            let inv = 1.0 / self.a[col * 9 + col];
            for r in col + 1..n {
                let f = self.a[r * 9 + col] * inv;
                if f == 0.0 {
                    continue;
                }
                for c in col..n {
                    self.a[r * 9 + c] -= f * self.a[col * 9 + c];
                }
                for comp in 0..self.dim {
                    self.b[comp][r] -= f * self.b[comp][col];
                }
            }
        }
        let mut out = [0.0; 3];
        for comp in 0..self.dim {
            let mut x = [0.0; 9];
            for r in (0..n).rev() {
                let mut v = self.b[comp][r];
                for c in r + 1..n {
                    v -= self.a[r * 9 + c] * x[c];
                }
                x[r] = v / self.a[r * 9 + r];
            }
            // H_aa sit at d, then after each row of the upper triangle.
            let mut k = self.dim;
            for a in 0..self.dim {
                out[comp] += x[k];
                k += self.dim - a;
            }
        }
        Some(V::from_slice(&out[..self.dim]))
    }
}
