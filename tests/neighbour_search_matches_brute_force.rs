//! The neighbour search of the schedule (gather, Morton sort, cell ranges, neighbour list)
//! finds exactly the pairs a brute-force search finds, with particles on cell edges and walls,
//! in 2D and 3D, with and without a periodic axis (the CPU scan is compiled separately for
//! each of the four).

mod common;
use isph::prelude::*;
use isph::systems::neighbour_search::{build_neighbour_list, gather_particles, update_cells};

/// Small deterministic generator (no external crate needed).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn check<V: Vector>(case_name: &str, overrides: &[&str], seed: u64) {
    let case = common::load_case(case_name, overrides);
    let mut world = World::new();
    isph::systems::setup::populate_world::<V>(&mut world, &case);
    world.insert_resource(Backend::default());
    let grid = world.resource::<GridIndex>().grid.clone();
    let mut rng = Lcg(seed);
    // Random fluid particles, a third of them snapped onto cell edges.
    for k in 0..3000 {
        let mut c = [0.0; 3];
        for (a, ca) in c.iter_mut().enumerate().take(V::DIM) {
            let len = case.tank.size_m[a];
            let mut x = rng.next() * len;
            if k % 3 == 0 {
                let cell = ((x - grid.origin_m[a]) / grid.cell_size_m).round();
                x = grid.origin_m[a] + cell * grid.cell_size_m;
            }
            *ca = x;
        }
        world.spawn((
            ParticleKind::Fluid,
            Position(V::from_slice(&c[..V::DIM])),
            Velocity(V::zero()),
            Pressure(0.0),
            Density(1000.0),
            Volume(1.0),
            FreeSurface(false),
        ));
    }
    let mut schedule = Schedule::default();
    schedule.add_systems(
        (
            gather_particles::<V>,
            update_cells::<V>,
            build_neighbour_list::<V>,
        )
            .chain(),
    );
    schedule.run(&mut world);
    let a = world.resource::<ParticleArrays<V>>();
    let list = world.resource::<NeighbourList>();
    let r = world.resource::<SimParams<V>>().kernel.support_m;
    let periodic = grid.periodic;
    // The nearest image on a periodic axis, written out here (not the library's separation).
    let distance = |p: V, q: V| {
        let mut d2 = 0.0;
        for k in 0..V::DIM {
            let mut d = p.axis(k) - q.axis(k);
            if periodic.axes[k] {
                let l = periodic.period_m[k];
                d -= l * (d / l).round();
            }
            d2 += d * d;
        }
        d2.sqrt()
    };
    let n = a.len();
    let mut pairs = 0usize;
    let mut across = 0usize;
    for i in 0..n {
        // Each list is strictly ascending: the PPE's rows are written in its order with
        // no sort (`ppe_assembly.rs`), and a repeated neighbour would be a repeated entry.
        let mut found: Vec<u32> = list.of(i).to_vec();
        assert!(
            found.windows(2).all(|w| w[0] < w[1]),
            "particle {i}: the list is not ascending: {found:?}"
        );
        found.sort_unstable();
        let mut brute: Vec<u32> = if a.kind[i].is_fluid() {
            (0..n)
                .filter(|&j| j != i && distance(a.position[i], a.position[j]) < r)
                .map(|j| j as u32)
                .collect()
        } else {
            vec![]
        };
        brute.sort_unstable();
        assert_eq!(found, brute, "particle {i} at {:?}", a.position[i]);
        pairs += found.len();
        across += found
            .iter()
            .filter(|&&j| (a.position[i] - a.position[j as usize]).norm() >= r)
            .count();
    }
    assert!(pairs > n, "the test must exercise real neighbourhoods");
    // Pairs through the periodic boundary exist exactly when an axis is periodic.
    assert_eq!(
        across > 0,
        periodic.any(),
        "{across} pairs across a periodic boundary"
    );
    // Cell entities hold exactly the particles of their range, and every particle is in one.
    let mut held = 0;
    let mut cells = world
        .try_query::<(&CellCoord, &CellParticles)>()
        .expect("cells");
    let grid_index = world.resource::<GridIndex>();
    for (coord, cp) in cells.iter(&world) {
        let lin = grid_index.grid.linear(coord.0) as u32;
        for i in cp.first..cp.first + cp.count {
            assert_eq!(a.cell[i as usize], lin);
        }
        held += cp.count as usize;
    }
    assert_eq!(held, n);
}

#[test]
fn neighbour_search_matches_brute_force_2d() {
    check::<DVec2>("hydrostatic_2d.ron", &[], 7);
}

#[test]
fn neighbour_search_matches_brute_force_2d_periodic_in_x() {
    check::<DVec2>("hydrostatic_2d.ron", &["tank.periodic=[true,false]"], 5);
}

#[test]
fn neighbour_search_matches_brute_force_3d() {
    check::<DVec3>("dam_break_3d.ron", &[], 11);
}

#[test]
fn neighbour_search_matches_brute_force_3d_periodic_in_z() {
    check::<DVec3>(
        "dam_break_3d.ron",
        &["tank.periodic=[false,false,true]"],
        13,
    );
}

/// Every sorted array holds, at each place, the components of the entity at that place,
/// gathered from more than one ECS table (walls, which carry a normal, and fluid, which does
/// not). The order is ascending along the Morton curve of the cells, ties by entity. Checked
/// again after the particles move, some are despawned and more are spawned (last step's
/// order is the sort's start, and the arrays shrink and grow).
#[test]
fn the_gather_puts_every_component_in_its_sorted_place() {
    type V = DVec2;
    let case = common::load_case("hydrostatic_2d.ron", &[]);
    let mut world = World::new();
    isph::systems::setup::populate_world::<V>(&mut world, &case);
    let grid = world.resource::<GridIndex>().grid.clone();
    let size = case.tank.size_m;
    let mut rng = Lcg(11);
    let random_fluid = |world: &mut World, count: usize, rng: &mut Lcg| {
        for _ in 0..count {
            let x = V::new(rng.next() * size[0], rng.next() * size[1]);
            world.spawn((
                ParticleKind::Fluid,
                Position(x),
                Velocity(V::new(rng.next(), -rng.next())),
                Pressure(1e3 * rng.next()),
                Density(990.0 + 20.0 * rng.next()),
                Volume(1e-6 * (1.0 + rng.next())),
                FreeSurface(false),
            ));
        }
    };
    random_fluid(&mut world, 2000, &mut rng);
    let mut schedule = Schedule::default();
    schedule.add_systems(gather_particles::<V>);
    let check = |world: &mut World, label: &str| {
        let a = world.resource::<ParticleArrays<V>>();
        let mut query = world
            .try_query::<(
                &ParticleKind,
                &Position<V>,
                &Velocity<V>,
                &Pressure,
                &Density,
                &Volume,
                Option<&WallNormal<V>>,
            )>()
            .expect("particles");
        assert_eq!(
            a.len(),
            query.iter(world).count(),
            "{label}: every particle"
        );
        let mut walls = 0;
        for r in 0..a.len() {
            let (kind, x, u, p, rho, vol, normal) =
                query.get(world, a.entity[r]).expect("a particle's entity");
            assert_eq!(a.kind[r], *kind, "{label}: kind at {r}");
            assert_eq!(a.position[r], x.0, "{label}: position at {r}");
            assert_eq!(a.velocity[r], u.0, "{label}: velocity at {r}");
            assert_eq!(a.velocity_star[r], u.0, "{label}: u* at {r}");
            assert_eq!(a.pressure[r], p.0, "{label}: pressure at {r}");
            assert_eq!(a.density[r], rho.0, "{label}: density at {r}");
            assert_eq!(a.volume[r], vol.0, "{label}: volume at {r}");
            assert_eq!(
                a.normal[r],
                normal.map_or(V::zero(), |n| n.0),
                "{label}: normal at {r}"
            );
            walls += normal.is_some() as usize;
            let c = grid.cell_of(x.0);
            assert_eq!(a.cell[r] as usize, grid.linear(c), "{label}: cell at {r}");
            if r > 0 {
                let before = (
                    grid.morton(grid.cell_of(a.position[r - 1])),
                    a.entity[r - 1].to_bits(),
                );
                assert!(
                    before < (grid.morton(c), a.entity[r].to_bits()),
                    "{label}: {r} is out of order"
                );
            }
        }
        assert!(walls > 100, "{label}: walls and fluid are both gathered");
    };
    schedule.run(&mut world);
    check(&mut world, "first gather");
    // Move every fluid particle a little, despawn a quarter of them, spawn some more.
    let mut moved = world.query::<(Entity, &ParticleKind, &mut Position<V>)>();
    let mut fluid = Vec::new();
    for (e, kind, mut x) in moved.iter_mut(&mut world) {
        if kind.is_fluid() {
            x.0 += V::new(0.01 * (rng.next() - 0.5), 0.01 * (rng.next() - 0.5));
            x.0 = x.0.clamp(V::ZERO, V::new(size[0], size[1]));
            fluid.push(e);
        }
    }
    for e in fluid.iter().step_by(4) {
        world.despawn(*e);
    }
    schedule.run(&mut world);
    check(&mut world, "after the move and the despawns");
    random_fluid(&mut world, 1000, &mut rng);
    schedule.run(&mut world);
    check(&mut world, "after more spawns");
}

/// A kinematic system that moves one wall particle a little every step.
fn move_a_wall(mut q: Query<(&ParticleKind, &mut Position<DVec2>)>) {
    if let Some((_, mut x)) = q.iter_mut().find(|(k, _)| !k.is_fluid()) {
        x.0.y -= 1e-5;
    }
}

/// A user's force system that writes a component the scatter does not (a wall's volume)
/// in the middle of step 5.
fn shrink_a_wall_in_step_5(mut q: Query<(&ParticleKind, &mut Volume)>, clock: Res<SimClock>) {
    if clock.step + 1 == 5 {
        if let Some((_, mut v)) = q.iter_mut().find(|(k, _)| !k.is_fluid()) {
            v.0 *= 0.9;
        }
    }
}

/// Equal arrays, or the first place where they differ.
fn same<T: PartialEq + std::fmt::Debug>(at: &str, what: &str, a: &[T], b: &[T]) {
    assert_eq!(a.len(), b.len(), "{at}: {what}' lengths");
    if let Some(i) = (0..a.len()).find(|&i| a[i] != b[i]) {
        panic!("{at}: {what} differ at {i}: {:?} against {:?}", a[i], b[i]);
    }
}

/// A user's force system that moves a wall particle without a normal (one that shares the
/// fluid's ECS table) in the middle of step 5.
fn move_the_wall_without_a_normal_in_step_5(
    mut q: Query<(&ParticleKind, &mut Position<DVec2>), Without<WallNormal<DVec2>>>,
    clock: Res<SimClock>,
) {
    if clock.step + 1 == 5 {
        if let Some((_, mut x)) = q.iter_mut().find(|(k, _)| !k.is_fluid()) {
            x.0.y -= 1e-4;
        }
    }
}

fn first_of(sim: &mut Simulation, fluid: bool) -> Entity {
    let mut q = sim.world.query::<(Entity, &ParticleKind)>();
    let mut all: Vec<Entity> = q
        .iter(&sim.world)
        .filter(|(_, k)| k.is_fluid() == fluid)
        .map(|(e, _)| e)
        .collect();
    all.sort();
    all[all.len() / 2]
}

/// After the first step the scatter has written the arrays' values to the components, and a
/// gather finds them already in the arrays: it permutes the arrays from last step's order
/// instead of copying the components out of the ECS tables. The particles a user wrote
/// since are copied into their places first: a fluid particle's velocity or a wall's
/// position written between steps, a wall moved by a kinematic system every step, and a
/// component the scatter does not write (a wall's volume) written by a system in the middle
/// of a step. A wall's normal removed and a despawn with a spawn (the same count) make it
/// copy every component again. In each, every step's arrays are bit for bit those of the
/// same run whose gather copies the components every step (one wall's normal is taken and
/// put back before each of its steps).
#[test]
fn a_gather_from_the_arrays_is_the_copy_from_the_components() {
    use isph::systems::neighbour_search::GatherCounts;
    type V = DVec2;
    let case = common::load_case("dam_break_2d.ron", &["spacing_m=0.00584"]);
    type Change = fn(&mut Simulation);
    let nothing: Change = |_| {};
    let fluid_velocity: Change = |sim| {
        let e = first_of(sim, true);
        sim.world.get_mut::<Velocity<V>>(e).expect("fluid").0 += V::new(0.01, 0.0);
    };
    let wall_position: Change = |sim| {
        let e = first_of(sim, false);
        sim.world.get_mut::<Position<V>>(e).expect("wall").0 += V::new(0.0, -1e-4);
    };
    let wall_normal: Change = |sim| {
        let e = first_of(sim, false);
        assert!(sim.world.entity_mut(e).take::<WallNormal<V>>().is_some());
    };
    let respawn: Change = |sim| {
        let e = first_of(sim, true);
        let x = sim.world.get::<Position<V>>(e).expect("fluid").0;
        sim.world.despawn(e);
        sim.world.spawn((
            ParticleKind::Fluid,
            Position(x + V::new(1e-4, 0.0)),
            Velocity(V::ZERO),
            Pressure(0.0),
            Density(1000.0),
            Volume(0.00584 * 0.00584),
            FreeSurface(false),
        ));
    };
    let force_a_copy = |sim: &mut Simulation| {
        let mut q = sim.world.query_filtered::<Entity, With<WallNormal<V>>>();
        let e = q.iter(&sim.world).min().expect("a wall");
        let normal = sim.world.entity_mut(e).take::<WallNormal<V>>();
        sim.world
            .entity_mut(e)
            .insert(normal.expect("a wall's normal"));
    };
    #[derive(Clone, Copy, PartialEq)]
    enum Extra {
        None,
        VolumeInStep5,
        MovingWall,
        WallInTheFluidsTable,
    }
    // (what changes, the system that changes it, gathers that copy, particles patched)
    let cases: [(&str, Change, Extra, u64, u64); 8] = [
        ("nothing", nothing, Extra::None, 1, 0),
        (
            "a fluid particle's velocity",
            fluid_velocity,
            Extra::None,
            1,
            1,
        ),
        ("a wall's position", wall_position, Extra::None, 1, 1),
        ("a wall moved every step", nothing, Extra::MovingWall, 1, 9),
        (
            "a wall's volume in step 5",
            nothing,
            Extra::VolumeInStep5,
            1,
            1,
        ),
        ("a wall's normal removed", wall_normal, Extra::None, 2, 0),
        ("a despawn and a spawn", respawn, Extra::None, 2, 0),
        // The scatter marks the fluid's table whole, this wall's rows too: every gather
        // copies, so the move inside step 5 is not hidden by the mark.
        (
            "a wall in the fluid's table moved in step 5",
            nothing,
            Extra::WallInTheFluidsTable,
            10,
            0,
        ),
    ];
    let steps = 10;
    for (label, change, extra, want_copies, want_patched) in cases {
        let mut fast = Simulation::new(&case);
        let mut copies = Simulation::new(&case);
        for sim in [&mut fast, &mut copies] {
            match extra {
                Extra::None => {}
                Extra::VolumeInStep5 => sim.add_force_system(shrink_a_wall_in_step_5),
                Extra::MovingWall => sim.add_kinematic_system(move_a_wall),
                Extra::WallInTheFluidsTable => {
                    sim.world.spawn((
                        ParticleKind::Wall,
                        Position(V::new(0.3, -0.003)),
                        Velocity(V::ZERO),
                        Pressure(0.0),
                        Density(1000.0),
                        Volume(0.00584 * 0.00584),
                        FreeSurface(false),
                    ));
                    sim.add_force_system(move_the_wall_without_a_normal_in_step_5);
                }
            }
        }
        for step in 1..=steps {
            if step == 5 {
                change(&mut fast);
                change(&mut copies);
            }
            force_a_copy(&mut copies);
            fast.step().expect("a good step");
            copies.step().expect("a good step");
            let (a, b) = (fast.arrays::<V>(), copies.arrays::<V>());
            let at = format!("{label}, step {step}");
            same(&at, "order", &a.entity, &b.entity);
            same(&at, "kinds", &a.kind, &b.kind);
            same(&at, "positions", &a.position, &b.position);
            same(&at, "velocities", &a.velocity, &b.velocity);
            same(&at, "pressures", &a.pressure, &b.pressure);
            same(&at, "densities", &a.density, &b.density);
            same(&at, "volumes", &a.volume, &b.volume);
            same(&at, "normals", &a.normal, &b.normal);
        }
        // The first gather copies; the change in step 5 is the next gather's.
        assert_eq!(
            *fast.world.resource::<GatherCounts>(),
            GatherCounts {
                from_components: want_copies,
                from_arrays: steps - want_copies,
                rows_patched: want_patched,
            },
            "{label}"
        );
        assert_eq!(
            copies.world.resource::<GatherCounts>().from_components,
            steps,
            "{label}: the reference run copies every step"
        );
    }
}
