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
pub fn taylor_green_error(
    arrays: Res<ParticleArrays<DVec2>>,
    reference: Res<TaylorGreenReference>,
    clock: Res<SimClock>,
    mut fields: ResMut<ParticleFields>,
) {
    let t = clock.time_s;
    let (mut err2, mut ref2, mut umax) = (0.0, 0.0, 0.0f64);
    for i in (0..arrays.len()).filter(|&i| arrays.kind[i].is_fluid()) {
        let exact = reference.velocity(arrays.position[i], t);
        err2 += (arrays.velocity[i] - exact).length_squared();
        ref2 += exact.length_squared();
        umax = umax.max(arrays.velocity[i].length());
    }
    fields.set_scalar("taylor_green_l2_error", (err2 / ref2).sqrt());
    fields.set_scalar(
        "taylor_green_umax_over_exact",
        umax / (reference.speed_m_s * reference.decay(t)),
    );
}
