//! A run that goes non-finite stops at once, naming the step, the stage and the first bad
//! particle; the state of the last good step stays in the components.

mod common;
use isph::prelude::*;

#[derive(Resource)]
struct PoisonAtStep(u64);

fn poison(mut arrays: ResMut<ParticleArrays<DVec2>>, clock: Res<SimClock>, at: Res<PoisonAtStep>) {
    if clock.step + 1 == at.0 {
        if let Some(i) = arrays.kind.iter().position(|k| k.is_fluid()) {
            arrays.acceleration[i] = DVec2::new(f64::NAN, 0.0);
        }
    }
}

#[test]
fn non_finite_run_stops_naming_step_stage_and_particle() {
    let mut sim = Simulation::new(&common::load_case("dam_break_2d.ron", &[]));
    sim.world.insert_resource(PoisonAtStep(4));
    sim.add_force_system(poison);
    for _ in 0..3 {
        sim.step().expect("good steps");
    }
    let before: Vec<DVec2> = {
        let mut q = sim.world.query::<(&ParticleKind, &Position<DVec2>)>();
        q.iter(&sim.world)
            .filter(|(k, _)| k.is_fluid())
            .map(|(_, p)| p.0)
            .collect()
    };
    let fault = sim.step().expect_err("step 4 is poisoned");
    assert_eq!(fault.step, 4);
    assert_eq!(fault.stage, "predictor");
    assert!(
        fault.message.contains("particle") && fault.message.contains("Fluid"),
        "{}",
        fault.message
    );
    // Nothing later in the step ran: components still hold step 3.
    let after: Vec<DVec2> = {
        let mut q = sim.world.query::<(&ParticleKind, &Position<DVec2>)>();
        q.iter(&sim.world)
            .filter(|(k, _)| k.is_fluid())
            .map(|(_, p)| p.0)
            .collect()
    };
    assert_eq!(before, after);
    assert_eq!(sim.steps(), 3);
    assert!(sim.step().is_err(), "a faulted simulation stays stopped");
}
