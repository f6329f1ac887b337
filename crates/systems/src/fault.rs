//! Stopping a run that goes non-finite: the first bad particle, its stage and step.

use rayon::prelude::*;
use sim_core::prelude::*;

pub fn first_non_finite_vector<V: Vector>(values: &[V]) -> Option<usize> {
    values.par_iter().position_first(|v| !v.is_finite())
}

pub fn first_non_finite(values: &[f64]) -> Option<usize> {
    values.par_iter().position_first(|v| !v.is_finite())
}

/// Record the first fault (later ones are ignored): every system is skipped from then on.
pub fn report<V: Vector>(
    fault: &mut RunFault,
    clock: &SimClock,
    stage: &'static str,
    arrays: &ParticleArrays<V>,
    i: usize,
    what: &str,
) {
    if fault.0.is_some() {
        return;
    }
    fault.0 = Some(Fault {
        step: clock.step + 1,
        stage,
        message: format!(
            "non-finite {what} at particle {:?} ({:?}, position {:?} m, velocity {:?} m/s)",
            arrays.entity[i], arrays.kind[i], arrays.position[i], arrays.velocity[i]
        ),
    });
}

/// Record a device stage's failure as the run's fault (the first one only): the run stops
/// with its last good output, and the message names the stage and the device's error.
pub fn report_device(
    fault: &mut RunFault,
    clock: &SimClock,
    stage: &'static str,
    what: &str,
    error: &dyn std::fmt::Display,
) {
    if fault.0.is_none() {
        fault.0 = Some(Fault {
            step: clock.step + 1,
            stage,
            message: format!("the device {what} failed: {error}"),
        });
    }
}

/// Run condition: no fault so far.
pub fn no_fault(fault: bevy_ecs::prelude::Res<RunFault>) -> bool {
    fault.0.is_none()
}
