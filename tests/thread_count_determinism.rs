//! The same run on 1 and 2 threads gives identical output, bit for bit.

mod common;
use isph::prelude::*;

fn run(threads: usize, case: &str, steps: usize) -> Vec<StateBits> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    pool.install(|| {
        let mut sim = Simulation::new(&common::load_case(case, &[]));
        for _ in 0..steps {
            sim.step().expect("step");
        }
        let mut out = if sim.dimension == 2 {
            state_bits::<DVec2>(&mut sim)
        } else {
            state_bits::<DVec3>(&mut sim)
        };
        out.sort_unstable();
        out
    })
}

type StateBits = (u64, Vec<u64>, Vec<u64>, u64);

/// Every particle's entity, position, velocity and pressure as raw bits.
fn state_bits<V: Vector>(sim: &mut Simulation) -> Vec<StateBits> {
    let bits = |v: V| v.to_vec().iter().map(|x| x.to_bits()).collect::<Vec<u64>>();
    let mut q = sim
        .world
        .query::<(Entity, &Position<V>, &Velocity<V>, &Pressure)>();
    q.iter(&sim.world)
        .map(|(e, x, u, p)| (e.to_bits(), bits(x.0), bits(u.0), p.0.to_bits()))
        .collect()
}

#[test]
fn thread_count_determinism_2d() {
    let one = run(1, "dam_break_2d.ron", 40);
    let two = run(2, "dam_break_2d.ron", 40);
    assert_eq!(one.len(), two.len());
    assert!(one == two, "1 and 2 threads differ");
}

#[test]
fn thread_count_determinism_3d() {
    assert!(
        run(1, "dam_break_3d.ron", 10) == run(2, "dam_break_3d.ron", 10),
        "1 and 2 threads differ"
    );
}
