//! Background-cell multigrid preconditioner (MGCG) after the Asai lab's GPU ISPH work:
//! level 1 is the neighbour-search cells themselves, levels 2, 3, ... merge 2 cells per axis,
//! and the preconditioner is the additive form M = D^-1 + P L1^-1 R, with L1^-1 one
//! symmetric V-cycle (damped Jacobi, equal pre- and post-smoothing) over the cell levels.
//!
//! This first version builds the cell operators by Galerkin projection (A_{k+1} = R A_k R^T,
//! R summing the unknowns of a cell), which keeps every level symmetric positive definite and
//! consistent with the particle operator without a scaling rule; the re-discretised 5/7-point
//! cell Laplacian of the research is the next step (issue 3).

use super::Preconditioner;
use gpu::ComputeBackend;
use sim_core::linalg::CsrMatrix;

/// Levels coarser than this many unknowns are not built; the coarsest is solved directly.
const DIRECT_SOLVE_MAX: usize = 400;

#[derive(Clone, Debug, Default)]
struct Level {
    /// Operator of this level.
    a: CsrMatrix,
    inv_diag: Vec<f64>,
    /// Aggregate (coarse index) of each unknown of this level, into the next level.
    parent: Vec<u32>,
}

/// The multigrid preconditioner. `set_geometry` gives it the level-1 cell of every unknown.
#[derive(Clone, Debug)]
pub struct MultigridPreconditioner {
    pub levels: usize,
    pub pre_smooth: usize,
    pub post_smooth: usize,
    /// Jacobi damping.
    pub omega: f64,
    inv_diag0: Vec<f64>,
    cell_coord_of_unknown: Vec<[i32; 3]>,
    hierarchy: Vec<Level>,
    /// Cholesky factor (row-major lower) of the coarsest operator when it is small.
    coarse_factor: Option<(usize, Vec<f64>)>,
    /// Level-1 cell (aggregate) of each particle unknown: the restriction R.
    hierarchy_parent0: Vec<u32>,
}

impl MultigridPreconditioner {
    pub fn new(levels: usize, pre_smooth: usize, post_smooth: usize) -> Self {
        Self {
            levels: levels.max(1),
            pre_smooth,
            post_smooth,
            omega: 2.0 / 3.0,
            inv_diag0: vec![],
            cell_coord_of_unknown: vec![],
            hierarchy: vec![],
            coarse_factor: None,
            hierarchy_parent0: vec![],
        }
    }

    /// Number of cell levels built at the last setup.
    pub fn built_levels(&self) -> usize {
        self.hierarchy.len()
    }
}

fn inverse_diagonal(a: &CsrMatrix) -> Vec<f64> {
    a.diagonal()
        .iter()
        .map(|d| if *d > 0.0 { 1.0 / d } else { 0.0 })
        .collect()
}

/// Aggregate unknowns by key; returns (parent of each unknown, key of each aggregate), with
/// aggregates numbered in order of first appearance (the Morton order of the unknowns).
fn aggregate(keys: &[[i32; 3]]) -> (Vec<u32>, Vec<[i32; 3]>) {
    let mut map = std::collections::HashMap::new();
    let mut parent = Vec::with_capacity(keys.len());
    let mut coarse = Vec::new();
    for k in keys {
        let id = *map.entry(*k).or_insert_with(|| {
            coarse.push(*k);
            coarse.len() as u32 - 1
        });
        parent.push(id);
    }
    (parent, coarse)
}

/// Galerkin coarse operator R A R^T for piecewise-constant aggregation.
fn galerkin(a: &CsrMatrix, parent: &[u32], n_coarse: usize) -> CsrMatrix {
    let mut rows: Vec<std::collections::BTreeMap<u32, f64>> = vec![Default::default(); n_coarse];
    for r in 0..a.rows {
        let pr = parent[r] as usize;
        for k in a.row_start[r]..a.row_start[r + 1] {
            *rows[pr].entry(parent[a.col[k] as usize]).or_insert(0.0) += a.val[k];
        }
    }
    let mut m = CsrMatrix {
        rows: n_coarse,
        row_start: vec![0],
        ..Default::default()
    };
    for row in rows {
        for (c, v) in row {
            m.col.push(c);
            m.val.push(v);
        }
        m.row_start.push(m.col.len());
    }
    m
}

fn spmv(a: &CsrMatrix, x: &[f64], y: &mut [f64]) {
    for r in 0..a.rows {
        let mut s = 0.0;
        for k in a.row_start[r]..a.row_start[r + 1] {
            s += a.val[k] * x[a.col[k] as usize];
        }
        y[r] = s;
    }
}

/// `sweeps` damped-Jacobi sweeps on A x = b from the current x.
fn jacobi(
    a: &CsrMatrix,
    inv_diag: &[f64],
    b: &[f64],
    x: &mut [f64],
    sweeps: usize,
    omega: f64,
    tmp: &mut Vec<f64>,
) {
    tmp.resize(a.rows, 0.0);
    for _ in 0..sweeps {
        spmv(a, x, tmp);
        for i in 0..a.rows {
            x[i] += omega * inv_diag[i] * (b[i] - tmp[i]);
        }
    }
}

fn cholesky(a: &CsrMatrix) -> Option<(usize, Vec<f64>)> {
    let n = a.rows;
    let mut l = vec![0.0; n * n];
    for r in 0..n {
        for k in a.row_start[r]..a.row_start[r + 1] {
            l[r * n + a.col[k] as usize] = a.val[k];
        }
    }
    for j in 0..n {
        let mut d = l[j * n + j];
        for k in 0..j {
            d -= l[j * n + k] * l[j * n + k];
        }
        if !(d > 0.0) {
            return None;
        }
        let d = d.sqrt();
        l[j * n + j] = d;
        for i in j + 1..n {
            let mut s = l[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            l[i * n + j] = s / d;
        }
        for i in 0..j {
            l[i * n + j] = 0.0;
        }
    }
    Some((n, l))
}

fn cholesky_solve(n: usize, l: &[f64], b: &[f64], x: &mut [f64]) {
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i * n + k] * x[k];
        }
        x[i] = s / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = x[i];
        for k in i + 1..n {
            s -= l[k * n + i] * x[k];
        }
        x[i] = s / l[i * n + i];
    }
}

impl MultigridPreconditioner {
    /// One symmetric V-cycle on level `k` for `A_k x = b` from x = 0.
    fn v_cycle(&self, k: usize, b: &[f64], x: &mut [f64]) {
        let lv = &self.hierarchy[k];
        x.iter_mut().for_each(|v| *v = 0.0);
        if k + 1 == self.hierarchy.len() {
            match &self.coarse_factor {
                Some((n, l)) => cholesky_solve(*n, l, b, x),
                None => {
                    let mut tmp = vec![];
                    jacobi(&lv.a, &lv.inv_diag, b, x, 50, self.omega, &mut tmp);
                }
            }
            return;
        }
        let mut tmp = vec![];
        jacobi(
            &lv.a,
            &lv.inv_diag,
            b,
            x,
            self.pre_smooth,
            self.omega,
            &mut tmp,
        );
        // Residual, restricted (sum over each aggregate).
        spmv(&lv.a, x, &mut tmp);
        let nc = self.hierarchy[k + 1].a.rows;
        let mut rc = vec![0.0; nc];
        for i in 0..lv.a.rows {
            rc[lv.parent[i] as usize] += b[i] - tmp[i];
        }
        let mut xc = vec![0.0; nc];
        self.v_cycle(k + 1, &rc, &mut xc);
        for i in 0..lv.a.rows {
            x[i] += xc[lv.parent[i] as usize];
        }
        jacobi(
            &lv.a,
            &lv.inv_diag,
            b,
            x,
            self.post_smooth,
            self.omega,
            &mut tmp,
        );
    }
}

impl Preconditioner for MultigridPreconditioner {
    fn name(&self) -> &'static str {
        "mgcg"
    }

    fn wants_cells(&self) -> bool {
        true
    }

    fn set_cells(&mut self, cell_coord_of_unknown: Vec<[i32; 3]>) {
        self.cell_coord_of_unknown = cell_coord_of_unknown;
    }

    fn setup(&mut self, a: &CsrMatrix) {
        self.inv_diag0 = inverse_diagonal(a);
        self.hierarchy.clear();
        self.coarse_factor = None;
        if self.cell_coord_of_unknown.len() != a.rows {
            return; // no geometry: M = D^-1 (Jacobi)
        }
        // Level 1: the neighbour-search cells.
        let (parent0, mut coords) = aggregate(&self.cell_coord_of_unknown);
        let mut op = galerkin(a, &parent0, coords.len());
        for level in 1..=self.levels {
            let n = op.rows;
            let last = level == self.levels || n <= DIRECT_SOLVE_MAX;
            let (parent, coarse) = if last {
                (vec![], vec![])
            } else {
                let merged: Vec<[i32; 3]> = coords
                    .iter()
                    .map(|c| [c[0] >> 1, c[1] >> 1, c[2] >> 1])
                    .collect();
                aggregate(&merged)
            };
            let inv_diag = inverse_diagonal(&op);
            let next = if last {
                None
            } else {
                Some(galerkin(&op, &parent, coarse.len()))
            };
            self.hierarchy.push(Level {
                a: op,
                inv_diag,
                parent,
            });
            match next {
                Some(m) => {
                    op = m;
                    coords = coarse;
                }
                None => break,
            }
        }
        let coarsest = &self.hierarchy.last().expect("one level").a;
        if coarsest.rows <= DIRECT_SOLVE_MAX {
            self.coarse_factor = cholesky(coarsest);
        }
        // Restriction from particles to level 1 is parents[0].
        self.hierarchy_parent0 = parent0;
    }

    fn apply(&self, r: &[f64], z: &mut [f64], backend: &dyn ComputeBackend) {
        backend.hadamard(&self.inv_diag0, r, z);
        if self.hierarchy.is_empty() {
            return;
        }
        let n1 = self.hierarchy[0].a.rows;
        let mut r1 = vec![0.0; n1];
        for (i, ri) in r.iter().enumerate() {
            r1[self.hierarchy_parent0[i] as usize] += ri;
        }
        let mut e1 = vec![0.0; n1];
        self.v_cycle(0, &r1, &mut e1);
        for (i, zi) in z.iter_mut().enumerate() {
            *zi += e1[self.hierarchy_parent0[i] as usize];
        }
    }

    fn memory_bytes(&self) -> usize {
        self.hierarchy
            .iter()
            .map(|l| l.a.memory_bytes() + l.inv_diag.capacity() * 8 + l.parent.capacity() * 4)
            .sum::<usize>()
            + self.inv_diag0.capacity() * 8
            + self.cell_coord_of_unknown.capacity() * 12
            + self
                .coarse_factor
                .as_ref()
                .map_or(0, |f| f.1.capacity() * 8)
    }
}
