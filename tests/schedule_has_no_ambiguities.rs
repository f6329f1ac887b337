//! The time-step schedule builds with ambiguity detection set to error, in 2D and 3D, also
//! with a user force added; and the detection is live: a conflicting system is refused.

mod common;
use isph::prelude::*;

fn push_right(mut arrays: ResMut<ParticleArrays<DVec2>>) {
    arrays.acceleration.iter_mut().for_each(|a| a.x += 1.0);
}

#[test]
fn schedule_has_no_ambiguities() {
    for name in ["dam_break_2d.ron", "hydrostatic_2d.ron", "dam_break_3d.ron"] {
        let mut sim = Simulation::new(&common::load_case(name, &[]));
        sim.initialize().unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    let mut sim = Simulation::new(&common::load_case("dam_break_2d.ron", &[]));
    sim.add_force_system(push_right);
    sim.initialize().expect("a registered force is ordered");
}

#[test]
fn unordered_conflicting_system_is_an_error() {
    let mut sim = Simulation::new(&common::load_case("dam_break_2d.ron", &[]));
    // Same data as the force systems, no order: must be reported.
    sim.schedule.add_systems(push_right.in_set(SimSet::Forces));
    let err = sim.initialize().expect_err("ambiguity must be an error");
    assert!(err.contains("conflicting data access"), "{err}");
}
