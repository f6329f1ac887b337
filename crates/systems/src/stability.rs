//! Stability monitor: a run whose largest fluid speed exceeds 10 times the scene's reference
//! speed (`Case::reference_speed_m_s`: max(sqrt(2 g H), largest initial speed)) has gone
//! unstable: no physical flow of the scene gets there. The step is stopped as a fault in the
//! same step, at the end of the corrector and before the scatter, so no output holds its
//! state (the non-finite checks of every stage catch the rest). Peers on the dam break
//! reported speeds above 200 m/s when they blew up, about 100x the scene's speeds.

use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;

/// The speed above which a run counts as unstable, in m/s.
#[derive(Resource, Clone, Copy, Debug)]
pub struct SpeedLimit {
    pub limit_m_s: f64,
    pub reference_m_s: f64,
}

impl SpeedLimit {
    pub fn from_case(case: &Case) -> SpeedLimit {
        // A scene with neither gravity nor an initial flow has no speed scale: 1 m/s.
        let reference = match case.reference_speed_m_s() {
            r if r > 0.0 => r,
            _ => 1.0,
        };
        SpeedLimit {
            limit_m_s: 10.0 * reference,
            reference_m_s: reference,
        }
    }
}

pub fn check_speed<V: Vector>(
    arrays: Res<ParticleArrays<V>>,
    limit: Res<SpeedLimit>,
    clock: Res<SimClock>,
    mut fault: ResMut<RunFault>,
) {
    let fastest = (0..arrays.len())
        .into_par_iter()
        .filter(|&i| arrays.kind[i].is_fluid())
        .map(|i| (arrays.velocity[i].norm_squared(), i))
        .reduce(|| (0.0, usize::MAX), |a, b| if b.0 > a.0 { b } else { a });
    let speed = fastest.0.sqrt();
    if speed > limit.limit_m_s && fault.0.is_none() {
        let i = fastest.1;
        fault.0 = Some(Fault {
            step: clock.step + 1,
            stage: "stability",
            message: format!(
                "unstable: fluid speed {speed:.3e} m/s at particle {:?} (position {:?} m) exceeds 10x the scene's reference speed {:.3} m/s",
                arrays.entity[i], arrays.position[i], limit.reference_m_s
            ),
        });
    }
}
