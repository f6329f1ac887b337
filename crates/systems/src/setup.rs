//! Spawning a case: fluid blocks on a lattice, the tank's boundary layers (wall + dummy), the
//! background cells, and every resource the schedule needs.

use bevy_ecs::prelude::*;
use sim_core::prelude::*;

/// Per-axis lattice coordinates across `[0, length]`: `n = round(length / spacing)` points at
/// cell centres, so walls line up with the tank faces even when the length is not a multiple.
fn interior_coords(length: f64, spacing: f64) -> Vec<f64> {
    let n = ((length / spacing).round() as usize).max(1);
    let h = length / n as f64;
    (0..n).map(|i| (i as f64 + 0.5) * h).collect()
}

/// Positions of the fluid particles of a case.
pub fn fluid_positions<V: Vector>(case: &Case) -> Vec<V> {
    let d = V::DIM;
    let dx = case.spacing_m;
    let mut out = Vec::new();
    for block in &case.fluid_blocks {
        let axes: Vec<Vec<f64>> = (0..d)
            .map(|k| {
                let n = ((block.max_m[k] - block.min_m[k]) / dx + 1e-9).floor() as usize;
                (0..n)
                    .map(|i| block.min_m[k] + (i as f64 + 0.5) * dx)
                    .collect()
            })
            .collect();
        for_each_product(&axes, |c| out.push(V::from_slice(c)));
    }
    out
}

/// Boundary particles of the tank: (position, kind, normal into the fluid).
pub fn boundary_particles<V: Vector>(case: &Case) -> Vec<(V, ParticleKind, V)> {
    let d = V::DIM;
    let dx = case.spacing_m;
    let layers = case.wall_layers();
    let size = &case.tank.size_m;
    let periodic = case.periodic_axes();
    let mut axes = Vec::new();
    for (k, &length) in size.iter().enumerate().take(d) {
        if periodic[k] {
            // No walls across a periodic axis: the boundary layers run along it.
            axes.push(interior_coords(length, dx));
            continue;
        }
        let mut c: Vec<f64> = (0..layers).rev().map(|j| -(j as f64 + 0.5) * dx).collect();
        c.extend(interior_coords(length, dx));
        let open_top = k == 1 && !case.tank.closed_top;
        if !open_top {
            c.extend((0..layers).map(|j| length + (j as f64 + 0.5) * dx));
        }
        axes.push(c);
    }
    let mut out = Vec::new();
    for_each_product(&axes, |c| {
        let mut depth_layers = 0usize;
        let mut nearest = [0.0f64; 3];
        for k in 0..d {
            nearest[k] = c[k].clamp(0.0, size[k]);
            let out_by = (c[k] - nearest[k]).abs();
            if out_by > 0.0 {
                depth_layers = depth_layers.max((out_by / dx + 0.5).round() as usize);
            }
        }
        if depth_layers == 0 {
            return; // interior point
        }
        let p = V::from_slice(c);
        let q = V::from_slice(&nearest[..d]);
        let to_fluid = q - p;
        let normal = to_fluid * (1.0 / to_fluid.norm());
        let kind = if depth_layers == 1 {
            ParticleKind::Wall
        } else {
            ParticleKind::Dummy
        };
        out.push((p, kind, normal));
    });
    out
}

fn for_each_product(axes: &[Vec<f64>], mut f: impl FnMut(&[f64])) {
    let d = axes.len();
    if axes.iter().any(|a| a.is_empty()) {
        return;
    }
    let mut idx = vec![0usize; d];
    let mut c = vec![0.0; d];
    loop {
        for k in 0..d {
            c[k] = axes[k][idx[k]];
        }
        f(&c);
        let mut k = 0;
        loop {
            idx[k] += 1;
            if idx[k] < axes[k].len() {
                break;
            }
            idx[k] = 0;
            k += 1;
            if k == d {
                return;
            }
        }
    }
}

/// The background-cell grid of a case (see [`Case::cell_grid`]).
pub fn cell_grid(case: &Case) -> CellGrid {
    case.cell_grid()
}

/// The components of a boundary particle (wall or dummy).
pub type BoundaryBundle<V> = (
    ParticleKind,
    Position<V>,
    Velocity<V>,
    Pressure,
    Density,
    Volume,
    WallNormal<V>,
);

/// The components of one boundary particle at rest.
pub fn boundary_bundle<V: Vector>(
    p: V,
    kind: ParticleKind,
    normal: V,
    volume: f64,
    rho0: f64,
) -> BoundaryBundle<V> {
    (
        kind,
        Position(p),
        Velocity(V::zero()),
        Pressure(0.0),
        Density(rho0),
        Volume(volume),
        WallNormal(normal),
    )
}

/// Spawn particles and cells and insert the resources. Returns (fluid, wall, dummy) counts.
pub fn populate_world<V: Vector>(world: &mut World, case: &Case) -> (usize, usize, usize) {
    let params = SimParams::<V>::from_case(case);
    let volume = params.particle_volume_m;
    let rho0 = params.rest_density_kg_m3;
    let fluid = fluid_positions::<V>(case);
    let boundary = boundary_particles::<V>(case);
    let n_fluid = fluid.len();
    // A prescribed initial field sets velocity and pressure; under WCSPH the density follows
    // the pressure through the inverse equation of state.
    let initial = case.initial_velocity.clone();
    let eos = crate::wcsph::TaitEos::from_params(&params);
    // WCSPH starts from the hydrostatic density of its still column (otherwise the whole
    // column first falls by the compression under gravity and rings acoustically); ISPH's
    // pressure comes from the first solve and starts at zero.
    let g = params.gravity_m_s2;
    let height = params.initial_fluid_height_m;
    let periodic_vertical = case.periodic_axes()[1];
    let hydrostatic = move |p: V| -> f64 {
        let vertical = g.axis(1) < 0.0 && (g.norm() + g.axis(1)).abs() < 1e-12 * g.norm();
        if eos.is_none() || !vertical || periodic_vertical {
            return 0.0;
        }
        rho0 * -g.axis(1) * (height - p.axis(1)).max(0.0)
    };
    world.spawn_batch(fluid.into_iter().map(move |p| {
        let (u, p_over_rho) = match &initial {
            Some(field) => {
                let (u, q) = field.at(&p.to_vec());
                (V::from_slice(&u), q)
            }
            None => (V::zero(), 0.0),
        };
        let pressure = rho0 * p_over_rho + hydrostatic(p);
        let density = eos.map_or(rho0, |eos| eos.density_kg_m3(pressure));
        (
            ParticleKind::Fluid,
            Position(p),
            Velocity(u),
            Pressure(pressure),
            Density(density),
            Volume(volume),
            FreeSurface(false),
        )
    }));
    let n_wall = boundary
        .iter()
        .filter(|b| b.1 == ParticleKind::Wall)
        .count();
    let n_dummy = boundary.len() - n_wall;
    world.spawn_batch(
        boundary
            .into_iter()
            .map(move |(p, kind, n)| boundary_bundle(p, kind, n, volume, rho0)),
    );
    let grid = cell_grid(case);
    let cells: Vec<_> = (0..grid.cell_count())
        .map(|c| {
            (
                CellCoord(grid.coord_of_linear(c)),
                CellParticles::default(),
                CellClass::Empty,
            )
        })
        .collect();
    world.spawn_batch(cells);
    world.insert_resource(GridIndex {
        cell_range: vec![(0, 0); grid.cell_count()],
        grid,
    });
    world.insert_resource(params);
    world.insert_resource(SimClock {
        dt_s: case.time.dt_max_s,
        dt_limit: "max",
        ..Default::default()
    });
    world.insert_resource(ParticleArrays::<V>::default());
    world.insert_resource(crate::neighbour_search::ScatterTick::default());
    world.insert_resource(crate::neighbour_search::GatherCounts::default());
    world.insert_resource(crate::neighbour_search::ArraySlots::default());
    world.insert_resource(NeighbourList::default());
    world.insert_resource(PpeSystem::default());
    world.insert_resource(SolverStats::default());
    world.insert_resource(StageTimers::default());
    world.insert_resource(RunFault::default());
    world.insert_resource(WallGuard::default());
    world.insert_resource(StepDiagnostics::default());
    world.insert_resource(ParticleFields::default());
    world.insert_resource(ProbeLog {
        names: case.probes.iter().map(|p| p.name().to_string()).collect(),
        rows: Vec::new(),
        next_sample_s: 0.0,
    });
    (n_fluid, n_wall, n_dummy)
}
