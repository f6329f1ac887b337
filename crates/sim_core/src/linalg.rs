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
        (0..self.rows)
            .map(|r| {
                (self.row_start[r]..self.row_start[r + 1])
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
