//! Still water, 2 s simulated: pressure along the floor within 2% of rho g H, the water at
//! rest (largest speed below 1% of sqrt(g H)), no particle lost, none outside the tank, and
//! the wall guard never needed.

mod common;
use isph::prelude::*;

#[test]
fn hydrostatic_tank_2d_after_2_seconds() {
    let case = common::load_case("hydrostatic_2d.ron", &[]);
    assert!(case.time.end_s >= 2.0);
    let depth_m = case.fluid_blocks[0].max_m[1];
    let rho_g_h = case.fluid.density_kg_m3 * 9.81 * depth_m;
    let mut sim = Simulation::new(&case);
    let fluid_start = sim.particle_counts.fluid;
    sim.run_until(case.time.end_s, |_| {})
        .expect("run completes");
    assert!((sim.time_s() - 2.0).abs() < 1e-9);

    // The case's own probes, last sample.
    let log = sim.world.resource::<ProbeLog>();
    let last = log.rows.last().expect("probe rows");
    for name in ["p_bottom", "p_floor_quarter"] {
        let col = 1 + log.names.iter().position(|h| h == name).expect("probe");
        let err = (last[col] - rho_g_h).abs() / rho_g_h;
        println!(
            "{name}: {:.1} Pa vs rho g H = {rho_g_h:.1} Pa ({:.2}%)",
            last[col],
            100.0 * err
        );
        assert!(
            err < 0.02,
            "{name}: {} Pa is not within 2% of {rho_g_h} Pa",
            last[col]
        );
    }

    let mut positions = vec![];
    let mut vmax: f64 = 0.0;
    let mut q = sim
        .world
        .query::<(&ParticleKind, &Position<DVec2>, &Velocity<DVec2>)>();
    for (k, x, u) in q.iter(&sim.world) {
        if k.is_fluid() {
            positions.push(x.0);
            vmax = vmax.max(u.0.length());
        }
    }
    assert_eq!(positions.len(), fluid_start, "particle count unchanged");
    let size = &case.tank.size_m;
    for x in &positions {
        assert!(
            x.x >= 0.0 && x.x <= size[0] && x.y >= 0.0,
            "particle outside the tank: {x:?}"
        );
    }
    let limit = 0.01 * (9.81 * depth_m).sqrt();
    println!("largest speed {vmax:.2e} m/s (limit {limit:.2e})");
    assert!(
        vmax < limit,
        "largest speed {vmax} m/s is not below 1% of sqrt(gH) = {limit}"
    );
    assert_eq!(
        sim.world.resource::<WallGuard>().events,
        0,
        "the wall guard fired"
    );

    // Floor pressure at nine points across the tank, corners' neighbours included.
    let arrays = sim.arrays::<DVec2>();
    let grid = sim.world.resource::<GridIndex>();
    let params = sim.world.resource::<SimParams<DVec2>>();
    for k in 1..10 {
        let x = size[0] * k as f64 / 10.0;
        let probe = Probe::Pressure {
            name: "p".into(),
            at_m: vec![x, 0.0],
            on_wall: true,
        };
        let p = isph::systems::output::evaluate_probe(&probe, arrays, grid, params);
        let err = (p - rho_g_h).abs() / rho_g_h;
        println!("floor x = {x:.3} m: {p:.1} Pa ({:.2}%)", 100.0 * err);
        assert!(
            err < 0.02,
            "floor pressure at x = {x}: {p} Pa vs {rho_g_h} Pa"
        );
    }
}

/// Long-run stability: 20 s simulated (40 000 steps of the wave-CFL rule would be the
/// default resolution; here dx = 10 mm, 1,200 fluid particles, about 20,000 steps): the
/// largest speed stays below 1% of sqrt(g H) over the last 5 s, and the free surface does not
/// drift (the water height at mid-tank stays within a third of a spacing of its start).
#[test]
fn hydrostatic_tank_2d_stays_still_for_20_seconds() {
    let case = common::load_case("hydrostatic_2d.ron", &["spacing_m=0.01", "time.end_s=20.0"]);
    let depth_m = case.fluid_blocks[0].max_m[1];
    let limit = 0.01 * (9.81 * depth_m).sqrt();
    let mut sim = Simulation::new(&case);
    let fluid_start = sim.particle_counts.fluid;
    let mut late_vmax: f64 = 0.0;
    sim.run_until(case.time.end_s, |s| {
        if s.time_s() >= 15.0 {
            late_vmax = late_vmax.max(s.world.resource::<StepDiagnostics>().max_speed_m_s);
        }
    })
    .expect("20 s of still water complete");
    println!(
        "{} steps; largest speed over the last 5 s {late_vmax:.2e} m/s (limit {limit:.2e})",
        sim.steps()
    );
    assert!(late_vmax < limit, "still water moves at {late_vmax} m/s");
    let log = sim.world.resource::<ProbeLog>();
    let col = 1 + log.names.iter().position(|n| n == "h_mid").expect("probe");
    let (first, last) = (log.rows[0][col], log.rows.last().expect("rows")[col]);
    let drift = (last - first).abs();
    println!("free surface at mid-tank: {first:.4} m -> {last:.4} m");
    assert!(
        drift < case.spacing_m / 3.0,
        "the free surface drifted by {drift} m"
    );
    assert_eq!(sim.particle_counts.fluid, fluid_start);
    assert_eq!(sim.world.resource::<WallGuard>().events, 0);
}
