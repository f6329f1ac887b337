//! Errors against closed-form solutions, computed every step by output systems and logged as
//! scalars (`ParticleFields::set_scalar`): they appear in the recording's time series, in
//! `summary.json` (`scalars`, the values after the last step) and in the studies.

use bevy_ecs::prelude::*;
use sim_core::prelude::*;

/// The Taylor-Green vortex of the case: u = U e^{bt} (-cos kx sin ky, sin kx cos ky),
/// k = 2 pi / L, b = -2 nu k^2 (= -8 pi^2 / Re for L = 1, U = 1).
#[derive(Resource, Clone, Copy, Debug)]
pub struct TaylorGreenReference {
    pub speed_m_s: f64,
    pub wavelength_m: f64,
    /// The physical viscosity (the artificial part is numerical and not in the closed form).
    pub kinematic_viscosity_m2_s: f64,
}

impl TaylorGreenReference {
    pub fn from_case(case: &Case) -> Option<Self> {
        match case.initial_velocity {
            Some(InitialVelocity::TaylorGreen {
                speed_m_s,
                wavelength_m,
            }) if case.dimension == 2 => Some(Self {
                speed_m_s,
                wavelength_m,
                kinematic_viscosity_m2_s: case.fluid.kinematic_viscosity_m2_s,
            }),
            _ => None,
        }
    }
    /// exp(b t): the decay of the velocity amplitude.
    pub fn decay(&self, t_s: f64) -> f64 {
        let k = 2.0 * std::f64::consts::PI / self.wavelength_m;
        (-2.0 * self.kinematic_viscosity_m2_s * k * k * t_s).exp()
    }
    pub fn velocity(&self, x: DVec2, t_s: f64) -> DVec2 {
        let k = 2.0 * std::f64::consts::PI / self.wavelength_m;
        let a = self.speed_m_s * self.decay(t_s);
        let (sx, cx) = (k * x.x).sin_cos();
        let (sy, cy) = (k * x.y).sin_cos();
        DVec2::new(-a * cx * sy, a * sx * cy)
    }
}

/// Relative L2 velocity error of the fluid particles against the Taylor-Green vortex,
/// sqrt(sum |u_i - u(x_i, t)|^2 / sum |u(x_i, t)|^2), and the largest speed over the
/// amplitude U e^{bt} (1 when the decay is exact).
///
/// The error is also split in two orthogonal parts, so that a study can tell a wrong decay
/// rate from particle noise: the amplitude of the vortex mode fitted by least squares,
/// A = sum u_i . u(x_i, t) / sum |u(x_i, t)|^2, gives `taylor_green_amplitude_error` = A - 1
/// (negative: the vortex decayed too fast), and what the mode does not explain,
/// sqrt(sum |u_i - A u(x_i, t)|^2 / sum |u(x_i, t)|^2), is `taylor_green_l2_residual`.
/// The two add in squares to the L2 error.
pub fn taylor_green_error(
    arrays: Res<ParticleArrays<DVec2>>,
    reference: Res<TaylorGreenReference>,
    clock: Res<SimClock>,
    mut fields: ResMut<ParticleFields>,
) {
    let t = clock.time_s;
    let (mut err2, mut ref2, mut projection, mut umax) = (0.0, 0.0, 0.0, 0.0f64);
    for i in (0..arrays.len()).filter(|&i| arrays.kind[i].is_fluid()) {
        let exact = reference.velocity(arrays.position[i], t);
        err2 += (arrays.velocity[i] - exact).length_squared();
        ref2 += exact.length_squared();
        projection += arrays.velocity[i].dot(exact);
        umax = umax.max(arrays.velocity[i].length());
    }
    let amplitude = projection / ref2;
    // |u - A e|^2 = |u - e|^2 - (A - 1)^2 |e|^2 summed, as u - A e is orthogonal to e.
    let residual2 = (err2 / ref2 - (amplitude - 1.0).powi(2)).max(0.0);
    fields.set_scalar("taylor_green_l2_error", (err2 / ref2).sqrt());
    fields.set_scalar("taylor_green_amplitude_error", amplitude - 1.0);
    fields.set_scalar("taylor_green_l2_residual", residual2.sqrt());
    fields.set_scalar(
        "taylor_green_umax_over_exact",
        umax / (reference.speed_m_s * reference.decay(t)),
    );
}
