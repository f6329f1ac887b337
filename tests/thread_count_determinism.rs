//! The same run on 1 and 2 threads gives identical output, bit for bit.

mod common;
use isph::prelude::*;

fn run(threads: usize, case: &str, steps: usize) -> Vec<(u64, [u64; 3], [u64; 3], u64)> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    pool.install(|| {
        let mut sim = Simulation::new(&common::load_case(case, &[]));
        for _ in 0..steps {
            sim.step().expect("step");
        }
        let bits = |v: &[f64]| {
            let mut b = [0u64; 3];
            for (k, x) in v.iter().enumerate() {
                b[k] = x.to_bits();
            }
            b
        };
        let mut out = vec![];
        if sim.dimension == 2 {
            let mut q = sim
                .world
                .query::<(Entity, &Position<DVec2>, &Velocity<DVec2>, &Pressure)>();
            for (e, x, u, p) in q.iter(&sim.world) {
                out.push((
                    e.to_bits(),
                    bits(&x.0.to_array()),
                    bits(&u.0.to_array()),
                    p.0.to_bits(),
                ));
            }
        } else {
            let mut q = sim
                .world
                .query::<(Entity, &Position<DVec3>, &Velocity<DVec3>, &Pressure)>();
            for (e, x, u, p) in q.iter(&sim.world) {
                out.push((
                    e.to_bits(),
                    bits(&x.0.to_array()),
                    bits(&u.0.to_array()),
                    p.0.to_bits(),
                ));
            }
        }
        out.sort_unstable();
        out
    })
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
