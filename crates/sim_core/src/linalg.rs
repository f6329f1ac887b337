//! Sparse matrix storage shared by the PPE assembly, the solvers and the compute backends.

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
        let mut m = CsrMatrix {
            rows: rows.len(),
            row_start: Vec::with_capacity(rows.len() + 1),
            ..Default::default()
        };
        m.row_start.push(0);
        let nnz = rows.iter().map(|r| r.len()).sum();
        m.col.reserve(nnz);
        m.val.reserve(nnz);
        m.diagonal_at.reserve(m.rows);
        for (r, row) in rows.into_iter().enumerate() {
            let at = row.iter().position(|e| e.0 as usize == r);
            m.diagonal_at.push(at.map_or(u32::MAX, |k| k as u32));
            for (c, v) in row {
                m.col.push(c);
                m.val.push(v);
            }
            m.row_start.push(m.col.len());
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
}
