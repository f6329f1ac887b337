//! Sparse matrix storage shared by the PPE assembly, the solvers and the compute backends.

/// Rows per task of [`CsrMatrix::from_row_fn`].
pub const ROWS_PER_TASK: usize = 1024;

/// Compressed sparse row matrix with f64 values. Columns of each row are sorted ascending.
#[derive(Clone, Debug, Default)]
pub struct CsrMatrix {
    pub rows: usize,
    pub row_start: Vec<usize>,
    pub col: Vec<u32>,
    pub val: Vec<f64>,
    /// Where each row's diagonal entry sits, as an offset from the row's start, where the
    /// builder knew it (the PPE assembly writes the diagonal itself; the coarse levels
    /// record it); empty otherwise. Only a hint: [`CsrMatrix::diagonal`] checks the column
    /// at each offset before it trusts it, so a stale hint costs a search, never a wrong
    /// value. Finding the diagonal by bisection touched about six cache lines of each row's
    /// columns (47-95 ms per step at 1 M rows on 2 threads); the hint touches one.
    pub diagonal_at: Vec<u32>,
}

/// The PPE matrix as a solver receives it: the host's f64 copy, or only its size where the
/// device formed the matrix and holds it alone (the GPU backend's `gpu.refinement:
/// Device`: the device then takes the refinement's f64 residual too, and the host forms
/// no rows).
#[derive(Clone, Copy, Debug)]
pub enum SystemMatrix<'a> {
    Host(&'a CsrMatrix),
    OnDevice { rows: usize },
}

impl<'a> SystemMatrix<'a> {
    pub fn rows(&self) -> usize {
        match self {
            SystemMatrix::Host(a) => a.rows,
            SystemMatrix::OnDevice { rows } => *rows,
        }
    }

    /// The host's copy, where there is one.
    pub fn host(&self) -> Option<&'a CsrMatrix> {
        match self {
            SystemMatrix::Host(a) => Some(a),
            SystemMatrix::OnDevice { .. } => None,
        }
    }
}

impl<'a> From<&'a CsrMatrix> for SystemMatrix<'a> {
    fn from(a: &'a CsrMatrix) -> Self {
        SystemMatrix::Host(a)
    }
}

/// Two matrices are equal when their entries are: the diagonal hint is not compared.
impl PartialEq for CsrMatrix {
    fn eq(&self, other: &Self) -> bool {
        self.rows == other.rows
            && self.row_start == other.row_start
            && self.col == other.col
            && self.val == other.val
    }
}

impl CsrMatrix {
    /// A matrix from its rows, each a list of (column, value) in ascending column order,
    /// with the diagonal hint of every row that holds its diagonal.
    pub fn from_rows(rows: Vec<Vec<(u32, f64)>>) -> CsrMatrix {
        let lengths: Vec<usize> = rows.iter().map(Vec::len).collect();
        Self::from_row_fn(&lengths, |r, col, val| {
            for (k, &(c, v)) in rows[r].iter().enumerate() {
                col[k] = c;
                val[k] = v;
            }
        })
    }

    /// A matrix of `lengths.len()` rows, row `r` holding `lengths[r]` entries that
    /// `fill(r, columns, values)` writes in ascending column order, on all threads (blocks
    /// of [`ROWS_PER_TASK`] rows), with the diagonal hint of every row that holds its
    /// diagonal. The level-1 Galerkin product's 14 k rows at 240 k particles took 1.6 ms
    /// in a serial copy out of one `Vec` per row, after the rows were formed in parallel.
    pub fn from_row_fn(
        lengths: &[usize],
        fill: impl Fn(usize, &mut [u32], &mut [f64]) + Sync,
    ) -> CsrMatrix {
        use rayon::prelude::*;
        let rows = lengths.len();
        let mut row_start = Vec::with_capacity(rows + 1);
        row_start.push(0);
        for &l in lengths {
            row_start.push(row_start[row_start.len() - 1] + l);
        }
        let nnz = row_start[rows];
        let mut m = CsrMatrix {
            rows,
            col: vec![0; nnz],
            val: vec![0.0; nnz],
            diagonal_at: vec![u32::MAX; rows],
            row_start,
        };
        // Each block of rows takes its own range of the entries.
        let mut blocks = Vec::with_capacity(rows.div_ceil(ROWS_PER_TASK));
        let (mut col, mut val) = (&mut m.col[..], &mut m.val[..]);
        for (b, diag) in m.diagonal_at.chunks_mut(ROWS_PER_TASK).enumerate() {
            let first = b * ROWS_PER_TASK;
            let len = m.row_start[first + diag.len()] - m.row_start[first];
            let (c, c_rest) = std::mem::take(&mut col).split_at_mut(len);
            let (v, v_rest) = std::mem::take(&mut val).split_at_mut(len);
            (col, val) = (c_rest, v_rest);
            blocks.push((first, diag, c, v));
        }
        let row_start = &m.row_start;
        let fill_block = |(first, diag, col, val): (usize, &mut [u32], &mut [u32], &mut [f64])| {
            let base = row_start[first];
            for (k, d) in diag.iter_mut().enumerate() {
                let r = first + k;
                let (lo, hi) = (row_start[r] - base, row_start[r + 1] - base);
                fill(r, &mut col[lo..hi], &mut val[lo..hi]);
                if let Some(at) = col[lo..hi].iter().position(|&c| c as usize == r) {
                    *d = at as u32;
                }
            }
        };
        if blocks.len() > 1 {
            blocks.into_par_iter().for_each(fill_block);
        } else {
            blocks.into_iter().for_each(fill_block);
        }
        m
    }

    pub fn nnz(&self) -> usize {
        self.val.len()
    }

    pub fn diagonal(&self) -> Vec<f64> {
        let mut d = Vec::new();
        self.diagonal_map_into(&mut d, |v| v);
        d
    }

    /// `f` of each row's diagonal entry (0 where a row has none) into `out`, whose
    /// allocation is kept: a fresh 8 MB array per step at 1 M rows was faulted in page by
    /// page.
    pub fn diagonal_map_into(&self, out: &mut Vec<f64>, f: impl Fn(f64) -> f64 + Sync) {
        use rayon::prelude::*;
        // On all threads: at the hinted offset where it holds the diagonal, else by
        // bisection in the sorted rows that the assembly and the coarse levels build (a
        // linear scan of every row was 0.11 s per step at 1 M rows on one thread); a row
        // out of order falls back to the scan.
        let hinted = self.diagonal_at.len() == self.rows;
        out.resize(self.rows, 0.0);
        out.par_iter_mut().enumerate().for_each(|(r, o)| {
            let (lo, hi) = (self.row_start[r], self.row_start[r + 1]);
            let at = |k: usize| k < hi && self.col[k] as usize == r;
            let k = if hinted && at(lo + self.diagonal_at[r] as usize) {
                Some(lo + self.diagonal_at[r] as usize)
            } else {
                let k = lo + self.col[lo..hi].partition_point(|&c| (c as usize) < r);
                if at(k) {
                    Some(k)
                } else {
                    (lo..hi).find(|&k| self.col[k] as usize == r)
                }
            };
            *o = f(k.map_or(0.0, |k| self.val[k]));
        });
    }

    /// Value at (r, c), 0 where not stored.
    pub fn get(&self, r: usize, c: usize) -> f64 {
        (self.row_start[r]..self.row_start[r + 1])
            .find(|&k| self.col[k] as usize == c)
            .map_or(0.0, |k| self.val[k])
    }

    pub fn memory_bytes(&self) -> usize {
        self.row_start.capacity() * 8
            + self.col.capacity() * 4
            + self.val.capacity() * 8
            + self.diagonal_at.capacity() * 4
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
            diagonal_at: vec![],
        };
        assert_eq!(m.diagonal(), vec![1.5, 7.0, 0.0, 0.0, 4.0]);
        for r in 0..m.rows {
            assert_eq!(m.diagonal()[r], m.get(r, r));
        }
    }

    #[test]
    fn a_diagonal_hint_is_trusted_only_where_it_holds_the_diagonal() {
        let mut m = CsrMatrix {
            rows: 3,
            row_start: vec![0, 3, 6, 9],
            col: vec![0, 1, 2, 0, 1, 2, 0, 1, 2],
            val: vec![4.0, -1.0, -2.0, -1.0, 5.0, -3.0, -2.0, -3.0, 6.0],
            diagonal_at: vec![0, 1, 2],
        };
        let exact = vec![4.0, 5.0, 6.0];
        assert_eq!(m.diagonal(), exact);
        // Stale offsets (pointing at an off-diagonal entry, past the row, or the wrong
        // length) fall back to the search.
        m.diagonal_at = vec![1, 7, 0];
        assert_eq!(m.diagonal(), exact);
        m.diagonal_at = vec![0, 1];
        assert_eq!(m.diagonal(), exact);
        // The hint is no part of the matrix's value.
        let mut other = m.clone();
        other.diagonal_at.clear();
        assert_eq!(m, other);
    }

    #[test]
    fn rows_built_in_blocks_are_the_rows_given() {
        // 3.5 blocks of rows: empty rows, rows without their diagonal, and rows whose
        // diagonal is first, inside or last.
        let rows: Vec<Vec<(u32, f64)>> = (0..3 * super::ROWS_PER_TASK + 517)
            .map(|r| {
                let len = (r * 7 + r / 3) % 6;
                let first = r.saturating_sub(len / 2 + r % 2) as u32;
                (0..len as u32)
                    .map(|k| (first + k, (r * 31 + k as usize) as f64 * 0.25))
                    .collect()
            })
            .collect();
        let m = CsrMatrix::from_rows(rows.clone());
        assert_eq!(m.rows, rows.len());
        let mut with_diagonal = 0;
        for (r, row) in rows.iter().enumerate() {
            let (lo, hi) = (m.row_start[r], m.row_start[r + 1]);
            let got: Vec<(u32, f64)> = (lo..hi).map(|k| (m.col[k], m.val[k])).collect();
            assert_eq!(&got, row, "row {r}");
            let at = row.iter().position(|e| e.0 as usize == r);
            assert_eq!(
                m.diagonal_at[r],
                at.map_or(u32::MAX, |k| k as u32),
                "row {r}"
            );
            with_diagonal += at.is_some() as usize;
        }
        assert_eq!(m.nnz(), rows.iter().map(Vec::len).sum::<usize>());
        assert!(with_diagonal > 1000 && with_diagonal < rows.len() - 1000);
    }
}
