//! A new physics system in one file plus one registration line: a uniform "wind" body force
//! that pushes the fluid of the 2D dam break along +x.
//!
//! Run: `cargo run --release --example custom_force`

use isph::prelude::*;

/// The whole physics system: add a body acceleration to every fluid particle.
/// Force systems work on the packed arrays of the step (`ParticleArrays`) and add to
/// `acceleration`; they run in `SimSet::Forces` in the order they were added.
fn wind_force(mut arrays: ResMut<ParticleArrays<DVec2>>) {
    let wind_m_s2 = DVec2::new(2.0, 0.0);
    let a = &mut *arrays;
    for (acc, kind) in a.acceleration.iter_mut().zip(&a.kind) {
        if kind.is_fluid() {
            *acc += wind_m_s2;
        }
    }
}

/// Mean fluid x-velocity after `steps` steps, with or without the wind.
fn mean_x_velocity(with_wind: bool, steps: usize) -> f64 {
    let case_path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/cases/dam_break_2d.ron");
    let case = Case::load(&case_path).expect("case loads");
    let mut sim = Simulation::new(&case);
    if with_wind {
        sim.add_force_system(wind_force); // <- the one registration line
    }
    for _ in 0..steps {
        sim.step().expect("step");
    }
    let mut q = sim.world.query::<(&ParticleKind, &Velocity<DVec2>)>();
    let (sum, n) = q
        .iter(&sim.world)
        .filter(|(k, _)| k.is_fluid())
        .fold((0.0, 0usize), |(s, n), (_, u)| (s + u.0.x, n + 1));
    sum / n as f64
}

fn main() {
    let steps = 20;
    let (calm, windy) = (mean_x_velocity(false, steps), mean_x_velocity(true, steps));
    println!("mean fluid x-velocity after {steps} steps: {calm:.4} m/s without wind, {windy:.4} m/s with wind");
}

#[test]
fn wind_force_accelerates_the_fluid() {
    let steps = 10;
    let calm = mean_x_velocity(false, steps);
    let windy = mean_x_velocity(true, steps);
    // Without pressure the added velocity would be 2 m/s^2 times the elapsed time; the walls
    // hold part of it back, so require a clear but partial effect.
    assert!(
        windy > calm + 1e-3,
        "wind must push the fluid: {windy} vs {calm}"
    );
}
