//! Adaptive time step: dt = min(cfl dx / u_ref, viscous dx^2 / nu, force sqrt(dx / a_max),
//! dt_max), the usual limits of incompressible SPH (Cummins & Rudman 1999, sec. 4; Shao & Lo
//! 2003). There is no acoustic limit: the pressure comes from the Poisson equation. The CFL
//! speed is u_ref = max(u_max, sqrt(|g| H)), H the initial fluid height: the free surface is
//! advanced explicitly, and long gravity waves of speed sqrt(g H) must not cross more than a
//! fraction of a spacing per step, even in water at rest (measured: still water 0.4 m deep
//! at dx = 5 mm goes unstable with dt = 2 ms, a wave CFL of 0.8, and stays at rest at 0.5 ms).

use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

pub fn choose_time_step<V: Vector>(
    arrays: Res<ParticleArrays<V>>,
    params: Res<SimParams<V>>,
    mut clock: ResMut<SimClock>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let dx = params.spacing_m;
    let (u2_max, a2_max) = arrays
        .velocity
        .par_iter()
        .zip(arrays.acceleration.par_iter())
        .zip(arrays.kind.par_iter())
        .filter(|(_, k)| k.is_fluid())
        .map(|((u, a), _)| (u.norm_squared(), a.norm_squared()))
        .reduce(|| (0.0, 0.0), |x, y| (x.0.max(y.0), x.1.max(y.1)));
    let mut dt = params.dt_max_s;
    let mut limit = "max";
    let mut consider = |candidate: f64, name: &'static str| {
        if candidate.is_finite() && candidate < dt {
            dt = candidate;
            limit = name;
        }
    };
    let wave_speed = (params.gravity_m_s2.norm() * params.initial_fluid_height_m).sqrt();
    let u_ref = u2_max.sqrt().max(wave_speed);
    if u_ref > 0.0 {
        consider(params.cfl * dx / u_ref, "cfl");
    }
    if params.kinematic_viscosity_m2_s > 0.0 {
        consider(
            params.viscous_coefficient * dx * dx / params.kinematic_viscosity_m2_s,
            "viscous",
        );
    }
    if params.sound_speed_m_s > 0.0 {
        // WCSPH only: sound must not cross more than a fraction of a spacing per step
        // (Monaghan 1992, Annu. Rev. Astron. Astrophys. 30, sec. 10.3).
        if let Scheme::Wcsph { acoustic_cfl, .. } = params.scheme {
            consider(
                acoustic_cfl * dx / (params.sound_speed_m_s + u2_max.sqrt()),
                "acoustic",
            );
        }
    }
    if a2_max > 0.0 {
        consider(
            params.force_coefficient * (dx / a2_max.sqrt()).sqrt(),
            "force",
        );
    }
    // Land exactly on the end time rather than overshooting it, in equal steps: with
    // remaining = n dt' and n = ceil(remaining / dt), dt' lies in [dt / 2, dt] (and dt' = dt
    // when the end falls on a step). Cutting the last step to whatever is left could make it
    // arbitrarily short, and the relaxation source (rho - rho0) / dt^2 of the PPE then gives a
    // pressure of order 1/dt^2 and a velocity kick of order 1/dt (measured: a 4.8e-5 s last
    // step after 2.9e-4 s steps gave -48 kPa in a 0.29 m column). The relaxation also takes
    // its time scale from the rule's dt (`dt_rule_s`, see ppe_assembly).
    clock.dt_rule_s = dt;
    let remaining = params.end_time_s - clock.time_s;
    if remaining > 0.0 && remaining < 2.0 * dt * 1.000001 {
        let steps = (remaining / dt * (1.0 - 1e-9)).ceil().max(1.0);
        dt = remaining / steps;
        if steps == 1.0 {
            dt = remaining;
        }
    }
    clock.dt_s = dt;
    clock.dt_limit = limit;
    timers.add(Stage::Predictor, start);
}
