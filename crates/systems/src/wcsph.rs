//! Weakly compressible SPH (WCSPH): the second scheme, composed from the same systems as ISPH.
//! It replaces the PPE assembly and the pressure solve by two systems:
//!
//! ```text
//! NeighbourSearch -> Forces -> Predictor -> [equation_of_state] -> Corrector -> [continuity] -> ...
//! ```
//!
//! - `equation_of_state` (in `SimSet::PpeAssembly`): p_i = B ((rho_i / rho0)^gamma - 1),
//!   B = rho0 c0^2 / gamma, the Tait equation (Monaghan 1994, J. Comput. Phys. 110, eq. 3.4).
//! - The shared corrector then gives u^{n+1} = u* - dt grad p / rho0 and x^{n+1}.
//! - `continuity` (in `SimSet::Corrector`, right after it): the density moves with the new
//!   velocity and positions (symplectic Euler, so the acoustic oscillation of the pair
//!   (u, rho) is neutrally stable below the acoustic limit rather than growing as under forward
//!   Euler):
//!   d rho_i / dt = rho_i sum_j V_j (u_i - u_j) . grad_i W_ij + delta h c0 sum_j V_j psi_ij . grad_i W_ij,
//!   the delta-SPH density diffusion of Molteni & Colagrossi (2009, Comput. Phys. Commun. 180,
//!   eq. 8) with psi_ij = 2 (rho_j - rho_i - rho^H_ji) (r_j - r_i) / |r_ij|^2, where the
//!   hydrostatic difference rho^H_ji = rho0 g . (r_j - r_i) / c0^2 is removed (Fourtakas et
//!   al. 2019, Comput. Fluids 190, eq. 13) so that still water stays still.
//!
//! The time step adds the acoustic limit dt <= acoustic_cfl dx / (c0 + u_max) (see `time_step`).

use crate::fault::{first_non_finite, report};
use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

/// The Tait equation of state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaitEos {
    pub rest_density_kg_m3: f64,
    /// B = rho0 c0^2 / gamma in Pa.
    pub stiffness_pa: f64,
    pub gamma: f64,
}

impl TaitEos {
    /// The case's equation of state under WCSPH, `None` under ISPH.
    pub fn from_params<V: Vector>(params: &SimParams<V>) -> Option<TaitEos> {
        match params.scheme {
            Scheme::Wcsph { gamma, .. } => {
                let rho0 = params.rest_density_kg_m3;
                let c0 = params.sound_speed_m_s;
                Some(TaitEos {
                    rest_density_kg_m3: rho0,
                    stiffness_pa: rho0 * c0 * c0 / gamma,
                    gamma,
                })
            }
            Scheme::Isph => None,
        }
    }
    #[inline]
    pub fn pressure_pa(&self, density_kg_m3: f64) -> f64 {
        self.stiffness_pa * ((density_kg_m3 / self.rest_density_kg_m3).powf(self.gamma) - 1.0)
    }
    /// The inverse: the density of a pressure (for initial pressure fields).
    pub fn density_kg_m3(&self, pressure_pa: f64) -> f64 {
        let ratio = (1.0 + pressure_pa / self.stiffness_pa).max(1e-6);
        self.rest_density_kg_m3 * ratio.powf(1.0 / self.gamma)
    }
}

/// Pressure of every fluid particle from its density.
pub fn equation_of_state<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    params: Res<SimParams<V>>,
    clock: Res<SimClock>,
    mut fault: ResMut<RunFault>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let Some(eos) = TaitEos::from_params(&params) else {
        return;
    };
    let a = &mut *arrays;
    let (density, kind) = (&a.density, &a.kind);
    a.pressure.par_iter_mut().enumerate().for_each(|(i, p)| {
        if kind[i].is_fluid() {
            *p = eos.pressure_pa(density[i]);
        }
    });
    if let Some(i) = first_non_finite(&a.pressure) {
        report(&mut fault, &clock, "equation_of_state", a, i, "pressure");
    }
    timers.add(Stage::PpeAssembly, start);
}

/// Density update by the continuity equation with delta-SPH diffusion (module docs).
pub fn continuity<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    clock: Res<SimClock>,
    mut fault: ResMut<RunFault>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let Scheme::Wcsph {
        density_diffusion, ..
    } = params.scheme
    else {
        return;
    };
    let dt = clock.dt_s;
    let kernel = params.kernel;
    let c0 = params.sound_speed_m_s;
    let rho0 = params.rest_density_kg_m3;
    let h = 0.5 * kernel.support_m;
    let diffusion = density_diffusion * h * c0;
    let hydrostatic = params.gravity_m_s2 * (rho0 / (c0 * c0));
    let a = &*arrays;
    let new_density: Vec<f64> = (0..a.len())
        .into_par_iter()
        .map(|i| {
            let rho_i = a.density[i];
            if !a.kind[i].is_fluid() {
                return rho_i;
            }
            let (xi, ui) = (a.position[i], a.velocity[i]);
            let (mut div, mut diff) = (0.0, 0.0);
            for &j in list.of(i) {
                let j = j as usize;
                let rij = params.separation(xi, a.position[j]);
                let r2 = rij.norm_squared();
                let grad_w = rij * kernel.dw_dr_over_r(r2.sqrt());
                let vj = a.volume[j];
                div += vj * (ui - a.velocity[j]).dot(grad_w);
                if a.kind[j].is_fluid() && r2 > 0.0 {
                    // psi_ij . grad_i W_ij with r_j - r_i = -r_ij.
                    let jump = a.density[j] - rho_i - hydrostatic.dot(-rij);
                    diff += vj * 2.0 * jump * (-rij).dot(grad_w) / r2;
                }
            }
            rho_i + dt * (rho_i * div + diffusion * diff)
        })
        .collect();
    let a = &mut *arrays;
    a.density = new_density;
    if let Some(i) = first_non_finite(&a.density) {
        report(&mut fault, &clock, "continuity", a, i, "density");
    }
    timers.add(Stage::Corrector, start);
}
