//! Predictor of the projection method (Chorin 1968; Cummins & Rudman 1999, eq. 10):
//! u* = u^n + dt a, with a the non-pressure acceleration.

use crate::fault::{first_non_finite_vector, report};
use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

pub fn predict_velocity<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    clock: Res<SimClock>,
    mut fault: ResMut<RunFault>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let dt = clock.dt_s;
    let a = &mut *arrays;
    let (vel, acc, kind) = (&a.velocity, &a.acceleration, &a.kind);
    a.velocity_star
        .par_iter_mut()
        .enumerate()
        .for_each(|(i, us)| {
            *us = if kind[i].is_fluid() {
                vel[i] + acc[i] * dt
            } else {
                vel[i]
            };
        });
    if let Some(i) = first_non_finite_vector(&a.velocity_star) {
        report(
            &mut fault,
            &clock,
            "predictor",
            a,
            i,
            "intermediate velocity u*",
        );
    }
    timers.add(Stage::Predictor, start);
}
