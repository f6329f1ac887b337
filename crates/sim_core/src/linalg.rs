//! Sparse matrix storage shared by the PPE assembly, the solvers and the compute backends.

/// Compressed sparse row matrix with f64 values. Columns of each row are sorted ascending.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CsrMatrix {
    pub rows: usize,
    pub row_start: Vec<usize>,
    pub col: Vec<u32>,
    pub val: Vec<f64>,
}

impl CsrMatrix {
    pub fn nnz(&self) -> usize {
        self.val.len()
    }

    pub fn diagonal(&self) -> Vec<f64> {
        use rayon::prelude::*;
        // On all threads, and by bisection in the sorted rows that the assembly and the
        // coarse levels build (a linear scan of every row was 0.11 s per step at 1 M rows
        // on one thread); a row out of order falls back to the scan.
        (0..self.rows)
            .into_par_iter()
            .map(|r| {
                let (lo, hi) = (self.row_start[r], self.row_start[r + 1]);
                let k = lo + self.col[lo..hi].partition_point(|&c| (c as usize) < r);
                if k < hi && self.col[k] as usize == r {
                    return self.val[k];
                }
                (lo..hi)
                    .find(|&k| self.col[k] as usize == r)
                    .map_or(0.0, |k| self.val[k])
            })
            .collect()
    }

    /// Value at (r, c), 0 where not stored.
    pub fn get(&self, r: usize, c: usize) -> f64 {
        (self.row_start[r]..self.row_start[r + 1])
            .find(|&k| self.col[k] as usize == c)
            .map_or(0.0, |k| self.val[k])
    }

    pub fn memory_bytes(&self) -> usize {
        self.row_start.capacity() * 8 + self.col.capacity() * 4 + self.val.capacity() * 8
    }
}

#[cfg(test)]
mod tests {
    use super::CsrMatrix;

    #[test]
    fn the_diagonal_is_each_rows_own_entry_sorted_or_not() {
        // Row 0 sorted, row 1 out of order (bisection lands on column 3), row 2 without a
        // diagonal, row 3 empty, row 4 with the diagonal only.
        let m = CsrMatrix {
            rows: 5,
            row_start: vec![0, 3, 6, 8, 8, 9],
            col: vec![0, 2, 4, 0, 3, 1, 0, 4, 4],
            val: vec![1.5, -1.0, -0.5, -3.0, -2.0, 7.0, -1.0, -2.0, 4.0],
        };
        assert_eq!(m.diagonal(), vec![1.5, 7.0, 0.0, 0.0, 4.0]);
        for r in 0..m.rows {
            assert_eq!(m.diagonal()[r], m.get(r, r));
        }
    }
}
