//! The search for fluid groups cut off from the free surface
//! (`free_surface::anchor_detached_groups`): it marks exactly the fluid particles that no
//! path of fluid neighbours joins to a free-surface particle, walls do not join groups, and
//! the result is a serial breadth-first search's on any number of threads.

mod common;
use isph::prelude::*;
use isph::systems::free_surface::anchor_detached_groups;
use std::collections::VecDeque;

/// Particles at `points` (`wall[i]`: a wall particle), none flagged free surface, with
/// their neighbour list within `radius` by brute force.
fn particles(
    points: &[[f64; 2]],
    wall: &[bool],
    radius: f64,
) -> (ParticleArrays<DVec2>, NeighbourList) {
    common::anchor_scene(points, wall, &vec![false; points.len()], radius)
}

/// The reference: a serial breadth-first search from the free surface through fluid.
fn unreachable_fluid(a: &ParticleArrays<DVec2>, list: &NeighbourList) -> Vec<bool> {
    let n = a.len();
    let mut reached: Vec<bool> = (0..n)
        .map(|i| a.kind[i].is_fluid() && a.free_surface[i])
        .collect();
    let mut queue: VecDeque<usize> = (0..n).filter(|&i| reached[i]).collect();
    while let Some(i) = queue.pop_front() {
        for &j in list.of(i) {
            let j = j as usize;
            if !reached[j] && a.kind[j].is_fluid() {
                reached[j] = true;
                queue.push_back(j);
            }
        }
    }
    (0..n)
        .map(|i| a.kind[i].is_fluid() && !reached[i])
        .collect()
}

#[test]
fn groups_cut_off_from_the_surface_are_marked_and_walls_join_nothing() {
    let mut points = Vec::new();
    let mut wall = Vec::new();
    let mut block = |x0: f64, nx: usize, ny: usize, is_wall: bool| {
        for i in 0..nx {
            for j in 0..ny {
                points.push([x0 + i as f64, j as f64]);
                wall.push(is_wall);
            }
        }
    };
    block(0.0, 10, 10, false); // A: 100 fluid, its top row on the surface
    block(10.0, 3, 1, true); // walls at x = 10, 11, 12 on the floor
    block(13.0, 3, 3, false); // C: 9 fluid, touching A only through the walls
    block(20.0, 4, 4, false); // B: 16 fluid, alone
    let (mut a, list) = particles(&points, &wall, 1.5);
    for i in 0..100 {
        a.free_surface[i] = i % 10 == 9; // y = 9
    }
    let marked = anchor_detached_groups(&mut a, &list);
    assert_eq!(marked, 9 + 16);
    for i in 0..a.len() {
        let expected = match i {
            0..=99 => i % 10 == 9,
            100..=102 => false, // walls are never surface
            _ => true,
        };
        assert_eq!(
            a.free_surface[i], expected,
            "particle {i} at {:?}",
            points[i]
        );
    }
    // No surface at all (a closed domain): nothing is marked.
    let (mut closed, list) = particles(&points, &wall, 1.5);
    assert_eq!(anchor_detached_groups(&mut closed, &list), 0);
    assert!(closed.free_surface.iter().all(|f| !f));
}

#[test]
fn the_parallel_search_marks_what_a_serial_search_leaves_unreached() {
    // Random points in a box with gaps: many groups, long thin paths, some surface flags.
    let mut next = common::xorshift(0x2545f4914f6cdd1du64);
    for threads in [1, 2, 4] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("thread pool");
        let n = 3000;
        let points: Vec<[f64; 2]> = (0..n).map(|_| [40.0 * next(), 40.0 * next()]).collect();
        let wall: Vec<bool> = (0..n).map(|_| next() < 0.1).collect();
        let (mut a, list) = particles(&points, &wall, 1.0);
        for i in 0..n {
            a.free_surface[i] = !wall[i] && next() < 0.01;
        }
        let expected = unreachable_fluid(&a, &list);
        let before = a.free_surface.clone();
        let marked = pool.install(|| anchor_detached_groups(&mut a, &list));
        assert_eq!(marked, expected.iter().filter(|e| **e).count());
        assert!(
            marked > 50 && marked < n / 2,
            "a test with groups of both kinds: {marked}"
        );
        for i in 0..n {
            assert_eq!(a.free_surface[i], before[i] || expected[i], "particle {i}");
        }
    }
}
