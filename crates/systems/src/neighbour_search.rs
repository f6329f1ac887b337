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

/// One particle's sort key: the Morton code of its cell, its entity's bits and its index in
/// the query's order (the tables one after another), which sort it, then its cell's linear
/// index, carried in what would be the tuple's padding (never compared: the entity is unique).
type SortKey = (u64, u64, u32, u32);

/// The gather's per-step buffers, kept between steps: the sort keys (this step's in the ECS
/// tables' order, and last step's sorted ones) and the sorted order as query indices. Fresh
/// arrays of this size cost more than their copy here (the pages are faulted in one by one:
/// about 0.5 s per step at 1 M particles).
#[derive(Default)]
pub struct GatherScratch {
    keys: Vec<SortKey>,
    table_keys: Vec<SortKey>,
    order: Vec<u32>,
}

/// `dst[r] = component(t, row)` for every sorted particle r, on all threads, where particle r
/// is row `row` of table `t` (`starts[t]`: the query index of table t's first row). Each
/// component goes from the ECS tables into its sorted place in one pass; `dst` keeps its
/// memory from last step (only growth past last step's length is filled with `fill`).
fn gather<U: Send + Copy>(
    dst: &mut Vec<U>,
    fill: U,
    order: &[u32],
    starts: &[usize],
    component: impl Fn(usize, usize) -> U + Sync,
) {
    dst.resize(order.len(), fill);
    dst.par_iter_mut()
        .zip(order.par_iter())
        .for_each(|(d, &g)| {
            let g = g as usize;
            // A handful of tables (fluid, walls): a scan from the last is cheaper than a search,
            // and runs of one kind along the curve keep its branch predicted.
            let t = starts.iter().rposition(|&first| first <= g).unwrap_or(0);
            *d = component(t, g - starts[t]);
        });
}

/// ECS -> packed arrays, renumbered along the Z-order curve of the cells (research item B of
/// the source report: space-filling-curve renumbering for memory locality).
///
/// The sort keys are formed table by table (bevy's contiguous access: each table's
/// components as slices) and sorted; then each component is read from the tables straight
/// into its sorted place in last step's array, all on all threads. No step faults in fresh
/// pages, no component is copied twice and no spare arrays are kept (a copy in the tables'
/// order, then a permutation through spares, held 80 B more per fluid particle at 1 M).
/// The time is the same: the reads along the curve, scattered over the tables, bound it
/// (about 100 ms per step at 1 M fluid particles, 1.9 M in all, on 2 threads, either way).
pub fn gather_particles<V: Vector>(
    particles: ParticleQuery<V>,
    mut grid_index: ResMut<GridIndex>,
    mut arrays: ResMut<ParticleArrays<V>>,
    mut scratch: Local<GatherScratch>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let grid = grid_index.grid.clone();
    let a = &mut *arrays;
    let s = &mut *scratch;
    let tables: Vec<_> = particles
        .contiguous_iter()
        .expect("the particle components are table components (dense queries)")
        .collect();
    let mut starts = Vec::with_capacity(tables.len());
    let mut n = 0;
    for t in &tables {
        starts.push(n);
        n += t.0.len();
    }
    // Only growth past last step's length is filled here; every entry is written below.
    s.table_keys.resize(n, (0, 0, 0, 0));
    for (t, (entity, _, pos, ..)) in tables.iter().enumerate() {
        let first = starts[t];
        // (morton code, entity bits, query order) is unique, so the order is the same on
        // any number of threads.
        s.table_keys[first..first + entity.len()]
            .par_iter_mut()
            .enumerate()
            .for_each(|(k, key)| {
                let c = grid.cell_of(pos[k].0);
                *key = (
                    grid.morton(c),
                    entity[k].to_bits(),
                    (first + k) as u32,
                    grid.linear(c) as u32,
                );
            });
    }
    // The keys are put in last step's sorted order before they are sorted: particles move
    // little in a step, so that order is nearly this step's, and a merge sort of it takes
    // 9 ms where a sort from the tables' order took 60 (1 M particles, 2 threads). Any
    // permutation of the keys sorts to the same order, as they are unique.
    if s.keys.len() == n {
        let table_keys = &s.table_keys;
        s.keys
            .par_iter_mut()
            .for_each(|k| *k = table_keys[k.2 as usize]);
    } else {
        s.keys.clear();
        s.keys.extend_from_slice(&s.table_keys);
    }
    s.keys.par_sort();
    s.order.resize(n, 0);
    a.cell.resize(n, 0);
    s.order
        .par_iter_mut()
        .zip(a.cell.par_iter_mut())
        .zip(s.keys.par_iter())
        .for_each(|((g, cell), k)| {
            *g = k.2;
            *cell = k.3;
        });
    let (order, starts) = (&s.order, &starts[..]);
    gather(&mut a.entity, Entity::PLACEHOLDER, order, starts, |t, r| {
        tables[t].0[r]
    });
    gather(&mut a.kind, ParticleKind::Fluid, order, starts, |t, r| {
        tables[t].1[r]
    });
    gather(&mut a.position, V::zero(), order, starts, |t, r| {
        tables[t].2[r].0
    });
    gather(&mut a.velocity, V::zero(), order, starts, |t, r| {
        tables[t].3[r].0
    });
    gather(&mut a.pressure, 0.0, order, starts, |t, r| tables[t].4[r].0);
    // The density is state under WCSPH (continuity equation); ISPH recomputes it.
    gather(&mut a.density, 0.0, order, starts, |t, r| tables[t].5[r].0);
    gather(&mut a.volume, 0.0, order, starts, |t, r| tables[t].6[r].0);
    gather(&mut a.normal, V::zero(), order, starts, |t, r| {
        tables[t].7.map_or(V::zero(), |normal| normal[r].0)
    });
    a.velocity_star.clear();
    a.velocity_star.par_extend(a.velocity.par_iter().copied());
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
