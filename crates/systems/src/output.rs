//! Stage 7, output: advance the clock, sample the probes, and scatter the packed arrays back to
//! the particle components (the ECS state between steps).

use crate::neighbour_search::{ArraySlots, ScatterTick};
use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::sync::atomic::{AtomicU32, Ordering::Relaxed};
use std::time::Instant;

pub fn advance_clock(mut clock: ResMut<SimClock>, mut timers: ResMut<StageTimers>) {
    let start = Instant::now();
    clock.time_s += clock.dt_s;
    clock.step += 1;
    timers.add(Stage::Output, start);
}

pub fn record_diagnostics<V: Vector>(
    arrays: Res<ParticleArrays<V>>,
    params: Res<SimParams<V>>,
    mut diag: ResMut<StepDiagnostics>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let m = params.particle_mass_kg();
    let (u2_max, ke) = arrays
        .velocity
        .par_iter()
        .zip(arrays.kind.par_iter())
        .filter(|(_, k)| k.is_fluid())
        .map(|(u, _)| (u.norm_squared(), 0.5 * m * u.norm_squared()))
        .reduce(|| (0.0, 0.0), |x, y| (x.0.max(y.0), x.1 + y.1));
    diag.max_speed_m_s = u2_max.sqrt();
    // rayon's reduction order depends on the thread count; KE is reported, never fed back.
    diag.kinetic_energy_j = ke;
    timers.add(Stage::Output, start);
}

/// Evaluate one probe on the current particle state.
pub fn evaluate_probe<V: Vector>(
    probe: &Probe,
    arrays: &ParticleArrays<V>,
    grid_index: &GridIndex,
    params: &SimParams<V>,
) -> f64 {
    let dx = params.spacing_m;
    let fluid = || (0..arrays.len()).filter(|&i| arrays.kind[i].is_fluid());
    match probe {
        Probe::Front { .. } => fluid()
            .filter(|&i| arrays.position[i].axis(1) < 2.0 * dx)
            .map(|i| arrays.position[i].axis(0) + 0.5 * dx)
            .fold(0.0, f64::max),
        Probe::WaterHeight { x_m, .. } => fluid()
            .filter(|&i| (arrays.position[i].axis(0) - x_m).abs() < dx)
            .map(|i| arrays.position[i].axis(1) + 0.5 * dx)
            .fold(0.0, f64::max),
        Probe::Pressure { at_m, on_wall, .. } => {
            let x = V::from_slice(at_m);
            let grid = &grid_index.grid;
            let kernel = params.kernel;
            let rho0 = params.rest_density_kg_m3;
            let g = params.gravity_m_s2;
            let (mut num, mut den) = (0.0, 0.0);
            grid.for_each_neighbour_cell(grid.cell_of(x), |cell| {
                let (first, end) = grid_index.cell_range[cell];
                for j in first as usize..end as usize {
                    if !arrays.kind[j].is_fluid() {
                        continue;
                    }
                    let w = arrays.volume[j]
                        * kernel.w(params.separation(x, arrays.position[j]).norm());
                    let mut p = arrays.pressure[j];
                    if *on_wall {
                        // Adami et al. 2012, eq. 27: hydrostatic part between fluid and wall point.
                        p += rho0 * g.dot(params.separation(x, arrays.position[j]));
                    }
                    num += w * p;
                    den += w;
                }
            });
            if den > 0.0 {
                num / den
            } else {
                0.0
            }
        }
        Probe::Velocity { at_m, axis, .. } => {
            let x = V::from_slice(at_m);
            let grid = &grid_index.grid;
            let (mut num, mut den) = (0.0, 0.0);
            grid.for_each_neighbour_cell(grid.cell_of(x), |cell| {
                let (first, end) = grid_index.cell_range[cell];
                for j in first as usize..end as usize {
                    if arrays.kind[j].is_fluid() {
                        let r = params.separation(x, arrays.position[j]).norm();
                        let w = arrays.volume[j] * params.kernel.w(r);
                        num += w * arrays.velocity[j].axis(*axis);
                        den += w;
                    }
                }
            });
            if den > 0.0 {
                num / den
            } else {
                f64::NAN
            }
        }
    }
}

pub fn sample_probes<V: Vector>(
    arrays: Res<ParticleArrays<V>>,
    grid_index: Res<GridIndex>,
    params: Res<SimParams<V>>,
    clock: Res<SimClock>,
    mut log: ResMut<ProbeLog>,
    mut timers: ResMut<StageTimers>,
) {
    if params.probes.is_empty() || clock.time_s + 1e-12 < log.next_sample_s {
        return;
    }
    let start = Instant::now();
    let mut row = Vec::with_capacity(params.probes.len() + 1);
    row.push(clock.time_s);
    for probe in &params.probes {
        row.push(evaluate_probe(probe, &arrays, &grid_index, &params));
    }
    log.rows.push(row);
    let interval = params.probe_interval_s;
    while log.next_sample_s <= clock.time_s + 1e-12 {
        if interval <= 0.0 {
            log.next_sample_s = clock.time_s + 1e-12;
            break;
        }
        log.next_sample_s += interval;
    }
    timers.add(Stage::Output, start);
}

type ScatterQuery<'w, 's, V> = Query<
    'w,
    's,
    (
        Entity,
        &'static mut Position<V>,
        &'static mut Velocity<V>,
        &'static mut Pressure,
        &'static mut Density,
        &'static mut FreeSurface,
    ),
>;

/// Packed arrays -> ECS components of the fluid particles (boundary particles do not move).
///
/// Table by table (bevy's contiguous access) and on all threads: each entity finds its
/// place in the arrays through `slot` (the arrays' index by entity index, rebuilt each
/// step and kept), where a lookup of each entity's table row was one thread's work
/// (about 90 ms per step at 1 M particles).
///
/// Its change tick is recorded ([`ScatterTick`]): what it marked changed holds the arrays'
/// values, so the next gather reads nothing back from components only it wrote.
pub fn scatter_particles<V: Vector>(
    arrays: Res<ParticleArrays<V>>,
    mut particles: ScatterQuery<V>,
    ticks: bevy_ecs::system::SystemChangeTick,
    mut scatter_tick: ResMut<ScatterTick>,
    mut slots: ResMut<ArraySlots>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let a = &*arrays;
    let slots_needed = a
        .entity
        .par_iter()
        .map(|e| e.index_u32() as usize + 1)
        .max()
        .unwrap_or(0);
    // Every particle's place (the next gather's map for the particles written since), the
    // walls' included.
    let slot = &mut slots.0;
    if slot.len() < slots_needed {
        slot.resize_with(slots_needed, || AtomicU32::new(u32::MAX));
    }
    slot.par_iter().for_each(|s| s.store(u32::MAX, Relaxed));
    a.entity
        .par_iter()
        .enumerate()
        .for_each(|(i, e)| slot[e.index_u32() as usize].store(i as u32, Relaxed));
    let slots = &*slots;
    // The arrays' particle of each table row, if it is one of the fluid's.
    let index_of = |e: &Entity| -> Option<usize> {
        slots
            .place_of(*e, &a.entity)
            .filter(|&i| a.kind[i].is_fluid())
    };
    // Whether every row the scatter marks holds the arrays' values (no table mixes fluid
    // with other particles, whose rows it marks without writing them).
    let mut marks_only_its_own = true;
    let tables = particles
        .contiguous_iter_mut()
        .expect("the particle components are table components (dense queries)");
    for (entity, mut x, mut u, mut p, mut rho, mut fs) in tables {
        // The fluid rows written, counted in the same pass.
        let fluid_rows: usize = x
            .bypass_change_detection()
            .par_iter_mut()
            .zip(u.bypass_change_detection().par_iter_mut())
            .zip(p.bypass_change_detection().par_iter_mut())
            .zip(rho.bypass_change_detection().par_iter_mut())
            .zip(fs.bypass_change_detection().par_iter_mut())
            .zip(entity.par_iter())
            .map(|(((((x, u), p), rho), fs), e)| {
                let Some(i) = index_of(e) else { return 0 };
                x.0 = a.position[i];
                u.0 = a.velocity[i];
                p.0 = a.pressure[i];
                rho.0 = a.density[i];
                fs.0 = a.free_surface[i];
                1
            })
            .sum();
        // bevy marks contiguous writes a table at a time: a table holding a fluid particle
        // is marked changed as a whole (walls that share it included).
        if fluid_rows > 0 {
            marks_only_its_own &= fluid_rows == entity.len();
            x.mark_all_as_changed();
            u.mark_all_as_changed();
            p.mark_all_as_changed();
            rho.mark_all_as_changed();
            fs.mark_all_as_changed();
        }
    }
    // A table that mixes fluid with walls has its walls' rows marked too: a write to one of
    // them since the gather would be hidden, so the next gather copies the components.
    scatter_tick.0 = marks_only_its_own.then(|| ticks.this_run());
    let elapsed = start.elapsed().as_secs_f64();
    timers.seconds[Stage::Output as usize] += elapsed;
    timers.ecs_sync_s += elapsed;
}
