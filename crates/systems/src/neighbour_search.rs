//! Stage 1, neighbour search: gather the particle components into packed arrays sorted along
//! the Morton curve of their cell, update the cell entities, and build the neighbour list.

use bevy_ecs::prelude::*;
use gpu::Backend;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

/// The gathered components, with their change ticks (read to tell whether anything but the
/// scatter wrote them since the last gather).
type ParticleQuery<'w, 's, V> = Query<
    'w,
    's,
    (
        Entity,
        Ref<'static, ParticleKind>,
        Ref<'static, Position<V>>,
        Ref<'static, Velocity<V>>,
        Ref<'static, Pressure>,
        Ref<'static, Density>,
        Ref<'static, Volume>,
        Option<Ref<'static, WallNormal<V>>>,
    ),
>;

/// The change tick of the last scatter of the arrays to the components
/// ([`crate::output::scatter_particles`]): its writes hold the arrays' own values, so the
/// next gather need not read them back. `None` before the first scatter, and where the
/// scatter marked a table that also holds walls (their rows marked, not written).
#[derive(Resource, Default, Clone, Copy, Debug)]
pub struct ScatterTick(pub Option<bevy_ecs::change_detection::Tick>);

/// How many gathers copied the components and how many found them already in the arrays,
/// and how many particles those took from their components (written since the scatter:
/// walls a kinematic system moved, a user's writes).
#[derive(Resource, Default, Clone, Copy, Debug, PartialEq, Eq)]
pub struct GatherCounts {
    pub from_components: u64,
    pub from_arrays: u64,
    pub rows_patched: u64,
}

/// Each particle's place in the arrays by entity index, as the scatter left them
/// (`u32::MAX`: none): the scatter's map to the arrays, and the next gather's for the
/// particles whose components were written since.
#[derive(Resource, Default)]
pub struct ArraySlots(pub Vec<std::sync::atomic::AtomicU32>);

impl ArraySlots {
    /// The arrays' place of `e`, where the arrays hold it.
    pub fn place_of(&self, e: Entity, entities: &[Entity]) -> Option<usize> {
        let i = self
            .0
            .get(e.index_u32() as usize)?
            .load(std::sync::atomic::Ordering::Relaxed);
        (i != u32::MAX && entities.get(i as usize) == Some(&e)).then_some(i as usize)
    }
}

/// The gather's per-step buffers, kept between steps: the sort keys (this step's in the ECS
/// tables' order, and last step's sorted ones) and one spare array of each component type.
/// Fresh arrays of this size cost more than their copy here (the pages are faulted in one
/// by one: about 0.5 s per step at 1 M particles), and these are about a third of the size
/// of a copy of every component.
#[derive(Default)]
pub struct GatherScratch<V: Vector> {
    keys: Vec<(u32, u64, u32)>,
    table_keys: Vec<(u32, u64, u32)>,
    /// Each cell's rank along the Z-order curve ([`CellGrid::morton_ranks`]), formed with
    /// the first gather on a grid of these dimensions (the ranks depend on nothing else).
    morton_rank: Vec<u32>,
    morton_rank_dims: (usize, [usize; 3]),
    /// The sorted keys' places before (`keys[r].2`), 4 bytes where a key takes 16: each
    /// array's permutation reads these.
    order: Vec<u32>,
    entity: Vec<Entity>,
    kind: Vec<ParticleKind>,
    vector: Vec<V>,
    scalar: Vec<f64>,
    cell: Vec<u32>,
}

/// `field[r] = field[order[r]]` for every r, on all threads: the gather into the spare
/// array, which then takes the field's place (the field's buffer becomes the spare).
fn permute<T: Copy + Send + Sync>(field: &mut Vec<T>, spare: &mut Vec<T>, order: &[u32]) {
    spare.clear();
    spare.par_extend(order.par_iter().map(|&i| field[i as usize]));
    std::mem::swap(field, spare);
}

/// Copy `src` (one table's components) into `dst` on all threads.
fn copy_in<T: Send + Sync, U: Send>(dst: &mut [U], src: &[T], f: impl Fn(&T) -> U + Sync) {
    dst.par_iter_mut()
        .zip(src.par_iter())
        .for_each(|(d, s)| *d = f(s));
}

/// ECS -> packed arrays, renumbered along the Z-order curve of the cells (research item B of
/// the source report: space-filling-curve renumbering for memory locality).
///
/// Where no component was written since the last gather but by the scatter (which wrote the
/// arrays' own values back), no particle was spawned or despawned and no wall lost its
/// normal, the arrays already hold the components, in last step's curve order: only the
/// new keys are formed, and each array is permuted from that nearly sorted order, a nearly
/// sequential pass. Particles written since (walls a kinematic system moved, a user's
/// writes; at most an eighth of them) are first copied into their places ([`ArraySlots`]).
/// Otherwise (the first step, spawns, despawns, a removed normal, more writes, a table the
/// scatter marked that also holds walls) the components are copied table by table (bevy's
/// contiguous access: each table's components as slices) into last step's arrays, then
/// each array is permuted into Morton order. Both paths give the same arrays, on all
/// threads, and no step faults in fresh pages.
#[allow(clippy::too_many_arguments)]
pub fn gather_particles<V: Vector>(
    particles: ParticleQuery<V>,
    mut normals_removed: RemovedComponents<WallNormal<V>>,
    scatter: Res<ScatterTick>,
    slots: Res<ArraySlots>,
    ticks: bevy_ecs::system::SystemChangeTick,
    mut counts: ResMut<GatherCounts>,
    mut grid_index: ResMut<GridIndex>,
    mut arrays: ResMut<ParticleArrays<V>>,
    mut scratch: Local<GatherScratch<V>>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let grid = grid_index.grid.clone();
    if scratch.morton_rank_dims != (grid.dim, grid.dims) || scratch.morton_rank.is_empty() {
        scratch.morton_rank = grid.morton_ranks();
        scratch.morton_rank_dims = (grid.dim, grid.dims);
    }
    let a = &mut *arrays;
    let s = &mut *scratch;
    let tables: Vec<_> = particles
        .contiguous_iter()
        .expect("the particle components are table components (dense queries)")
        .collect();
    let n: usize = tables.iter().map(|t| t.0.len()).sum();
    // Every removal is read (and so cleared) whichever path is taken.
    let normal_removed = normals_removed.read().count() > 0;
    let (last_run, this_run) = (ticks.last_run(), ticks.this_run());
    let in_arrays = n > 0 && n == a.entity.len() && scatter.0.is_some() && !normal_removed;
    // Each table's rows written since the last gather by anything but the scatter.
    let written = |t: &bevy_ecs::change_detection::Tick| {
        t.is_newer_than(last_run, this_run) && Some(*t) != scatter.0
    };
    let written_rows: Vec<Vec<u32>> = if in_arrays {
        tables
            .iter()
            .map(|(e, kind, x, u, p, rho, vol, normal)| {
                let ticks = [
                    kind.changed_ticks_slice(),
                    x.changed_ticks_slice(),
                    u.changed_ticks_slice(),
                    p.changed_ticks_slice(),
                    rho.changed_ticks_slice(),
                    vol.changed_ticks_slice(),
                ];
                let normal = normal.as_ref().map(|m| m.changed_ticks_slice());
                // Column by column first (a sequential scan each): most steps find none. In
                // chunks: rayon's `any` tests a shared flag between single ticks.
                let any = |t: &[bevy_ecs::change_detection::Tick]| {
                    crate::fault::first_where(t, written).is_some()
                };
                if !(ticks.iter().any(|t| any(t)) || normal.is_some_and(any)) {
                    return Vec::new();
                }
                (0..e.len())
                    .into_par_iter()
                    .filter(|&r| {
                        ticks.iter().any(|t| written(&t[r]))
                            || normal.is_some_and(|t| written(&t[r]))
                    })
                    .map(|r| r as u32)
                    .collect()
            })
            .collect()
    } else {
        Vec::new()
    };
    // Where those are few and all in the arrays, they are copied into their places there.
    let patched: usize = written_rows.iter().map(Vec::len).sum();
    let places: Option<Vec<(usize, usize, usize)>> = (in_arrays && patched <= n / 8)
        .then(|| {
            tables
                .iter()
                .zip(&written_rows)
                .enumerate()
                .flat_map(|(t, (table, rows))| {
                    rows.iter().map(move |&r| {
                        let r = r as usize;
                        (t, r, table.0[r])
                    })
                })
                .map(|(t, r, e)| Some((t, r, slots.place_of(e, &a.entity)?)))
                .collect()
        })
        .flatten();
    if let Some(places) = places {
        for (t, r, i) in places {
            let (_, kind, x, u, p, rho, vol, normal) = &tables[t];
            a.kind[i] = kind[r];
            a.position[i] = x[r].0;
            a.velocity[i] = u[r].0;
            a.pressure[i] = p[r].0;
            a.density[i] = rho[r].0;
            a.volume[i] = vol[r].0;
            a.normal[i] = normal.as_ref().map_or(V::zero(), |m| m[r].0);
        }
        counts.rows_patched += patched as u64;
        // (the cell's Morton rank, entity bits, index in last step's order): the same unique
        // keys as the copy's below, so the same order.
        s.keys.resize(n, (0, 0, 0));
        let rank = &s.morton_rank;
        s.keys
            .par_iter_mut()
            .zip(a.cell.par_iter_mut())
            .zip(a.position.par_iter().zip(a.entity.par_iter()))
            .enumerate()
            .for_each(|(i, ((key, cell), (x, e)))| {
                let c = grid.linear(grid.cell_of(*x));
                *key = (rank[c], e.to_bits(), i as u32);
                *cell = c as u32;
            });
        counts.from_arrays += 1;
    } else {
        // Only growth past last step's length is filled here; every entry is written below.
        s.table_keys.resize(n, (0, 0, 0));
        a.entity.resize(n, Entity::PLACEHOLDER);
        a.kind.resize(n, ParticleKind::Fluid);
        a.position.resize(n, V::zero());
        a.velocity.resize(n, V::zero());
        a.pressure.resize(n, 0.0);
        a.volume.resize(n, 0.0);
        a.normal.resize(n, V::zero());
        a.cell.resize(n, 0);
        a.density.resize(n, 0.0);
        let mut first = 0;
        for (entity, kind, pos, vel, p, rho, vol, normal) in tables {
            let (kind, pos, vel, p) = (
                kind.into_inner(),
                pos.into_inner(),
                vel.into_inner(),
                p.into_inner(),
            );
            let (rho, vol) = (rho.into_inner(), vol.into_inner());
            let normal = normal.map(|m| m.into_inner());
            let r = first..first + entity.len();
            // (the cell's Morton rank, entity bits, query order) is unique, so the order is
            // the same on any number of threads.
            let rank = &s.morton_rank;
            s.table_keys[r.clone()]
                .par_iter_mut()
                .zip(a.cell[r.clone()].par_iter_mut())
                .enumerate()
                .for_each(|(k, (key, cell))| {
                    let c = grid.linear(grid.cell_of(pos[k].0));
                    *key = (rank[c], entity[k].to_bits(), (first + k) as u32);
                    *cell = c as u32;
                });
            copy_in(&mut a.entity[r.clone()], entity, |e| *e);
            copy_in(&mut a.kind[r.clone()], kind, |k| *k);
            copy_in(&mut a.position[r.clone()], pos, |x| x.0);
            copy_in(&mut a.velocity[r.clone()], vel, |u| u.0);
            copy_in(&mut a.pressure[r.clone()], p, |p| p.0);
            copy_in(&mut a.volume[r.clone()], vol, |v| v.0);
            match normal {
                Some(normal) => copy_in(&mut a.normal[r.clone()], normal, |n| n.0),
                None => a.normal[r.clone()]
                    .par_iter_mut()
                    .for_each(|n| *n = V::zero()),
            }
            // The density is state under WCSPH (continuity equation); ISPH recomputes it.
            copy_in(&mut a.density[r.clone()], rho, |d| d.0);
            first = r.end;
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
        counts.from_components += 1;
    }
    s.keys.par_sort();
    finish_gather(a, s, &mut grid_index, n);
    let elapsed = start.elapsed().as_secs_f64();
    timers.seconds[Stage::NeighbourSearch as usize] += elapsed;
    timers.ecs_sync_s += elapsed;
}

/// The gather's end: every array permuted into the sorted keys' order (`keys[r].2` is each
/// particle's place before), the step's fresh fields, and the cells' ranges.
fn finish_gather<V: Vector>(
    a: &mut ParticleArrays<V>,
    s: &mut GatherScratch<V>,
    grid_index: &mut GridIndex,
    n: usize,
) {
    s.order.clear();
    s.order.par_extend(s.keys.par_iter().map(|k| k.2));
    let order = &s.order;
    permute(&mut a.entity, &mut s.entity, order);
    permute(&mut a.kind, &mut s.kind, order);
    permute(&mut a.position, &mut s.vector, order);
    permute(&mut a.velocity, &mut s.vector, order);
    permute(&mut a.normal, &mut s.vector, order);
    permute(&mut a.pressure, &mut s.scalar, order);
    permute(&mut a.volume, &mut s.scalar, order);
    permute(&mut a.density, &mut s.scalar, order);
    permute(&mut a.cell, &mut s.cell, order);
    a.velocity_star.clear();
    a.velocity_star.par_extend(a.velocity.par_iter().copied());
    a.acceleration.clear();
    a.acceleration.resize(n, V::zero());
    a.free_surface.resize(n, false);
    index_cell_ranges(&mut grid_index.cell_range, &a.cell);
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

/// Neighbour list of the fluid particles (all kinds of neighbour), through the backend. A
/// device that cannot hold the search's arrays stops the run with a fault naming the array
/// and the limit; the particles keep the last good step.
#[allow(clippy::too_many_arguments)]
pub fn build_neighbour_list<V: Vector>(
    arrays: Res<ParticleArrays<V>>,
    grid_index: Res<GridIndex>,
    params: Res<SimParams<V>>,
    backend: Res<Backend>,
    clock: Res<SimClock>,
    mut list: ResMut<NeighbourList>,
    mut fault: ResMut<RunFault>,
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
        records: Some(gpu::SearchRecords {
            volume_m3: &arrays.volume,
            kind: &arrays.kind,
        }),
    };
    if let Err(e) = backend.neighbour_list_into(&query, &mut list) {
        crate::fault::report_device(
            &mut fault,
            &clock,
            "neighbour search",
            "neighbour search",
            &e,
        );
    }
    timers.add(Stage::NeighbourSearch, start);
}
