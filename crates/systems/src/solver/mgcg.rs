//! Background-cell multigrid preconditioner (MGCG) after the Asai lab's GPU ISPH work:
//! level 1 is the neighbour-search cells themselves, levels 2, 3, ... merge 2 cells per axis,
//! and one symmetric V-cycle (damped Jacobi, equal pre- and post-smoothing) over the cell
//! levels enters conjugate gradient either additively, M^-1 = D^-1 + P V R (the research's
//! form), or multiplicatively, as the coarse correction of a V-cycle whose finest level is
//! the particles.
//!
//! Cell operators are either re-discretised on every level (5-point / 7-point Laplacian from
//! the cell classification: a cell holding unknowns is an unknown, an empty or free-surface
//! cell is Dirichlet p = 0, a wall cell is Neumann) or Galerkin products R A R^T. R sums the
//! unknowns of a cell and P = R^T copies a cell value to its unknowns, so every level stays
//! symmetric and the V-cycle is a symmetric positive definite operator.
//!
//! Scaling of the re-discretised operator: a row of the particle matrix approximates
//! -lap p at its particle (ppe_assembly.rs), so R A p over a cell approximates
//! (1 / V_p) * integral of -lap p over the cell, V_p the particle volume. The finite-volume
//! form of that integral gives each cell face the coefficient h^(d-1) / h / V_p = h^(d-2) / V_p
//! at cell size h, which is what the levels use (h doubles per level).

use super::{CellGeometry, Preconditioner};
use gpu::ComputeBackend;
use rayon::prelude::*;
use sim_core::case::{CellOperator, MgCycle, MgShape};
use sim_core::linalg::{CsrMatrix, SystemMatrix};
use std::hash::{BuildHasherDefault, Hasher};

/// Cell maps are rebuilt every step: a multiply-rotate hash (the Fx hash of rustc) on the
/// integer cell coordinates is several times faster than the default SipHash here, and the
/// keys are not attacker-controlled.
#[derive(Default, Clone, Copy)]
struct CellHasher(u64);

impl Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.write_u64(*b as u64);
        }
    }
    fn write_i32(&mut self, v: i32) {
        self.write_u64(v as u32 as u64);
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_usize(&mut self, v: usize) {
        self.write_u64(v as u64);
    }
}

type HashMap<K, V> = std::collections::HashMap<K, V, BuildHasherDefault<CellHasher>>;

/// The coarsest level is solved by dense Cholesky when it has at most this many cells, and
/// coarsening stops there.
pub const DIRECT_SOLVE_MAX: usize = 64;
/// Jacobi sweeps on a coarsest level too large for the direct solve (a level count that stops
/// coarsening early): a fixed sweep count keeps the cycle a fixed symmetric operator.
const COARSE_SWEEPS: usize = 50;
/// Below this many rows the level kernels run on one thread (rayon overhead dominates).
const PARALLEL_MIN_ROWS: usize = 8192;

/// Class of a background cell on one level.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CellClass {
    /// Holds pressure unknowns.
    Fluid,
    /// Holds only free-surface (Dirichlet) fluid particles: p = 0.
    FreeSurface,
    /// Holds boundary particles and no fluid: Neumann (no flux through its faces).
    Wall,
    /// Holds nothing: outside the fluid, p = 0 (Dirichlet).
    Empty,
}

impl CellClass {
    /// Whether a face towards a cell of this class carries a Dirichlet p = 0 condition.
    pub fn is_dirichlet(self) -> bool {
        matches!(self, CellClass::FreeSurface | CellClass::Empty)
    }
}

#[derive(Clone, Debug, Default)]
struct Level {
    a: CsrMatrix,
    inv_diag: Vec<f64>,
    /// Cell coordinate of each unknown of this level (in this level's units).
    coords: Vec<[i32; 3]>,
    /// Non-fluid cells of this level that border the fluid, with their class.
    boundary: HashMap<[i32; 3], CellClass>,
    /// Aggregate of each row in the next coarser level (empty on the coarsest).
    parent: Vec<u32>,
    /// Children (rows of this level) of each coarse row, CSR-style.
    child_start: Vec<usize>,
    child: Vec<u32>,
    // Scratch, kept between applies.
    b: Vec<f64>,
    x: Vec<f64>,
    tmp: Vec<f64>,
}

/// The multigrid preconditioner. [`Preconditioner::set_geometry`] gives it the cells.
#[derive(Clone, Debug)]
pub struct MultigridPreconditioner {
    pub levels: usize,
    pub pre_smooth: usize,
    pub post_smooth: usize,
    /// Jacobi damping.
    pub omega: f64,
    pub operator: CellOperator,
    pub cycle: MgCycle,
    /// Least fill for a cell to be a fluid unknown of the re-discretised levels.
    pub min_fill: f64,
    /// Coarsening stops at a level of at most this many cells, solved by Cholesky.
    pub direct_solve_max: usize,
    /// Coarse corrections per level and cycle: 1 is the V-cycle, 2 the W-cycle.
    pub cycle_index: usize,
    geometry: CellGeometry,
    inv_diag0: Vec<f64>,
    /// The device solver takes D0^-1 from its own copy of the matrix: the set-up leaves
    /// `inv_diag0` empty (and the CPU `apply` must not be called).
    inverse_diagonal_on_device: bool,
    /// Level-1 cell of each particle unknown (restriction R from the particles).
    parent0: Vec<u32>,
    child_start0: Vec<usize>,
    child0: Vec<u32>,
    hierarchy: Vec<Level>,
    /// Whether the set-up found each level's boundary classes (the re-discretised
    /// operator needs them; for Galerkin levels they are found when asked for).
    classes_built: bool,
    /// Cholesky factor (row-major lower) of the coarsest operator when it is small.
    coarse_factor: Option<(usize, Vec<f64>)>,
    /// Particle-level scratch of the multiplicative cycle.
    t0: Vec<f64>,
}

impl MultigridPreconditioner {
    pub fn new(levels: usize, pre_smooth: usize, post_smooth: usize) -> Self {
        Self {
            levels: levels.max(1),
            pre_smooth,
            post_smooth,
            omega: 2.0 / 3.0,
            operator: CellOperator::default(),
            cycle: MgCycle::default(),
            min_fill: 0.25,
            direct_solve_max: DIRECT_SOLVE_MAX,
            cycle_index: MgShape::default().cycle_index(),
            geometry: CellGeometry::default(),
            inv_diag0: vec![],
            inverse_diagonal_on_device: false,
            parent0: vec![],
            child_start0: vec![],
            child0: vec![],
            hierarchy: vec![],
            classes_built: false,
            coarse_factor: None,
            t0: vec![],
        }
    }

    pub fn with_operator(mut self, operator: CellOperator) -> Self {
        self.operator = operator;
        self
    }

    pub fn with_cycle(mut self, cycle: MgCycle) -> Self {
        self.cycle = cycle;
        self
    }

    pub fn with_shape(mut self, shape: MgShape) -> Self {
        self.cycle_index = shape.cycle_index();
        self
    }

    pub fn with_damping(mut self, omega: f64) -> Self {
        self.omega = omega;
        self
    }

    /// Leave D0^-1 to the device solver, which takes it from its copy of the matrix
    /// (`DevicePcg::inverts_diagonal`): `setup` then skips it (37 ms per step at 1 M on
    /// 2 threads) and this preconditioner can no longer be applied on the CPU.
    pub fn set_inverse_diagonal_on_device(&mut self, on_device: bool) {
        self.inverse_diagonal_on_device = on_device;
    }

    /// Number of cell levels built at the last setup.
    pub fn built_levels(&self) -> usize {
        self.hierarchy.len()
    }

    /// Operator of cell level `k` (0 = the neighbour-search cells) from the last setup.
    pub fn level_operator(&self, k: usize) -> &CsrMatrix {
        &self.hierarchy[k].a
    }

    /// Cell coordinates of the unknowns of level `k`, in that level's cell units.
    pub fn level_cells(&self, k: usize) -> &[[i32; 3]] {
        &self.hierarchy[k].coords
    }

    /// Class of cell `c` (in level-`k` units) at the last setup: fluid, or the class of a face
    /// neighbour of the fluid (cells away from the fluid read as Empty).
    pub fn level_class(&self, k: usize, c: [i32; 3]) -> CellClass {
        let lv = &self.hierarchy[k];
        if lv.coords.contains(&c) {
            return CellClass::Fluid;
        }
        let found = |b: &HashMap<[i32; 3], CellClass>| b.get(&c).copied();
        let class = if self.classes_built {
            found(&lv.boundary)
        } else {
            found(&self.boundary_classes()[k])
        };
        class.unwrap_or(CellClass::Empty)
    }

    /// The hierarchy of the last setup for the device solver (`gpu::device::pcg`): the level
    /// operators, their inverse diagonals and the cell maps. None when no level was built
    /// (M = D^-1).
    pub fn export_device(&self) -> Option<gpu::device::pcg::DeviceMultigrid<'_>> {
        if self.hierarchy.is_empty() {
            return None;
        }
        Some(gpu::device::pcg::DeviceMultigrid {
            levels: self
                .hierarchy
                .iter()
                .map(|l| gpu::device::pcg::DeviceLevel {
                    a: &l.a,
                    inv_diag: &l.inv_diag,
                    parent: &l.parent,
                    child_start: &l.child_start,
                    child: &l.child,
                })
                .collect(),
            inv_diag0: &self.inv_diag0,
            parent0: &self.parent0,
            child_start0: &self.child_start0,
            child0: &self.child0,
            omega: self.omega,
            pre_smooth: self.pre_smooth,
            post_smooth: self.post_smooth,
            cycle_index: self.cycle_index,
            multiplicative: self.cycle == MgCycle::Multiplicative,
            direct_solve_max: if self.coarse_factor.is_some() {
                self.direct_solve_max.max(1)
            } else {
                0
            },
        })
    }

    /// (rows, nonzeros) of every level, finest first.
    pub fn level_sizes(&self) -> Vec<(usize, usize)> {
        self.hierarchy
            .iter()
            .map(|l| (l.a.rows, l.a.nnz()))
            .collect()
    }

    /// Bytes one application moves through memory, by the streaming model of BENCHMARKS.md:
    /// a CSR product streams 12 bytes per nonzero and 24 per row, a Jacobi update 40 per row,
    /// restriction and prolongation 24 per fine row, a diagonal scaling 24 per row.
    pub fn bytes_per_apply(&self, particle_matrix: &CsrMatrix) -> f64 {
        let spmv = |a: &CsrMatrix| 12.0 * a.nnz() as f64 + 24.0 * a.rows as f64;
        let sweep = |a: &CsrMatrix| spmv(a) + 40.0 * a.rows as f64;
        let n0 = particle_matrix.rows as f64;
        let mut bytes = 24.0 * n0 + 24.0 * n0 * 2.0; // D^-1 r, restrict, prolong
        if self.cycle == MgCycle::Multiplicative {
            bytes += (self.pre_smooth + self.post_smooth) as f64 * sweep(particle_matrix);
        }
        // Level k (0 = level 1) is visited gamma^k times per cycle; each visit smooths
        // pre + post times and makes gamma coarse corrections (residual, restrict, prolong).
        let gamma = self.cycle_index.max(1) as f64;
        let last = self.hierarchy.len().saturating_sub(1);
        for (k, lv) in self.hierarchy.iter().enumerate() {
            let visits = gamma.powi(k as i32);
            if k == last {
                bytes += visits
                    * match &self.coarse_factor {
                        Some((n, _)) => 8.0 * (*n * *n) as f64,
                        None => COARSE_SWEEPS as f64 * sweep(&lv.a),
                    };
            } else {
                bytes += visits
                    * ((self.pre_smooth + self.post_smooth) as f64 * sweep(&lv.a)
                        + gamma * (spmv(&lv.a) + 48.0 * lv.a.rows as f64));
            }
        }
        bytes
    }
}

fn inverse_diagonal(a: &CsrMatrix) -> Vec<f64> {
    let mut inv = Vec::new();
    inverse_diagonal_into(a, &mut inv);
    inv
}

/// 1 / A_ii, 0 where A_ii <= 0, into `out` (its allocation kept between steps).
fn inverse_diagonal_into(a: &CsrMatrix, out: &mut Vec<f64>) {
    a.diagonal_map_into(out, |d| if d > 0.0 { 1.0 / d } else { 0.0 });
}

/// Aggregate rows by key: (parent of each row, key of each aggregate). The
/// aggregates are numbered in order of first appearance, so Morton-ordered rows give
/// Morton-ordered aggregates (the children of one cell are contiguous in Morton order).
fn aggregate(keys: &[[i32; 3]]) -> (Vec<u32>, Vec<[i32; 3]>) {
    let mut map: HashMap<[i32; 3], u32> = HashMap::default();
    let mut parent = Vec::with_capacity(keys.len());
    let mut coarse: Vec<[i32; 3]> = Vec::new();
    let mut last: Option<([i32; 3], u32)> = None;
    for k in keys {
        let id = match last {
            Some((key, id)) if key == *k => id,
            _ => *map.entry(*k).or_insert_with(|| {
                coarse.push(*k);
                coarse.len() as u32 - 1
            }),
        };
        last = Some((*k, id));
        parent.push(id);
    }
    (parent, coarse)
}

/// Galerkin coarse operator R A R^T for piecewise-constant aggregation: one coarse row per
/// aggregate, built in parallel from its children's rows with a sparse accumulator (a marker
/// per coarse column, so each fine nonzero costs O(1); a coarse row has at most 3^d entries).
///
/// Where every aggregate's rows are one contiguous range (on level 1 the cell-sorted
/// particles make it so, on the cell levels their Morton numbering), a row's columns that
/// fall in the range of the last column's aggregate are added without looking up their
/// parent: the sorted rows of a cell's particles hold one run of columns per neighbour
/// cell, so most entries continue a run. The entries are added in the same order either
/// way, so the result is the same to the bit.
fn galerkin(a: &CsrMatrix, parent: &[u32], child_start: &[usize], child: &[u32]) -> CsrMatrix {
    galerkin_by(a, parent, child_start, child, true)
}

/// [`galerkin`], taking the runs of columns (`runs`) where the aggregates allow it.
fn galerkin_by(
    a: &CsrMatrix,
    parent: &[u32],
    child_start: &[usize],
    child: &[u32],
    runs: bool,
) -> CsrMatrix {
    let n_coarse = child_start.len() - 1;
    // The fine range [first, end) of each aggregate, where each is contiguous.
    let ranges: Option<Vec<(u32, u32)>> = if runs {
        (0..n_coarse)
            .map(|i| {
                let c = &child[child_start[i]..child_start[i + 1]];
                let (first, last) = (*c.first()?, *c.last()?);
                let contiguous = c.windows(2).all(|w| w[1] == w[0] + 1);
                contiguous.then_some((first, last + 1))
            })
            .collect()
    } else {
        None
    };
    let rows: Vec<Vec<(u32, f64)>> = (0..n_coarse)
        .into_par_iter()
        .map_init(
            || vec![u32::MAX; n_coarse],
            |slot, i| {
                // slot[c] = position of coarse column c in this row's output, valid when the
                // entry there has column c (stale slots from other rows are detected).
                let mut out: Vec<(u32, f64)> = Vec::with_capacity(32);
                let mut add = |p: u32, v: f64, out: &mut Vec<(u32, f64)>| -> usize {
                    let s = slot[p as usize] as usize;
                    match out.get_mut(s) {
                        Some(e) if e.0 == p => {
                            e.1 += v;
                            s
                        }
                        _ => {
                            slot[p as usize] = out.len() as u32;
                            out.push((p, v));
                            out.len() - 1
                        }
                    }
                };
                for &r in &child[child_start[i]..child_start[i + 1]] {
                    let r = r as usize;
                    let (k0, k1) = (a.row_start[r], a.row_start[r + 1]);
                    match &ranges {
                        Some(ranges) => {
                            // Each run of columns in one aggregate's range is summed in a
                            // register from the entry's partial sum, in the entries' order.
                            let (cols, vals) = (&a.col[k0..k1], &a.val[k0..k1]);
                            let mut k = 0;
                            while k < cols.len() {
                                let p = parent[cols[k] as usize];
                                if p == NO_PARENT {
                                    k += 1;
                                    continue;
                                }
                                let at = add(p, vals[k], &mut out);
                                let mut sum = out[at].1;
                                let (lo, hi) = ranges[p as usize];
                                k += 1;
                                while k < cols.len() && cols[k] >= lo && cols[k] < hi {
                                    sum += vals[k];
                                    k += 1;
                                }
                                out[at].1 = sum;
                            }
                        }
                        None => {
                            for k in k0..k1 {
                                let p = parent[a.col[k] as usize];
                                if p != NO_PARENT {
                                    add(p, a.val[k], &mut out);
                                }
                            }
                        }
                    }
                }
                out.sort_by_key(|e| e.0);
                out
            },
        )
        .collect();
    CsrMatrix::from_rows(rows)
}

/// Faces of a cell: the 2d axis neighbours.
fn face_neighbours(c: [i32; 3], dim: usize) -> impl Iterator<Item = [i32; 3]> {
    (0..dim).flat_map(move |k| {
        [-1, 1].into_iter().map(move |s| {
            let mut n = c;
            n[k] += s;
            n
        })
    })
}

/// Classes of the non-fluid cells next to the fluid cells `fluid`, given the classes of the
/// occupied non-fluid cells of this level (`occupied`); the rest are Empty.
fn border_classes(
    fluid: &HashMap<[i32; 3], u32>,
    occupied: &HashMap<[i32; 3], CellClass>,
    coords: &[[i32; 3]],
    dim: usize,
) -> HashMap<[i32; 3], CellClass> {
    let mut boundary = HashMap::default();
    for &c in coords {
        for n in face_neighbours(c, dim) {
            if !fluid.contains_key(&n) {
                boundary.insert(n, occupied.get(&n).copied().unwrap_or(CellClass::Empty));
            }
        }
    }
    boundary
}

/// The re-discretised cell Laplacian of one level: face coefficient `coeff` towards fluid
/// and Dirichlet neighbours (a Dirichlet face adds to the diagonal only), none towards walls.
fn finite_difference(
    coords: &[[i32; 3]],
    index: &HashMap<[i32; 3], u32>,
    boundary: &HashMap<[i32; 3], CellClass>,
    dim: usize,
    coeff: f64,
) -> CsrMatrix {
    let rows: Vec<Vec<(u32, f64)>> = coords
        .par_iter()
        .enumerate()
        .map(|(i, &c)| {
            let mut row = Vec::with_capacity(2 * dim + 1);
            let mut diag = 0.0;
            for n in face_neighbours(c, dim) {
                if let Some(&j) = index.get(&n) {
                    diag += coeff;
                    row.push((j, -coeff));
                } else if boundary
                    .get(&n)
                    .copied()
                    .unwrap_or(CellClass::Empty)
                    .is_dirichlet()
                {
                    diag += coeff;
                }
            }
            row.push((i as u32, diag));
            row.sort_by_key(|e| e.0);
            row
        })
        .collect();
    CsrMatrix::from_rows(rows)
}

/// Class of a coarse non-fluid cell from its children: a free-surface child makes it
/// Dirichlet, else a wall child makes it Neumann, else it is empty (Dirichlet).
fn merge_class(a: CellClass, b: CellClass) -> CellClass {
    use CellClass::*;
    match (a, b) {
        (Fluid, _) | (_, Fluid) => Fluid,
        (FreeSurface, _) | (_, FreeSurface) => FreeSurface,
        (Wall, _) | (_, Wall) => Wall,
        _ => Empty,
    }
}

fn spmv(a: &CsrMatrix, x: &[f64], y: &mut [f64]) {
    let row = |r: usize| {
        let mut s = 0.0;
        for k in a.row_start[r]..a.row_start[r + 1] {
            s += a.val[k] * x[a.col[k] as usize];
        }
        s
    };
    if a.rows >= PARALLEL_MIN_ROWS {
        y.par_iter_mut().enumerate().for_each(|(r, v)| *v = row(r));
    } else {
        y.iter_mut().enumerate().for_each(|(r, v)| *v = row(r));
    }
}

/// x += omega D^-1 (b - t), row by row.
fn jacobi_update(inv_diag: &[f64], b: &[f64], t: &[f64], x: &mut [f64], omega: f64) {
    let f = |(i, v): (usize, &mut f64)| *v += omega * inv_diag[i] * (b[i] - t[i]);
    if x.len() >= PARALLEL_MIN_ROWS {
        x.par_iter_mut().enumerate().for_each(f);
    } else {
        x.iter_mut().enumerate().for_each(f);
    }
}

/// `sweeps` damped-Jacobi sweeps on A x = b; `from_zero` skips the product of the first.
#[allow(clippy::too_many_arguments)]
fn jacobi(
    a: &CsrMatrix,
    inv_diag: &[f64],
    b: &[f64],
    x: &mut [f64],
    tmp: &mut [f64],
    sweeps: usize,
    omega: f64,
    from_zero: bool,
) {
    for s in 0..sweeps {
        if s == 0 && from_zero {
            for i in 0..x.len() {
                x[i] = omega * inv_diag[i] * b[i];
            }
            continue;
        }
        spmv(a, x, tmp);
        jacobi_update(inv_diag, b, tmp, x, omega);
    }
}

/// out[i] = sum over the children c of i of (b[c] - t[c]).
fn restrict(child_start: &[usize], child: &[u32], b: &[f64], t: Option<&[f64]>, out: &mut [f64]) {
    let f = |(i, v): (usize, &mut f64)| {
        let mut s = 0.0;
        for &c in &child[child_start[i]..child_start[i + 1]] {
            let c = c as usize;
            s += b[c] - t.map_or(0.0, |t| t[c]);
        }
        *v = s;
    };
    if child.len() >= PARALLEL_MIN_ROWS {
        out.par_iter_mut().enumerate().for_each(f);
    } else {
        out.iter_mut().enumerate().for_each(f);
    }
}

/// x[c] += xc[parent[c]].
fn prolong_add(parent: &[u32], xc: &[f64], x: &mut [f64]) {
    let f = |(c, v): (usize, &mut f64)| {
        if let Some(e) = xc.get(parent[c] as usize) {
            *v += e; // NO_PARENT indexes past the end: no coarse correction
        }
    };
    if x.len() >= PARALLEL_MIN_ROWS {
        x.par_iter_mut().enumerate().for_each(f);
    } else {
        x.iter_mut().enumerate().for_each(f);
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
    /// One symmetric cycle over the cell levels for A_1 x = b, with b in `hierarchy[0].b` on
    /// entry and x in `hierarchy[0].x` on exit: a V-cycle for `cycle_index` 1, a W-cycle for 2.
    fn v_cycle(&mut self) {
        let coarse = self.coarse_factor.as_ref();
        let (omega, pre, post, gamma) = (
            self.omega,
            self.pre_smooth,
            self.post_smooth,
            self.cycle_index.max(1),
        );
        cycle(&mut self.hierarchy, coarse, omega, pre, post, gamma);
    }

    /// Level-1 cells and classes from the geometry; then each coarser level.
    ///
    /// A cell is a fluid unknown of its level when its fill (unknown particles times particle
    /// volume over cell volume) reaches `min_fill` (re-discretised operator only; Galerkin
    /// keeps every occupied cell). A nearly empty cell at the free surface would otherwise
    /// count as a full cell of water and put the coarse free surface up to a cell too far
    /// out; left out, it is a Dirichlet neighbour and its particles get the smoother's
    /// correction only (R and P = R^T skip them alike, so M stays symmetric).
    ///
    /// The Galerkin levels need neither the fills nor the classes of the cells around the
    /// fluid (R A R^T holds the boundary conditions), so they are built from the cells
    /// alone, and the classes are found only when asked for ([`Self::level_class`], the
    /// recording's cell levels): the hash maps of the fills and the classes were about a
    /// fifth of the set-up at 1 M particles.
    fn build_hierarchy(&mut self, a: SystemMatrix<'_>, product: &mut Level1Product<'_>) {
        let g = &self.geometry;
        let dim = g.dimension.clamp(1, 3);
        let rediscretised = self.operator == CellOperator::Rediscretised;
        let theta = if rediscretised { self.min_fill } else { 0.0 };
        let volume = if g.particle_volume_m3 > 0.0 {
            g.particle_volume_m3
        } else {
            g.cell_size_m.powi(dim as i32)
        };
        let mut cell_size = g.cell_size_m;
        let mut occupied = if rediscretised {
            level1_classes(g)
        } else {
            HashMap::default()
        };
        // Level 1: the cells holding unknowns, and (re-discretised) the fill of every
        // occupied cell (unknown and boundary particles: a corner cell that is mostly wall is
        // still a full cell).
        let (agg_parent, agg_coords) = aggregate(&g.cell_of_unknown);
        let mut fills: HashMap<[i32; 3], f64> = HashMap::default();
        if rediscretised {
            let (agg_start, _) = children_of(&agg_parent, agg_coords.len());
            let full = cell_size.powi(dim as i32) / volume;
            for (k, c) in agg_coords.iter().enumerate() {
                fills.insert(*c, (agg_start[k + 1] - agg_start[k]) as f64 / full);
            }
            for &(cell, particles) in &g.wall_cells {
                let fill = fills.entry(cell).or_insert(0.0);
                for _ in 0..particles {
                    *fill += 1.0 / full; // one particle at a time, as the sum was always taken
                }
            }
        }
        let (parent0, mut coords) = if rediscretised {
            let (keep, coords) = keep_filled(&agg_coords, &fills, theta, &mut occupied);
            let parent0: Vec<u32> = agg_parent.iter().map(|&p| keep[p as usize]).collect();
            (parent0, coords)
        } else {
            (agg_parent, agg_coords)
        };
        let (cs0, c0) = children_of(&parent0, coords.len());
        let mut op_galerkin = if rediscretised {
            None
        } else {
            let given = product(&parent0, &cs0, &c0, &coords).filter(|m| m.rows == coords.len());
            match (given, a) {
                (Some(m), _) => Some(m),
                (None, SystemMatrix::Host(a)) => Some(galerkin(a, &parent0, &cs0, &c0)),
                // No product and no host matrix to take it from: no levels (the caller's
                // product reports why).
                (None, SystemMatrix::OnDevice { .. }) => return,
            }
        };
        for level in 1..=self.levels {
            if coords.is_empty() {
                break;
            }
            let (op, boundary) = match op_galerkin.take() {
                Some(m) => (m, HashMap::default()),
                None => {
                    let index: HashMap<[i32; 3], u32> = coords
                        .iter()
                        .enumerate()
                        .map(|(i, c)| (*c, i as u32))
                        .collect();
                    for c in &coords {
                        occupied.remove(c);
                    }
                    let boundary = border_classes(&index, &occupied, &coords, dim);
                    let coeff = cell_size.powi(dim as i32 - 2) / volume;
                    let op = finite_difference(&coords, &index, &boundary, dim, coeff);
                    (op, boundary)
                }
            };
            let n = op.rows;
            let last = level == self.levels || n <= self.direct_solve_max;
            let inv_diag = inverse_diagonal(&op);
            let mut lv = Level {
                inv_diag,
                boundary,
                b: vec![0.0; n],
                x: vec![0.0; n],
                tmp: vec![0.0; n],
                ..Default::default()
            };
            if !last {
                let merged: Vec<[i32; 3]> = coords.iter().map(up).collect();
                let (agg_parent, agg_coords) = aggregate(&merged);
                let (parent, coarse) = if rediscretised {
                    // Fill of the next level from every occupied cell of this one.
                    let mut next_fill: HashMap<[i32; 3], f64> = HashMap::default();
                    let children = (1usize << dim) as f64;
                    for (c, f) in &fills {
                        *next_fill.entry(up(c)).or_insert(0.0) += f / children;
                    }
                    let mut next = coarser_classes(&occupied);
                    let (keep, coarse) = keep_filled(&agg_coords, &next_fill, theta, &mut next);
                    occupied = next;
                    fills = next_fill;
                    let parent: Vec<u32> = agg_parent.iter().map(|&p| keep[p as usize]).collect();
                    (parent, coarse)
                } else {
                    (agg_parent, agg_coords)
                };
                let (cs, ch) = children_of(&parent, coarse.len());
                if !rediscretised {
                    op_galerkin = Some(galerkin(&op, &parent, &cs, &ch));
                }
                lv.parent = parent;
                lv.child_start = cs;
                lv.child = ch;
                lv.coords = std::mem::replace(&mut coords, coarse);
                if coords.is_empty() {
                    lv.parent.clear();
                    lv.child_start.clear();
                    lv.child.clear();
                    lv.a = op;
                    self.hierarchy.push(lv);
                    break;
                }
            }
            if last {
                lv.coords = std::mem::take(&mut coords);
            }
            lv.a = op;
            self.hierarchy.push(lv);
            cell_size *= 2.0;
            if last {
                break;
            }
        }
        self.parent0 = parent0;
        self.child_start0 = cs0;
        self.child0 = c0;
        self.classes_built = rediscretised;
    }

    /// The classes of the non-fluid cells bordering each level's fluid cells, as the
    /// re-discretised set-up finds them: the level-1 classes from the geometry, then each
    /// level's occupied cells merged into the next (Galerkin keeps every occupied cell, so
    /// no cell is dropped for its fill). Built on demand for the Galerkin levels.
    fn boundary_classes(&self) -> Vec<HashMap<[i32; 3], CellClass>> {
        if self.classes_built {
            return self.hierarchy.iter().map(|l| l.boundary.clone()).collect();
        }
        let dim = self.geometry.dimension.clamp(1, 3);
        let mut occupied = level1_classes(&self.geometry);
        let mut out = Vec::with_capacity(self.hierarchy.len());
        for (k, lv) in self.hierarchy.iter().enumerate() {
            let index: HashMap<[i32; 3], u32> = lv
                .coords
                .iter()
                .enumerate()
                .map(|(i, c)| (*c, i as u32))
                .collect();
            for c in &lv.coords {
                occupied.remove(c);
            }
            out.push(border_classes(&index, &occupied, &lv.coords, dim));
            if k + 1 < self.hierarchy.len() {
                occupied = coarser_classes(&occupied);
            }
        }
        out
    }
}

/// The cell of the next coarser level holding cell `c` (2 cells per axis merge).
fn up(c: &[i32; 3]) -> [i32; 3] {
    [c[0] >> 1, c[1] >> 1, c[2] >> 1]
}

/// Occupied non-fluid level-1 cells and their classes, from the geometry: one map
/// operation per run of particles in one cell (the particles are sorted by cell, so about
/// one per cell, for about 0.9 M wall particles at 1 M fluid).
fn level1_classes(g: &CellGeometry) -> HashMap<[i32; 3], CellClass> {
    let mut occupied: HashMap<[i32; 3], CellClass> = HashMap::default();
    for &(cell, _) in &g.wall_cells {
        occupied.insert(cell, CellClass::Wall);
    }
    for &(cell, _) in &g.free_surface_cells {
        occupied.insert(cell, CellClass::FreeSurface); // fluid wins over wall
    }
    occupied
}

/// The occupied non-fluid cells of the next coarser level, from this level's.
fn coarser_classes(occupied: &HashMap<[i32; 3], CellClass>) -> HashMap<[i32; 3], CellClass> {
    let mut next: HashMap<[i32; 3], CellClass> = HashMap::default();
    for (c, class) in occupied.iter() {
        let e = next.entry(up(c)).or_insert(CellClass::Empty);
        *e = merge_class(*e, *class);
    }
    next
}

/// The cycle on `levels[0]` (the rest are coarser): smooth from zero, `gamma` coarse
/// corrections (each restricts the current residual, cycles the next level and prolongs),
/// smooth again. S C^gamma S^T with A-self-adjoint C stays symmetric for any gamma.
fn cycle(
    levels: &mut [Level],
    coarse_factor: Option<&(usize, Vec<f64>)>,
    omega: f64,
    pre: usize,
    post: usize,
    gamma: usize,
) {
    let (lv, rest) = levels.split_first_mut().expect("a level");
    if rest.is_empty() {
        match coarse_factor {
            Some((n, l)) => cholesky_solve(*n, l, &lv.b, &mut lv.x),
            None => jacobi(
                &lv.a,
                &lv.inv_diag,
                &lv.b,
                &mut lv.x,
                &mut lv.tmp,
                COARSE_SWEEPS,
                omega,
                true,
            ),
        }
        return;
    }
    jacobi(
        &lv.a,
        &lv.inv_diag,
        &lv.b,
        &mut lv.x,
        &mut lv.tmp,
        pre,
        omega,
        true,
    );
    for _ in 0..gamma {
        spmv(&lv.a, &lv.x, &mut lv.tmp);
        restrict(
            &lv.child_start,
            &lv.child,
            &lv.b,
            Some(&lv.tmp),
            &mut rest[0].b,
        );
        cycle(rest, coarse_factor, omega, pre, post, gamma);
        prolong_add(&lv.parent, &rest[0].x, &mut lv.x);
    }
    jacobi(
        &lv.a,
        &lv.inv_diag,
        &lv.b,
        &mut lv.x,
        &mut lv.tmp,
        post,
        omega,
        false,
    );
}

/// Rows with no coarse cell (a cell left out for low fill).
const NO_PARENT: u32 = u32::MAX;

/// Keep the aggregates whose fill reaches `theta`: (new index or NO_PARENT of each aggregate,
/// kept coordinates). Dropped cells become free-surface (Dirichlet) cells in `occupied`.
fn keep_filled(
    coords: &[[i32; 3]],
    fill: &HashMap<[i32; 3], f64>,
    theta: f64,
    occupied: &mut HashMap<[i32; 3], CellClass>,
) -> (Vec<u32>, Vec<[i32; 3]>) {
    let mut keep = Vec::with_capacity(coords.len());
    let mut kept = Vec::with_capacity(coords.len());
    for c in coords {
        if fill.get(c).copied().unwrap_or(0.0) >= theta {
            keep.push(kept.len() as u32);
            kept.push(*c);
        } else {
            keep.push(NO_PARENT);
            occupied.insert(*c, CellClass::FreeSurface);
        }
    }
    (keep, kept)
}

/// Children CSR of `n` coarse rows from the parent of each fine row (NO_PARENT skipped).
fn children_of(parent: &[u32], n: usize) -> (Vec<usize>, Vec<u32>) {
    let mut start = vec![0usize; n + 1];
    for &p in parent {
        if p != NO_PARENT {
            start[p as usize + 1] += 1;
        }
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut child = vec![0u32; start[n]];
    for (r, &p) in parent.iter().enumerate() {
        if p != NO_PARENT {
            child[fill[p as usize]] = r as u32;
            fill[p as usize] += 1;
        }
    }
    (start, child)
}

/// Takes the level-1 Galerkin product R A R^T elsewhere (the device solver's
/// `DevicePcg::level1_galerkin`): given the level-1 cell of each unknown, each cell's
/// unknowns and each cell's coordinates, the product, or None where the host must take it.
pub type Level1Product<'a> =
    dyn FnMut(&[u32], &[usize], &[u32], &[[i32; 3]]) -> Option<CsrMatrix> + 'a;

impl MultigridPreconditioner {
    /// [`Preconditioner::setup`], with the level-1 Galerkin product taken by `product`
    /// where it gives one (the re-discretised operator takes no product). Without the
    /// host's matrix ([`SystemMatrix::OnDevice`]) D0^-1 must be left to the device
    /// ([`Self::set_inverse_diagonal_on_device`]) and the Galerkin levels need `product`:
    /// where it gives none, no levels are built.
    pub fn setup_with_level1<'m>(
        &mut self,
        a: impl Into<SystemMatrix<'m>>,
        product: &mut Level1Product<'_>,
    ) {
        let a = a.into();
        let rows = a.rows();
        match a {
            _ if self.inverse_diagonal_on_device => self.inv_diag0.clear(),
            SystemMatrix::Host(a) => inverse_diagonal_into(a, &mut self.inv_diag0),
            SystemMatrix::OnDevice { .. } => {
                panic!("a multigrid set up without the host's matrix leaves D0^-1 to the device")
            }
        }
        self.hierarchy.clear();
        self.coarse_factor = None;
        if self.geometry.cell_of_unknown.len() != rows || rows == 0 {
            return; // no geometry: M = D^-1 (Jacobi)
        }
        self.build_hierarchy(a, product);
        let Some(coarsest) = self.hierarchy.last() else {
            return; // no cell is full enough: M = D^-1
        };
        if coarsest.a.rows <= self.direct_solve_max.max(1) {
            self.coarse_factor = cholesky(&coarsest.a);
        }
        if self.cycle == MgCycle::Multiplicative {
            self.t0.resize(rows, 0.0);
        }
    }
}

impl Preconditioner for MultigridPreconditioner {
    fn name(&self) -> &'static str {
        match (self.operator, self.cycle) {
            (CellOperator::Rediscretised, MgCycle::Additive) => "mgcg(additive, re-discretised)",
            (CellOperator::Rediscretised, MgCycle::Multiplicative) => {
                "mgcg(multiplicative, re-discretised)"
            }
            (CellOperator::Galerkin, MgCycle::Additive) => "mgcg(additive, Galerkin)",
            (CellOperator::Galerkin, MgCycle::Multiplicative) => "mgcg(multiplicative, Galerkin)",
        }
    }

    fn wants_cells(&self) -> bool {
        true
    }

    fn set_geometry(&mut self, geometry: CellGeometry) {
        self.geometry = geometry;
    }

    fn setup(&mut self, a: &CsrMatrix) {
        self.setup_with_level1(a, &mut |_, _, _, _| None);
    }

    fn apply(&mut self, a: &CsrMatrix, r: &[f64], z: &mut [f64], backend: &dyn ComputeBackend) {
        assert!(
            !self.inverse_diagonal_on_device,
            "the CPU multigrid was set up for the device (its D0^-1 left to the device)"
        );
        if self.hierarchy.is_empty() {
            backend.hadamard(&self.inv_diag0, r, z);
            return;
        }
        match self.cycle {
            MgCycle::Additive => {
                // z = D^-1 r + P V R r (Asai lab's M = D^-1 + P L1^-1 R).
                backend.hadamard(&self.inv_diag0, r, z);
                restrict(
                    &self.child_start0,
                    &self.child0,
                    r,
                    None,
                    &mut self.hierarchy[0].b,
                );
                self.v_cycle();
                prolong_add(&self.parent0, &self.hierarchy[0].x, z);
            }
            MgCycle::Multiplicative => {
                let omega = self.omega;
                // Pre-smooth on the particles from z = 0.
                backend.hadamard(&self.inv_diag0, r, z);
                z.iter_mut().for_each(|v| *v *= omega);
                for _ in 1..self.pre_smooth {
                    backend.spmv(a, z, &mut self.t0);
                    jacobi_update(&self.inv_diag0, r, &self.t0, z, omega);
                }
                backend.spmv(a, z, &mut self.t0);
                restrict(
                    &self.child_start0,
                    &self.child0,
                    r,
                    Some(&self.t0),
                    &mut self.hierarchy[0].b,
                );
                self.v_cycle();
                prolong_add(&self.parent0, &self.hierarchy[0].x, z);
                for _ in 0..self.post_smooth {
                    backend.spmv(a, z, &mut self.t0);
                    jacobi_update(&self.inv_diag0, r, &self.t0, z, omega);
                }
            }
        }
    }

    fn memory_bytes(&self) -> usize {
        self.hierarchy
            .iter()
            .map(|l| {
                l.a.memory_bytes()
                    + (l.inv_diag.capacity() + l.b.capacity() + l.x.capacity() + l.tmp.capacity())
                        * 8
                    + (l.parent.capacity() + l.child.capacity()) * 4
                    + l.child_start.capacity() * 8
                    + l.coords.capacity() * 12
                    + l.boundary.capacity() * 16
            })
            .sum::<usize>()
            + (self.inv_diag0.capacity() + self.t0.capacity()) * 8
            + (self.parent0.capacity() + self.child0.capacity()) * 4
            + self.child_start0.capacity() * 8
            + self.geometry.memory_bytes()
            + self
                .coarse_factor
                .as_ref()
                .map_or(0, |f| f.1.capacity() * 8)
    }

    fn cell_levels(&self) -> Vec<super::CellLevelView> {
        let mut size = self.geometry.cell_size_m;
        self.hierarchy
            .iter()
            .zip(self.boundary_classes())
            .map(|(lv, boundary)| {
                let mut cells: Vec<([i32; 3], CellClass)> =
                    lv.coords.iter().map(|c| (*c, CellClass::Fluid)).collect();
                cells.extend(boundary.iter().map(|(c, k)| (*c, *k)));
                // HashMap order is arbitrary: sort so the output is reproducible.
                cells.sort_unstable_by_key(|(c, _)| *c);
                let view = super::CellLevelView {
                    cell_size_m: size,
                    cells,
                };
                size *= 2.0;
                view
            })
            .collect()
    }

    fn hierarchy_bytes(&self) -> usize {
        self.memory_bytes() - self.inv_diag0.capacity() * 8
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A symmetric sparse matrix of `n` rows whose columns are sorted (or not), a few
    /// entries per row, deterministic pseudo-random values.
    fn random_matrix(n: usize, sorted: bool) -> CsrMatrix {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut rows: Vec<Vec<(u32, f64)>> = vec![Vec::new(); n];
        for r in 0..n {
            rows[r].push((r as u32, 10.0 + (next() % 1000) as f64 / 7.0));
            for _ in 0..4 {
                let c = (r + 1 + (next() % 12) as usize) % n;
                if c != r && !rows[r].iter().any(|e| e.0 == c as u32) {
                    let v = -((next() % 997) as f64 + 1.0) / 13.0;
                    rows[r].push((c as u32, v));
                    rows[c].push((r as u32, v));
                }
            }
        }
        for row in &mut rows {
            if sorted {
                row.sort_by_key(|e| e.0);
            } else {
                row.reverse();
            }
        }
        CsrMatrix::from_rows(rows)
    }

    /// R A R^T entry by entry, as a dense matrix.
    fn dense_galerkin(a: &CsrMatrix, parent: &[u32], n_coarse: usize) -> Vec<f64> {
        let mut d = vec![0.0; n_coarse * n_coarse];
        for r in 0..a.rows {
            for k in a.row_start[r]..a.row_start[r + 1] {
                let (p, q) = (parent[r], parent[a.col[k] as usize]);
                if p != NO_PARENT && q != NO_PARENT {
                    d[p as usize * n_coarse + q as usize] += a.val[k];
                }
            }
        }
        d
    }

    fn dense(m: &CsrMatrix) -> Vec<f64> {
        let mut d = vec![0.0; m.rows * m.rows];
        for r in 0..m.rows {
            for k in m.row_start[r]..m.row_start[r + 1] {
                d[r * m.rows + m.col[k] as usize] += m.val[k];
            }
        }
        d
    }

    /// The Galerkin product equals R A R^T; where the aggregates are contiguous ranges, the
    /// runs of columns give the same matrix to the bit as the lookup of every column's
    /// parent, with sorted rows or not and with rows left out of the coarse level
    /// (NO_PARENT); aggregates out of order fall back to the lookups.
    #[test]
    fn the_galerkin_product_is_r_a_rt_with_or_without_the_runs() {
        let n = 240;
        // Contiguous aggregates of 1 to 7 rows; every 11th aggregate is left out.
        let mut parent = Vec::with_capacity(n);
        let mut agg = 0u32;
        while parent.len() < n {
            let size = 1 + (agg as usize * 5) % 7;
            let p = if agg % 11 == 3 { NO_PARENT } else { agg };
            parent.extend(std::iter::repeat_n(p, size.min(n - parent.len())));
            agg += 1;
        }
        // Renumber the kept aggregates 0.. in order.
        let mut map = HashMap::default();
        for p in parent.iter_mut() {
            if *p != NO_PARENT {
                let len = map.len() as u32;
                *p = *map.entry(*p).or_insert(len);
            }
        }
        let n_coarse = map.len();
        let (cs, ch) = children_of(&parent, n_coarse);
        for sorted in [true, false] {
            let a = random_matrix(n, sorted);
            let with_runs = galerkin_by(&a, &parent, &cs, &ch, true);
            let without = galerkin_by(&a, &parent, &cs, &ch, false);
            assert_eq!(with_runs.row_start, without.row_start);
            assert_eq!(with_runs.col, without.col);
            let bits = |m: &CsrMatrix| m.val.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&with_runs), bits(&without), "sorted rows: {sorted}");
            let want = dense_galerkin(&a, &parent, n_coarse);
            for (got, want) in dense(&with_runs).iter().zip(&want) {
                assert!(
                    (got - want).abs() <= 1e-12 * want.abs().max(1.0),
                    "{got} vs {want}"
                );
            }
        }
        // Aggregates whose rows interleave: no ranges, the same product.
        let shuffled: Vec<u32> = (0..n as u32).map(|r| r % 13).collect();
        let (cs, ch) = children_of(&shuffled, 13);
        let a = random_matrix(n, true);
        let m = galerkin(&a, &shuffled, &cs, &ch);
        let want = dense_galerkin(&a, &shuffled, 13);
        for (got, want) in dense(&m).iter().zip(&want) {
            assert!(
                (got - want).abs() <= 1e-12 * want.abs().max(1.0),
                "{got} vs {want}"
            );
        }
    }
}
