//! Uniform gravity on fluid particles.

use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

pub fn apply_gravity<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    params: Res<SimParams<V>>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let g = params.gravity_m_s2;
    let a = &mut *arrays;
    a.acceleration
        .par_iter_mut()
        .zip(a.kind.par_iter())
        .for_each(|(acc, kind)| {
            if kind.is_fluid() {
                *acc += g;
            }
        });
    timers.add(Stage::Forces, start);
}
