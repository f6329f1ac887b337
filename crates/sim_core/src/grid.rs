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
            let f = ((p.axis(k) - self.origin_m[k]) / self.cell_size_m).floor();
            let max = self.dims[k] as f64 - 1.0;
            *ck = if f.is_nan() {
                0
            } else if self.periodic.axes[k] {
                f.rem_euclid(self.dims[k] as f64).clamp(0.0, max) as i32
            } else {
                f.clamp(0.0, max) as i32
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
