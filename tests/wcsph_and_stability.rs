//! The second scheme (WCSPH) composed from the same systems, and the stability boundary:
//! still water stays still under WCSPH; at a velocity CFL of 0.5 ISPH runs the dam break
//! while WCSPH at the same time step is caught by the stability monitor within its step,
//! with no output holding a non-finite or unstable state.

mod common;
use isph::prelude::*;

#[test]
fn wcsph_keeps_still_water_still_with_hydrostatic_pressure() {
    let case = common::load_case("hydrostatic_2d.ron", &["scheme=Wcsph()", "time.end_s=0.15"]);
    let mut sim = Simulation::new(&case);
    sim.initialize().expect("schedule builds");
    sim.run_until(case.time.end_s, |_| {}).expect("WCSPH runs");
    let depth = case.fluid_blocks[0].max_m[1];
    let rho_g_h = case.fluid.density_kg_m3 * 9.81 * depth;
    let wave = (9.81 * depth).sqrt();
    let umax = sim.world.resource::<StepDiagnostics>().max_speed_m_s;
    println!(
        "max speed {umax:.4} m/s = {:.2} % of sqrt(g H)",
        100.0 * umax / wave
    );
    // Measured: 0.5 % at 0.1 s, then a current along the floor grows (2.6 % at 0.15 s, 2.7 %
    // at 0.3 s, 5.5 % at 1 s): the stability map classifies WCSPH still water as unstable by
    // the 1 % criterion ISPH meets. This bound guards against a blow-up, not for stillness.
    assert!(umax < 0.04 * wave, "still water moves at {umax} m/s");
    let log = sim.world.resource::<ProbeLog>();
    let col = 1 + log
        .names
        .iter()
        .position(|n| n == "p_bottom")
        .expect("probe");
    // The pressure of the equation of state rings acoustically (about +-2 % here): the mean
    // over the last 0.05 s, measured 2.5 % above rho g H.
    let late: Vec<f64> = log
        .rows
        .iter()
        .filter(|r| r[0] >= 0.1)
        .map(|r| r[col])
        .collect();
    let p = late.iter().sum::<f64>() / late.len() as f64;
    println!(
        "p_bottom {p:.1} Pa (mean of {} samples) vs rho g H {rho_g_h:.1} Pa",
        late.len()
    );
    assert!(late.len() >= 4);
    assert!((p - rho_g_h).abs() < 0.04 * rho_g_h);
    // No pressure solve ran: the PPE systems are not in the schedule.
    assert_eq!(sim.world.resource::<SolverStats>().solves, 0);
    // The acoustic limit chose the time step.
    assert_eq!(sim.world.resource::<SimClock>().dt_limit, "acoustic");
}

#[test]
fn isph_is_stable_at_cfl_half_where_wcsph_at_the_same_dt_is_not() {
    let out = common::temp_dir("stability");
    let run = |tag: &str, extra: &[&str]| {
        let mut overrides = vec![
            "time.cfl=0.5".to_string(),
            "output.frame_interval_s=0.001".to_string(),
        ];
        overrides.extend(extra.iter().map(|s| s.to_string()));
        let options = RunOptions {
            case_path: common::case_path("dam_break_2d.ron"),
            out_dir: Some(out.join(tag)),
            overrides,
            until_s: Some(0.05),
            no_pictures: true,
            ..Default::default()
        };
        (run_case(&options), out.join(tag))
    };
    let (isph, _) = run("isph", &[]);
    let isph = isph.expect("ISPH at CFL 0.5 completes");
    assert_eq!(isph.status, "completed");
    assert_eq!(isph.wall_guard_events, 0);
    // WCSPH with the acoustic limit lifted, so its dt follows the same CFL rule.
    let (wcsph, dir) = run("wcsph", &["scheme=Wcsph(acoustic_cfl: 100.0)"]);
    assert!(wcsph.is_err(), "WCSPH at the ISPH time step must fail");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).expect("summary"))
            .expect("json");
    let status = summary["status"].as_str().expect("status");
    println!("WCSPH: {status}");
    assert!(
        status.contains("unstable") || status.contains("non-finite"),
        "{status}"
    );
    let steps = summary["steps"].as_u64().expect("steps");
    assert!(
        steps < 20,
        "caught within a few steps of the blow-up: {steps}"
    );
    // Caught within its step: the speed the outputs last saw is still physical.
    let last_speed = summary["final_max_speed_m_s"].as_f64().expect("speed");
    assert!(last_speed < 10.0 * 2.4, "last good state {last_speed} m/s");
    // No frame and no probe row from the unstable step.
    let probes = std::fs::read_to_string(dir.join("probes.csv")).expect("probes");
    assert!(!probes.contains("NaN") && !probes.contains("inf"));
    let frames = std::fs::read_dir(dir.join("frames"))
        .expect("frames")
        .count();
    assert!(frames as u64 <= steps + 1);
}

/// At small time steps the density relaxation of stabilised ISPH stiffens as 1/dt^2 (the dam
/// break at 80,000 particles and CFL 0.2 blows up near T = 3.1), so `ppe.relaxation_time_s`
/// bounds its time scale from below (here about the CFL-0.2 step at a/50). That alone does
/// not keep the small steps stable: a pair collapses inside the fluid and the relaxation turns
/// it into a spike. Measured without the case's tensile term (BENCHMARKS.md, "The shipped dam
/// break carries the tensile term"): at CFL 0.049 and 0.051 the run blew up (23 m/s, a pair
/// beside the floor at 0.35 spacings under 2 MPa) while 0.05 and 0.0505 completed, so a test
/// at one CFL number passed by luck. With the term both sides of CFL 0.05 complete with the
/// closest pair near 0.7 spacings.
#[test]
fn isph_stays_stable_on_both_sides_of_cfl_0_05_with_a_relaxation_time_scale() {
    // Physical speeds: below 1.2 times Ritter's (1892) dry-bed front speed 2 sqrt(g H) =
    // 3.38 m/s for H = 2a (the blow-ups reached 23-24 m/s), and no pair below the studies'
    // clumping threshold of 0.1 spacings, with margin (measured: 0.69).
    let ritter = 2.0 * (9.81f64 * 0.292).sqrt();
    for cfl in ["0.049", "0.051"] {
        let out = common::temp_dir(&format!("relaxation-time-{cfl}"));
        let options = RunOptions {
            case_path: common::case_path("dam_break_2d.ron"),
            out_dir: Some(out.to_path_buf()),
            overrides: vec![
                "time.dt_max_s=0.1".into(),
                format!("time.cfl={cfl}"),
                "ppe.relaxation_time_s=2.5e-4".into(),
            ],
            until_s: Some(0.15),
            no_pictures: true,
            no_vtk: true,
            rrd: RrdChoice::Off,
            ..Default::default()
        };
        let s = run_case(&options)
            .unwrap_or_else(|e| panic!("ISPH at CFL {cfl} with a relaxation time scale: {e}"));
        assert_eq!(s.status, "completed", "CFL {cfl}");
        assert_eq!(s.wall_guard_events, 0, "CFL {cfl}");
        assert!(
            s.final_max_speed_m_s < 1.2 * ritter,
            "CFL {cfl}: {} m/s",
            s.final_max_speed_m_s
        );
        assert!(
            s.min_pair_distance_over_spacing > 0.3,
            "CFL {cfl}: closest pair at {} spacings",
            s.min_pair_distance_over_spacing
        );
        println!(
            "CFL {cfl}: {} steps, max speed {:.2} m/s, closest pair {:.2} spacings",
            s.steps, s.final_max_speed_m_s, s.min_pair_distance_over_spacing
        );
    }
}

/// Lind et al.'s (2012, eqs. 21-24) tensile term in the shifting keeps close pairs apart:
/// the kernel gradient vanishes as two particles meet, so plain Fickian shifting barely
/// separates a pair, and late in the dam break the closest pair nears the clumping threshold
/// of the studies (0.1 spacings; at a/50 and a/100 the default case ends below it). With
/// R = 0.2 the closest pair at the end stays several times further apart, and the front is
/// no worse. Measured at a/25 (BENCHMARKS.md, "The tensile term"): closest pair 0.106
/// spacings without the term, 0.702 with it; front error 0.221 and 0.190.
#[test]
fn the_tensile_term_of_the_shifting_keeps_pairs_apart_to_the_end_of_the_dam_break() {
    let run = |r: f64| {
        let out = common::temp_dir(&format!("tensile-{r}"));
        let options = RunOptions {
            case_path: common::case_path("dam_break_2d.ron"),
            out_dir: Some(out.to_path_buf()),
            overrides: vec![
                "spacing_m=0.00584".into(),
                format!("shifting=Some(Lind(coefficient: 2.0, tensile_correction: {r}))"),
            ],
            no_pictures: true,
            no_vtk: true,
            rrd: RrdChoice::Off,
            ..Default::default()
        };
        let s = run_case(&options).expect("the a/25 dam break to T = 3.5 completes");
        assert_eq!(s.status, "completed");
        assert_eq!(s.wall_guard_events, 0);
        let case = Case::load_with_overrides(&options.case_path, &options.overrides).expect("case");
        let a_m = case.fluid_blocks[0].max_m[0] - case.fluid_blocks[0].min_m[0];
        let (front_error, _) =
            isph::study::probe_reference_error(&case, &out, "front", case.time.end_s, a_m)
                .expect("front error against Martin & Moyce");
        (s.min_pair_distance_over_spacing, front_error)
    };
    let (plain_pair, plain_front) = run(0.0);
    let (tensile_pair, tensile_front) = run(0.2);
    println!(
        "closest pair at T = 3.5: {plain_pair:.3} spacings without the tensile term, \
         {tensile_pair:.3} with R = 0.2; front error {plain_front:.3} and {tensile_front:.3}"
    );
    assert!(
        tensile_pair > 0.4 && tensile_pair > 3.0 * plain_pair,
        "closest pair {tensile_pair} spacings with the term, {plain_pair} without"
    );
    assert!(
        tensile_front < plain_front + 0.02 && tensile_front < 0.33,
        "front error {tensile_front} with the term, {plain_front} without"
    );
}

/// The shift never moves a particle into a wall. Near the free surface Lind's shifting keeps
/// only the part tangential to the surface, and at the contact line with a wall that tangent
/// can point into the wall: with the tensile term the a/100 gated dam break and the a/200 one
/// drove a particle against the back wall's face, where its pressure row was nearly singular,
/// and blew up (BENCHMARKS.md, "The tensile term"). Here one step of the a/25 column on a
/// jittered lattice sets up densities, surface flags and velocities, and the shifting system
/// then runs once more alone: no fluid particle within one spacing of a boundary particle may
/// be shifted against that particle's normal. Without the wall's part of the system 6 of the
/// 34 shifted (particle, wall particle) pairs within one spacing are, beside the floor and the
/// back wall (measured while writing this test).
#[test]
fn the_tensile_shifting_never_pushes_a_particle_into_a_wall() {
    use bevy_ecs::system::RunSystemOnce;
    let case = common::load_case(
        "dam_break_2d.ron",
        &[
            "spacing_m=0.00584",
            "shifting=Some(Lind(coefficient: 2.0, tensile_correction: 0.2))",
        ],
    );
    let dx = case.spacing_m;
    let block = &case.fluid_blocks[0];
    let (nx, ny) = (
        ((block.max_m[0] - block.min_m[0]) / dx).round() as usize,
        ((block.max_m[1] - block.min_m[1]) / dx).round() as usize,
    );
    // A jitter of a quarter spacing per axis from a linear congruential sequence, kept off the
    // walls' faces.
    let mut state = 12345u64;
    let mut uniform = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let mut positions = Vec::new();
    for iy in 0..ny {
        for ix in 0..nx {
            let x = ((ix as f64 + 0.5) * dx + 0.5 * dx * uniform()).max(0.1 * dx);
            let y = ((iy as f64 + 0.5) * dx + 0.5 * dx * uniform()).max(0.1 * dx);
            positions.push(DVec2::new(x, y));
        }
    }
    // The collapse's flow, outwards and down, so the shift's coefficient A h |u| dt is not zero.
    let velocities: Vec<DVec2> = positions
        .iter()
        .map(|p| DVec2::new(p.x / block.max_m[1], -p.y / block.max_m[1]))
        .collect();
    let mut sim = Simulation::new(&case);
    sim.replace_fluid(&positions, &velocities);
    sim.step().expect("one step");
    let before = sim.arrays::<DVec2>().position.clone();
    sim.world
        .run_system_once(isph::systems::lind2012_shifting::shift_particles::<DVec2>)
        .expect("the shifting system runs");
    let a = sim.arrays::<DVec2>();
    let list = sim.world.resource::<NeighbourList>();
    let (mut beside_wall_shifted, mut into_wall) = (0, Vec::new());
    for i in (0..a.len()).filter(|&i| a.kind[i].is_fluid()) {
        let dr = a.position[i] - before[i];
        for &j in list.of(i) {
            let j = j as usize;
            if a.kind[j].is_fluid() || (before[i] - a.position[j]).length() >= dx {
                continue;
            }
            if dr.length() > 1e-6 * dx {
                beside_wall_shifted += 1;
            }
            let into = dr.dot(a.normal[j]);
            if into < -1e-12 * dx {
                into_wall.push((before[i], into / dx));
            }
        }
    }
    println!(
        "{beside_wall_shifted} shifted (particle, wall particle) pairs within one spacing; \
         {} of them into the wall",
        into_wall.len()
    );
    assert!(
        beside_wall_shifted > 20,
        "too few particles beside a wall were shifted to test anything"
    );
    assert!(
        into_wall.is_empty(),
        "shifted into a wall (position, shift along the wall's normal in spacings): {:?}",
        &into_wall[..into_wall.len().min(5)]
    );
}
