//! The consistent particle operators against the closed form on disordered particles: the
//! renormalised PPE divergence (`ppe.divergence: Renormalised`) and the normalised viscous
//! Laplacian (`viscous_laplacian: Normalised`). The Taylor-Green field is divergence-free
//! with Laplacian -2 k^2 u; on a jittered lattice the published operators carry an error of
//! the order of the disorder, which does not fall with resolution.

mod common;
use isph::prelude::*;
use isph::systems::analytic::TaylorGreenReference;

/// Deterministic jitter in [-amplitude, amplitude] per axis (a hash of the lattice index).
fn jitter(i: usize, axis: u64, amplitude: f64) -> f64 {
    let mut z = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ axis.wrapping_mul(0xBF58_476D);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    amplitude * (2.0 * (z >> 11) as f64 / (1u64 << 53) as f64 - 1.0)
}

/// How the lattice is disturbed.
#[derive(Clone, Copy)]
enum Disturbance {
    /// None: the perfect lattice.
    Lattice,
    /// Random, a fifth of a spacing per axis.
    Jitter,
    /// Smooth: x -> x + sin(k x) / (10 k), the spacing along x varying by ±10 % (the strain
    /// a vortex puts on the lattice), y unchanged.
    Stretch,
}

/// The Taylor-Green case at `n`^2 particles on a disturbed lattice, with the closed-form
/// velocity at the disturbed positions, after one step.
fn one_step_on_disturbed_lattice(
    n: usize,
    disturbance: Disturbance,
    overrides: &[&str],
) -> (Simulation, f64) {
    let spacing = 1.0 / n as f64;
    let mut o = vec![
        format!("spacing_m={spacing}"),
        "shifting=None".to_string(),
        "ppe.relaxation=0.0".to_string(),
    ];
    o.extend(overrides.iter().map(|s| s.to_string()));
    let o: Vec<&str> = o.iter().map(|s| s.as_str()).collect();
    let case = common::load_case("taylor_green_2d.ron", &o);
    let reference = TaylorGreenReference::from_case(&case).expect("Taylor-Green case");
    let mut positions = Vec::with_capacity(n * n);
    for iy in 0..n {
        for ix in 0..n {
            let i = iy * n + ix;
            let (x, y) = ((ix as f64 + 0.5) * spacing, (iy as f64 + 0.5) * spacing);
            let k = 2.0 * std::f64::consts::PI;
            positions.push(match disturbance {
                Disturbance::Jitter => DVec2::new(
                    x + jitter(i, 1, 0.2 * spacing),
                    y + jitter(i, 2, 0.2 * spacing),
                ),
                Disturbance::Lattice => DVec2::new(x, y),
                Disturbance::Stretch => DVec2::new(x + (k * x).sin() / (10.0 * k), y),
            });
        }
    }
    let velocities: Vec<DVec2> = positions
        .iter()
        .map(|&x| reference.velocity(x, 0.0))
        .collect();
    let mut sim = Simulation::new(&case);
    sim.replace_fluid(&positions, &velocities);
    sim.step().expect("one step");
    let dt = sim.world.resource::<SimClock>().dt_s;
    (sim, dt)
}

/// RMS of the discrete divergence of u* over U k, from the PPE source b = -(rho0 / dt) div u*.
fn relative_divergence(n: usize, divergence: &str) -> f64 {
    let (sim, dt) = one_step_on_disturbed_lattice(
        n,
        Disturbance::Jitter,
        &["viscosity=false", &format!("ppe.divergence={divergence}")],
    );
    let ppe = sim.world.resource::<PpeSystem>();
    let rho0 = 1000.0;
    let k = 2.0 * std::f64::consts::PI;
    let rms = (ppe.rhs.iter().map(|b| b * b).sum::<f64>() / ppe.rhs.len() as f64).sqrt();
    rms * dt / rho0 / k
}

#[test]
fn renormalised_divergence_of_a_solenoidal_field_converges_on_disordered_particles() {
    let difference = [
        relative_divergence(50, "Difference"),
        relative_divergence(100, "Difference"),
    ];
    let renormalised = [
        relative_divergence(50, "Renormalised"),
        relative_divergence(100, "Renormalised"),
    ];
    println!("relative divergence, 50^2 and 100^2: difference form {difference:?}, renormalised {renormalised:?}");
    // Measured: 3.7 % and 3.4 % for the difference form, whose error is the disorder's and
    // does not fall with resolution; 0.36 % and 0.18 % renormalised, exact for linear fields,
    // so the error is the curvature's over a one-sided neighbourhood: first order.
    assert!(difference[1] > 0.7 * difference[0], "{difference:?}");
    assert!(renormalised[0] < 0.2 * difference[0], "{renormalised:?}");
    let order = (renormalised[0] / renormalised[1]).log2();
    assert!(order > 0.8, "observed order {order}");
}

/// Relative L2 error of the viscous acceleration against nu lap u = -2 nu k^2 u.
fn laplacian_error(n: usize, disturbance: Disturbance, support: f64, laplacian: &str) -> f64 {
    let (sim, dt) = one_step_on_disturbed_lattice(
        n,
        disturbance,
        &[
            &format!("viscous_laplacian={laplacian}"),
            &format!("support_over_spacing={support}"),
        ],
    );
    let case = common::load_case("taylor_green_2d.ron", &[]);
    let reference = TaylorGreenReference::from_case(&case).expect("Taylor-Green case");
    let nu = case.fluid.kinematic_viscosity_m2_s;
    let k2 = 2.0 * (2.0 * std::f64::consts::PI).powi(2);
    let a = sim.arrays::<DVec2>();
    let (mut err2, mut ref2) = (0.0, 0.0);
    for i in 0..a.len() {
        // The forces were taken before the corrector moved the particle by dt u (no shifting).
        let x = a.position[i] - a.velocity[i] * dt;
        let exact = reference.velocity(x, 0.0) * (-nu * k2);
        err2 += (a.acceleration[i] - exact).length_squared();
        ref2 += exact.length_squared();
    }
    (err2 / ref2).sqrt()
}

#[test]
fn normalised_viscous_laplacian_converges_where_morris_stalls() {
    use Disturbance::*;
    // On the perfect lattice Morris's sum carries the lattice's second-moment deficit, which
    // does not fall with resolution (measured 3.6 % and 3.4 % at 50^2 and 100^2 with 2.6
    // spacings of support, 1.5 % and 1.1 % with 3.2); the normalised sum is left with the
    // kernel's smoothing error, of second order (0.37 % and 0.093 %; 0.56 % and 0.14 %).
    for support in [2.6, 3.2] {
        let errors = |laplacian: &str| -> Vec<f64> {
            [50, 100]
                .iter()
                .map(|&n| laplacian_error(n, Lattice, support, laplacian))
                .collect()
        };
        let (morris, normalised) = (errors("Morris"), errors("Normalised"));
        println!(
            "lattice, support {support}: viscous acceleration error at 50^2 and 100^2: Morris {morris:?}, normalised {normalised:?}"
        );
        assert!(morris[1] > 0.7 * morris[0], "{morris:?}");
        assert!(
            normalised[1] < 0.5 * morris[1],
            "{morris:?} against {normalised:?}"
        );
        let order = (normalised[0] / normalised[1]).log2();
        assert!(order > 1.5, "observed order {order}");
    }
    // On a lattice stretched along x by ±10 % the second-moment tensor is anisotropic, which
    // a scalar normalisation corrects only in its trace: smaller, but not convergent
    // (measured 11.1 % against 7.8 %).
    let morris = laplacian_error(100, Stretch, 2.6, "Morris");
    let normalised = laplacian_error(100, Stretch, 2.6, "Normalised");
    println!("stretched lattice, 100^2: Morris {morris}, normalised {normalised}");
    assert!(normalised < 0.8 * morris, "{morris} against {normalised}");
}

#[test]
fn least_squares_viscous_laplacian_converges_on_strained_and_jittered_lattices() {
    use Disturbance::*;
    // The LSMPS fit is exact for quadratic fields on any neighbourhood, so what is left is
    // the cubic and quartic Taylor terms: it converges where the scalar normalisation stalls
    // (the stretched lattice), and it is far closer on a randomly jittered one.
    for disturbance in [Lattice, Stretch] {
        let corrected: Vec<f64> = [50, 100]
            .iter()
            .map(|&n| laplacian_error(n, disturbance, 2.6, "Corrected"))
            .collect();
        let normalised = laplacian_error(100, disturbance, 2.6, "Normalised");
        println!("corrected Laplacian at 50^2 and 100^2: {corrected:?} (normalised at 100^2: {normalised})");
        let order = (corrected[0] / corrected[1]).log2();
        assert!(order > 1.5, "observed order {order}");
        if let Stretch = disturbance {
            assert!(
                corrected[1] < normalised,
                "{corrected:?} against {normalised}"
            );
        }
    }
    let jittered = [
        laplacian_error(100, Jitter, 2.6, "Morris"),
        laplacian_error(100, Jitter, 2.6, "Corrected"),
    ];
    println!(
        "jittered lattice, 100^2: Morris {} corrected {}",
        jittered[0], jittered[1]
    );
    assert!(jittered[1] < 0.2 * jittered[0], "{jittered:?}");
}
