//! The analytic cases against their closed forms: the periodic Taylor-Green vortex (decay and
//! L2 velocity error) and Poiseuille start-up between plates (centreline velocity against the
//! series solution of Morris et al. 1997), both read from `../shared/validation`; and the
//! periodic neighbour search against brute force through the nearest image.

mod common;
use isph::prelude::*;

/// The `value` column of the rows of `analytical_reference_values.csv` for `case` and
/// `quantity` whose parameters contain `filter`, with the `t=` of the parameters.
fn reference_rows(case: &str, quantity: &str, filter: &str) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(common::validation_file("analytical_reference_values.csv"))
        .expect("analytical_reference_values.csv beside the project");
    let mut out = Vec::new();
    for line in text.lines().skip(1) {
        // "case","quantity","parameters","value","source": split on the quoted commas.
        let fields: Vec<&str> = line.split("\",\"").map(|f| f.trim_matches('"')).collect();
        if fields.len() < 4 || fields[0] != case || fields[1] != quantity {
            continue;
        }
        if !fields[2].contains(filter) {
            continue;
        }
        let t: f64 = fields[2]
            .rsplit("t=")
            .next()
            .and_then(|s| s.trim_end_matches(" s").parse().ok())
            .expect("t= in parameters");
        out.push((t, fields[3].parse().expect("value")));
    }
    out
}

#[test]
fn taylor_green_vortex_decays_as_the_closed_form() {
    let case = common::load_case("taylor_green_2d.ron", &[]);
    let mut sim = Simulation::new(&case);
    assert_eq!(sim.particle_counts.fluid, 2500);
    assert_eq!(sim.particle_counts.wall + sim.particle_counts.dummy, 0);
    let refs = reference_rows("TaylorGreen2D", "KE/KE0(t)", "Re=100,");
    assert!(refs.len() >= 2, "Re = 100 rows in the validation file");
    let ke0 = 0.25 * case.fluid.density_kg_m3; // U^2/4 per unit area, times rho, area 1
    let mut checked = 0;
    for (t, ke_ratio) in refs.into_iter().filter(|(t, _)| *t <= 1.0) {
        sim.run_until(t, |_| {}).expect("Taylor-Green runs");
        let ke = sim.world.resource::<StepDiagnostics>().kinetic_energy_j;
        let l2 = scalar(&sim, "taylor_green_l2_error");
        println!(
            "t = {t}: KE/KE0 {:.5} (closed form {ke_ratio}), velocity L2 error {:.4}",
            ke / ke0,
            l2
        );
        // 50^2 particles: measured 1.7 % and 1.6 % L2 error at t = 0.5 and 1, the kinetic
        // energy 1.9 % and 2.6 % below the closed form (BENCHMARKS.md; with the published
        // operators the error was 3.2 % at t = 1, the amplitude 3 % too high).
        assert!(
            (ke / ke0 / ke_ratio - 1.0).abs() < 0.04,
            "KE/KE0 at t = {t}"
        );
        assert!(l2 < 0.025, "L2 velocity error {l2} at t = {t}");
        checked += 1;
    }
    assert!(checked >= 2);
    // Periodic: every particle still inside the unit square, none lost.
    let a = sim.arrays::<DVec2>();
    assert_eq!(a.len(), 2500);
    assert!(a
        .position
        .iter()
        .all(|x| (0.0..1.0).contains(&x.x) && (0.0..1.0).contains(&x.y)));
}

/// The last value of a scalar that a system logged.
fn scalar(sim: &Simulation, name: &str) -> f64 {
    sim.world
        .resource::<ParticleFields>()
        .scalars
        .iter()
        .find(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("scalar {name} is logged"))
        .1
}

/// The fitted amplitude of the vortex over the closed form's, minus 1, at `t_s` (50^2).
fn taylor_green_amplitude_error(overrides: &[&str], t_s: f64) -> f64 {
    let case = common::load_case("taylor_green_2d.ron", overrides);
    let mut sim = Simulation::new(&case);
    sim.run_until(t_s, |_| {}).expect("Taylor-Green runs");
    scalar(&sim, "taylor_green_amplitude_error")
}

/// The density-invariance source of the PPE, alpha (rho - rho0) / (rho0 dt tau), moves
/// particles towards the lattice density with velocity kicks of about alpha delta h / tau
/// (delta the relative density error). On the step's time scale (tau = dt, as published) the
/// kick does not fall with the step, and it feeds the vortex: the smaller the step, the higher
/// the vortex's amplitude (BENCHMARKS.md: at 100^2, +0.23 % at CFL 0.1, +0.57 % at CFL 0.05).
/// On a fixed time scale (`ppe.relaxation_time_s`, the case's 2e-3 s) what the relaxation
/// adds does not depend on the step. What it adds: the amplitude error minus that of the same
/// run without relaxation. Measured at 50^2, t = 0.5: +0.63 % at CFL 0.1 (where dt >= 2e-3 s,
/// so both forms are the same), at CFL 0.05 +0.82 % on the step's scale, +0.58 % on the
/// fixed one.
#[test]
fn density_relaxation_on_a_fixed_time_scale_feeds_the_vortex_no_more_as_the_step_shrinks() {
    let t = 0.5;
    let fixed = "ppe.relaxation_time_s=Some(0.002)";
    let step = "ppe.relaxation_time_s=None";
    let without_01 = taylor_green_amplitude_error(&["time.cfl=0.1", "ppe.relaxation=0.0"], t);
    let without_005 = taylor_green_amplitude_error(&["time.cfl=0.05", "ppe.relaxation=0.0"], t);
    let at_01 = taylor_green_amplitude_error(&["time.cfl=0.1", fixed], t) - without_01;
    let fixed_005 = taylor_green_amplitude_error(&["time.cfl=0.05", fixed], t) - without_005;
    let step_005 = taylor_green_amplitude_error(&["time.cfl=0.05", step], t) - without_005;
    println!("amplitude error without relaxation: {without_01:+.5} at CFL 0.1, {without_005:+.5} at CFL 0.05");
    println!("added by the relaxation: {at_01:+.5} at CFL 0.1; at CFL 0.05 {fixed_005:+.5} (fixed time scale), {step_005:+.5} (the step's)");
    assert!(at_01 > 0.0, "the relaxation raises the amplitude: {at_01}");
    assert!(
        step_005 > 1.15 * at_01,
        "on the step's time scale it adds more at the smaller step: {step_005} against {at_01}"
    );
    assert!(
        (fixed_005 / at_01 - 1.0).abs() < 0.15,
        "on a fixed time scale it adds the same: {fixed_005} against {at_01}"
    );
}

/// Amplitude error of the vortex at `t_s` (50^2, no density relaxation) and the first-order
/// loss that semi-implicit Euler's projection predicts: the projection removes the gradient
/// part of the drifted velocity, dt grad p / rho0, with the kinetic energy
/// dt^2 |grad p / rho0|^2 every step. For the vortex |grad p / rho0|^2 / |u|^2 = k^2 U^2 / 2
/// (p = -rho0 U^2 (cos 2kx + cos 2ky) / 4, k = 2 pi), so the amplitude loses dt^2 k^2 U^2 / 4
/// per step, U = exp(-2 k^2 nu t) the closed form's.
fn amplitude_error_and_projection_loss(overrides: &[&str], t_s: f64) -> (f64, f64) {
    let mut all = vec!["ppe.relaxation=0.0"];
    all.extend_from_slice(overrides);
    let case = common::load_case("taylor_green_2d.ron", &all);
    let k = 2.0 * std::f64::consts::PI;
    let decay = -2.0 * k * k * case.fluid.kinematic_viscosity_m2_s;
    let mut sim = Simulation::new(&case);
    let mut loss = 0.0;
    sim.run_until(t_s, |sim| {
        let clock = sim.world.resource::<SimClock>();
        let u = (decay * (clock.time_s - 0.5 * clock.dt_s)).exp();
        loss += clock.dt_s * clock.dt_s * k * k * u * u / 4.0;
    })
    .expect("Taylor-Green runs");
    (scalar(&sim, "taylor_green_amplitude_error"), loss)
}

/// `time.integrator`: semi-implicit Euler's first-order amplitude error is the projection's
/// energy loss, and the kick-drift-kick split removes it. The time error is isolated by
/// halving the CFL number (the spatial error stays). Measured at 50^2, t = 0.5: Euler
/// -0.730 % at CFL 0.1, -0.298 % at 0.05 (difference -0.43 %; the loss predicts -0.42 %);
/// KickDriftKick +0.071 % and +0.097 % (difference -0.025 %).
#[test]
fn kick_drift_kick_removes_the_first_order_energy_loss_of_the_projection() {
    let t = 0.5;
    let kdk = "time.integrator=KickDriftKick";
    let (euler_01, loss_01) = amplitude_error_and_projection_loss(&["time.cfl=0.1"], t);
    let (euler_005, loss_005) = amplitude_error_and_projection_loss(&["time.cfl=0.05"], t);
    let (kdk_01, _) = amplitude_error_and_projection_loss(&["time.cfl=0.1", kdk], t);
    let (kdk_005, _) = amplitude_error_and_projection_loss(&["time.cfl=0.05", kdk], t);
    let euler_time = euler_01 - euler_005;
    let predicted = -(loss_01 - loss_005);
    let kdk_time = kdk_01 - kdk_005;
    println!("semi-implicit Euler: amplitude error {euler_01:+.5} (CFL 0.1), {euler_005:+.5} (CFL 0.05): time part {euler_time:+.5}, predicted {predicted:+.5}");
    println!("kick-drift-kick: {kdk_01:+.5} (CFL 0.1), {kdk_005:+.5} (CFL 0.05): time part {kdk_time:+.5}");
    assert!(
        euler_time < 0.0 && (euler_time / predicted - 1.0).abs() < 0.25,
        "Euler's time error is the projection's energy loss: {euler_time} against {predicted}"
    );
    assert!(
        kdk_time.abs() < 0.2 * euler_time.abs(),
        "the split kick's time error is a fraction of Euler's: {kdk_time} against {euler_time}"
    );
    assert!(
        kdk_01.abs() < 0.25 * euler_01.abs(),
        "and so is its amplitude error at CFL 0.1: {kdk_01} against {euler_01}"
    );
}

/// Morris et al. (1997), eq. 21: u(y, t) = F/(2 nu) y (L - y)
///   - sum_{n >= 0} 4 F L^2 / (nu pi^3 (2n+1)^3) sin(pi y (2n+1) / L) exp(-(2n+1)^2 pi^2 nu t / L^2).
fn poiseuille_series(y: f64, t: f64, l: f64, nu: f64, f: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let mut u = f / (2.0 * nu) * y * (l - y);
    for n in 0..200 {
        let k = (2 * n + 1) as f64;
        u -= 4.0 * f * l * l / (nu * pi.powi(3) * k.powi(3))
            * (pi * y * k / l).sin()
            * (-(k * k) * pi * pi * nu * t / (l * l)).exp();
    }
    u
}

#[test]
fn poiseuille_start_up_follows_the_series_solution() {
    let case = common::load_case("poiseuille_2d.ron", &[]);
    let (l, nu, f) = (
        1e-3,
        case.fluid.kinematic_viscosity_m2_s,
        case.gravity_m_s2[0],
    );
    let v0 = f * l * l / (8.0 * nu);
    let refs = reference_rows("Poiseuille_startup", "u_centre/v0", "Morris1997");
    assert!(refs.len() >= 4);
    // The series reproduces the tabulated values (so the file and the formula agree).
    for &(t, ratio) in &refs {
        let u = poiseuille_series(0.5 * l, t, l, nu, f);
        assert!(
            (u / v0 - ratio).abs() < 2e-4,
            "series {} vs table {ratio} at t = {t}",
            u / v0
        );
    }
    let mut sim = Simulation::new(&case);
    let mut worst: f64 = 0.0;
    for (t, ratio) in refs
        .into_iter()
        .filter(|(t, _)| *t <= case.time.end_s + 1e-12)
    {
        sim.run_until(t, |_| {}).expect("Poiseuille runs");
        let log = sim.world.resource::<ProbeLog>();
        let col = 1 + log
            .names
            .iter()
            .position(|n| n == "u_centre")
            .expect("probe");
        let u = log.rows.last().expect("rows")[col];
        let err = (u / v0 - ratio).abs() / ratio;
        println!(
            "t = {t}: u_centre/v0 {:.5} (series {ratio}), {:.2} %",
            u / v0,
            100.0 * err
        );
        worst = worst.max(err);
    }
    // Measured 0.02-0.09 % with the case's mirrored wall velocity and normalised Laplacian
    // (6.1 % at t = 0.225 s with zero-velocity walls and Morris's Laplacian as published: the
    // no-slip plane then lies half a spacing outside each plate).
    assert!(worst < 0.005, "worst centreline error {worst}");
    assert_eq!(sim.world.resource::<WallGuard>().events, 0);
}

#[test]
fn periodic_neighbour_search_matches_brute_force_through_the_nearest_image() {
    let case = common::load_case("taylor_green_2d.ron", &[]);
    let grid = case.cell_grid();
    assert!(grid.periodic.axes[0] && grid.periodic.axes[1]);
    assert!((grid.periodic.period_m[0] - 1.0).abs() < 1e-12);
    // Pseudo-random points in the unit square (a fixed LCG), sorted by cell as the gather does.
    let mut state = 12345u64;
    let mut next = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut points: Vec<(u32, DVec2)> = (0..3000)
        .map(|_| {
            let p = DVec2::new(next(), next());
            (grid.linear(grid.cell_of(p)) as u32, p)
        })
        .collect();
    points.sort_by_key(|p| p.0);
    let cells: Vec<u32> = points.iter().map(|p| p.0).collect();
    let positions: Vec<DVec2> = points.iter().map(|p| p.1).collect();
    let mut ranges = vec![(0u32, 0u32); grid.cell_count()];
    for (i, &c) in cells.iter().enumerate() {
        let r = &mut ranges[c as usize];
        if r.1 == 0 {
            r.0 = i as u32;
        }
        r.1 = i as u32 + 1;
    }
    let radius = case.support_radius_m();
    let wants = vec![true; positions.len()];
    let query = isph::gpu::NeighbourQuery {
        positions: DVec2::flatten(&positions),
        dim: 2,
        cell_of: &cells,
        wants: &wants,
        grid: &grid,
        cell_range: &ranges,
        radius_m: radius,
        records: None,
    };
    let list = CpuBackend.neighbour_list(&query).expect("the search fits");
    // Built into a used list (as every step builds into the last one), longer and holding
    // other indices: the same list, so nothing of the old one survives.
    let mut reused = isph::sim_core::resources::NeighbourList::from_parts(
        vec![7; 2 * positions.len()],
        vec![u32::MAX; 2 * list.entries()],
    );
    CpuBackend
        .neighbour_list_into(&query, &mut reused)
        .expect("the search fits");
    assert_eq!((&reused.start, reused.index()), (&list.start, list.index()));
    // And into a shorter one (the list grew since the last step).
    reused.start.truncate(3);
    reused.index_mut().truncate(5);
    CpuBackend
        .neighbour_list_into(&query, &mut reused)
        .expect("the search fits");
    assert_eq!((&reused.start, reused.index()), (&list.start, list.index()));
    let image = |d: f64| d - d.round();
    let mut across = 0;
    for i in 0..positions.len() {
        let mut expected: Vec<u32> = (0..positions.len())
            .filter(|&j| j != i)
            .filter(|&j| {
                let d = positions[i] - positions[j];
                DVec2::new(image(d.x), image(d.y)).length() < radius
            })
            .map(|j| j as u32)
            .collect();
        let mut got = list.of(i).to_vec();
        expected.sort_unstable();
        got.sort_unstable();
        assert_eq!(
            got, expected,
            "neighbours of point {i} at {:?}",
            positions[i]
        );
        across += got
            .iter()
            .filter(|&&j| (positions[i] - positions[j as usize]).length() >= radius)
            .count();
        // The separation every pair loop uses is the nearest image.
        for &j in &got {
            let d = grid
                .periodic
                .separation(positions[i], positions[j as usize]);
            assert!(d.length() < radius);
        }
    }
    assert!(
        across > 100,
        "pairs interact across the periodic boundaries ({across})"
    );
}

/// `time.integrator: KickDriftKick` searches neighbours a second time, after the drift: at
/// the end of each step (no shifting, so nothing moves after that search) the particles are
/// sorted by the cell of their drifted position, and the neighbour list is exactly the
/// nearest-image pairs within the support there.
#[test]
fn kick_drift_kick_searches_neighbours_at_the_drifted_positions() {
    let case = common::load_case(
        "taylor_green_2d.ron",
        &[
            "time.integrator=KickDriftKick",
            "ppe.relaxation=0.0",
            "shifting=None",
        ],
    );
    let radius = case.support_radius_m();
    let grid = case.cell_grid();
    let mut sim = Simulation::new(&case);
    for _ in 0..3 {
        sim.step().expect("a step");
    }
    let a = sim.arrays::<DVec2>();
    let list = sim.world.resource::<NeighbourList>();
    let moved = a
        .position
        .iter()
        .zip(a.velocity.iter())
        .filter(|(_, u)| u.length() > 0.1)
        .count();
    assert!(moved > 1000, "the vortex moves the particles ({moved})");
    for i in 0..a.len() {
        assert_eq!(
            a.cell[i] as usize,
            grid.linear(grid.cell_of(a.position[i])),
            "particle {i} is binned at its position"
        );
        if i > 0 {
            let (c0, c1) = (grid.cell_of(a.position[i - 1]), grid.cell_of(a.position[i]));
            assert!(grid.morton(c0) <= grid.morton(c1), "sorted by Morton code");
        }
        let mut expected: Vec<u32> = (0..a.len())
            .filter(|&j| j != i)
            .filter(|&j| {
                grid.periodic
                    .separation(a.position[i], a.position[j])
                    .length()
                    < radius
            })
            .map(|j| j as u32)
            .collect();
        let mut got = list.of(i).to_vec();
        expected.sort_unstable();
        got.sort_unstable();
        assert_eq!(got, expected, "neighbours of particle {i}");
    }
}
