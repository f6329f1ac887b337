//! The CPU backend: rayon over fixed-size chunks. Every reduction sums fixed chunks in order,
//! so results do not depend on how many threads run.

use crate::{ComputeBackend, GpuError, NeighbourQuery};
use rayon::prelude::*;
use sim_core::linalg::CsrMatrix;
use sim_core::resources::NeighbourList;

/// Elements per chunk of a parallel loop: large enough to amortise scheduling, small enough
/// to balance two to sixteen threads on 10^4..10^7 particles.
pub const CHUNK: usize = 4096;

/// Below this length a vector kernel runs on the calling thread: waking the pool costs more
/// than the work (measured: tens of microseconds per parallel call on the 2-core VMs).
/// The chunked summation order is the same either way, so results do not change.
pub const PARALLEL_MIN_LEN: usize = 1 << 16;

#[derive(Clone, Copy, Debug, Default)]
pub struct CpuBackend;

impl ComputeBackend for CpuBackend {
    fn name(&self) -> &'static str {
        "cpu"
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }

    fn dot(&self, a: &[f64], b: &[f64]) -> f64 {
        debug_assert_eq!(a.len(), b.len());
        let chunk_dot = |(x, y): (&[f64], &[f64])| dot_unrolled(x, y);
        if a.len() < PARALLEL_MIN_LEN {
            return a
                .chunks(CHUNK)
                .zip(b.chunks(CHUNK))
                .map(chunk_dot)
                .fold(0.0, |s, v| s + v);
        }
        let partial: Vec<f64> = a
            .par_chunks(CHUNK)
            .zip(b.par_chunks(CHUNK))
            .map(chunk_dot)
            .collect();
        partial.iter().fold(0.0, |s, v| s + v)
    }

    fn axpy(&self, alpha: f64, x: &[f64], y: &mut [f64]) {
        if y.len() < PARALLEL_MIN_LEN {
            y.iter_mut().zip(x).for_each(|(y, x)| *y += alpha * x);
            return;
        }
        y.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(y, x)| y.iter_mut().zip(x).for_each(|(y, x)| *y += alpha * x));
    }

    fn xpby(&self, x: &[f64], beta: f64, y: &mut [f64]) {
        if y.len() < PARALLEL_MIN_LEN {
            y.iter_mut().zip(x).for_each(|(y, x)| *y = x + beta * *y);
            return;
        }
        y.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(y, x)| y.iter_mut().zip(x).for_each(|(y, x)| *y = x + beta * *y));
    }

    fn hadamard(&self, d: &[f64], x: &[f64], y: &mut [f64]) {
        if y.len() < PARALLEL_MIN_LEN {
            y.iter_mut()
                .zip(x.iter().zip(d))
                .for_each(|(y, (x, d))| *y = d * x);
            return;
        }
        y.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK).zip(d.par_chunks(CHUNK)))
            .for_each(|(y, (x, d))| {
                y.iter_mut()
                    .zip(x.iter().zip(d))
                    .for_each(|(y, (x, d))| *y = d * x)
            });
    }

    fn spmv(&self, a: &CsrMatrix, x: &[f64], y: &mut [f64]) {
        let rows = |r0: usize, ys: &mut [f64]| {
            for (k, y) in ys.iter_mut().enumerate() {
                let r = r0 + k;
                let (lo, hi) = (a.row_start[r], a.row_start[r + 1]);
                *y = row_dot(&a.val[lo..hi], &a.col[lo..hi], x);
            }
        };
        // A row holds about 20 (2D) to 60 (3D) entries: parallel from fewer rows than vectors.
        if y.len() * 8 < PARALLEL_MIN_LEN {
            rows(0, y);
            return;
        }
        y.par_chunks_mut(CHUNK / 4)
            .enumerate()
            .for_each(|(c, ys)| rows(c * (CHUNK / 4), ys));
    }

    fn neighbour_list(&self, q: &NeighbourQuery<'_>) -> Result<NeighbourList, GpuError> {
        let mut out = NeighbourList::default();
        self.neighbour_list_into(q, &mut out)?;
        Ok(out)
    }

    fn neighbour_list_into(
        &self,
        q: &NeighbourQuery<'_>,
        out: &mut NeighbourList,
    ) -> Result<(), GpuError> {
        let n = q.wants.len();
        let r2 = q.radius_m * q.radius_m;
        let chunk = 1024;
        // Cases are validated to 2 or 3 dimensions before a backend sees them.
        let scan = |c: usize| match (q.dim, q.grid.periodic.any()) {
            (2, false) => scan_chunk::<2, false>(q, r2, c, chunk),
            (2, true) => scan_chunk::<2, true>(q, r2, c, chunk),
            (3, false) => scan_chunk::<3, false>(q, r2, c, chunk),
            (3, true) => scan_chunk::<3, true>(q, r2, c, chunk),
            (d, _) => unreachable!("neighbour list: dimension {d} (cases have 2 or 3)"),
        };
        let parts: Vec<(Vec<u32>, Vec<u32>)> =
            (0..n.div_ceil(chunk)).into_par_iter().map(scan).collect();
        // Last step's arrays are reused (their pages are already mapped): only growth is
        // zero-filled. Each chunk's counts and neighbours are then copied into their own
        // stretch on all threads (a serial copy of the list was 0.06 s per step at 1 M).
        let mut first_pair = Vec::with_capacity(parts.len() + 1);
        first_pair.push(0usize);
        for p in &parts {
            first_pair.push(first_pair.last().expect("non-empty") + p.1.len());
        }
        let total = *first_pair.last().expect("non-empty");
        let (start, index) = out.rebuild_parts();
        start.resize(n + 1, 0);
        index.resize(total, 0);
        start[0] = 0;
        let mut start_rest = &mut start[1..];
        let mut index_rest = &mut index[..];
        let mut pieces = Vec::with_capacity(parts.len());
        for (p, &offset) in parts.iter().zip(&first_pair) {
            let (s, sr) = std::mem::take(&mut start_rest).split_at_mut(p.0.len());
            let (x, xr) = std::mem::take(&mut index_rest).split_at_mut(p.1.len());
            pieces.push((p, offset, s, x));
            (start_rest, index_rest) = (sr, xr);
        }
        pieces
            .into_par_iter()
            .for_each(|((counts, idx), offset, s, x)| {
                let mut end = offset as u32;
                for (s, &c) in s.iter_mut().zip(counts) {
                    end += c;
                    *s = end;
                }
                x.copy_from_slice(idx);
            });
        Ok(())
    }
}

/// The pairs of the particles `c * chunk ..` within the radius (squared: `r2`): the count of
/// each particle and its neighbours in ascending order. The dimension and whether any axis is
/// periodic are compile-time constants, so the distance loop is straight-line code; the
/// arithmetic (d = x_i - x_j, wrapped on periodic axes, summed in axis order) is the same in
/// every instance.
fn scan_chunk<const D: usize, const PERIODIC: bool>(
    q: &NeighbourQuery<'_>,
    r2: f64,
    c: usize,
    chunk: usize,
) -> (Vec<u32>, Vec<u32>) {
    let (positions, grid, wants) = (q.positions, q.grid, q.wants);
    let periodic = grid.periodic;
    let lo = c * chunk;
    let hi = (lo + chunk).min(wants.len());
    let mut counts = Vec::with_capacity(hi - lo);
    let mut index = Vec::with_capacity((hi - lo) * 24);
    let point = |i: usize| -> [f64; D] {
        positions[i * D..i * D + D]
            .try_into()
            .expect("D coordinates per particle")
    };
    // The neighbour cells' particle ranges in ascending order (the particles are sorted by
    // cell, so each cell's are one range): every list comes out in ascending particle
    // order, and the PPE's rows need no sort. Consecutive particles share a cell, so the
    // ranges are gathered and sorted once per cell.
    let mut stencil: Vec<(u32, u32)> = Vec::with_capacity(27);
    let mut stencil_cell = u32::MAX;
    for i in lo..hi {
        let before = index.len();
        if wants[i] {
            let pi = point(i);
            if q.cell_of[i] != stencil_cell {
                stencil_cell = q.cell_of[i];
                stencil.clear();
                let ci = grid.coord_of_linear(stencil_cell as usize);
                grid.for_each_neighbour_cell(ci, |cell| {
                    let range = q.cell_range[cell];
                    if range.0 < range.1 {
                        stencil.push(range);
                    }
                });
                stencil.sort_unstable();
            }
            for &(first, end) in &stencil {
                for j in first as usize..end as usize {
                    if j == i {
                        continue;
                    }
                    let pj = point(j);
                    let mut d2 = 0.0;
                    for k in 0..D {
                        let mut d = pi[k] - pj[k];
                        if PERIODIC && periodic.axes[k] {
                            let l = periodic.period_m[k];
                            d -= l * (d / l).round();
                        }
                        d2 += d * d;
                    }
                    if d2 < r2 {
                        index.push(j as u32);
                    }
                }
            }
        }
        counts.push((index.len() - before) as u32);
    }
    (counts, index)
}

/// Dot product with four independent accumulators: a single running sum is bound by the
/// floating-point add latency (about 4 cycles per element); four keep the FMA units busy.
/// The summation order is fixed, so the result is the same on any thread count.
#[inline]
pub fn dot_unrolled(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len());
    let (x, y) = (&x[..n], &y[..n]);
    let mut acc = [0.0f64; 4];
    let mut xc = x.chunks_exact(4);
    let mut yc = y.chunks_exact(4);
    for (a, b) in (&mut xc).zip(&mut yc) {
        for k in 0..4 {
            acc[k] += a[k] * b[k];
        }
    }
    let mut tail = 0.0;
    for (a, b) in xc.remainder().iter().zip(yc.remainder()) {
        tail += a * b;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// One CSR row times x, with four accumulators (see [`dot_unrolled`]).
#[inline]
pub fn row_dot(val: &[f64], col: &[u32], x: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let mut vc = val.chunks_exact(4);
    let mut cc = col.chunks_exact(4);
    for (v, c) in (&mut vc).zip(&mut cc) {
        for k in 0..4 {
            acc[k] += v[k] * x[c[k] as usize];
        }
    }
    let mut tail = 0.0;
    for (v, c) in vc.remainder().iter().zip(cc.remainder()) {
        tail += v * x[*c as usize];
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}
