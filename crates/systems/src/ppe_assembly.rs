//! PPE assembly: the pressure Poisson equation of the projection method,
//!   div(grad p / rho) = div(u*) / dt   (Cummins & Rudman 1999, eq. 12),
//! plus the density-invariance relaxation of stabilised ISPH (Asai et al. 2012, eq. 20):
//!   source += alpha (rho_i - rho_ref) / (rho_ref dt^2) rho0.
//! Laplacian: the symmetric form of Cummins & Rudman (1999, eq. 13) / Shao & Lo (2003):
//!   lap(p)_i = sum_j (V_i + V_j) (p_i - p_j) F_ij, F_ij = (r_ij . grad_i W_ij) / (r_ij^2 + eta^2),
//! so A = -lap is symmetric with a positive diagonal; Dirichlet (free-surface) unknowns are
//! eliminated, which makes it positive definite.
//! Walls are Neumann: a boundary particle b seen from fluid particle i carries the ghost pressure
//!   p_b = p_i + (rho0 / dt) ((u*_i - u_b) . n_b) (n_b . (r_b - r_i)),
//! the linear extension of p with the normal gradient that makes the corrected velocity's
//! normal component equal the wall's. Its Laplacian term is then known and moves to the
//! right-hand side, and the corrector uses the same ghost pressures in its gradient.
//! The divergence of u* is the difference form sum_j V_j (u*_j - u*_i) . grad_i W_ij, or with
//! `ppe.divergence: Renormalised` the trace of the velocity gradient renormalised as in the
//! corrector (Bonet & Lok 1999, eq. 36), exact for linear fields on any neighbourhood.
//! Under the GPU backend with `gpu.ppe_assembly: Device` the pair loops (F_ij of every
//! neighbour entry, the divergence and the walls' sum of every particle) run on the device
//! in f32 (`crates/gpu/src/device/ppe.rs`); the rows, each diagonal (summed in f64 from the
//! same F_ij, so every row keeps its exact row sum) and the right-hand side are formed here
//! in f64 either way. Where the device solve forms the matrix itself and takes the
//! refinement's residual there too (`gpu.refinement: Device`,
//! [`crate::solver::PressureSolver::solves_without_host_matrix`]), only the right-hand
//! side is formed here: no F_ij come back and no rows are written, unless a dump of this
//! step's system asks for them.

use crate::corrector::min_renormalisation_det;
use bevy_ecs::prelude::*;
use gpu::Backend;
use rayon::prelude::*;
use sim_core::case::{GpuOptions, StagePlace};
use sim_core::prelude::*;
use std::time::Instant;

pub const NOT_UNKNOWN: u32 = u32::MAX;
/// A boundary particle's row code ([`row_codes`]).
const WALL_CODE: u32 = u32::MAX - 1;

/// The fraction of the step's pressure kick that the solved pressure applies: 1, or 1/2
/// under `time.integrator: KickDriftKick` (its first half is the carried pressure's). The
/// source and the wall ghost pressures scale with its inverse, so the kick is the same.
pub fn kick_fraction<V: Vector>(params: &SimParams<V>) -> f64 {
    match params.integrator {
        Integrator::SemiImplicitEuler => 1.0,
        Integrator::KickDriftKick => 0.5,
    }
}

/// Ghost-pressure jump p_b - p_i of boundary particle b as seen from fluid particle i.
#[inline]
pub fn wall_ghost_jump<V: Vector>(
    rho0_over_dt: f64,
    us_i: V,
    u_b: V,
    n_b: V,
    r_b_minus_r_i: V,
) -> f64 {
    rho0_over_dt * (us_i - u_b).dot(n_b) * n_b.dot(r_b_minus_r_i)
}

#[allow(clippy::too_many_arguments)]
pub fn assemble_ppe<V: Vector>(
    arrays: Res<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    clock: Res<SimClock>,
    backend: Res<Backend>,
    gpu_options: Res<GpuOptions>,
    grid: Res<GridIndex>,
    mut fault: ResMut<RunFault>,
    mut ppe: ResMut<PpeSystem>,
    mut timers: ResMut<StageTimers>,
    solver: Option<Res<crate::pressure_solve::PressureSolverRes>>,
    dump: Option<Res<PpeDumpRequest>>,
    mut device_terms: Local<gpu::PpeTerms>,
    mut codes: Local<Vec<u32>>,
) {
    let start = Instant::now();
    let a = &*arrays;
    let n = a.len();
    let ppe = &mut *ppe;
    // Unknowns: fluid particles off the free surface, in sorted (Morton) order.
    ppe.unknown_of_particle.clear();
    ppe.unknown_of_particle.resize(n, NOT_UNKNOWN);
    ppe.particle_of_unknown.clear();
    for i in 0..n {
        if a.kind[i].is_fluid() && !a.free_surface[i] {
            ppe.unknown_of_particle[i] = ppe.particle_of_unknown.len() as u32;
            ppe.particle_of_unknown.push(i as u32);
        }
    }
    let m = ppe.particle_of_unknown.len();
    ppe.closed_domain = m > 0 && m == a.kind.par_iter().filter(|k| k.is_fluid()).count();
    // The host's rows only where the solver needs them or a dump of this step asks for
    // them; the device solve may form the matrix and refine on its own.
    let dumped = dump.is_some_and(|d| d.0 == Some(clock.step + 1));
    let wants_rows =
        dumped || !solver.is_some_and(|s| s.0.solves_without_host_matrix(ppe.closed_domain));
    let dt = clock.dt_s;
    let rho0 = params.rest_density_kg_m3;
    let kick = kick_fraction(&params);
    let rho0_over_dt = rho0 / (kick * dt);
    // Asai et al. 2012: alpha (rho - rho0) / dt^2. One dt is the step's, the other the step
    // rule's (`dt_rule_s`): they differ only on the steps shortened to land on the end time,
    // where dt^2 would make the pressure O(1/dt^2) and kick the particles (the correction
    // then moves particles by the same fraction of the density error per unit time).
    let dt_rule = if clock.dt_rule_s > 0.0 {
        clock.dt_rule_s
    } else {
        dt
    };
    // `ppe.relaxation_time_s` bounds the second time scale from below, so the relaxation
    // does not stiffen as 1/dt^2 at fine resolution.
    let dt_rule = dt_rule.max(params.relaxation_time_s.unwrap_or(0.0));
    let relax = params.relaxation * rho0 / (params.lattice_density_kg_m3 * kick * dt * dt_rule);
    let rho_ref = params.lattice_density_kg_m3;
    let kernel = params.kernel;
    let eta2 = 0.01 * params.spacing_m * params.spacing_m;
    ppe.eta2_m2 = eta2;
    // The pair loops on the device (`gpu.ppe_assembly`): each entry's coefficient F_ij and
    // each particle's divergence and wall sum; `None`: the host's f64 loops below.
    let device = if gpu_options.ppe_assembly == StagePlace::Device {
        let origin_m = grid.grid.origin_m;
        backend_ppe_terms(
            &backend,
            a,
            &list,
            &params,
            origin_m,
            eta2,
            wants_rows,
            &mut device_terms,
        )
    } else {
        None
    };
    let device = match device {
        Some(Ok(())) => Some(&*device_terms),
        Some(Err(e)) => {
            let what = "PPE pair coefficients and source";
            crate::fault::report_device(&mut fault, &clock, "PPE assembly", what, &e);
            return;
        }
        None => None,
    };
    ppe.diagonal_shift = 0.0;
    if let (Some(d), false) = (device, wants_rows) {
        // The right-hand side alone, from the device's sums (as the rows' loop forms it).
        let rows = &ppe.particle_of_unknown;
        ppe.rhs.resize(m, 0.0);
        ppe.rhs
            .par_iter_mut()
            .zip(rows.par_iter())
            .for_each(|(b, &i)| {
                let i = i as usize;
                let div = d.source[2 * i] as f64;
                let mut rhs = rho0_over_dt * d.source[2 * i + 1] as f64;
                rhs += -rho0_over_dt * div + relax * (a.density[i] - rho_ref);
                *b = rhs;
            });
        // Released: the device holds the matrix (12 bytes per nonzero here at 1 M).
        ppe.matrix = CsrMatrix::default();
        ppe.host_matrix = false;
        timers.add(Stage::PpeAssembly, start);
        return;
    }
    ppe.host_matrix = true;
    row_codes(a, &ppe.unknown_of_particle, &mut codes);
    let codes = &*codes;
    let rows = &ppe.particle_of_unknown;
    let renormalised = params.divergence == Divergence::Renormalised;
    let min_det = min_renormalisation_det(V::DIM);
    // Count pass: each row holds its unknown neighbours and the diagonal, so the matrix's
    // arrays are sized once and each chunk of rows fills its own stretch of them in
    // parallel (no per-chunk buffers to merge). The rows are counted on all threads (a
    // serial pass over the whole list cost 0.14 s per step at 1 M particles); only the
    // prefix sum over the rows is serial.
    let mat = &mut ppe.matrix;
    mat.rows = m;
    mat.row_start.clear();
    mat.row_start.resize(m + 1, 0);
    mat.row_start[1..]
        .par_iter_mut()
        .zip(rows.par_iter())
        .for_each(|(len, &i)| {
            *len = 1 + list
                .of(i as usize)
                .iter()
                .filter(|&&j| codes[j as usize] < WALL_CODE)
                .count();
        });
    for r in 1..=m {
        mat.row_start[r] += mat.row_start[r - 1];
    }
    let total = mat.row_start[m];
    // Only the growth past last step's length is zero-filled; every entry is written below.
    mat.col.resize(total, 0);
    mat.val.resize(total, 0.0);
    mat.diagonal_at.resize(m, 0);
    ppe.rhs.resize(m, 0.0);
    let chunk = 1024;
    let mut pieces = Vec::with_capacity(m.div_ceil(chunk));
    {
        let (mut col_rest, mut val_rest, mut rhs_rest, mut diag_rest) = (
            &mut mat.col[..],
            &mut mat.val[..],
            &mut ppe.rhs[..],
            &mut mat.diagonal_at[..],
        );
        for c in 0..m.div_ceil(chunk) {
            let (lo, hi) = (c * chunk, ((c + 1) * chunk).min(m));
            let len = mat.row_start[hi] - mat.row_start[lo];
            let (cc, cr) = col_rest.split_at_mut(len);
            let (vc, vr) = val_rest.split_at_mut(len);
            let (bc, br) = rhs_rest.split_at_mut(hi - lo);
            let (dc, dr) = diag_rest.split_at_mut(hi - lo);
            pieces.push((lo, hi, cc, vc, bc, dc));
            (col_rest, val_rest, rhs_rest, diag_rest) = (cr, vr, br, dr);
        }
    }
    let row_start = &mat.row_start;
    pieces
        .into_par_iter()
        .for_each(|(lo, hi, cols, vals, rhs, diag_at)| {
            let base = row_start[lo];
            let mut spill: Vec<(u32, f64)> = Vec::with_capacity(64);
            for u in lo..hi {
                let i = rows[u] as usize;
                let (ri, usi, vi) = (a.position[i], a.velocity_star[i], a.volume[i]);
                let mut diag = 0.0;
                let mut div = 0.0;
                let mut b = 0.0;
                // Renormalisation matrix and velocity-gradient columns (`Divergence::Renormalised`).
                let mut m = [0.0f64; 9];
                let mut grad_u = [V::zero(); 3];
                let mut wall_neighbour = false;
                let (k0, k1) = (row_start[u] - base, row_start[u + 1] - base);
                let mut row = RowWriter::new(u as u32, &mut cols[k0..k1], &mut vals[k0..k1]);
                if let Some(d) = device {
                    // The device's F_ij: the same row, each diagonal summed here in f64.
                    let k0 = list.start[i] as usize;
                    for (k, &j) in list.of(i).iter().enumerate() {
                        let uj = codes[j as usize];
                        if uj == WALL_CODE {
                            continue;
                        }
                        let coeff = d.coefficients[k0 + k] as f64;
                        diag += coeff;
                        if uj != NOT_UNKNOWN {
                            row.push(uj, -coeff);
                        }
                    }
                    div = d.source[2 * i] as f64;
                    b = rho0_over_dt * d.source[2 * i + 1] as f64;
                } else {
                    for &j in list.of(i) {
                        let j = j as usize;
                        let rij = params.separation(ri, a.position[j]);
                        let r2 = rij.norm_squared();
                        let dwr = kernel.dw_dr_over_r(r2.sqrt());
                        let coeff = -(vi + a.volume[j]) * dwr * r2 / (r2 + eta2);
                        let uj = codes[j];
                        if uj != WALL_CODE {
                            // div u*_i = sum_j V_j (u*_j - u*_i) . grad_i W_ij
                            let du = a.velocity_star[j] - usi;
                            div += a.volume[j] * du.dot(rij) * dwr;
                            if renormalised {
                                let grad_w = rij * (a.volume[j] * dwr);
                                grad_w.add_outer(-rij, 1.0, &mut m);
                                for (k, g) in grad_u.iter_mut().enumerate().take(V::DIM) {
                                    *g += grad_w * du.axis(k);
                                }
                            }
                            diag += coeff;
                            if uj != NOT_UNKNOWN {
                                row.push(uj, -coeff);
                            }
                        } else {
                            wall_neighbour = true;
                            let jump = wall_ghost_jump(
                                rho0_over_dt,
                                usi,
                                a.velocity[j],
                                a.normal[j],
                                -rij,
                            );
                            b += coeff * jump;
                        }
                    }
                }
                if renormalised && !wall_neighbour && device.is_none() {
                    // div u = sum_k (M^-1 sum_j V_j (u_j - u_i)_k grad_i W_ij)_k; a splash
                    // particle whose M is near-singular keeps the difference form.
                    let trace: Option<f64> = (0..V::DIM)
                        .map(|k| solve_small(&m, grad_u[k], min_det).map(|g| g.axis(k)))
                        .sum();
                    if let Some(t) = trace {
                        div = t;
                    }
                }
                b += -rho0_over_dt * div + relax * (a.density[i] - rho_ref);
                diag_at[u - lo] = row.finish(diag, &mut spill);
                rhs[u - lo] = b;
            }
        });
    if ppe.closed_domain {
        make_closed_system_solvable(ppe);
    }
    timers.add(Stage::PpeAssembly, start);
}

/// Each particle's code for the rows, one word to gather per neighbour entry instead of
/// two (its kind and its unknown index): its unknown index, [`NOT_UNKNOWN`] (free-surface
/// fluid) or `WALL_CODE` (boundary). The row loop is bound by these gathers' latency, not
/// by bandwidth.
fn row_codes<V: Vector>(a: &ParticleArrays<V>, unknown_of: &[u32], codes: &mut Vec<u32>) {
    codes.resize(a.len(), 0);
    codes.par_iter_mut().enumerate().for_each(|(j, c)| {
        *c = if a.kind[j].is_fluid() {
            unknown_of[j]
        } else {
            WALL_CODE
        };
    });
}

/// The PPE's pair terms into `out` from the backend where it computes them (the GPU
/// backend, kernels `ppe_coefficients` and `ppe_source`), or `None` where the host does.
pub fn backend_ppe_terms<V: Vector>(
    backend: &Backend,
    a: &ParticleArrays<V>,
    list: &NeighbourList,
    params: &SimParams<V>,
    origin_m: [f64; 3],
    eta2_m2: f64,
    coefficients: bool,
    out: &mut gpu::PpeTerms,
) -> Option<Result<(), gpu::GpuError>> {
    let query = gpu::PpeQuery {
        particles: crate::device_stages::pair_particles(a, list, params, origin_m),
        velocity_star_m_s: V::flatten(&a.velocity_star),
        eta2_m2,
        renormalised: params.divergence == Divergence::Renormalised,
        min_det: min_renormalisation_det(V::DIM),
        coefficients,
    };
    backend.ppe_terms(&query, out)
}

/// Writes one matrix row into its stretch of the CSR arrays: the off-diagonal entries as
/// they come, in the neighbour list's order, with a slot kept for the diagonal before the
/// first column above the row's own. The neighbour search lists each particle's neighbours
/// in ascending order and the unknowns are numbered in particle order, so the row comes
/// out sorted with no sort (sorting each row was a quarter of the assembly, and ordering
/// it by its cells' runs, the method before, cost a push and a merge per entry). The
/// order is checked as the row is written; a row out of order (a list not built that way)
/// is sorted at the end.
struct RowWriter<'a> {
    diag_col: u32,
    cols: &'a mut [u32],
    vals: &'a mut [f64],
    len: usize,
    diag_at: Option<usize>,
    last: Option<u32>,
    ordered: bool,
}

impl<'a> RowWriter<'a> {
    fn new(diag_col: u32, cols: &'a mut [u32], vals: &'a mut [f64]) -> Self {
        Self {
            diag_col,
            cols,
            vals,
            len: 0,
            diag_at: None,
            last: None,
            ordered: true,
        }
    }

    #[inline]
    fn push(&mut self, col: u32, value: f64) {
        if self.diag_at.is_none() && col > self.diag_col {
            self.diag_at = Some(self.len);
            self.len += 1;
        }
        if self.last.is_some_and(|l| col <= l) || col == self.diag_col {
            self.ordered = false;
        }
        self.cols[self.len] = col;
        self.vals[self.len] = value;
        self.len += 1;
        self.last = Some(col);
    }

    /// Put the diagonal in its slot (the row's stretch is then full); sort a row that came
    /// out of order, `spill` being the scratch for it. Returns the diagonal's offset in the
    /// row (the matrix's [`CsrMatrix::diagonal_at`] hint).
    fn finish(self, diag: f64, spill: &mut Vec<(u32, f64)>) -> u32 {
        let at = self.diag_at.unwrap_or(self.len);
        debug_assert_eq!(
            self.len + usize::from(self.diag_at.is_none()),
            self.cols.len()
        );
        self.cols[at] = self.diag_col;
        self.vals[at] = diag;
        if !self.ordered {
            spill.clear();
            spill.extend(self.cols.iter().copied().zip(self.vals.iter().copied()));
            spill.sort_by_key(|e| e.0);
            for (k, &(col, v)) in spill.iter().enumerate() {
                self.cols[k] = col;
                self.vals[k] = v;
            }
            let diag_col = self.diag_col;
            return self.cols.iter().position(|&c| c == diag_col).unwrap_or(0) as u32;
        }
        at as u32
    }
}

/// A closed domain's A is singular: its rows sum to zero (A 1 = 0), and A is symmetric, so
/// A p = b has a solution only when b sums to zero. The discrete divergence does not sum to
/// zero exactly, so its mean is removed (the projection of b onto the range of A). A shift of
/// 1e-9 times the mean diagonal then makes A positive definite for every solver (the dense
/// coarse solve of the multigrid included) while changing the smoothest pressure mode by
/// about 1e-9 / 1e-4 relative (the smallest nonzero eigenvalue of the particle Laplacian
/// over its diagonal is of order (dx / L)^2 or more).
fn make_closed_system_solvable(ppe: &mut PpeSystem) {
    let m = ppe.rhs.len();
    let mean = ppe.rhs.iter().sum::<f64>() / m as f64;
    ppe.rhs.iter_mut().for_each(|b| *b -= mean);
    let mat = &mut ppe.matrix;
    let mut diag_sum = 0.0;
    for r in 0..m {
        for k in mat.row_start[r]..mat.row_start[r + 1] {
            if mat.col[k] as usize == r {
                diag_sum += mat.val[k];
            }
        }
    }
    let shift = 1e-9 * diag_sum / m as f64;
    ppe.diagonal_shift = shift;
    for r in 0..m {
        for k in mat.row_start[r]..mat.row_start[r + 1] {
            if mat.col[k] as usize == r {
                mat.val[k] += shift;
            }
        }
    }
}

/// Which step's PPE system to keep for `--dump-ppe` (1-based step number), if any.
#[derive(Resource, Clone, Debug, Default)]
pub struct PpeDumpRequest(pub Option<u64>);

/// The particle geometry at assembly time of the requested step (positions move in the
/// corrector, so they are copied here, beside the matrix that was built from them).
#[derive(Resource, Clone, Debug, Default)]
pub struct PpeSnapshot {
    pub step: u64,
    pub dimension: usize,
    /// Flattened positions, `dimension` entries per sorted particle.
    pub positions_m: Vec<f64>,
    pub kinds: Vec<ParticleKind>,
    pub free_surface: Vec<bool>,
    pub unknown_of_particle: Vec<u32>,
    pub matrix: CsrMatrix,
    pub rhs: Vec<f64>,
}

pub fn snapshot_ppe<V: Vector>(
    request: Res<PpeDumpRequest>,
    clock: Res<SimClock>,
    arrays: Res<ParticleArrays<V>>,
    ppe: Res<PpeSystem>,
    mut snapshot: ResMut<PpeSnapshot>,
) {
    if request.0 != Some(clock.step + 1) {
        return;
    }
    *snapshot = PpeSnapshot {
        step: clock.step + 1,
        dimension: V::DIM,
        positions_m: V::flatten(&arrays.position).to_vec(),
        kinds: arrays.kind.clone(),
        free_surface: arrays.free_surface.clone(),
        unknown_of_particle: ppe.unknown_of_particle.clone(),
        matrix: ppe.matrix.clone(),
        rhs: ppe.rhs.clone(),
    };
}

#[cfg(test)]
mod tests {
    use super::RowWriter;

    /// The row `entries` (in their order) with diagonal `diag`, as the assembly writes it.
    fn written(entries: &[(u32, f64)], diag: (u32, f64)) -> Vec<(u32, f64)> {
        let n = entries.len() + 1;
        let (mut cols, mut vals) = (vec![u32::MAX; n], vec![f64::NAN; n]);
        let mut row = RowWriter::new(diag.0, &mut cols, &mut vals);
        for &(c, v) in entries {
            row.push(c, v);
        }
        let at = row.finish(diag.1, &mut Vec::new()) as usize;
        // The offset it returns (the matrix's diagonal hint) holds the diagonal.
        assert_eq!((cols[at], vals[at]), diag, "diagonal offset {at}");
        cols.into_iter().zip(vals).collect()
    }

    fn sorted(entries: &[(u32, f64)], diag: (u32, f64)) -> Vec<(u32, f64)> {
        let mut want = entries.to_vec();
        want.push(diag);
        want.sort_by_key(|e| e.0);
        want
    }

    #[test]
    fn an_ascending_row_gets_its_diagonal_in_place() {
        let row = [
            (1, 0.1),
            (5, 0.5),
            (9, 0.9),
            (20, 2.0),
            (21, 2.1),
            (30, 3.0),
        ];
        for diag in [(7, 7.0), (0, -1.0), (99, 9.9), (10, 1.0)] {
            assert_eq!(written(&row, diag), sorted(&row, diag), "diagonal {diag:?}");
        }
        assert_eq!(written(&row, (0, -1.0))[0], (0, -1.0));
        assert_eq!(*written(&row, (99, 9.9)).last().unwrap(), (99, 9.9));
        // A row with no off-diagonal entries.
        assert_eq!(written(&[], (3, 1.0)), vec![(3, 1.0)]);
    }

    #[test]
    fn a_row_out_of_order_is_sorted() {
        // Cells' runs out of order, the diagonal inside one of them; a descending row; a
        // repeated column (kept, as a list that repeats a neighbour would give).
        let rows: [&[(u32, f64)]; 3] = [
            &[
                (20, 2.0),
                (21, 2.1),
                (5, 0.5),
                (9, 0.9),
                (30, 3.0),
                (1, 0.1),
            ],
            &[(9, 0.9), (5, 0.5), (4, 0.4)],
            &[(4, 0.4), (4, 0.5), (8, 0.8)],
        ];
        for row in rows {
            for diag in [(7, 7.0), (0, 0.0), (50, 5.0)] {
                let got = written(row, diag);
                let cols = |r: &[(u32, f64)]| r.iter().map(|e| e.0).collect::<Vec<_>>();
                assert_eq!(cols(&got), cols(&sorted(row, diag)), "{row:?}");
                let mut got_sorted = got.clone();
                got_sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
                let mut want = sorted(row, diag);
                want.sort_by(|a, b| a.partial_cmp(b).unwrap());
                assert_eq!(got_sorted, want, "the same entries, {row:?}");
            }
        }
    }
}
