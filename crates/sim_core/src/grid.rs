//! The fixed background-cell grid of the neighbour search. Cell size equals the kernel support
//! radius, so all neighbours of a particle lie in the 3^D cells around its own.

use crate::vector::Vector;

#[derive(Clone, Debug, PartialEq)]
pub struct CellGrid {
    pub dim: usize,
    /// Lower corner of cell (0, 0, 0) in m.
    pub origin_m: [f64; 3],
    pub cell_size_m: f64,
    /// Cells per axis (1 on unused axes).
    pub dims: [usize; 3],
    /// Periodic axes and their periods (the grid spans exactly one period on them).
    pub periodic: Periodic,
}

/// Periodic boundaries: on a periodic axis a particle leaving at `period_m` re-enters at 0,
/// and pairs interact across the boundary through the nearest image (the minimum-image
/// convention, Allen & Tildesley 1987, sec. 1.5.2). Every pair loop takes its separation
/// r_i - r_j from [`Periodic::separation`], so a system written once works in periodic and
/// walled domains alike.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Periodic {
    pub axes: [bool; 3],
    pub period_m: [f64; 3],
}

impl Periodic {
    pub fn none() -> Self {
        Self::default()
    }
    #[inline]
    pub fn any(&self) -> bool {
        self.axes[0] || self.axes[1] || self.axes[2]
    }
    /// r_i - r_j through the nearest periodic image.
    #[inline]
    pub fn separation<V: Vector>(&self, ri: V, rj: V) -> V {
        let mut d = ri - rj;
        if self.any() {
            for k in 0..V::DIM {
                if self.axes[k] {
                    let l = self.period_m[k];
                    let x = d.axis(k);
                    d.set_axis(k, x - l * (x / l).round());
                }
            }
        }
        d
    }
    /// The position moved into [0, period) on every periodic axis.
    #[inline]
    pub fn wrap<V: Vector>(&self, mut x: V) -> V {
        for k in 0..V::DIM {
            if self.axes[k] {
                let l = self.period_m[k];
                let mut v = x.axis(k).rem_euclid(l);
                if v >= l {
                    v = 0.0; // rem_euclid of a tiny negative number can round up to l
                }
                x.set_axis(k, v);
            }
        }
        x
    }
}

impl CellGrid {
    pub fn new(dim: usize, min_m: &[f64], max_m: &[f64], cell_size_m: f64) -> Self {
        let mut origin_m = [0.0; 3];
        let mut dims = [1usize; 3];
        for k in 0..dim {
            origin_m[k] = min_m[k];
            dims[k] = (((max_m[k] - min_m[k]) / cell_size_m).ceil() as usize).max(1);
        }
        Self {
            dim,
            origin_m,
            cell_size_m,
            dims,
            periodic: Periodic::none(),
        }
    }

    /// Make `axes` periodic. On those axes the grid must start at 0 and hold at least 3
    /// cells (so the 3 neighbour cells of a cell are distinct); the period is the grid's extent.
    pub fn with_periodic(mut self, axes: [bool; 3]) -> Self {
        for k in 0..3 {
            if axes[k] {
                debug_assert!(self.dims[k] >= 3 && self.origin_m[k] == 0.0);
                self.periodic.axes[k] = true;
                self.periodic.period_m[k] = self.dims[k] as f64 * self.cell_size_m;
            }
        }
        self
    }

    /// Multigrid levels this grid supports: level 1 is the grid itself and each further level
    /// merges 2 cells per axis, down to a single cell along the longest axis.
    pub fn supported_levels(&self) -> usize {
        let longest = self.dims[..self.dim]
            .iter()
            .copied()
            .max()
            .unwrap_or(1)
            .max(1);
        1 + (usize::BITS - (longest - 1).leading_zeros()) as usize
    }

    pub fn cell_count(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// Cell of a position, clamped into the grid. Clamping keeps neighbours in adjacent cells
    /// (it is 1-Lipschitz), so a particle that leaves the grid is still found, only slower.
    #[inline]
    pub fn cell_of<V: Vector>(&self, p: V) -> [i32; 3] {
        let mut c = [0i32; 3];
        for (k, ck) in c.iter_mut().enumerate().take(V::DIM) {
            let f = (p.axis(k) - self.origin_m[k]) / self.cell_size_m;
            let max = self.dims[k] as f64 - 1.0;
            *ck = if f.is_nan() {
                0
            } else if self.periodic.axes[k] {
                f.floor().rem_euclid(self.dims[k] as f64).clamp(0.0, max) as i32
            } else {
                // Truncation is the floor wherever the clamp keeps it (f >= 0; below, both
                // clamp to 0), and is one instruction where `floor` is a software routine
                // (the x86-64 baseline has no SSE4.1 rounding).
                (f as i64).clamp(0, self.dims[k] as i64 - 1) as i32
            };
        }
        c
    }

    #[inline]
    pub fn linear(&self, c: [i32; 3]) -> usize {
        (c[0] as usize) + self.dims[0] * ((c[1] as usize) + self.dims[1] * (c[2] as usize))
    }

    #[inline]
    pub fn coord_of_linear(&self, mut i: usize) -> [i32; 3] {
        let x = i % self.dims[0];
        i /= self.dims[0];
        let y = i % self.dims[1];
        let z = i / self.dims[1];
        [x as i32, y as i32, z as i32]
    }

    /// Z-order (Morton) code of a cell: particles sorted by it are close in memory when close
    /// in space (research item B of the source report: space-filling-curve renumbering).
    #[inline]
    pub fn morton(&self, c: [i32; 3]) -> u64 {
        if self.dim == 2 {
            spread2(c[0] as u64) | (spread2(c[1] as u64) << 1)
        } else {
            spread3(c[0] as u64) | (spread3(c[1] as u64) << 1) | (spread3(c[2] as u64) << 2)
        }
    }

    /// Each cell's place along the Z-order curve, by linear index: `morton_ranks()[a] <
    /// morton_ranks()[b]` exactly where `morton(a) < morton(b)` (the codes are unique). The
    /// particles' sort reads its rank from this table (4 bytes per cell, formed once per
    /// grid) instead of spreading the bits of each particle's cell every step: 1.9 M
    /// particles' keys took 34 ms of one thread with the codes and 16 with the ranks
    /// (BENCHMARKS.md, "The gather's keys by the cells' ranks").
    pub fn morton_ranks(&self) -> Vec<u32> {
        let n = self.cell_count();
        let mut by_code: Vec<(u64, u32)> = (0..n)
            .map(|l| (self.morton(self.coord_of_linear(l)), l as u32))
            .collect();
        by_code.sort_unstable();
        let mut rank = vec![0u32; n];
        for (r, &(_, l)) in by_code.iter().enumerate() {
            rank[l as usize] = r as u32;
        }
        rank
    }

    /// Linear indices of the cells adjacent to `c` (itself included), within the grid; on a
    /// periodic axis the neighbours wrap around.
    #[inline]
    pub fn for_each_neighbour_cell(&self, c: [i32; 3], mut f: impl FnMut(usize)) {
        if self.periodic.any() {
            let d = |k: usize| self.dims[k] as i32;
            let range = |k: usize| -> std::ops::RangeInclusive<i32> {
                if k >= self.dim {
                    0..=0
                } else if self.periodic.axes[k] {
                    c[k] - 1..=c[k] + 1
                } else {
                    (c[k] - 1).max(0)..=(c[k] + 1).min(d(k) - 1)
                }
            };
            for z in range(2) {
                for y in range(1) {
                    for x in range(0) {
                        let w = [x.rem_euclid(d(0)), y.rem_euclid(d(1)), z.rem_euclid(d(2))];
                        f(self.linear(w));
                    }
                }
            }
            return;
        }
        let r = |k: usize| -> (i32, i32) {
            if k < self.dim {
                ((c[k] - 1).max(0), (c[k] + 1).min(self.dims[k] as i32 - 1))
            } else {
                (0, 0)
            }
        };
        let (x0, x1) = r(0);
        let (y0, y1) = r(1);
        let (z0, z1) = r(2);
        for z in z0..=z1 {
            for y in y0..=y1 {
                for x in x0..=x1 {
                    f(self.linear([x, y, z]));
                }
            }
        }
    }
}

/// Spread the low 32 bits of `x` to the even bits.
fn spread2(mut x: u64) -> u64 {
    x &= 0xffff_ffff;
    x = (x | (x << 16)) & 0x0000_ffff_0000_ffff;
    x = (x | (x << 8)) & 0x00ff_00ff_00ff_00ff;
    x = (x | (x << 4)) & 0x0f0f_0f0f_0f0f_0f0f;
    x = (x | (x << 2)) & 0x3333_3333_3333_3333;
    x = (x | (x << 1)) & 0x5555_5555_5555_5555;
    x
}

/// Spread the low 21 bits of `x` to every third bit.
fn spread3(mut x: u64) -> u64 {
    x &= 0x1f_ffff;
    x = (x | (x << 32)) & 0x001f_0000_0000_ffff;
    x = (x | (x << 16)) & 0x001f_0000_ff00_00ff;
    x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x << 2)) & 0x1249_2492_4924_9249;
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    /// The ranks order the cells as their Morton codes do, in 2D and 3D, on grids whose
    /// sides are not powers of two, and each rank is taken once.
    #[test]
    fn the_cells_ranks_follow_their_morton_codes() {
        for (dim, size) in [(2, [1.3, 0.7, 0.0]), (3, [0.9, 0.5, 0.35])] {
            let g = CellGrid::new(dim, &[-0.1, 0.2, 0.0], &size, 0.05);
            let rank = g.morton_ranks();
            assert_eq!(rank.len(), g.cell_count());
            let mut seen = vec![false; rank.len()];
            for &r in &rank {
                assert!(
                    !std::mem::replace(&mut seen[r as usize], true),
                    "rank {r} twice"
                );
            }
            let code = |l: usize| g.morton(g.coord_of_linear(l));
            let mut by_rank: Vec<usize> = (0..rank.len()).collect();
            by_rank.sort_by_key(|&l| rank[l]);
            for w in by_rank.windows(2) {
                assert!(
                    code(w[0]) < code(w[1]),
                    "cells {} and {} out of order",
                    w[0],
                    w[1]
                );
            }
        }
    }

    /// The cell of each axis as the floor of the offset over the cell size, clamped into
    /// the grid (0 for NaN): the definition `cell_of`'s truncation must keep.
    fn floor_clamped(g: &CellGrid, p: DVec3) -> [i32; 3] {
        let mut c = [0i32; 3];
        for (k, ck) in c.iter_mut().enumerate() {
            let f = ((p.axis(k) - g.origin_m[k]) / g.cell_size_m).floor();
            let max = g.dims[k] as f64 - 1.0;
            *ck = if f.is_nan() {
                0
            } else if g.periodic.axes[k] {
                f.rem_euclid(g.dims[k] as f64).clamp(0.0, max) as i32
            } else {
                f.clamp(0.0, max) as i32
            };
        }
        c
    }

    #[test]
    fn a_position_is_in_the_cell_its_floor_gives_inside_and_outside_the_grid() {
        let h = 0.0125;
        let open = CellGrid::new(3, &[-0.1, 0.0, 0.2], &[1.5, 0.7, 0.8], h);
        let periodic = CellGrid::new(3, &[0.0, 0.0, 0.0], &[1.0, 0.5, 0.25], h)
            .with_periodic([true, false, true]);
        // Offsets in cells along each axis: inside, on the cells' borders (and one ulp
        // either side), just below the grid's start, far outside, and not numbers.
        let mut cells: Vec<f64> = vec![
            0.0, 0.5, 1.0, 7.0, 7.999, 63.0, 127.5, -0.0, -1e-12, -0.5, -1.0, -1.5, -3.7, 1e6,
            -1e6, 1e300, -1e300,
        ];
        for k in [1.0f64, 13.0, 40.0] {
            cells.push(f64::from_bits(k.to_bits() - 1));
            cells.push(f64::from_bits(k.to_bits() + 1));
        }
        let special = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY];
        let mut checked = 0;
        for g in [&open, &periodic] {
            for (i, &a) in cells.iter().enumerate() {
                let b = cells[(i * 7 + 3) % cells.len()];
                let c = cells[(i * 5 + 1) % cells.len()];
                for p in [
                    DVec3::new(a, b, c),
                    DVec3::new(b, c, a),
                    DVec3::new(special[i % 3], a, b),
                ] {
                    let p = DVec3::from_array(std::array::from_fn(|k| {
                        g.origin_m[k] + p.axis(k) * g.cell_size_m
                    }));
                    let cell = g.cell_of(p);
                    assert_eq!(cell, floor_clamped(g, p), "position {p:?}");
                    for k in 0..3 {
                        assert!(
                            (0..g.dims[k] as i32).contains(&cell[k]),
                            "{p:?} -> {cell:?}"
                        );
                    }
                    checked += 1;
                }
            }
        }
        assert_eq!(checked, 2 * 3 * cells.len());
    }
}
