//! How long the host's per-particle scans take on 376 k particles (the 240 k fluid-particle
//! 3D dam break's count of every kind), the figures behind `fault::first_where` and
//! `CellGrid::cell_of`'s truncation (BENCHMARKS.md, "The non-finite checks in chunks"):
//! rayon's `position_first` over the values against a serial scan and the chunked scan the
//! checks use; `cell_of` against the same cell by `floor`; the gather's sort keys with each
//! particle's Morton code against its cell's rank from `CellGrid::morton_ranks` (1.9 M
//! positions, the 1 M fluid-particle dam break's count of every kind; BENCHMARKS.md, "The
//! gather's keys by the cells' ranks"); the gather's scan of six columns of change ticks
//! for writes, rayon's `any` against `fault::first_where`'s chunks, and the pair stages'
//! comparison of the positions with the last upload's, rayon's `all` against chunks (not
//! kept: no faster).
//! `cargo run --release -p systems --example scan_probe`

use bevy_ecs::change_detection::Tick;
use rayon::prelude::*;
use sim_core::grid::CellGrid;
use sim_core::prelude::*;
use std::time::Instant;

fn ms(f: &mut dyn FnMut()) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64() * 1e3
}

fn main() {
    let n = 376_000;
    println!("{n} values, {} threads", rayon::current_num_threads());
    let v: Vec<DVec3> = (0..n).map(|i| DVec3::new(i as f64, 1.0, 2.0)).collect();
    for _ in 0..3 {
        let (mut a, mut b, mut c) = (None, None, None);
        let rayon_first = ms(&mut || a = v.par_iter().position_first(|x| !x.is_finite()));
        let serial = ms(&mut || b = v.iter().position(|x| !x.is_finite()));
        let chunked = ms(&mut || c = systems::fault::first_non_finite_vector(&v));
        assert!(a.is_none() && b.is_none() && c.is_none());
        println!(
            "first non-finite of {n} vectors (none): rayon position_first {rayon_first:.2} ms, \
             serial {serial:.2} ms, fault::first_where's chunks {chunked:.2} ms"
        );
    }
    // Positions spread over the 3D dam break's tank, in its grid's cells.
    let grid = CellGrid::new(3, &[0.0; 3], &[1.6, 0.67, 0.6], 0.0125);
    let mut s = 0x2545_f491u64;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s % 1_000_000) as f64 / 1e6
    };
    let x: Vec<DVec3> = (0..n)
        .map(|_| DVec3::new(1.6 * next(), 0.67 * next(), 0.6 * next()))
        .collect();
    let by_floor = |p: DVec3| -> [i32; 3] {
        std::array::from_fn(|k| {
            let f = ((p.axis(k) - grid.origin_m[k]) / grid.cell_size_m).floor();
            if f.is_nan() {
                0
            } else {
                f.clamp(0.0, grid.dims[k] as f64 - 1.0) as i32
            }
        })
    };
    for _ in 0..3 {
        let (mut a, mut b) = (0u64, 0u64);
        let floor = ms(&mut || a = x.iter().map(|p| grid.linear(by_floor(*p)) as u64).sum());
        let trunc = ms(&mut || b = x.iter().map(|p| grid.linear(grid.cell_of(*p)) as u64).sum());
        assert_eq!(a, b, "the same cells");
        println!("cells of {n} positions, serial: by floor {floor:.2} ms, cell_of {trunc:.2} ms");
    }
    // The gather's keys (cell order, entity bits, place) and cells, one thread, over
    // positions already in curve order (as the gather finds last step's).
    let m = 1_900_000;
    let mut x: Vec<DVec3> = (0..m)
        .map(|_| DVec3::new(1.6 * next(), 0.67 * next(), 0.6 * next()))
        .collect();
    x.sort_by_key(|p| grid.morton(grid.cell_of(*p)));
    let rank = grid.morton_ranks();
    let mut by_code = vec![(0u64, 0u64, 0u32); m];
    let mut by_rank = vec![(0u32, 0u64, 0u32); m];
    let mut cell = vec![0u32; m];
    for _ in 0..3 {
        let code = ms(&mut || {
            for (i, ((k, ce), p)) in by_code.iter_mut().zip(&mut cell).zip(&x).enumerate() {
                let c = grid.cell_of(*p);
                *k = (grid.morton(c), 7 * i as u64, i as u32);
                *ce = grid.linear(c) as u32;
            }
        });
        let ranked = ms(&mut || {
            for (i, ((k, ce), p)) in by_rank.iter_mut().zip(&mut cell).zip(&x).enumerate() {
                let c = grid.linear(grid.cell_of(*p));
                *k = (rank[c], 7 * i as u64, i as u32);
                *ce = c as u32;
            }
        });
        assert!(by_code.windows(2).all(|w| w[0] <= w[1]));
        assert!(by_rank.windows(2).all(|w| w[0] <= w[1]), "the same order");
        println!(
            "sort keys of {m} positions, serial: Morton codes ({} B each) {code:.2} ms, \
             cells' ranks ({} B each) {ranked:.2} ms",
            std::mem::size_of_val(&by_code[0]),
            std::mem::size_of_val(&by_rank[0])
        );
    }
    // Six columns of 1.9 M change ticks, none written since the last gather.
    let ticks = vec![Tick::new(100); m];
    let (last_run, this_run) = (Tick::new(200), Tick::new(300));
    let written = |t: &Tick| t.is_newer_than(last_run, this_run);
    // The positions' comparison with the last upload's (equal: every value is compared).
    let flat: Vec<f64> = x.iter().flat_map(|p| p.to_array()).collect();
    let kept = flat.clone();
    for _ in 0..3 {
        let (mut a, mut b) = (false, false);
        let rayon_any = ms(&mut || a = (0..6).any(|_| ticks.par_iter().any(written)));
        let chunks =
            ms(&mut || b = (0..6).any(|_| systems::fault::first_where(&ticks, written).is_some()));
        assert!(!a && !b);
        let (mut c, mut d) = (false, false);
        let rayon_all = ms(&mut || c = kept.par_iter().zip(&flat).all(|(p, q)| p == q));
        let chunked = ms(&mut || {
            d = kept
                .par_chunks(8192)
                .zip(flat.par_chunks(8192))
                .all(|(p, q)| p == q)
        });
        assert!(c && d);
        println!(
            "six columns of {m} change ticks (none written): rayon any {rayon_any:.2} ms, \
             chunks {chunks:.2} ms; {} positions compared (equal): rayon all {rayon_all:.2} \
             ms, chunks {chunked:.2} ms",
            flat.len()
        );
    }
}
