//! Non-pressure forces, each one file and one registration line in `lib.rs`. They add to
//! `ParticleArrays::acceleration` of fluid particles, in registration order.

pub mod gravity;
pub mod morris1997_viscosity;

use bevy_ecs::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

/// Zero the accelerations before the force systems add to them.
pub fn reset_accelerations<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    arrays.acceleration.iter_mut().for_each(|a| *a = V::zero());
    timers.add(Stage::Forces, start);
}
