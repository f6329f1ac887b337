//! Stopping a run that goes non-finite: the first bad particle, its stage and step.

use rayon::prelude::*;
use sim_core::prelude::*;

pub fn first_non_finite_vector<V: Vector>(values: &[V]) -> Option<usize> {
    first_where(values, |v| !v.is_finite())
}

pub fn first_non_finite(values: &[f64]) -> Option<usize> {
    first_where(values, |v| !v.is_finite())
}

/// Values per task of [`first_where`].
pub const SCAN_CHUNK: usize = 8192;

/// The first index whose value is `bad`, on all threads: a serial scan per chunk of
/// [`SCAN_CHUNK`] values, the chunks in parallel. Rayon's `position_first` over the values
/// themselves split the scan into tasks of single values: 3.3-3.5 ms for 376 k vectors on
/// two threads, against 0.31-0.35 ms for one thread's serial scan and 0.20-0.22 ms in
/// chunks (`cargo run --release -p systems --example scan_probe`), and the corrector's two
/// checks were 12 ms of its 33 ms of host work per step at 240 k fluid particles
/// (BENCHMARKS.md, "The non-finite checks in chunks").
pub fn first_where<T: Sync>(values: &[T], bad: impl Fn(&T) -> bool + Sync) -> Option<usize> {
    values
        .par_chunks(SCAN_CHUNK)
        .enumerate()
        .find_map_first(|(k, chunk)| chunk.iter().position(&bad).map(|i| k * SCAN_CHUNK + i))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_non_finite_value_is_found_in_any_chunk() {
        let n = 5 * SCAN_CHUNK + 17;
        let mut v = vec![DVec3::new(1.0, -2.0, 3.0); n];
        let mut p = vec![0.5f64; n];
        assert_eq!(first_non_finite_vector(&v), None);
        assert_eq!(first_non_finite(&p), None);
        // Bad values at the ends and on both sides of the chunks' borders; the first of
        // several is the one reported, as a serial scan finds it.
        let places = [
            vec![0],
            vec![n - 1],
            vec![SCAN_CHUNK - 1, 3 * SCAN_CHUNK],
            vec![4 * SCAN_CHUNK + 5, SCAN_CHUNK, 2 * SCAN_CHUNK + 1],
        ];
        for bad in &places {
            v.fill(DVec3::new(1.0, -2.0, 3.0));
            p.fill(0.5);
            for (k, &i) in bad.iter().enumerate() {
                v[i].y = if k % 2 == 0 { f64::NAN } else { f64::INFINITY };
                p[i] = if k % 2 == 0 {
                    f64::NEG_INFINITY
                } else {
                    f64::NAN
                };
            }
            let serial = v.iter().position(|x| !x.is_finite());
            assert_eq!(serial, bad.iter().min().copied());
            assert_eq!(first_non_finite_vector(&v), serial, "bad at {bad:?}");
            assert_eq!(first_non_finite(&p), serial, "bad at {bad:?}");
        }
        assert_eq!(first_non_finite(&[]), None);
    }
}
