//! Stage 1, neighbour search: gather the particle components into packed arrays sorted along
//! the Morton curve of their cell, update the cell entities, and build the neighbour list.

use bevy_ecs::prelude::*;
use gpu::Backend;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

type ParticleQuery<'w, 's, V> = Query<
    'w,
    's,
    (
        Entity,
        &'static ParticleKind,
        &'static Position<V>,
        &'static Velocity<V>,
        &'static Pressure,
        &'static Density,
        &'static Volume,
        Option<&'static WallNormal<V>>,
    ),
>;

/// ECS -> packed arrays, renumbered along the Z-order curve of the cells (research item B of
/// the source report: space-filling-curve renumbering for memory locality).
pub fn gather_particles<V: Vector>(
    particles: ParticleQuery<V>,
    mut grid_index: ResMut<GridIndex>,
    mut arrays: ResMut<ParticleArrays<V>>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let grid = grid_index.grid.clone();
    let n = particles.iter().len();
    // (morton code, entity bits, query order) is unique, so the order is the same on any
    // number of threads.
    let mut records = Vec::with_capacity(n);
    let mut keys: Vec<(u64, u64, u32)> = Vec::with_capacity(n);
    for (k, (entity, kind, pos, vel, p, rho, vol, normal)) in particles.iter().enumerate() {
        let c = grid.cell_of(pos.0);
        keys.push((grid.morton(c), entity.to_bits(), k as u32));
        records.push((
            entity,
            *kind,
            pos.0,
            vel.0,
            p.0,
            vol.0,
            normal.map_or(V::zero(), |n| n.0),
            grid.linear(c) as u32,
            rho.0,
        ));
    }
    keys.par_sort_unstable();
    let a = &mut *arrays;
    // Each array is a gather in Morton order, filled on all threads (in place, so last
    // step's allocation is reused).
    macro_rules! fill {
        ($field:ident, $idx:tt) => {
            a.$field.clear();
            a.$field
                .par_extend(keys.par_iter().map(|k| records[k.2 as usize].$idx));
        };
    }
    fill!(entity, 0);
    fill!(kind, 1);
    fill!(position, 2);
    fill!(velocity, 3);
    fill!(pressure, 4);
    fill!(volume, 5);
    fill!(normal, 6);
    fill!(cell, 7);
    // The density is state under WCSPH (continuity equation); ISPH recomputes it every step.
    fill!(density, 8);
    a.velocity_star.clear();
    a.velocity_star.extend_from_slice(&a.velocity);
    a.acceleration.clear();
    a.acceleration.resize(n, V::zero());
    a.free_surface.resize(n, false);
    index_cell_ranges(&mut grid_index.cell_range, &a.cell);
    let elapsed = start.elapsed().as_secs_f64();
    timers.seconds[Stage::NeighbourSearch as usize] += elapsed;
    timers.ecs_sync_s += elapsed;
}

/// Cell ranges of particles sorted by cell: the particles of a cell are one contiguous run.
pub fn index_cell_ranges(ranges: &mut [(u32, u32)], cell_of_particle: &[u32]) {
    let n = cell_of_particle.len();
    ranges.iter_mut().for_each(|r| *r = (0, 0));
    let mut i = 0usize;
    while i < n {
        let c = cell_of_particle[i];
        let mut j = i + 1;
        while j < n && cell_of_particle[j] == c {
            j += 1;
        }
        ranges[c as usize] = (i as u32, j as u32);
        i = j;
    }
}

/// Update the cell entities: which particles each holds and its occupancy class.
pub fn update_cells<V: Vector>(
    mut cells: Query<(&CellCoord, &mut CellParticles, &mut CellClass)>,
    grid_index: Res<GridIndex>,
    arrays: Res<ParticleArrays<V>>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    for (coord, mut held, mut class) in cells.iter_mut() {
        let (first, end) = grid_index.cell_range[grid_index.grid.linear(coord.0)];
        let new_held = CellParticles {
            first,
            count: end - first,
        };
        let kinds = &arrays.kind[first as usize..end as usize];
        let new_class = if kinds.iter().any(|k| k.is_fluid()) {
            CellClass::Fluid
        } else if !kinds.is_empty() {
            CellClass::Wall
        } else {
            CellClass::Empty
        };
        // Write only on change so change detection stays meaningful.
        if *held != new_held {
            *held = new_held;
        }
        if *class != new_class {
            *class = new_class;
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    timers.seconds[Stage::NeighbourSearch as usize] += elapsed;
    timers.ecs_sync_s += elapsed;
}

/// Neighbour list of the fluid particles (all kinds of neighbour), through the backend.
pub fn build_neighbour_list<V: Vector>(
    arrays: Res<ParticleArrays<V>>,
    grid_index: Res<GridIndex>,
    params: Res<SimParams<V>>,
    backend: Res<Backend>,
    mut list: ResMut<NeighbourList>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let wants: Vec<bool> = arrays.kind.iter().map(|k| k.is_fluid()).collect();
    let query = gpu::NeighbourQuery {
        positions: V::flatten(&arrays.position),
        dim: V::DIM,
        cell_of: &arrays.cell,
        wants: &wants,
        grid: &grid_index.grid,
        cell_range: &grid_index.cell_range,
        radius_m: params.kernel.support_m,
    };
    backend.neighbour_list_into(&query, &mut list);
    timers.add(Stage::NeighbourSearch, start);
}
