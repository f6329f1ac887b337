//! Each device kernel against the CPU backend on random data. f32 on the device: the stated
//! tolerances are relative to the sum of absolute terms (what f32 rounding scales with).
//! Without an adapter the tests print SKIPPED and pass, unless ISPH_REQUIRE_GPU is set (the
//! test command sets it after installing Mesa's software Vulkan driver), where they fail.

use gpu::device::pcg::{DevicePcg, DevicePreconditioner};
use gpu::device::SpmvLayout;
use gpu::{ComputeBackend, CpuBackend, NeighbourQuery, WgpuBackend};
use sim_core::grid::CellGrid;
use sim_core::linalg::CsrMatrix;

fn device() -> Option<WgpuBackend> {
    match WgpuBackend::shared() {
        Ok(b) => {
            eprintln!("device: {}", b.context().describe());
            Some(b)
        }
        Err(e) => {
            if std::env::var_os("ISPH_REQUIRE_GPU").is_some() {
                panic!("ISPH_REQUIRE_GPU is set, but there is no GPU backend: {e}");
            }
            eprintln!("SKIPPED: no GPU adapter ({e})");
            None
        }
    }
}

/// xorshift64*: reproducible random numbers without a dependency.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn vec(&mut self, n: usize) -> Vec<f64> {
        (0..n).map(|_| 2.0 * self.next() - 1.0).collect()
    }
}

#[test]
fn reductions_and_vector_updates_match_the_cpu() {
    let Some(gpu) = device() else { return };
    let cpu = CpuBackend;
    let mut rng = Rng(7);
    // Over one dispatch axis of threads (the folded 2D launch) and an odd length.
    for n in [1, 255, 257, 100_003, 5_000_001] {
        let (a, b) = (rng.vec(n), rng.vec(n));
        let scale: f64 = a.iter().zip(&b).map(|(x, y)| (x * y).abs()).sum();
        let waited_s = gpu.context().device_wait_s();
        let (d_gpu, d_cpu) = (gpu.dot(&a, &b), cpu.dot(&a, &b));
        // The dot's submit and readback are counted as time in the device's hands.
        assert!(
            gpu.context().device_wait_s() > waited_s,
            "n = {n}: no wait counted"
        );
        assert!(
            (d_gpu - d_cpu).abs() <= 1e-5 * scale,
            "n = {n}: dot {d_gpu} against {d_cpu} (scale {scale})"
        );
        if n > 200_000 {
            continue; // the elementwise kernels are checked on the smaller lengths
        }
        let mut y_gpu = b.clone();
        let mut y_cpu = b.clone();
        gpu.axpy(0.37, &a, &mut y_gpu);
        cpu.axpy(0.37, &a, &mut y_cpu);
        close(&y_gpu, &y_cpu, 1e-6, "axpy");
        gpu.xpby(&a, -1.25, &mut y_gpu);
        cpu.xpby(&a, -1.25, &mut y_cpu);
        close(&y_gpu, &y_cpu, 1e-6, "xpby");
        gpu.hadamard(&a, &b, &mut y_gpu);
        cpu.hadamard(&a, &b, &mut y_cpu);
        close(&y_gpu, &y_cpu, 1e-6, "hadamard");
    }
}

fn close(x: &[f64], y: &[f64], tol: f64, what: &str) {
    for (i, (a, b)) in x.iter().zip(y).enumerate() {
        assert!(
            (a - b).abs() <= tol * (1.0 + b.abs()),
            "{what}[{i}]: {a} against {b}"
        );
    }
}

/// A random sparse matrix with `per_row` entries per row (and a dominant diagonal).
fn random_matrix(rng: &mut Rng, rows: usize, per_row: usize) -> CsrMatrix {
    let mut m = CsrMatrix {
        rows,
        row_start: vec![0],
        ..Default::default()
    };
    for r in 0..rows {
        let mut cols: Vec<u32> = (0..per_row)
            .map(|_| (rng.next() * rows as f64) as u32 % rows as u32)
            .collect();
        cols.push(r as u32);
        cols.sort_unstable();
        cols.dedup();
        for c in cols {
            m.col.push(c);
            m.val.push(if c as usize == r {
                per_row as f64 + 1.0
            } else {
                rng.next() - 1.0
            });
        }
        m.row_start.push(m.col.len());
    }
    m
}

#[test]
fn sparse_products_match_the_cpu() {
    let Some(gpu) = device() else { return };
    let mut rng = Rng(11);
    // 1,000 rows: not a whole number of 32-row slices; 60,000 rows x 60: past one dispatch
    // axis for the 8-threads-per-row kernel.
    for (rows, per_row) in [(1, 1), (1000, 20), (60_000, 60)] {
        let a = random_matrix(&mut rng, rows, per_row);
        let x = rng.vec(rows);
        let mut y_cpu = vec![0.0; rows];
        CpuBackend.spmv(&a, &x, &mut y_cpu);
        let mut y_csr = vec![0.0; rows];
        for layout in [
            SpmvLayout::Csr,
            SpmvLayout::SlicedEll,
            SpmvLayout::VectorCsr,
        ] {
            let mut whole = WgpuBackend::new(gpu.context().clone());
            whole.spmv_layout = layout;
            let mut y_gpu = vec![0.0; rows];
            whole.spmv(&a, &x, &mut y_gpu);
            // Split into row blocks of at most 5,000 stored entries (as a matrix beyond one
            // binding is): the same products, bit for bit.
            let mut split = WgpuBackend::new(gpu.context().clone());
            split.spmv_layout = layout;
            split.max_block_words = Some(5000);
            let mut y_split = vec![0.0; rows];
            split.spmv(&a, &x, &mut y_split);
            assert_eq!(y_split, y_gpu, "{layout:?}, {rows} rows: split matrix");
            for r in 0..rows {
                let scale: f64 = (a.row_start[r]..a.row_start[r + 1])
                    .map(|k| (a.val[k] * x[a.col[k] as usize]).abs())
                    .sum();
                assert!(
                    (y_gpu[r] - y_cpu[r]).abs() <= 1e-6 * scale,
                    "{layout:?}, row {r} of {rows}: {} against {}",
                    y_gpu[r],
                    y_cpu[r]
                );
            }
            if layout == SpmvLayout::Csr {
                y_csr = y_gpu;
            } else {
                let same = y_gpu.iter().zip(&y_csr).filter(|(a, b)| a == b).count();
                println!("{layout:?}, {rows} rows: {same} rows bit-identical to CSR");
            }
        }
    }
}

/// The sliced layout on the host: every nonzero lands at slice start + 32 j + lane, and the
/// padding is column 0 with value 0, so the stored entries are each slice's longest row times 32.
#[test]
fn sliced_ell_places_every_entry_and_pads_with_zeros() {
    let mut rng = Rng(5);
    let a = random_matrix(&mut rng, 100, 7);
    let (starts, col, val) = gpu::device::sliced_ell(&a, 0, a.rows);
    assert_eq!(starts.len(), 100usize.div_ceil(32) + 1);
    let mut placed = 0;
    for s in 0..starts.len() - 1 {
        let rows = (32 * s)..(32 * (s + 1)).min(a.rows);
        let longest = rows
            .clone()
            .map(|r| a.row_start[r + 1] - a.row_start[r])
            .max()
            .unwrap();
        assert_eq!(starts[s + 1] - starts[s], 32 * longest as u32, "slice {s}");
        for lane in 0..32 {
            let r = 32 * s + lane;
            let len = if r < a.rows {
                a.row_start[r + 1] - a.row_start[r]
            } else {
                0
            };
            for j in 0..longest {
                let k = starts[s] as usize + 32 * j + lane;
                if j < len {
                    let kc = a.row_start[r] + j;
                    assert_eq!((col[k], val[k]), (a.col[kc], a.val[kc] as f32), "row {r}");
                    placed += 1;
                } else {
                    assert_eq!((col[k], val[k]), (0, 0.0), "padding of row {r}");
                }
            }
        }
    }
    assert_eq!(placed, a.col.len());
}

/// Random particles, cell-sorted as the neighbour search sorts them.
fn sorted_particles(
    rng: &mut Rng,
    grid: &CellGrid,
    n: usize,
    size: [f64; 3],
) -> (Vec<f64>, Vec<u32>, Vec<(u32, u32)>) {
    let dim = grid.dim;
    let points = (0..n)
        .map(|_| {
            (0..dim)
                .map(|k| grid.origin_m[k] + rng.next() * size[k])
                .collect()
        })
        .collect();
    sorted_points(grid, points)
}

/// `points` (`grid.dim` coordinates each) sorted by cell: (positions, cells, cell ranges).
fn sorted_points(grid: &CellGrid, points: Vec<Vec<f64>>) -> (Vec<f64>, Vec<u32>, Vec<(u32, u32)>) {
    let dim = grid.dim;
    let n = points.len();
    let mut pts: Vec<(u32, Vec<f64>)> = points
        .into_iter()
        .map(|p| {
            let c = match dim {
                2 => grid.cell_of(glam::DVec2::new(p[0], p[1])),
                _ => grid.cell_of(glam::DVec3::new(p[0], p[1], p[2])),
            };
            (grid.linear(c) as u32, p)
        })
        .collect();
    pts.sort_by_key(|a| a.0);
    let mut ranges = vec![(0u32, 0u32); grid.cell_count()];
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j < n && pts[j].0 == pts[i].0 {
            j += 1;
        }
        ranges[pts[i].0 as usize] = (i as u32, j as u32);
        i = j;
    }
    let cells = pts.iter().map(|p| p.0).collect();
    let pos = pts.into_iter().flat_map(|p| p.1).collect();
    (pos, cells, ranges)
}

/// |r_i - r_j| in f64, the minimum image on the grid's periodic axes.
fn distance(grid: &CellGrid, pos: &[f64], i: usize, j: usize) -> f64 {
    separation(grid, pos, i, j)
        .iter()
        .map(|d| d * d)
        .sum::<f64>()
        .sqrt()
}

/// r_i - r_j, the minimum image on periodic axes (zero past `grid.dim`).
fn separation(grid: &CellGrid, pos: &[f64], i: usize, j: usize) -> [f64; 3] {
    let dim = grid.dim;
    let mut d = [0.0; 3];
    for k in 0..dim {
        d[k] = pos[i * dim + k] - pos[j * dim + k];
        if grid.periodic.axes[k] {
            let l = grid.periodic.period_m[k];
            d[k] -= l * (d[k] / l).round();
        }
    }
    d
}

/// Pairs placed a few millionths of the radius inside or outside it, across a grid of
/// 4,000 cells (and across its periodic boundary): the device classes every one as the
/// CPU's f64 does. Coordinates taken relative to the grid origin carried about 1e-7 of the
/// grid's 40 m there, 3e-5 of the radius, and classed many of these pairs wrongly (run and
/// seen); relative to each particle's own cell they carry 1e-7 of a cell.
#[test]
fn pairs_a_hair_from_the_radius_far_from_the_origin_are_classed_as_on_the_cpu() {
    let Some(gpu) = device() else { return };
    let mut rng = Rng(11);
    let h = 0.01;
    for periodic in [false, true] {
        let mut grid = CellGrid::new(2, &[0.0, 0.0], &[40.0, 0.05], h);
        if periodic {
            grid = grid.with_periodic([true, false, false]);
        }
        let length = grid.dims[0] as f64 * h;
        let mut points: Vec<Vec<f64>> = Vec::new();
        let mut placed = [0usize; 2];
        for k in 0..600 {
            // Half the pairs a hair inside the radius, half a hair outside.
            let inside = k % 2 == 0;
            let hair = (1.0 + 4.0 * rng.next()) * 1e-6;
            let r = h * if inside { 1.0 - hair } else { 1.0 + hair };
            let theta = 2.0 * std::f64::consts::PI * rng.next();
            // Every twentieth pair straddles the right-hand end (periodic: across the
            // boundary).
            let x = if k % 20 == 0 {
                length - 0.5 * h * rng.next()
            } else {
                0.02 + rng.next() * (length - 0.04)
            };
            let a = [x, 0.015 + 0.02 * rng.next()];
            let mut b = [a[0] + r * theta.cos().abs(), a[1] + r * theta.sin()];
            if b[0] >= length {
                if !periodic {
                    continue;
                }
                b[0] -= length;
            }
            points.push(a.to_vec());
            points.push(b.to_vec());
            placed[usize::from(inside)] += 1;
        }
        let n = points.len();
        let (pos, cells, ranges) = sorted_points(&grid, points);
        let wants = vec![true; n];
        let query = NeighbourQuery {
            positions: &pos,
            dim: 2,
            cell_of: &cells,
            wants: &wants,
            grid: &grid,
            cell_range: &ranges,
            radius_m: h,
            records: None,
        };
        let cpu = CpuBackend.neighbour_list(&query).expect("the search fits");
        let dev = gpu.neighbour_list(&query).expect("the search fits");
        // The CPU found the pairs placed inside, each from both ends (and those that chance
        // put together, mostly among the pairs at the end).
        let cpu_pairs = cpu.entries();
        assert!(
            cpu_pairs >= 2 * placed[1],
            "periodic {periodic}: {cpu_pairs} list entries for {} pairs inside",
            placed[1]
        );
        if periodic {
            assert!(placed[1] > 250, "{} pairs inside", placed[1]);
        }
        // The same search with its coordinates formed on the device from the pair stages'
        // records (split positions relative to the origin, 4,000 cells away at the far
        // end): each cell's corner is split too, so the offsets keep a cell's digits, where
        // f32 corners would keep the grid's (2e-4 of the radius at the far end).
        let from_records = WgpuBackend::new(gpu.context().clone());
        from_records.keep_neighbour_lists();
        let volume = vec![1e-6; n];
        let kind = vec![sim_core::components::ParticleKind::Fluid; n];
        let rec = from_records
            .neighbour_list(&NeighbourQuery {
                records: Some(gpu::SearchRecords {
                    volume_m3: &volume,
                    kind: &kind,
                }),
                ..query
            })
            .expect("the search fits");
        for (name, list) in [("uploaded coordinates", &dev), ("the records", &rec)] {
            let wrong: Vec<(usize, &[u32], &[u32])> = (0..n)
                .filter(|&i| cpu.of(i) != list.of(i))
                .map(|i| (i, cpu.of(i), list.of(i)))
                .collect();
            assert!(
                wrong.is_empty(),
                "periodic {periodic}, from {name}: {} of {n} particles' lists differ from \
                 the CPU's, first {:?}",
                wrong.len(),
                wrong.first()
            );
        }
    }
}

#[test]
fn neighbour_lists_match_the_cpu_within_f32_of_the_radius() {
    let Some(gpu) = device() else { return };
    let mut rng = Rng(3);
    let h = 0.1;
    // 2D periodic in x (with an origin away from zero), and 3D with walls.
    let cases = [
        (
            CellGrid::new(2, &[0.0, 5.0], &[1.0, 6.0], h).with_periodic([true, false, false]),
            4000,
            [1.0, 1.0, 0.0],
        ),
        (
            CellGrid::new(3, &[0.0, 0.0, 0.0], &[0.6, 0.5, 0.4], h),
            6000,
            [0.6, 0.5, 0.4],
        ),
        (
            CellGrid::new(3, &[0.0, 0.0, 0.0], &[0.3, 0.3, 0.2], h),
            1500,
            [0.3, 0.3, 0.2],
        ),
    ];
    // One backend that keeps its builds' lists, and so the search's input and count
    // arrays, for all three cases in turn: they grow (4,000 2D particles, then 6,000 3D)
    // and shrink (1,500, on a smaller grid), and each build must be this case's alone.
    let across = WgpuBackend::new(gpu.context().clone());
    across.keep_neighbour_lists();
    for (grid, n, size) in cases {
        let (pos, cells, ranges) = sorted_particles(&mut rng, &grid, n, size);
        let wants: Vec<bool> = (0..n).map(|i| i % 5 != 0).collect();
        let dim = grid.dim;
        let query = NeighbourQuery {
            positions: &pos,
            dim,
            cell_of: &cells,
            wants: &wants,
            grid: &grid,
            cell_range: &ranges,
            radius_m: h,
            records: None,
        };
        let cpu = CpuBackend.neighbour_list(&query).expect("the search fits");
        let dev = gpu.neighbour_list(&query).expect("the search fits");
        assert_eq!(dev.start.len(), n + 1);
        // `across` forms its coordinates from the pair stages' records (kinds as the
        // wants), on this case's grid: the corners of the last grid would give other lists.
        let volume = vec![1e-3; n];
        let kind: Vec<sim_core::components::ParticleKind> = wants
            .iter()
            .map(|&w| {
                if w {
                    sim_core::components::ParticleKind::Fluid
                } else {
                    sim_core::components::ParticleKind::Wall
                }
            })
            .collect();
        let kept_arrays = across
            .neighbour_list(&NeighbourQuery {
                records: Some(gpu::SearchRecords {
                    volume_m3: &volume,
                    kind: &kind,
                }),
                ..query
            })
            .expect("the search fits");
        assert_eq!(
            (&kept_arrays.start, kept_arrays.index()),
            (&dev.start, dev.index()),
            "{n} particles: a build from the records, into the search arrays of earlier builds"
        );
        // Filled in blocks of at most 3,000 indices: the same list.
        let mut split = WgpuBackend::new(gpu.context().clone());
        split.max_block_words = Some(3000);
        let blocks = split.neighbour_list(&query).expect("the search fits");
        assert_eq!(blocks.start, dev.start);
        assert_eq!(blocks.index(), dev.index());
        // Read back into a used list (as every step builds into the last one), longer and
        // holding other values, or shorter: the same list, nothing of the old one left.
        for (starts, indices) in [(2 * (n + 1), 2 * dev.entries()), (3, 5)] {
            let mut reused = sim_core::resources::NeighbourList::from_parts(
                vec![7; starts],
                vec![u32::MAX; indices],
            );
            split
                .neighbour_list_into(&query, &mut reused)
                .expect("the search fits");
            assert_eq!((&reused.start, reused.index()), (&dev.start, dev.index()));
        }
        // A backend whose builds a device stage reads (`resident_list` asks, as the
        // matrix-free operator does) leaves the index on the device: it comes to the host
        // only on the first read. A build into another list first reads the earlier list's
        // index to the host (the device's copy is overwritten; without that, the read below
        // would find another build there); a copy of a deferred list is the whole list.
        // (Byte counts are checked only from below: other tests share the device.)
        let kept = WgpuBackend::new(gpu.context().clone());
        kept.resident_list(&dev);
        let first = kept.neighbour_list(&query).expect("the search fits");
        assert!(
            !first.index_on_host(),
            "the index was read back at the build"
        );
        assert!(kept.resident_list(&first).is_some());
        let mut other_wants = wants.clone();
        other_wants[1] = !other_wants[1];
        let other = NeighbourQuery {
            wants: &other_wants,
            ..query
        };
        let second = kept.neighbour_list(&other).expect("the search fits");
        assert!(!second.index_on_host() && !first.index_on_host());
        assert_eq!(
            first.index(),
            dev.index(),
            "the first list, read after the second build"
        );
        let second_cpu = CpuBackend.neighbour_list(&other).expect("the search fits");
        let before = gpu.context().transferred();
        let copy = second.clone();
        let index_bytes = 4 * second.entries() as u64;
        assert!((gpu.context().transferred() - before).to_host_bytes >= index_bytes);
        assert!(copy.index_on_host() && second.index_on_host());
        assert_eq!(copy.start, second_cpu.start);
        assert_eq!(copy.entries(), second_cpu.entries());
        assert_eq!(copy, second);
        // A list built into again drops its deferred index unread.
        let mut again = kept.neighbour_list(&other).expect("the search fits");
        kept.neighbour_list_into(&query, &mut again)
            .expect("the search fits");
        assert!(!again.index_on_host());
        assert_eq!((&again.start, again.index()), (&dev.start, dev.index()));
        // A list changed in place is fetched first, and no longer claims a device copy.
        let mut changed = kept.neighbour_list(&query).expect("the search fits");
        assert!(changed.device_tag != 0 && !changed.index_on_host());
        assert_eq!(changed.index_mut().as_slice(), dev.index());
        assert_eq!(changed.device_tag, 0);
        assert!(kept.resident_list(&changed).is_none());
        let mut pairs = 0;
        let mut borderline = 0;
        for i in 0..n {
            let (a, b) = (cpu.of(i), dev.of(i));
            // Both in strictly ascending order, which the PPE's rows rely on.
            for (list, which) in [(a, "CPU"), (b, "device")] {
                assert!(
                    list.windows(2).all(|w| w[0] < w[1]),
                    "particle {i}: the {which} list is not ascending"
                );
            }
            pairs += a.len();
            if a == b {
                continue;
            }
            // Only pairs within f32 rounding of the radius may differ.
            let sym: Vec<u32> = a
                .iter()
                .filter(|j| !b.contains(j))
                .chain(b.iter().filter(|j| !a.contains(j)))
                .copied()
                .collect();
            for j in sym {
                let r = distance(&grid, &pos, i, j as usize);
                assert!(
                    (r - h).abs() < 1e-5 * h,
                    "particle {i}: neighbour {j} at {r} differs (radius {h})"
                );
                borderline += 1;
            }
        }
        assert!(
            pairs > 10 * n,
            "{pairs} pairs: the test should have many neighbours"
        );
        assert!(borderline < 5, "{borderline} borderline pairs");
    }
}

/// A device too small for the search's arrays (a context of its own, its binding limit
/// lowered to 8 KiB) gives an error naming the array and the limit, not a panic. The list it
/// was to be built into is left empty, and the search keeps nothing on the device. Then a
/// search that fits, on the same backend, is the unrestricted device's list (nothing of the
/// failed build is left), filled in blocks of the lowered binding and kept for the stages.
#[test]
fn a_search_too_large_for_the_device_is_an_error_that_leaves_nothing_behind() {
    use gpu::device::{GpuContext, GpuError};
    use sim_core::resources::NeighbourList;
    let Some(gpu) = device() else { return };
    let mut ctx = GpuContext::open().expect("a context of its own");
    let limit = 8192;
    ctx.limits.max_storage_buffer_binding_size = limit;
    assert_eq!(ctx.max_binding_bytes(), limit);
    let small = WgpuBackend::new(std::sync::Arc::new(ctx));
    small.keep_neighbour_lists();
    let mut rng = Rng(17);
    let h = 0.1;
    let grid = CellGrid::new(2, &[0.0, 0.0], &[1.0, 1.0], h);
    let search = |pos: &[f64], cells: &[u32], ranges: &[(u32, u32)], wants: &[bool]| {
        let query = NeighbourQuery {
            positions: pos,
            dim: 2,
            cell_of: cells,
            wants,
            grid: &grid,
            cell_range: ranges,
            radius_m: h,
            records: None,
        };
        let want = gpu.neighbour_list(&query).expect("the shared device fits");
        let mut list = NeighbourList::from_parts(vec![7; 9], vec![3; 20]);
        let got = small.neighbour_list_into(&query, &mut list);
        (got, list, want)
    };
    // 500 particles fit every input; their list, about 7,800 indices, goes in blocks of at
    // most 2,048. The backend keeps it and its inputs on the device.
    let n = 500;
    let (pos, cells, ranges) = sorted_particles(&mut rng, &grid, n, [1.0, 1.0, 0.0]);
    let fits = |list: &NeighbourList, want: &NeighbourList| {
        assert!(want.entries() > 2 * 2048, "{} indices", want.entries());
        assert_eq!((&list.start, list.index()), (&want.start, want.index()));
        assert!(small.resident_list(list).is_some());
        assert!(small.device_bytes() > 4 * want.entries());
    };
    let (got, list, want) = search(&pos, &cells, &ranges, &vec![true; n]);
    got.expect("500 particles fit");
    fits(&list, &want);
    // 2,000 particles: 16,000 bytes of f32 coordinates, over the limit.
    let big = 2000;
    let (big_pos, big_cells, big_ranges) = sorted_particles(&mut rng, &grid, big, [1.0, 1.0, 0.0]);
    let (got, failed, _) = search(&big_pos, &big_cells, &big_ranges, &vec![true; big]);
    match got {
        Err(GpuError::TooLarge {
            what,
            bytes,
            limit: l,
        }) => {
            assert!(what.contains("neighbour search"), "{what}");
            assert_eq!((bytes, l), (8 * big as u64, limit));
        }
        other => panic!("2,000 particles under an 8 KiB binding: {other:?}"),
    }
    assert!(
        failed.start.is_empty() && failed.entries() == 0,
        "{failed:?}"
    );
    assert_eq!(
        small.device_bytes(),
        0,
        "the failed search kept device arrays"
    );
    // The 500 again, after the failure: the same list, kept again.
    let (got, list, want) = search(&pos, &cells, &ranges, &vec![true; n]);
    got.expect("500 particles fit after the failure");
    fits(&list, &want);
}

/// The pair stages' random particles: 5,000 in 2D periodic in x with the grid 100 m from
/// the origin, and 8,000 in 3D; cell-sorted, with their neighbour lists within `h`, and
/// every fifth a wall.
fn pair_stage_cases(
    rng: &mut Rng,
    h: f64,
) -> Vec<(
    CellGrid,
    Vec<f64>,
    sim_core::resources::NeighbourList,
    Vec<sim_core::components::ParticleKind>,
)> {
    use sim_core::components::ParticleKind;
    let cases = [
        (
            CellGrid::new(2, &[0.0, 100.0], &[1.0, 101.0], h).with_periodic([true, false, false]),
            5000,
            [1.0, 1.0, 0.0],
        ),
        (
            CellGrid::new(3, &[0.0, 0.0, 0.0], &[0.6, 0.5, 0.4], h),
            8000,
            [0.6, 0.5, 0.4],
        ),
    ];
    cases
        .into_iter()
        .map(|(grid, n, size)| {
            let (pos, cells, ranges) = sorted_particles(rng, &grid, n, size);
            let list = CpuBackend
                .neighbour_list(&NeighbourQuery {
                    positions: &pos,
                    dim: grid.dim,
                    cell_of: &cells,
                    wants: &vec![true; n],
                    grid: &grid,
                    cell_range: &ranges,
                    radius_m: h,
                    records: None,
                })
                .expect("the search fits");
            let kind = (0..n)
                .map(|i| {
                    if i % 5 == 2 {
                        ParticleKind::Wall
                    } else {
                        ParticleKind::Fluid
                    }
                })
                .collect();
            (grid, pos, list, kind)
        })
        .collect()
}

/// The kernel-sum density's pair sum (kernel `kernel_density`) against f64 on random
/// particles, a fifth of them walls (whose sums are 0): 2D periodic in x with the grid far
/// from the origin, and 3D. Every term is positive, so f32 keeps about 1e-7 of the sum.
#[test]
fn kernel_sums_match_the_cpu_in_f64() {
    use gpu::{DensityQuery, PairParticles};
    let Some(gpu) = device() else { return };
    let mut rng = Rng(11);
    let h = 0.1;
    for (grid, pos, list, kind) in pair_stage_cases(&mut rng, h) {
        let (dim, n) = (grid.dim, kind.len());
        let zeros = vec![0.0; dim * n];
        let volume = vec![1.0; n];
        let query = |list| DensityQuery {
            particles: PairParticles {
                dim,
                positions_m: &pos,
                origin_m: grid.origin_m,
                velocity_m_s: &zeros,
                volume_m3: &volume,
                kind: &kind,
                normal: &zeros,
                neighbours: list,
                support_m: h,
                kernel_c20: 1.0,
                periodic: grid.periodic,
            },
        };
        assert!(CpuBackend.kernel_sums(&query(&list)).is_none());
        let dev = gpu
            .kernel_sums(&query(&list))
            .expect("the GPU backend computes it")
            .expect("device kernel sums");
        // The list in blocks of at most 3,000 entries: the same sums, bit for bit.
        let mut split = WgpuBackend::new(gpu.context().clone());
        split.max_block_words = Some(3000);
        let blocks = split.kernel_sums(&query(&list)).unwrap().unwrap();
        assert_eq!(blocks, dev);
        let (mut worst, mut terms) = (0.0f64, 0usize);
        for i in 0..n {
            if !kind[i].is_fluid() {
                assert_eq!(dev[i], 0.0, "wall particle {i}");
                continue;
            }
            let mut sum = 0.0;
            for &j in list.of(i) {
                let q = distance(&grid, &pos, i, j as usize) / h;
                if q < 1.0 {
                    sum += (1.0 - q).powi(4) * (1.0 + 4.0 * q);
                    terms += 1;
                }
            }
            worst = worst.max((dev[i] - sum).abs() / sum.max(1e-30));
        }
        println!("{dim}D: {n} particles, {terms} terms, worst relative error {worst:.2e}");
        assert!(terms > 10 * n, "{terms} terms: the test should have many");
        assert!(worst < 2e-6, "{dim}D: kernel sums differ by {worst:.2e}");
    }
}

/// The velocity divergence (kernel `velocity_divergence`, the run's max |div u| where the
/// list stays on the device) against the host's f64 sum, with velocities of 10 m/s that
/// differ by 1 cm/s (an f32 velocity would lose 1e-4 of each difference; the split ones
/// keep its digits), and the search for
/// detached fluid (kernels `anchor_sweep`, `anchor_collect`) against a serial
/// breadth-first search, on a sparse list of the same particles (many groups, some cut
/// off). Each with the list whole and in blocks of 3,000 entries, to the same bits.
#[test]
fn velocity_divergence_and_detached_fluid_match_the_cpu() {
    use gpu::{DetachedQuery, DivergenceQuery, PairParticles};
    use std::collections::VecDeque;
    let Some(gpu) = device() else { return };
    let mut split = WgpuBackend::new(gpu.context().clone());
    split.max_block_words = Some(3000);
    let mut rng = Rng(17);
    let h = 0.1;
    for (grid, pos, list, kind) in pair_stage_cases(&mut rng, h) {
        let (dim, n) = (grid.dim, kind.len());
        let velocity: Vec<f64> = (0..dim * n)
            .map(|e| if e % dim == 0 { 10.0 } else { 0.0 } + 0.01 * (2.0 * rng.next() - 1.0))
            .collect();
        let zeros = vec![0.0; dim * n];
        let volume: Vec<f64> = (0..n).map(|_| 0.5 + rng.next()).collect();
        let c20 = 3.0;
        let particles = |list| PairParticles {
            dim,
            positions_m: &pos,
            origin_m: grid.origin_m,
            velocity_m_s: &velocity,
            volume_m3: &volume,
            kind: &kind,
            normal: &zeros,
            neighbours: list,
            support_m: h,
            kernel_c20: c20,
            periodic: grid.periodic,
        };
        let query = DivergenceQuery {
            particles: particles(&list),
        };
        assert!(CpuBackend.velocity_divergence(&query).is_none());
        let dev = gpu.velocity_divergence(&query).unwrap().unwrap();
        assert_eq!(split.velocity_divergence(&query).unwrap().unwrap(), dev);
        let mut worst = 0.0f64;
        for i in 0..n {
            if !kind[i].is_fluid() {
                assert_eq!(dev[i], 0.0, "wall particle {i}");
                continue;
            }
            let (mut div, mut scale) = (0.0, 0.0);
            for &j in list.of(i) {
                let j = j as usize;
                let d = separation(&grid, &pos, i, j);
                let q = d.iter().map(|x| x * x).sum::<f64>().sqrt() / h;
                if q >= 1.0 {
                    continue;
                }
                let du: f64 = (0..dim)
                    .map(|k| (velocity[j * dim + k] - velocity[i * dim + k]) * d[k])
                    .sum();
                let term = volume[j] * (-c20 * (1.0 - q).powi(3)) * du;
                div += term;
                scale += term.abs();
            }
            worst = worst.max((dev[i] - div).abs() / scale.max(1e-30));
        }
        println!("{dim}D divergence: worst error {worst:.2e} of the terms' magnitudes");
        assert!(worst < 2e-6, "{dim}D: divergence differs by {worst:.2e}");

        // A sparse list of the same fluid particles (about six neighbours each, a little
        // above the random graph's percolation threshold): one large group and many small
        // ones.
        // The particles are cell-sorted already: the stable sort keeps their order and
        // gives their cells and the cells' ranges.
        let (sorted, cells, ranges) =
            sorted_points(&grid, pos.chunks(dim).map(|p| p.to_vec()).collect());
        assert_eq!(sorted, pos);
        let wants: Vec<bool> = kind.iter().map(|k| k.is_fluid()).collect();
        let radius = if dim == 2 { 0.022 } else { 0.028 };
        let sparse = CpuBackend
            .neighbour_list(&NeighbourQuery {
                positions: &pos,
                dim,
                cell_of: &cells,
                wants: &wants,
                grid: &grid,
                cell_range: &ranges,
                radius_m: radius,
                records: None,
            })
            .expect("the search fits");
        let surface: Vec<bool> = (0..n).map(|i| wants[i] && rng.next() < 0.02).collect();
        let mut reached: Vec<bool> = surface.clone();
        let mut queue: VecDeque<usize> = (0..n).filter(|&i| reached[i]).collect();
        while let Some(i) = queue.pop_front() {
            for &j in sparse.of(i) {
                let j = j as usize;
                if wants[j] && !reached[j] {
                    reached[j] = true;
                    queue.push_back(j);
                }
            }
        }
        let expected: Vec<u32> = (0..n as u32)
            .filter(|&i| wants[i as usize] && !reached[i as usize])
            .collect();
        let query = DetachedQuery {
            kind: &kind,
            free_surface: &surface,
            neighbours: &sparse,
        };
        assert!(CpuBackend.detached_fluid(&query).is_none());
        let found = gpu.detached_fluid(&query).unwrap().unwrap();
        let fluid = wants.iter().filter(|w| **w).count();
        println!(
            "{dim}D detached fluid: {} of {fluid} fluid particles in {} passes, {} batches",
            found.particles.len(),
            found.passes,
            found.batches
        );
        assert!(
            expected.len() >= 10 && expected.len() < fluid / 2,
            "a test with groups of both kinds: {} of {fluid}",
            expected.len()
        );
        assert_eq!(found.particles, expected, "{dim}D");
        assert_eq!(
            split.detached_fluid(&query).unwrap().unwrap().particles,
            expected
        );
    }
}

/// The pair stages share the particles' records on the device (split positions, volumes,
/// fluid flags): a stage given the particles of the last upload uploads none of them (32
/// bytes per particle fewer, counted on a context of its own), and one given particles
/// that moved, or whose volumes or kinds changed, with the same neighbour list uploads
/// them again. Each result is compared bit for bit with a fresh backend's, which has no
/// records to reuse: a record kept stale would give the last particles' answer. Of the
/// records and inputs that go up, the walls' go only when they changed (fluid moved with the
/// walls still; the walls' velocities changed). Only the fluid particles' results come back
/// (the device packs them, from an index it builds for each upload of the records), and the
/// walls' read zero; a changed kind rebuilds the index (a stale one would place a result on
/// the wrong particle).
#[test]
fn pair_stages_upload_the_particles_only_when_they_changed() {
    use gpu::device::GpuContext;
    use gpu::{GradientQuery, PairParticles, ViscosityQuery};
    use sim_core::components::ParticleKind;
    if device().is_none() {
        return;
    }
    let ctx = std::sync::Arc::new(GpuContext::open().expect("a context of its own"));
    let mut rng = Rng(41);
    let h = 0.1;
    let (grid, pos, list, kind) = pair_stage_cases(&mut rng, h).pop().expect("the 3D case");
    let (dim, n) = (grid.dim, kind.len());
    let velocity = rng.vec(dim * n);
    let pressure: Vec<f64> = rng.vec(n).iter().map(|p| 1e4 + 1e3 * p).collect();
    let normal: Vec<f64> = (0..n).flat_map(|_| [0.0, 0.0, 1.0]).collect();
    let volume = vec![1e-3; n];
    let base = PairParticles {
        dim,
        positions_m: &pos,
        origin_m: grid.origin_m,
        velocity_m_s: &velocity,
        volume_m3: &volume,
        kind: &kind,
        normal: &normal,
        neighbours: &list,
        support_m: h,
        kernel_c20: 20.0 / (h * h),
        periodic: grid.periodic,
    };
    let viscosity = |p| ViscosityQuery {
        particles: p,
        eta2_m2: 0.01 * h * h,
        nu_m2_s: 1e-3,
        normalised: false,
        wall_depth_m: None,
    };
    let gradient = |p| GradientQuery {
        particles: p,
        pressure_pa: &pressure,
        velocity_star_m_s: &velocity,
        rho0_over_dt: 1e6,
        min_det: 1e-6,
    };
    let backend = WgpuBackend::new(ctx.clone());
    let uploaded = |f: &dyn Fn() -> Vec<f64>| {
        let before = ctx.transferred();
        let out = f();
        let moved = ctx.transferred() - before;
        (out, moved.to_device_bytes, moved.to_host_bytes)
    };
    let fresh_viscosity = |p| {
        let b = WgpuBackend::new(ctx.clone());
        b.viscous_acceleration(&viscosity(p)).unwrap().unwrap()
    };
    let fluid = kind.iter().filter(|k| k.is_fluid()).count();
    let walls_n = n - fluid;
    assert!(0 < fluid && fluid < n, "a case of fluid and walls");
    // An upload of the records sends one kind bit per particle, the fluid particles' two
    // records, and launches the building of the two indices (three launches) and the
    // scatter: their parameters. The walls' two records and their three records of a
    // stage's inputs go up only when they are not on the device already. A stage's fluid
    // inputs (two records each, and the launch that places them) go up unless the last
    // stage's are on the device in the same layout: none where they are the same, 8 B per
    // fluid particle where only their fourth words differ.
    let params = std::mem::size_of::<gpu::device::Params>() as u64;
    let records_upload = (4 * n.div_ceil(32) + 32 * fluid) as u64 + 4 * params;
    let (wall_records, wall_inputs) = ((32 * walls_n) as u64, (48 * walls_n) as u64);
    let inputs_upload = (32 * fluid) as u64 + params;

    let (first, first_bytes, _) = uploaded(&|| {
        backend
            .viscous_acceleration(&viscosity(base))
            .unwrap()
            .unwrap()
    });
    let (again, again_bytes, again_back) = uploaded(&|| {
        backend
            .viscous_acceleration(&viscosity(base))
            .unwrap()
            .unwrap()
    });
    assert_eq!(again, first);
    assert_eq!(
        first_bytes - again_bytes,
        records_upload + wall_records + wall_inputs + inputs_upload,
        "the unchanged particles went up again"
    );
    // Only the fluid particles' accelerations come back (`dim` words each: not the
    // kernel's fourth, padding word), and the walls' are zero.
    assert_eq!(
        again_back,
        (4 * dim * fluid) as u64,
        "the walls' results, or the padding, came back"
    );
    for (i, k) in kind.iter().enumerate() {
        if !k.is_fluid() {
            assert_eq!(&again[dim * i..dim * (i + 1)], &[0.0; 3][..dim], "wall {i}");
        }
    }
    // Another stage on the same particles reads the same records. The gradient's u* is the
    // velocity the viscosity sent, in the same layout: only its pressures go up (8 B per
    // fluid particle where all its inputs are 32), and it gives a fresh backend's answer.
    // With another u* all of them go up, and again a fresh backend's answer.
    let (grad, reused_bytes, _) =
        uploaded(&|| backend.pressure_gradient(&gradient(base)).unwrap().unwrap());
    let fresh = WgpuBackend::new(ctx.clone());
    assert_eq!(
        grad,
        fresh.pressure_gradient(&gradient(base)).unwrap().unwrap()
    );
    assert!(grad.iter().any(|&g| g != 0.0));
    let other_star: Vec<f64> = velocity.iter().map(|u| 0.5 * u).collect();
    let other = |p| GradientQuery {
        velocity_star_m_s: &other_star,
        ..gradient(p)
    };
    let (grad_other, full_bytes, _) =
        uploaded(&|| backend.pressure_gradient(&other(base)).unwrap().unwrap());
    assert_eq!(
        full_bytes - reused_bytes,
        (24 * fluid) as u64,
        "the gradient's bytes with the u* on the device and without"
    );
    let fresh = WgpuBackend::new(ctx.clone());
    assert_eq!(
        grad_other,
        fresh.pressure_gradient(&other(base)).unwrap().unwrap()
    );
    assert_ne!(grad_other, grad, "u* enters the walls' ghost pressures");

    // The fluid moved and the walls did not: only the fluid's records go up. Then the
    // walls' velocities changed (their positions did not): only their inputs go up. A wall
    // store kept stale would give the earlier walls' answer.
    let fluid_moved: Vec<f64> = pos
        .chunks(dim)
        .zip(&kind)
        .flat_map(|(x, k)| {
            let shift = if k.is_fluid() { 1e-4 * h } else { 0.0 };
            x.iter().map(move |x| x + shift).collect::<Vec<_>>()
        })
        .collect();
    let fluid_moved_p = PairParticles {
        positions_m: &fluid_moved,
        ..base
    };
    let wall_velocity: Vec<f64> = velocity
        .chunks(dim)
        .zip(&kind)
        .flat_map(|(u, k)| {
            let f = if k.is_fluid() { 1.0 } else { -2.0 };
            u.iter().map(move |u| f * u).collect::<Vec<_>>()
        })
        .collect();
    let walls_moving_p = PairParticles {
        velocity_m_s: &wall_velocity,
        ..fluid_moved_p
    };
    for (p, expected, what) in [
        (
            fluid_moved_p,
            records_upload + inputs_upload,
            "the fluid moved",
        ),
        (
            walls_moving_p,
            wall_inputs + inputs_upload,
            "the walls' velocities changed",
        ),
    ] {
        let (out, bytes, _) = uploaded(&|| {
            let q = viscosity(p);
            backend.viscous_acceleration(&q).unwrap().unwrap()
        });
        assert_eq!(
            bytes - again_bytes,
            expected,
            "{what}: the bytes that went up"
        );
        assert_eq!(out, fresh_viscosity(p), "{what}");
        assert_ne!(out, first, "{what}");
    }

    // The same list with the particles moved (by up to 1e-3 of the support), then their
    // volumes changed too, then one kind too (a fluid particle made a wall): each is
    // uploaded again and gives a fresh backend's answer.
    let moved: Vec<f64> = pos.iter().map(|x| x + 1e-4 * rng.vec(1)[0]).collect();
    let grown: Vec<f64> = volume.iter().map(|v| v * 1.5).collect();
    let mut walls = kind.clone();
    let i = walls
        .iter()
        .position(|k| k.is_fluid())
        .expect("a fluid particle");
    walls[i] = ParticleKind::Wall;
    let moved_p = PairParticles {
        positions_m: &moved,
        ..base
    };
    let grown_p = PairParticles {
        volume_m3: &grown,
        ..moved_p
    };
    let walls_p = PairParticles {
        kind: &walls,
        ..grown_p
    };
    // Every particle moved: the walls' records go up again, their inputs do not (the
    // walls' velocities are base's again, which the store no longer holds: they do). A
    // changed kind changes which particles the walls are: all of it goes up, as at first,
    // with one fluid particle fewer and one wall more: its records cost the same (32 B
    // either way), its stage inputs 48 B as a wall (velocity, remainder, normal) against 32
    // as fluid (velocity and remainder: a fluid particle's second `aux` record is read by
    // no kernel and is cleared on the device, not sent).
    for (p, expected, what) in [
        (moved_p, first_bytes, "moved particles"),
        (grown_p, first_bytes - wall_inputs, "changed volumes"),
        (walls_p, first_bytes + 48 - 32, "a changed kind"),
    ] {
        let (out, bytes, _) = uploaded(&|| {
            let q = viscosity(p);
            backend.viscous_acceleration(&q).unwrap().unwrap()
        });
        assert_eq!(bytes, expected, "{what}: the bytes that went up");
        assert_eq!(out, fresh_viscosity(p), "{what}");
        assert_ne!(out, first, "{what}");
    }
    let last = fresh_viscosity(walls_p);
    assert!(last[i * dim..(i + 1) * dim].iter().all(|&a| a == 0.0));
}

/// The PPE assembly's pair terms (kernels `ppe_coefficients` and `ppe_source`) against f64
/// on random particles and velocities, a fifth of them walls with random unit normals: 2D
/// periodic in x with the grid far from the origin, and 3D. The coefficients are checked
/// against their row's largest (near the support a coefficient is small and its own
/// relative error large), the two sums against the sum of their terms' sizes.
#[test]
fn ppe_pair_terms_match_the_cpu_in_f64() {
    use gpu::{PairParticles, PpeQuery, PpeTerms};
    let Some(gpu) = device() else { return };
    let mut rng = Rng(13);
    let h = 0.1;
    let eta2 = 0.01 * 0.025 * 0.025;
    for (grid, pos, list, kind) in pair_stage_cases(&mut rng, h) {
        let (dim, n) = (grid.dim, kind.len());
        // u* of the fluid, the walls' own velocity (a tenth of it), unit wall normals.
        let velocity_star: Vec<f64> = rng.vec(dim * n);
        let velocity: Vec<f64> = rng.vec(dim * n).iter().map(|v| 0.1 * v).collect();
        let mut normal = rng.vec(dim * n);
        for c in normal.chunks_mut(dim) {
            let l = c.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-9);
            c.iter_mut().for_each(|x| *x /= l);
        }
        let volume: Vec<f64> = (0..n).map(|_| 0.5 + rng.next()).collect();
        let query = |list| PpeQuery {
            particles: PairParticles {
                dim,
                positions_m: &pos,
                origin_m: grid.origin_m,
                velocity_m_s: &velocity,
                volume_m3: &volume,
                kind: &kind,
                normal: &normal,
                neighbours: list,
                support_m: h,
                kernel_c20: 1.0,
                periodic: grid.periodic,
            },
            velocity_star_m_s: &velocity_star,
            eta2_m2: eta2,
            renormalised: false,
            min_det: 0.0,
            coefficients: true,
        };
        let mut dev = PpeTerms::default();
        assert!(CpuBackend.ppe_terms(&query(&list), &mut dev).is_none());
        gpu.ppe_terms(&query(&list), &mut dev)
            .expect("the GPU backend computes them")
            .expect("device PPE terms");
        assert_eq!(dev.coefficients.len(), list.entries());
        assert_eq!(dev.source.len(), 2 * n);
        // The list in blocks of at most 3,000 entries: the same terms, bit for bit.
        let mut split = WgpuBackend::new(gpu.context().clone());
        split.max_block_words = Some(3000);
        // Into arrays holding another call's values: every word is written.
        let mut blocks = PpeTerms {
            coefficients: vec![f32::NAN; dev.coefficients.len() / 2],
            source: vec![f32::NAN; 3 * n],
        };
        split
            .ppe_terms(&query(&list), &mut blocks)
            .unwrap()
            .unwrap();
        assert_eq!(blocks.coefficients, dev.coefficients);
        assert_eq!(blocks.source, dev.source);
        // Without the coefficients (the device refinement's assembly): the same sources,
        // and no coefficients kept, on the host or on the device.
        let with_coefficients = gpu.device_bytes();
        let mut source_only = PpeTerms {
            coefficients: vec![1.0; 10],
            source: Vec::new(),
        };
        gpu.ppe_terms(
            &PpeQuery {
                coefficients: false,
                ..query(&list)
            },
            &mut source_only,
        )
        .unwrap()
        .unwrap();
        assert!(source_only.coefficients.is_empty());
        assert_eq!(source_only.source, dev.source);
        assert!(
            gpu.device_bytes() + 4 * list.entries() <= with_coefficients,
            "the device's coefficients kept: {} against {with_coefficients} bytes",
            gpu.device_bytes()
        );
        let (mut worst_coef, mut worst_div, mut worst_wall) = (0.0f64, 0.0f64, 0.0f64);
        let (mut pairs, mut wall_pairs) = (0usize, 0usize);
        let vel = |i: usize| {
            if kind[i].is_fluid() {
                &velocity_star
            } else {
                &velocity
            }
        };
        for i in 0..n {
            let k0 = list.start[i] as usize;
            if !kind[i].is_fluid() {
                assert_eq!(&dev.source[2 * i..2 * i + 2], &[0.0, 0.0], "wall {i}");
                assert!(dev.coefficients[k0..list.start[i + 1] as usize]
                    .iter()
                    .all(|&c| c == 0.0));
                continue;
            }
            let (mut div, mut div_scale, mut wall, mut wall_scale) = (0.0, 0.0, 0.0, 0.0);
            let mut coef = Vec::new();
            for &j in list.of(i) {
                let j = j as usize;
                let d = separation(&grid, &pos, i, j);
                let r2: f64 = d.iter().map(|x| x * x).sum();
                let q = r2.sqrt() / h;
                let dwr = if q < 1.0 { -(1.0 - q).powi(3) } else { 0.0 };
                let f = -(volume[i] + volume[j]) * dwr * r2 / (r2 + eta2);
                coef.push(f);
                pairs += 1;
                let du: Vec<f64> = (0..dim)
                    .map(|k| vel(j)[j * dim + k] - vel(i)[i * dim + k])
                    .collect();
                if kind[j].is_fluid() {
                    let t: f64 = (0..dim).map(|k| volume[j] * du[k] * d[k] * dwr).sum();
                    div += t;
                    div_scale += t.abs();
                } else {
                    wall_pairs += 1;
                    let nb = &normal[j * dim..(j + 1) * dim];
                    let un: f64 = (0..dim).map(|k| -du[k] * nb[k]).sum();
                    let nd: f64 = (0..dim).map(|k| -nb[k] * d[k]).sum();
                    wall += f * un * nd;
                    wall_scale += (f * un * nd).abs();
                }
            }
            let row_max = coef.iter().fold(0.0f64, |m, c| m.max(c.abs())).max(1e-30);
            for (k, c) in coef.iter().enumerate() {
                let e = (dev.coefficients[k0 + k] as f64 - c).abs() / row_max;
                worst_coef = worst_coef.max(e);
            }
            worst_div =
                worst_div.max((dev.source[2 * i] as f64 - div).abs() / div_scale.max(1e-30));
            worst_wall =
                worst_wall.max((dev.source[2 * i + 1] as f64 - wall).abs() / wall_scale.max(1e-30));
        }
        println!(
            "{dim}D: {n} particles, {pairs} pairs ({wall_pairs} with walls), worst error: \
             coefficients {worst_coef:.2e} of the row's largest, divergence {worst_div:.2e} \
             and wall sum {worst_wall:.2e} of their terms' sizes"
        );
        assert!(
            pairs > 10 * n && wall_pairs > n,
            "{pairs} pairs: the test should have many"
        );
        assert!(
            worst_coef < 2e-6,
            "{dim}D: coefficients differ by {worst_coef:.2e}"
        );
        assert!(
            worst_div < 2e-6,
            "{dim}D: divergence differs by {worst_div:.2e}"
        );
        assert!(
            worst_wall < 2e-6,
            "{dim}D: wall sum differs by {worst_wall:.2e}"
        );
    }
}

#[test]
fn counting_sort_by_cell_matches_a_stable_sort() {
    let Some(gpu) = device() else { return };
    let mut rng = Rng(5);
    let cells = 1500;
    let n = 200_000;
    let key: Vec<u32> = (0..n)
        .map(|_| (rng.next() * cells as f64) as u32 % cells as u32)
        .collect();
    let (order, ranges) = gpu.sort_by_cell(&key, cells as usize).expect("sort");
    let mut expect: Vec<u32> = (0..n as u32).collect();
    expect.sort_by_key(|&i| key[i as usize]); // stable: by index within a cell
    assert_eq!(order, expect);
    for (c, (first, end)) in ranges.iter().enumerate() {
        let count = key.iter().filter(|&&k| k as usize == c).count() as u32;
        assert_eq!(end - first, count, "cell {c}");
        assert!(order[*first as usize..*end as usize]
            .iter()
            .all(|&i| key[i as usize] as usize == c));
    }
}

/// 5-point Laplacian on an m x m grid with Dirichlet borders (SPD, condition ~ m^2).
fn laplacian(m: usize) -> CsrMatrix {
    let mut a = CsrMatrix {
        rows: m * m,
        row_start: vec![0],
        ..Default::default()
    };
    for y in 0..m {
        for x in 0..m {
            let mut row = vec![((y * m + x) as u32, 4.0)];
            if x > 0 {
                row.push(((y * m + x - 1) as u32, -1.0));
            }
            if x + 1 < m {
                row.push(((y * m + x + 1) as u32, -1.0));
            }
            if y > 0 {
                row.push((((y - 1) * m + x) as u32, -1.0));
            }
            if y + 1 < m {
                row.push((((y + 1) * m + x) as u32, -1.0));
            }
            row.sort_by_key(|e| e.0);
            for (c, v) in row {
                a.col.push(c);
                a.val.push(v);
            }
            a.row_start.push(a.col.len());
        }
    }
    a
}

#[test]
fn device_cg_reaches_an_f64_tolerance_by_refinement() {
    let Some(gpu) = device() else { return };
    let a = laplacian(64);
    let mut rng = Rng(9);
    let b: Vec<f64> = rng.vec(a.rows).iter().map(|v| 1e4 * v).collect();
    let mut pcg = DevicePcg::new(gpu.context().clone());
    for (pre, name) in [
        (DevicePreconditioner::Identity, "CG"),
        (DevicePreconditioner::Jacobi, "Jacobi-CG"),
    ] {
        let mut x = vec![0.0; a.rows];
        let info = pcg.solve(&a, &b, &mut x, &pre, 1e-8, 2000).expect(name);
        let mut r = vec![0.0; a.rows];
        CpuBackend.spmv(&a, &x, &mut r);
        let res: f64 = r
            .iter()
            .zip(&b)
            .map(|(ax, b)| (b - ax).powi(2))
            .sum::<f64>()
            .sqrt();
        let bn: f64 = b.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(res <= 1e-8 * bn, "{name}: f64 residual {:.2e}", res / bn);
        assert!(info.relative_residual <= 1e-8);
        // f32 alone stalls far above 1e-8: the refinement did work.
        assert!(
            info.refinement_passes >= 2,
            "{name}: {} passes",
            info.refinement_passes
        );
        // Unpreconditioned CG on a 64^2 Laplacian needs about 200 iterations to 1e-8 in
        // exact arithmetic (sqrt(condition) ~ 64 times ln(2/1e-8) / 2); restarts cost more.
        assert!(
            info.iterations < 600,
            "{name}: {} iterations",
            info.iterations
        );
        eprintln!(
            "{name}: {} iterations in {} passes",
            info.iterations, info.refinement_passes
        );
    }
}

/// Where the pair stages read the list on the device, the neighbour search uploads their
/// records (split positions, volumes, fluid flags) instead of f32 coordinates of its own
/// and forms its cell-relative coordinates from them on the device: the same list, the
/// first stage finds the records there and sends none, and the step sends 12 B per 3D
/// particle less, less the first stage's records, which now go up with the search. Counted
/// exactly, on a context of its own.
#[test]
fn the_search_forms_its_coordinates_from_the_records_the_stages_read() {
    use gpu::device::{GpuContext, Params};
    use gpu::{PairParticles, SearchRecords, ViscosityQuery};
    use sim_core::components::ParticleKind;
    if device().is_none() {
        return;
    }
    let ctx = std::sync::Arc::new(GpuContext::open().expect("a context of its own"));
    let mut rng = Rng(43);
    let h = 0.1;
    let size = [0.6, 0.5, 0.4];
    let grid = CellGrid::new(3, &[0.0, 0.0, 0.0], &size, h);
    let n = 6000;
    let (pos, cells, ranges) = sorted_particles(&mut rng, &grid, n, size);
    let kind: Vec<ParticleKind> = (0..n)
        .map(|i| {
            if i % 3 == 1 {
                ParticleKind::Wall
            } else {
                ParticleKind::Fluid
            }
        })
        .collect();
    let wants: Vec<bool> = kind.iter().map(|k| k.is_fluid()).collect();
    let volume = vec![1e-3; n];
    let velocity = rng.vec(3 * n);
    let normal: Vec<f64> = (0..n).flat_map(|_| [0.0, 0.0, 1.0]).collect();
    let plain = NeighbourQuery {
        positions: &pos,
        dim: 3,
        cell_of: &cells,
        wants: &wants,
        grid: &grid,
        cell_range: &ranges,
        radius_m: h,
        records: None,
    };
    let with_records = NeighbourQuery {
        records: Some(SearchRecords {
            volume_m3: &volume,
            kind: &kind,
        }),
        ..plain
    };
    // A build and the viscosity after it, on a backend whose stages read the list on the
    // device: the list, the accelerations, and the bytes each sent.
    let step = |q: &NeighbourQuery<'_>| {
        let b = WgpuBackend::new(ctx.clone());
        b.keep_neighbour_lists();
        let t0 = ctx.transferred();
        let list = b.neighbour_list(q).expect("the search fits");
        let t1 = ctx.transferred();
        let p = PairParticles {
            dim: 3,
            positions_m: &pos,
            origin_m: grid.origin_m,
            velocity_m_s: &velocity,
            volume_m3: &volume,
            kind: &kind,
            normal: &normal,
            neighbours: &list,
            support_m: h,
            kernel_c20: 20.0 / (h * h),
            periodic: grid.periodic,
        };
        let acc = b
            .viscous_acceleration(&ViscosityQuery {
                particles: p,
                eta2_m2: 0.01 * h * h,
                nu_m2_s: 1e-3,
                normalised: false,
                wall_depth_m: None,
            })
            .expect("the viscosity fits")
            .expect("on the device");
        let t2 = ctx.transferred();
        assert!(b.viscosity_read_resident_list());
        let lists = (list.start.clone(), list.index().to_vec());
        (
            lists,
            acc,
            (t1 - t0).to_device_bytes,
            (t2 - t1).to_device_bytes,
        )
    };
    let (list_plain, acc_plain, search_plain, stage_plain) = step(&plain);
    let (list_rec, acc_rec, search_rec, stage_rec) = step(&with_records);
    let first_start = (0..list_plain.0.len()).find(|&i| list_plain.0[i] != list_rec.0[i]);
    let first_index =
        (0..list_plain.1.len().min(list_rec.1.len())).find(|&i| list_plain.1[i] != list_rec.1[i]);
    assert!(
        list_rec == list_plain,
        "the list from the records: first start that differs {first_start:?}, first index \
         {first_index:?}, lengths {} and {}",
        list_rec.1.len(),
        list_plain.1.len()
    );
    // (The plain search against the CPU's, within f32 of the radius: the tests above.)
    assert!(
        list_plain.1.len() > 50 * fluid_count(&wants),
        "a list worth the name"
    );
    assert_eq!(
        acc_rec, acc_plain,
        "the viscosity after the search that sent the records"
    );
    assert!(acc_rec.iter().any(|&a| a != 0.0));
    let fluid = fluid_count(&wants);
    let params = std::mem::size_of::<Params>() as u64;
    // An upload of the records: one kind bit per particle, two records per fluid particle
    // and per wall, and four launches' parameters.
    let records = (4 * n.div_ceil(32) + 32 * fluid + 32 * (n - fluid)) as u64 + 4 * params;
    let corners = 8 * grid.dims.iter().map(|&d| d.max(1)).sum::<usize>() as u64;
    assert_eq!(
        stage_plain - stage_rec,
        records,
        "the viscosity sent the records the search had sent"
    );
    assert_eq!(
        search_plain + records,
        search_rec + (12 * n) as u64 - corners - params,
        "the search sent its coordinates, or not the records, the corners and a launch"
    );
}

/// The neighbour search forms each particle's cell and the cells' particle ranges on the
/// device from the occupied cells' runs of the cell-sorted particles (kernel `cell_runs`):
/// 8 B per occupied cell go up instead of 4 B per particle and 8 B per cell of the grid,
/// counted exactly on a context of its own, for the same list. Where the ranges are not the
/// runs of the particles' cells (here one occupied cell's range left empty), both go up as
/// given, and the list is the one those ranges say: no particle sees that cell's particles.
#[test]
fn the_search_forms_the_cells_and_their_ranges_from_the_runs() {
    use gpu::device::{GpuContext, Params};
    if device().is_none() {
        return;
    }
    let ctx = std::sync::Arc::new(GpuContext::open().expect("a context of its own"));
    let mut rng = Rng(59);
    let h = 0.1;
    // The particles fill the lowest 3 of the grid's 8 layers of cells: the others are
    // empty, as the air above a dam break's water.
    let grid = CellGrid::new(3, &[0.0, 0.0, 0.0], &[0.6, 0.5, 0.8], h);
    let n = 5000;
    let (pos, cells, ranges) = sorted_particles(&mut rng, &grid, n, [0.6, 0.5, 0.3]);
    let wants: Vec<bool> = (0..n).map(|i| i % 4 != 0).collect();
    let query = NeighbourQuery {
        positions: &pos,
        dim: 3,
        cell_of: &cells,
        wants: &wants,
        grid: &grid,
        cell_range: &ranges,
        radius_m: h,
        records: None,
    };
    let occupied: Vec<usize> = (0..ranges.len())
        .filter(|&c| ranges[c].0 < ranges[c].1)
        .collect();
    assert!(
        occupied.len() < ranges.len() / 2 && occupied.len() > 50,
        "{} of {} cells occupied",
        occupied.len(),
        ranges.len()
    );
    // The middle occupied cell's range left empty: its particles are not in the ranges.
    let dropped = occupied[occupied.len() / 2];
    let mut holed = ranges.clone();
    holed[dropped] = (0, 0);
    let search = |q: &NeighbourQuery<'_>| {
        let b = WgpuBackend::new(ctx.clone());
        let t0 = ctx.transferred();
        let list = b.neighbour_list(q).expect("the search fits");
        (
            (list.start.clone(), list.index().to_vec()),
            ctx.transferred() - t0,
        )
    };
    let (runs_list, runs_bytes) = search(&query);
    let (holed_list, holed_bytes) = search(&NeighbourQuery {
        cell_range: &holed,
        ..query
    });
    let cpu = CpuBackend.neighbour_list(&query).expect("the search fits");
    assert_eq!(runs_list.0.len(), n + 1);
    assert!(runs_list.1.len() > 20 * n, "a list worth the name");
    // Within f32 of the radius of the CPU's f64 (the tests above): here, the same lengths
    // to a few pairs.
    assert!(
        runs_list.1.len().abs_diff(cpu.entries()) <= n / 100,
        "{} pairs on the device, {} on the CPU",
        runs_list.1.len(),
        cpu.entries()
    );
    // The holed ranges' list: each particle's list from the runs, less the dropped cell's
    // particles.
    let (first, end) = ranges[dropped];
    let mut expected = (vec![0u32], Vec::new());
    for i in 0..n {
        let of_i = &runs_list.1[runs_list.0[i] as usize..runs_list.0[i + 1] as usize];
        expected
            .1
            .extend(of_i.iter().filter(|&&j| j < first || j >= end));
        expected.0.push(expected.1.len() as u32);
    }
    assert!(expected.1.len() < runs_list.1.len());
    assert!(
        holed_list == expected,
        "the holed ranges' list is the list without the dropped cell's particles"
    );
    let params = std::mem::size_of::<Params>() as u64;
    assert_eq!(
        holed_bytes.to_device_bytes + (8 * occupied.len()) as u64 + params,
        runs_bytes.to_device_bytes + (4 * n + 8 * ranges.len()) as u64,
        "the runs (8 B per occupied cell and one launch) went up instead of the cells and \
         the ranges"
    );
}

fn fluid_count(wants: &[bool]) -> usize {
    wants.iter().filter(|&&w| w).count()
}

/// The host-link count (`GpuContext::transferred`, what `gpu_bench` reports per
/// particle-step) counts every byte written and read back, and nothing else: on a context
/// of its own (the shared one counts the other tests' traffic too), an array upload, a
/// readback and a backend call whose buffers are made with their contents.
#[test]
fn the_transfer_count_is_every_byte_that_crossed() {
    use gpu::device::{DeviceArray, GpuContext, Params, Transferred};
    if device().is_none() {
        return;
    }
    let ctx = std::sync::Arc::new(GpuContext::open().expect("a second context"));
    assert_eq!(ctx.transferred(), Transferred::default());
    let data: Vec<u32> = (0..1000).collect();
    let mut a = DeviceArray::new("counted");
    a.upload(&ctx, &data).expect("upload");
    let after_upload = ctx.transferred();
    assert_eq!(after_upload.to_device_bytes, 4000);
    assert_eq!(after_upload.to_host_bytes, 0);
    let back: Vec<u32> = ctx.read_words(a.buffer(), 1000).expect("read");
    assert_eq!(back, data);
    assert_eq!(
        ctx.transferred() - after_upload,
        Transferred {
            to_device_bytes: 0,
            to_host_bytes: 4000
        }
    );
    // A dot product of 1000 entries: both vectors, 256 partials and 8 scalars are made
    // with their contents, each of the two launches uploads its parameters, and one f32
    // comes back.
    let before = ctx.transferred();
    let backend = WgpuBackend::new(ctx.clone());
    let x = vec![0.5; 1000];
    assert_eq!(backend.dot(&x, &x), 250.0);
    let params = std::mem::size_of::<Params>() as u64;
    assert_eq!(
        ctx.transferred() - before,
        Transferred {
            to_device_bytes: 4000 + 4000 + 256 * 4 + 8 * 4 + 2 * params,
            to_host_bytes: 4
        }
    );
}

/// Uploads and readbacks large enough to be split over the threads (pieces of 1 MiB up,
/// 256 KiB back, in writes of 16 MiB and reads of 64 MiB) arrive whole and in place: every
/// word, across the pieces' and chunks' borders, with a last piece shorter than the rest;
/// a second upload over the first replaces it. Lavapipe binds at most 128 MiB.
#[test]
fn large_uploads_and_readbacks_split_over_threads_arrive_whole() {
    use gpu::device::{DeviceArray, GpuContext, PARALLEL_COPY_BYTES, WRITE_CHUNK_BYTES};
    if device().is_none() {
        return;
    }
    let ctx = GpuContext::open().expect("a context");
    let words = (WRITE_CHUNK_BYTES + 3 * PARALLEL_COPY_BYTES) / 4 + 4099;
    let max_words = (ctx.max_binding_bytes() / 4) as usize;
    let words = words.min(max_words);
    assert!(4 * words > WRITE_CHUNK_BYTES, "{words} words fit one write");
    let mut rng = Rng(0x5eed_cafe);
    let data: Vec<u32> = (0..words).map(|_| (rng.next() * 4e9) as u32).collect();
    let mut a = DeviceArray::new("large");
    a.upload(&ctx, &data).expect("upload");
    let mut back = vec![0u32; words];
    ctx.read_words_into(a.buffer(), &mut back).expect("read");
    let first_wrong = back.iter().zip(&data).position(|(b, d)| b != d);
    assert_eq!(first_wrong, None, "of {words} words");
    // The same array again, reversed: no word of the first upload is left.
    let reversed: Vec<u32> = data.iter().rev().copied().collect();
    a.upload(&ctx, &reversed).expect("second upload");
    ctx.read_words_into(a.buffer(), &mut back).expect("read");
    assert_eq!(back.iter().zip(&reversed).position(|(b, d)| b != d), None);
    // A read shorter than one piece, and one that ends inside a piece.
    let mut short = vec![0u32; 1000];
    ctx.read_words_into(a.buffer(), &mut short)
        .expect("short read");
    assert_eq!(short[..], reversed[..1000]);
    let mut odd = vec![0u32; PARALLEL_COPY_BYTES / 4 + 12_345];
    ctx.read_words_into(a.buffer(), &mut odd).expect("read");
    assert_eq!(odd[..], reversed[..odd.len()]);
}

/// Every kernel but the device assembly binds at most 8 storage buffers (the least an
/// adapter may allow), so the GPU backend runs on any adapter; the device assembly (9, and
/// 10 with its f64 diagonal) is compiled only where the adapter allows it, and its absence
/// is an error that says so. The refinement's f64 kernels are compiled only where the
/// adapter has f64 in shaders. lavapipe allows more and has f64: every kernel is compiled
/// there.
#[test]
fn kernels_fit_the_smallest_storage_buffer_limit() {
    use gpu::device::shaders::ALL;
    let over: Vec<(&str, u32)> = ALL
        .iter()
        .filter(|k| k.storage_buffers() > 8)
        .map(|k| (k.name, k.storage_buffers()))
        .collect();
    assert_eq!(over, vec![("ppe_assemble", 9), ("ppe_assemble_f64", 10)]);
    let f64_kernels: Vec<&str> = ALL
        .iter()
        .filter(|k| k.needs_f64())
        .map(|k| k.name)
        .collect();
    assert_eq!(
        f64_kernels,
        vec![
            "ppe_assemble_f64",
            "residual_f64",
            "dot_f64_partial",
            "scale_f64_to_f32",
            "axpy_f32_into_f64"
        ]
    );
    let Some(gpu) = device() else { return };
    let ctx = gpu.context();
    for k in ALL {
        assert_eq!(
            ctx.has_kernel(k.name),
            k.storage_buffers() <= ctx.limits.max_storage_buffers_per_shader_stage
                && (ctx.has_f64() || !k.needs_f64()),
            "{}",
            k.name
        );
    }
    assert!(ctx.has_f64(), "lavapipe has f64 in shaders");
    assert!(
        ctx.has_kernel("ppe_assemble"),
        "lavapipe and GPUs bind more than 8"
    );
}
