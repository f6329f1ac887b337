//! Preconditioned conjugate gradient on the device, with the background-cell multigrid
//! V-cycle (or Jacobi) as the preconditioner: every iteration (SpMV, dot products, vector
//! updates, the smoother, restriction, prolongation and the coarse solve of every level)
//! runs as recorded kernel launches; the host reads back only CG's scalars, once per batch
//! of iterations.
//!
//! Precision (f32 on the device). f32 CG alone stalls near a relative residual of 1e-6 and
//! its f32 copy of the matrix differs from the f64 one by about 1e-7 per entry, so a tighter
//! tolerance (the cases use 1e-8) is reached by iterative refinement (mixed-precision
//! defect correction, e.g. Higham 2002, ch. 12): the host holds x in f64, takes the residual
//! r = b - A x in f64 with the f64 matrix, the device solves A e = r / |r| in f32 to a
//! relative 1e-4 (or less where that is enough), and the host adds |r| e to x. Each pass
//! costs one host SpMV and one upload and download of a vector; a solve to 1e-8 takes two
//! or three passes.
//!
//! On an adapter with f64 in shaders, with the matrix formed on the device and
//! `refine_on_device` set (the case's `gpu.refinement: Device`), the refinement runs on the
//! device instead ([`SystemMatrix::OnDevice`]): x, b and r are f64 arrays there, the
//! residual is taken in f64 with the device's f32 off-diagonal entries and an f64 diagonal
//! summed from the same f32 coefficients in the host's order (kernels `ppe_assemble_f64`,
//! `residual_f64`), so the operator is the host's f64 matrix, and the host forms no rows.
//! Each pass then reads back 256 partial sums (|r|); b and the warm start go up once and x
//! comes back once per solve.

use super::operator::{MatrixFreeOperator, PpeParticles};
use super::shaders::{self, SC_LEN, SC_PQ, SC_RR, SC_RZ, SC_RZ_NEW, SC_SUM};
use super::{
    encode, DeviceArray, DeviceMatrix, DeviceOperator, GpuContext, GpuError, Launch, Params,
    SpmvLayout, View,
};
use crate::cpu::CpuBackend;
use crate::ComputeBackend;
use rayon::prelude::*;
use sim_core::linalg::{CsrMatrix, SystemMatrix};
use std::sync::Arc;
use std::time::Instant;

/// Appends a launch (and keeps its uniform buffer alive) to a launch list.
type Push<'a> = dyn FnMut(&mut Vec<Launch>, (Launch, wgpu::Buffer)) + 'a;

/// Relative residual each f32 pass aims for: two decades above where f32 CG stalls.
pub const INNER_TOL: f64 = 1e-4;
/// CG iterations recorded per submission before the host reads the residual back: fewer
/// round trips, at most this many minus one iterations beyond convergence.
pub const DEFAULT_SYNC_EVERY: usize = 4;
/// Jacobi sweeps on a coarsest level without a dense inverse (as the CPU multigrid).
pub const COARSE_SWEEPS: usize = 50;
/// Refinement passes that may fail to reduce the residual tenfold before the solve stops.
const STALLED_PASSES: usize = 2;
/// Workgroups of the f64 norm's partial sums (`dot_f64_partial`), added on the host.
const F64_PARTS: usize = 256;

/// One cell level of the multigrid, borrowed from the hierarchy the CPU built (uploaded
/// from there, not copied first).
#[derive(Clone, Copy, Debug)]
pub struct DeviceLevel<'a> {
    pub a: &'a CsrMatrix,
    pub inv_diag: &'a [f64],
    /// Coarse row of each row (u32::MAX: none); empty on the coarsest level.
    pub parent: &'a [u32],
    pub child_start: &'a [usize],
    pub child: &'a [u32],
}

/// The multigrid preconditioner's data for the device, borrowed from the CPU hierarchy.
#[derive(Clone, Debug)]
pub struct DeviceMultigrid<'a> {
    pub levels: Vec<DeviceLevel<'a>>,
    /// The particle matrix's inverse diagonal as the multigrid set-up computed it (0 where
    /// the diagonal is not positive), so that the upload does not compute it again; empty
    /// where the set-up left it to the device ([`DevicePcg::inverts_diagonal`]), which then
    /// takes it from its copy of the matrix.
    pub inv_diag0: &'a [f64],
    /// Level-1 cell of each particle unknown, and the cells' particle lists.
    pub parent0: &'a [u32],
    pub child_start0: &'a [usize],
    pub child0: &'a [u32],
    pub omega: f64,
    pub pre_smooth: usize,
    pub post_smooth: usize,
    /// 1: V-cycle, 2: W-cycle.
    pub cycle_index: usize,
    /// Additive M = D^-1 + P V R (false), or a particle-level V-cycle (true).
    pub multiplicative: bool,
    /// Solve the coarsest level with its dense inverse when it has at most this many rows.
    pub direct_solve_max: usize,
}

#[derive(Clone, Debug)]
pub enum DevicePreconditioner<'a> {
    Identity,
    Jacobi,
    Multigrid(DeviceMultigrid<'a>),
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct DeviceSolveInfo {
    /// CG iterations run on the device, over all passes.
    pub iterations: usize,
    pub relative_residual: f64,
    pub refinement_passes: usize,
    /// Estimated ||r|| / ||b|| after every device iteration.
    pub residual_history: Vec<f64>,
    /// Host-side time: f64 residuals and conversions, s.
    pub host_s: f64,
    /// Uploads of the matrix and the hierarchy, s.
    pub upload_s: f64,
    /// Device iterations including the scalar readbacks, s.
    pub device_s: f64,
    /// The multigrid lost positive definiteness (r.z <= 0) and Jacobi finished the solve.
    pub fell_back_to_jacobi: bool,
    /// The matrix-free or device-assembled operator uploaded its own neighbour list for
    /// this solve (it found no resident copy of the system's list on the device).
    pub operator_list_uploaded: bool,
    /// The matrix-free or device-assembled operator uploaded its own positions for this
    /// solve (the backend's pair stages held no records of these particles).
    pub operator_positions_uploaded: bool,
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DeviceSolveError {
    #[error("no convergence on the device: relative residual {} after {} iterations (tolerance {tol})", .info.relative_residual, .info.iterations)]
    NoConvergence { info: DeviceSolveInfo, tol: f64 },
    #[error("breakdown on the device at iteration {iteration}: p.Ap <= 0 (the matrix is not symmetric positive definite)")]
    Breakdown { iteration: usize },
    #[error("non-finite value on the device ({what})")]
    NonFinite { what: &'static str },
    #[error(transparent)]
    Gpu(#[from] GpuError),
}

struct LevelBuffers {
    a: DeviceMatrix,
    d: DeviceArray,
    parent: DeviceArray,
    cs: DeviceArray,
    ch: DeviceArray,
    b: DeviceArray,
    x: DeviceArray,
    tmp: DeviceArray,
    rows: usize,
}

impl LevelBuffers {
    fn new() -> Self {
        Self {
            a: DeviceMatrix::new(),
            d: DeviceArray::new("level inverse diagonal"),
            parent: DeviceArray::new("level parents"),
            cs: DeviceArray::new("level child starts"),
            ch: DeviceArray::new("level children"),
            b: DeviceArray::new("level right-hand side"),
            x: DeviceArray::new("level solution"),
            tmp: DeviceArray::new("level scratch"),
            rows: 0,
        }
    }
    fn bytes(&self) -> usize {
        self.a.bytes()
            + [
                &self.d,
                &self.parent,
                &self.cs,
                &self.ch,
                &self.b,
                &self.x,
                &self.tmp,
            ]
            .iter()
            .map(|a| a.bytes())
            .sum::<usize>()
    }
}

/// Device CG; buffers are kept and reused between solves.
pub struct DevicePcg {
    ctx: Arc<GpuContext>,
    pub sync_every: usize,
    /// Layout of the particle matrix and of every level's operator (the case's `gpu.spmv`).
    pub spmv_layout: SpmvLayout,
    /// The system is a closed domain's (no free surface): A is singular up to a constant,
    /// definite only by a diagonal shift of 1e-9 that f32 loses. The device then iterates
    /// on the range of A: every preconditioned residual has its mean removed, the
    /// right-hand side of each pass too, and the coarsest level's dense inverse is taken
    /// of A_c + s 1 1^T (s its mean diagonal over its rows), whose inverse is bounded and
    /// equals the pseudo-inverse on the range.
    pub closed_domain: bool,
    /// Ones, for the sums of the mean removal.
    ones: DeviceArray,
    /// How the particle-level products are taken (the case's `gpu.operator`; `Auto` is
    /// resolved by [`DevicePcg::resolved_operator`]). With `MatrixFree` or
    /// `DeviceAssembled`, [`DevicePcg::set_particles`] must be called before each solve.
    pub operator: DeviceOperator,
    /// The particle matrix (split into row blocks when it exceeds one binding); not
    /// used under `DeviceOperator::MatrixFree`, formed on the device under
    /// `DeviceAssembled`.
    pub a0: DeviceMatrix,
    /// The matrix-free operator of the particles of the next solve.
    matrix_free: MatrixFreeOperator,
    /// `set_particles` was called since the last solve's upload (a stale operator with the
    /// same number of unknowns would otherwise go unnoticed).
    particles_fresh: bool,
    /// Time of that upload, s, reported with the solve's uploads.
    particles_upload_s: f64,
    /// That upload included the neighbour list (no resident copy was given).
    particles_list_uploaded: bool,
    /// That upload included the positions (no resident records were given).
    particles_positions_uploaded: bool,
    /// Take the multigrid's level-1 Galerkin product on the device
    /// ([`DevicePcg::level1_galerkin`]; the case's `gpu.galerkin`).
    pub galerkin_on_device: bool,
    /// Level-1 products `level1_galerkin` has taken on the device.
    pub level1_products: usize,
    /// (rows, nonzeros) of the matrix `level1_galerkin` uploaded under `Assembled`: the
    /// solve that follows does not upload it again.
    a0_ready: Option<(usize, usize)>,
    /// (unknowns, cells) of the level-1 cell maps `level1_galerkin` uploaded.
    cells_ready: Option<(usize, usize)>,
    /// The row starts of the level-1 product `level1_galerkin` gave the host, whose slots
    /// are still in `a1`: the solve's level 1 forms its matrix from them on the device
    /// (kernel `galerkin_rows`) instead of uploading the host's copy.
    a1_ready: Option<Vec<usize>>,
    /// Form on the device what follows from what is there already, where it can (the
    /// default): level 1's matrix from the level-1 product's slots, and the levels' cell
    /// maps from the cells' starts; false uploads the host's copies, as before (for tests
    /// that compare).
    pub form_hierarchy_on_device: bool,
    /// Level-1 matrices formed on the device from the product's slots, not uploaded.
    pub level1_formed_on_device: usize,
    /// Levels' cell maps (the particle level's included) formed on the device from the
    /// cells' starts.
    pub cell_maps_formed: usize,
    /// Take the refinement's f64 residual on the device where it can
    /// ([`DevicePcg::refines_on_device`]; the case's `gpu.refinement`).
    pub refine_on_device: bool,
    /// `set_particles` took the f64 diagonal `d64` of the matrix it formed (for a solve of
    /// [`SystemMatrix::OnDevice`]).
    diag64_fresh: bool,
    /// The device refinement's f64 arrays: the matrix's diagonal, b, x, r, the norm's
    /// partial sums and the pass's scalars (1/|r|, |r|).
    d64: DeviceArray,
    b64: DeviceArray,
    x64: DeviceArray,
    r64: DeviceArray,
    parts64: DeviceArray,
    s64: DeviceArray,
    /// Level-1 cell coordinates, and the product's slots, for `level1_galerkin`.
    a1_cells: DeviceArray,
    a1: DeviceArray,
    d0: DeviceArray,
    parent0: DeviceArray,
    cs0: DeviceArray,
    ch0: DeviceArray,
    x: DeviceArray,
    r: DeviceArray,
    z: DeviceArray,
    p: DeviceArray,
    q: DeviceArray,
    t0: DeviceArray,
    parts: DeviceArray,
    sc: DeviceArray,
    hist: DeviceArray,
    coarse_inverse: DeviceArray,
    levels: Vec<LevelBuffers>,
}

/// Upload a level's cell maps: each row's cell `parent`, each cell's first row
/// `child_start` and the cells' rows `child`. Where every row has a cell, each cell's rows
/// are one run and the cells are numbered in the rows' order (`child` the identity: the
/// particle unknowns of cell-sorted particles, the Morton-numbered cell levels), only the
/// starts go up and the device forms the rest (kernel `cell_maps`), unless `form` is off;
/// the arrays are the same either way. True where they were formed on the device.
fn upload_cell_maps(
    ctx: &GpuContext,
    [p, cs, ch]: [&mut DeviceArray; 3],
    parent: &[u32],
    child_start: &[usize],
    child: &[u32],
    form: bool,
) -> Result<bool, GpuError> {
    cs.upload_usize(ctx, child_start)?;
    let cells = child_start.len().saturating_sub(1);
    let runs = form
        && child.len() == parent.len()
        && child_start.last() == Some(&child.len())
        && child.par_iter().enumerate().all(|(k, &r)| r as usize == k)
        && parent.par_iter().enumerate().all(|(r, &c)| {
            let c = c as usize;
            c < cells && (child_start[c]..child_start[c + 1]).contains(&r)
        });
    if !runs {
        p.upload(ctx, parent)?;
        ch.upload(ctx, child)?;
        return Ok(false);
    }
    p.reserve(ctx, parent.len())?;
    ch.reserve(ctx, child.len())?;
    if cells > 0 {
        let l = Launch::over(
            ctx,
            "cell_maps",
            Params::n(cells),
            &[cs.view(), p.view(), ch.view()],
            cells,
        );
        submit_launches(ctx, vec![l]);
    }
    Ok(true)
}

/// Form level 1's CSR matrix `m` on the device from the level-1 product's slots `slots`
/// (kernel `galerkin_rows`), with the row starts of `a1`, the host's copy of the same
/// product: only the row starts go up. False (nothing formed) where the matrix needs more
/// than one row block; the caller then uploads `a1`.
fn form_level1(
    ctx: &GpuContext,
    m: &mut DeviceMatrix,
    a1: &CsrMatrix,
    slots: &DeviceArray,
) -> Result<bool, GpuError> {
    let row_start: Vec<u32> = a1.row_start.par_iter().map(|&k| k as u32).collect();
    let blocks = m.reserve_csr(ctx, &row_start)?;
    let [b] = &blocks[..] else {
        return Ok(false);
    };
    if a1.rows > 0 {
        let l = Launch::over(
            ctx,
            "galerkin_rows",
            Params::n(a1.rows),
            &[slots.view(), b.rs, b.col, b.val],
            a1.rows,
        );
        submit_launches(ctx, vec![l]);
    }
    Ok(true)
}

impl DevicePcg {
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Self {
            ctx,
            sync_every: DEFAULT_SYNC_EVERY,
            spmv_layout: SpmvLayout::Csr,
            closed_domain: false,
            ones: DeviceArray::new("ones"),
            operator: DeviceOperator::Assembled,
            a0: DeviceMatrix::new(),
            matrix_free: MatrixFreeOperator::new(),
            particles_fresh: false,
            particles_upload_s: 0.0,
            particles_list_uploaded: false,
            particles_positions_uploaded: false,
            galerkin_on_device: true,
            level1_products: 0,
            a0_ready: None,
            cells_ready: None,
            a1_ready: None,
            form_hierarchy_on_device: true,
            level1_formed_on_device: 0,
            cell_maps_formed: 0,
            refine_on_device: true,
            diag64_fresh: false,
            d64: DeviceArray::new("f64 diagonal"),
            b64: DeviceArray::new("f64 right-hand side"),
            x64: DeviceArray::new("f64 solution"),
            r64: DeviceArray::new("f64 residual"),
            parts64: DeviceArray::new("f64 norm partial sums"),
            s64: DeviceArray::new("f64 pass scalars"),
            a1_cells: DeviceArray::new("level-1 cell coordinates"),
            a1: DeviceArray::new("level-1 product slots"),
            d0: DeviceArray::new("inverse diagonal"),
            parent0: DeviceArray::new("particle cells"),
            cs0: DeviceArray::new("cell particle starts"),
            ch0: DeviceArray::new("cell particles"),
            x: DeviceArray::new("correction"),
            r: DeviceArray::new("residual"),
            z: DeviceArray::new("preconditioned residual"),
            p: DeviceArray::new("search direction"),
            q: DeviceArray::new("A p"),
            t0: DeviceArray::new("particle scratch"),
            parts: DeviceArray::new("dot partial sums"),
            sc: DeviceArray::new("CG scalars"),
            hist: DeviceArray::new("residual history"),
            coarse_inverse: DeviceArray::new("coarse inverse"),
            levels: Vec::new(),
        }
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Upload the particles, positions and neighbour list of the next solve's PPE (unless
    /// the backend's resident list is given), for the matrix-free operator
    /// (`DeviceOperator::MatrixFree`), or to form the matrix from them on the device
    /// (`DeviceOperator::DeviceAssembled`); a no-op for `Assembled`.
    pub fn set_particles(&mut self, p: &PpeParticles<'_>) -> Result<(), GpuError> {
        let operator = self.resolved_operator();
        let assemble = operator == DeviceOperator::DeviceAssembled;
        if assemble && self.spmv_layout == SpmvLayout::SlicedEll {
            return Err(GpuError::Device(
                "gpu.operator DeviceAssembled forms a CSR matrix: gpu.spmv must be Csr or \
                 VectorCsr, not SlicedEll"
                    .into(),
            ));
        }
        if operator != DeviceOperator::Assembled {
            let t = Instant::now();
            self.matrix_free.upload(&self.ctx, p)?;
            // Without the host's matrix the device refines, with the f64 diagonal of the
            // matrix it forms.
            self.diag64_fresh = false;
            if !p.host_matrix {
                if !self.refines_on_device() {
                    return Err(GpuError::Device(
                        "the host formed no PPE matrix, and this device solve cannot take the \
                         refinement's residual itself: set gpu.refinement Host"
                            .into(),
                    ));
                }
                self.d64
                    .reserve(&self.ctx, 2 * p.particle_of_unknown.len())?;
            }
            if assemble {
                let diag64 = (!p.host_matrix).then(|| self.d64.view());
                self.matrix_free
                    .assemble(&self.ctx, p, &mut self.a0, diag64)?;
                // The CSR arrays serve the vector kernel as they are.
                self.a0.layout = self.spmv_layout;
            }
            self.diag64_fresh = !p.host_matrix;
            self.particles_fresh = true;
            self.particles_upload_s = t.elapsed().as_secs_f64();
            self.particles_list_uploaded = !self.matrix_free.reads_resident_list();
            self.particles_positions_uploaded = !self.matrix_free.reads_resident_records();
        }
        Ok(())
    }

    /// The operator the solve uses: `operator`, with `Auto` resolved for this layout and
    /// adapter (`DeviceAssembled` where the adapter has its kernel and the layout is CSR).
    pub fn resolved_operator(&self) -> DeviceOperator {
        self.operator
            .resolved(self.spmv_layout, self.ctx.has_kernel("ppe_assemble"))
    }

    /// Whether a solve of the system given to the last `set_particles` may be
    /// [`SystemMatrix::OnDevice`] (the refinement's residual on the device, no host matrix):
    /// `refine_on_device`, the matrix formed on the device (`DeviceAssembled`), an adapter
    /// with the f64 kernels, and not a closed domain (whose diagonal shift is the mean of the
    /// host's f64 diagonal). Set `closed_domain` before `set_particles`.
    pub fn refines_on_device(&self) -> bool {
        !self.closed_domain && self.can_refine_on_device()
    }

    /// [`DevicePcg::refines_on_device`] for a system that is not a closed domain.
    pub fn can_refine_on_device(&self) -> bool {
        self.refine_on_device
            && self.resolved_operator() == DeviceOperator::DeviceAssembled
            && self.inverts_diagonal()
            && [
                "ppe_assemble_f64",
                "residual_f64",
                "dot_f64_partial",
                "scale_f64_to_f32",
                "axpy_f32_into_f64",
            ]
            .iter()
            .all(|k| self.ctx.has_kernel(k))
    }

    /// y = A x on the particles, with the operator the solve uses.
    fn particle_spmv(&self, x: View<'_>, y: View<'_>) -> Vec<(Launch, wgpu::Buffer)> {
        match self.resolved_operator() {
            DeviceOperator::Auto | DeviceOperator::Assembled | DeviceOperator::DeviceAssembled => {
                self.a0.spmv(&self.ctx, x, y)
            }
            DeviceOperator::MatrixFree => self.matrix_free.apply(&self.ctx, x, y),
        }
    }

    /// Device memory held, bytes.
    pub fn device_bytes(&self) -> usize {
        self.a0.bytes()
            + self.matrix_free.bytes()
            + [
                &self.d0,
                &self.parent0,
                &self.cs0,
                &self.ch0,
                &self.x,
                &self.r,
                &self.z,
                &self.p,
                &self.q,
                &self.t0,
                &self.parts,
                &self.sc,
                &self.hist,
                &self.coarse_inverse,
                &self.a1_cells,
                &self.a1,
                &self.d64,
                &self.b64,
                &self.x64,
                &self.r64,
                &self.parts64,
                &self.s64,
            ]
            .iter()
            .map(|a| a.bytes())
            .sum::<usize>()
            + self.levels.iter().map(|l| l.bytes()).sum::<usize>()
    }

    /// Solve A x = b to ||b - A x|| <= tol ||b|| (residual in f64); `x` holds the initial
    /// guess and receives the solution (the last iterate on `NoConvergence`). `a` is the
    /// host's f64 matrix, or [`SystemMatrix::OnDevice`] for the matrix `set_particles` formed
    /// (given `host_matrix: false`): the refinement then runs on the device.
    pub fn solve<'m>(
        &mut self,
        a: impl Into<SystemMatrix<'m>>,
        b: &[f64],
        x: &mut [f64],
        pre: &DevicePreconditioner<'_>,
        tol: f64,
        max_iter: usize,
    ) -> Result<DeviceSolveInfo, DeviceSolveError> {
        let a = a.into();
        let n = a.rows();
        assert_eq!(b.len(), n, "rhs length");
        assert_eq!(x.len(), n, "solution length");
        let on_device = a.host().is_none();
        let diag64_fresh = std::mem::take(&mut self.diag64_fresh);
        let mut info = DeviceSolveInfo::default();
        let b_norm = CpuBackend.dot(b, b).sqrt();
        if !b_norm.is_finite() {
            return Err(DeviceSolveError::NonFinite {
                what: "right-hand side",
            });
        }
        if b_norm == 0.0 || n == 0 {
            self.forget_prepared();
            x.iter_mut().for_each(|v| *v = 0.0);
            return Ok(info);
        }
        if on_device && (!diag64_fresh || self.d64.len_words != 2 * n || self.closed_domain) {
            return Err(GpuError::Device(format!(
                "a solve of the device's own matrix ({n} unknowns) needs set_particles with \
                 host_matrix false and this system's particles first, and no closed domain"
            ))
            .into());
        }
        let t = Instant::now();
        self.upload(a, pre, max_iter)?;
        if on_device {
            self.b64.upload_f64_exact(&self.ctx, b)?;
            self.x64.upload_f64_exact(&self.ctx, x)?;
            self.r64.reserve(&self.ctx, 2 * n)?;
            self.parts64.reserve(&self.ctx, 2 * F64_PARTS)?;
            self.s64.reserve(&self.ctx, 4)?;
        }
        info.upload_s = t.elapsed().as_secs_f64() + std::mem::take(&mut self.particles_upload_s);
        info.operator_list_uploaded = std::mem::take(&mut self.particles_list_uploaded);
        info.operator_positions_uploaded = std::mem::take(&mut self.particles_positions_uploaded);
        let result = self.refine(a, b, x, pre, tol, max_iter, b_norm, &mut info);
        if on_device && matches!(result, Ok(()) | Err(DeviceSolveError::NoConvergence { .. })) {
            let th = Instant::now();
            self.ctx.read_words_into(self.x64.buffer(), x)?;
            info.host_s += th.elapsed().as_secs_f64();
        }
        match result {
            Ok(()) => Ok(info),
            Err(DeviceSolveError::NoConvergence { tol, .. }) => {
                Err(DeviceSolveError::NoConvergence { info, tol })
            }
            Err(e) => Err(e),
        }
    }

    /// The refinement loop of [`DevicePcg::solve`], its residual on the host (`a` the host's
    /// matrix, `x` updated in place) or on the device (`x64` updated there). A
    /// `NoConvergence` it returns carries an empty info: `info` is the solve's.
    #[allow(clippy::too_many_arguments)]
    fn refine(
        &mut self,
        a: SystemMatrix<'_>,
        b: &[f64],
        x: &mut [f64],
        pre: &DevicePreconditioner<'_>,
        tol: f64,
        max_iter: usize,
        b_norm: f64,
        info: &mut DeviceSolveInfo,
    ) -> Result<(), DeviceSolveError> {
        let n = a.rows();
        let cpu = CpuBackend;
        let device = match a {
            SystemMatrix::Host(_) => None,
            SystemMatrix::OnDevice { .. } => Some(self.record_refinement(n)?),
        };
        let mut use_jacobi = matches!(pre, DevicePreconditioner::Jacobi);
        let mut launches = self.record(n, pre, use_jacobi);
        let mut r = if device.is_some() {
            Vec::new()
        } else {
            vec![0.0; n]
        };
        let mut stalled = 0;
        let mut last_rel = f64::INFINITY;
        let no_convergence = || DeviceSolveError::NoConvergence {
            info: DeviceSolveInfo::default(),
            tol,
        };
        loop {
            let th = Instant::now();
            let mut r_norm = match (&device, a) {
                (Some(d), _) => self.device_residual_norm(d)?,
                (None, SystemMatrix::Host(a)) => {
                    cpu.spmv(a, x, &mut r);
                    cpu.xpby(b, -1.0, &mut r);
                    cpu.dot(&r, &r).sqrt()
                }
                (None, SystemMatrix::OnDevice { .. }) => unreachable!("recorded above"),
            };
            // A warm start worse than zero is dropped: its residual is computed in f64 from
            // |A x| >> |b|, and the rounding of that product (1e-16 |A| |x|) is a floor the
            // passes cannot go below (measured: the Taylor-Green box's first step starts at
            // 7.6e13 |b| from the initial pressure and stalls at 5e-3).
            if info.refinement_passes == 0 && r_norm > b_norm {
                if device.is_some() {
                    let mut enc = self.ctx.device.create_command_encoder(&Default::default());
                    enc.clear_buffer(self.x64.buffer(), 0, Some((8 * n) as u64));
                    enc.copy_buffer_to_buffer(
                        self.b64.buffer(),
                        0,
                        self.r64.buffer(),
                        0,
                        (8 * n) as u64,
                    );
                    self.ctx.submit(enc);
                } else {
                    x.iter_mut().for_each(|v| *v = 0.0);
                    r.copy_from_slice(b);
                }
                r_norm = b_norm;
            }
            let rel = r_norm / b_norm;
            info.relative_residual = rel;
            let residual_s = th.elapsed().as_secs_f64();
            if device.is_some() {
                info.device_s += residual_s;
            } else {
                info.host_s += residual_s;
            }
            if !rel.is_finite() {
                return Err(DeviceSolveError::NonFinite { what: "residual" });
            }
            if rel <= tol {
                return Ok(());
            }
            if rel > 0.1 * last_rel {
                stalled += 1;
            }
            if info.iterations >= max_iter || stalled > STALLED_PASSES {
                return Err(no_convergence());
            }
            last_rel = rel;
            // The pass solves A e = r / |r| (unit right-hand side: no f32 range problems).
            let inner_tol = (tol / rel).clamp(INNER_TOL, 0.5);
            let td = Instant::now();
            let scaled: Vec<f32> = match &device {
                Some(d) => {
                    // The scalars the pass's two f64 kernels read: 1/|r| now, |r| after.
                    self.ctx.write(self.s64.buffer(), &[1.0 / r_norm, r_norm]);
                    submit_recorded(&self.ctx, &d.scale);
                    Vec::new()
                }
                None => {
                    let mean = if self.closed_domain {
                        r.iter().sum::<f64>() / n as f64
                    } else {
                        0.0
                    };
                    r.par_iter().map(|v| ((v - mean) / r_norm) as f32).collect()
                }
            };
            let r_hat = device.is_none().then_some(&scaled[..]);
            let outcome = self.run_pass(
                &launches,
                r_hat,
                n,
                inner_tol,
                max_iter - info.iterations,
                rel,
                info,
            )?;
            info.device_s += td.elapsed().as_secs_f64();
            info.refinement_passes += 1;
            match outcome {
                PassOutcome::Done => {}
                PassOutcome::Breakdown {
                    pq_failed,
                    iteration,
                } => {
                    if pq_failed || use_jacobi {
                        return Err(DeviceSolveError::Breakdown { iteration });
                    }
                    // r.z <= 0: the multigrid is not positive definite here; as the CPU
                    // solver, finish with Jacobi from the current iterate.
                    use_jacobi = true;
                    info.fell_back_to_jacobi = true;
                    launches = self.record(n, pre, true);
                    continue;
                }
            }
            match &device {
                Some(d) => {
                    let td = Instant::now();
                    submit_recorded(&self.ctx, &d.correct);
                    info.device_s += td.elapsed().as_secs_f64();
                }
                None => {
                    let th = Instant::now();
                    let e: Vec<f32> = self.ctx.read_words(self.x.buffer(), n)?;
                    for (xi, ei) in x.iter_mut().zip(&e) {
                        *xi += r_norm * *ei as f64;
                    }
                    info.host_s += th.elapsed().as_secs_f64();
                }
            }
        }
    }

    /// The device refinement's launches for `n` unknowns: the residual r = b - A x in f64
    /// and its norm's partial sums, the pass's f32 right-hand side r / |r|, and the
    /// correction x += |r| e.
    fn record_refinement(&self, n: usize) -> Result<RecordedRefinement, GpuError> {
        let ctx = &*self.ctx;
        fn v(a: &DeviceArray) -> View<'_> {
            a.view()
        }
        let mut uniforms = Vec::new();
        let mut keep = |launches: Vec<(Launch, wgpu::Buffer)>| -> Vec<Launch> {
            launches
                .into_iter()
                .map(|(l, u)| {
                    uniforms.push(u);
                    l
                })
                .collect()
        };
        let mut residual = self
            .a0
            .residual_f64(
                ctx,
                [v(&self.d64), v(&self.x64), v(&self.b64), v(&self.r64)],
            )
            .ok_or_else(|| GpuError::Device("the device's PPE matrix is not CSR".into()))?;
        let threads = F64_PARTS * shaders::WORKGROUP as usize;
        residual.push(Launch::groups(
            ctx,
            "dot_f64_partial",
            Params::n(n).with_a(threads as u32),
            &[v(&self.r64), v(&self.parts64)],
            F64_PARTS as u32,
        ));
        let residual = keep(residual);
        let scale = keep(vec![Launch::over(
            ctx,
            "scale_f64_to_f32",
            Params::n(n),
            &[v(&self.s64), v(&self.r64), v(&self.r)],
            n,
        )]);
        let correct = keep(vec![Launch::over(
            ctx,
            "axpy_f32_into_f64",
            Params::n(n),
            &[v(&self.s64), v(&self.x), v(&self.x64)],
            n,
        )]);
        Ok(RecordedRefinement {
            residual,
            scale,
            correct,
            _uniforms: uniforms,
        })
    }

    /// |b - A x| in f64 on the device: the residual's launches, then its 256 partial sums
    /// read back and added here.
    fn device_residual_norm(&self, d: &RecordedRefinement) -> Result<f64, GpuError> {
        submit_recorded(&self.ctx, &d.residual);
        let parts: Vec<f64> = self.ctx.read_words(self.parts64.buffer(), F64_PARTS)?;
        Ok(parts.iter().sum::<f64>().sqrt())
    }

    /// z = M^-1 r once, on the device (for tests against the CPU preconditioner).
    pub fn apply_preconditioner(
        &mut self,
        a: &CsrMatrix,
        pre: &DevicePreconditioner<'_>,
        r: &[f64],
    ) -> Result<Vec<f64>, GpuError> {
        let n = a.rows;
        self.upload(a.into(), pre, 1)?;
        let rec = self.record(n, pre, false);
        let r32: Vec<f32> = r.par_iter().map(|&v| v as f32).collect();
        let ctx = self.ctx.clone();
        ctx.write(self.r.buffer(), &r32);
        ctx.write(self.sc.buffer(), &[0f32; SC_LEN]);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            encode(&ctx, &mut pass, &rec.start);
        }
        ctx.submit(enc);
        let z: Vec<f32> = ctx.read_words(self.z.buffer(), n)?;
        Ok(z.into_iter().map(|v| v as f64).collect())
    }

    /// Forget what [`DevicePcg::level1_galerkin`] uploaded for the next solve (the matrix
    /// under `Assembled`, the cell maps): that solve uploads them itself. The device solver
    /// calls it before each set-up, so that nothing prepared for a solve that did not run
    /// (a zero right-hand side, an error) is taken for another system's.
    pub fn forget_prepared(&mut self) {
        self.a0_ready = None;
        self.cells_ready = None;
        self.a1_ready = None;
    }

    /// Whether the solve can take the multigrid's particle-level inverse diagonal from the
    /// device's CSR matrix (kernel `inverse_diagonal`), so that the set-up need not (a CSR
    /// matrix on the device: not `MatrixFree`, not `SlicedEll`).
    pub fn inverts_diagonal(&self) -> bool {
        self.resolved_operator() != DeviceOperator::MatrixFree
            && self.spmv_layout != SpmvLayout::SlicedEll
            && self.ctx.has_kernel("inverse_diagonal")
    }

    /// Whether [`DevicePcg::level1_galerkin`] takes the product on the device (it may still
    /// give it back to the host for cells that are not neighbours).
    pub fn takes_level1_product(&self) -> bool {
        self.galerkin_on_device
            && self.ctx.has_kernel("galerkin_level1")
            && self.spmv_layout != SpmvLayout::SlicedEll
            && self.resolved_operator() != DeviceOperator::MatrixFree
    }

    /// The multigrid's level-1 operator A1 = R A0 R^T taken on the device from its copy of
    /// the particle matrix (kernel `galerkin_level1`; the host's product is the largest part
    /// of the set-up at 1 M particles), for the multigrid set-up (`systems::solver::mgcg`):
    /// `parent0`
    /// is the level-1 cell of each unknown, `child_start0` and `child0` each cell's
    /// unknowns. The entries are summed in f32 in the host's order, and come back as f64.
    ///
    /// Under `Assembled` it uploads `a` here, and the solve of the same system that follows
    /// does not upload it again; under `DeviceAssembled` it reads the matrix
    /// [`DevicePcg::set_particles`] formed. The cell maps stay on the device for the solve.
    /// `Ok(None)` where the host must take the product: `galerkin_on_device` off, the
    /// matrix-free operator or the sliced layout (no CSR matrix on the device), an adapter
    /// without the kernel, or a cell whose particles reach cells that are not its neighbours.
    pub fn level1_galerkin<'m>(
        &mut self,
        a: impl Into<SystemMatrix<'m>>,
        parent0: &[u32],
        child_start0: &[usize],
        child0: &[u32],
        cell_coords: &[[i32; 3]],
    ) -> Result<Option<CsrMatrix>, GpuError> {
        use shaders::{GALERKIN_EMPTY, GALERKIN_OVERFLOW, GALERKIN_WIDTH as W};
        self.forget_prepared();
        let a = a.into();
        let ctx = self.ctx.clone();
        let n = a.rows();
        let cells = child_start0.len().saturating_sub(1);
        if !self.takes_level1_product()
            || parent0.len() != n
            || cell_coords.len() != cells
            || cells == 0
        {
            return Ok(None);
        }
        match self.resolved_operator() {
            DeviceOperator::MatrixFree => return Ok(None),
            DeviceOperator::DeviceAssembled => {
                if !self.particles_fresh || self.matrix_free.rows() != n {
                    return Ok(None); // the solve reports the missing particles
                }
            }
            DeviceOperator::Auto | DeviceOperator::Assembled => {
                let Some(a) = a.host() else {
                    return Ok(None); // the solve reports the missing matrix
                };
                self.a0.layout = self.spmv_layout;
                self.a0.upload(&ctx, a)?;
                self.a0_ready = Some((n, a.nnz()));
            }
        }
        self.cell_maps_formed += upload_cell_maps(
            &ctx,
            [&mut self.parent0, &mut self.cs0, &mut self.ch0],
            parent0,
            child_start0,
            child0,
            self.form_hierarchy_on_device,
        )? as usize;
        self.cells_ready = Some((parent0.len(), child_start0.len()));
        let flat: Vec<i32> = cell_coords.iter().flatten().copied().collect();
        self.a1_cells.upload(&ctx, &flat)?;
        self.a1.reserve(&ctx, 2 * cells * W)?;
        let Some(launches) = self.a0.galerkin_level1(
            &ctx,
            cells,
            [
                self.parent0.view(),
                self.cs0.view(),
                self.ch0.view(),
                self.a1_cells.view(),
            ],
            self.a1.view(),
        ) else {
            return Ok(None);
        };
        submit_launches(&ctx, launches);
        // Viewed as (column, value) pairs in place: a copy into pairs was a serial pass and
        // a second fresh array of 216 B per level-1 cell (at 1 M fluid particles the
        // pressure solve's host work 80-89 -> 61-64 ms per step; BENCHMARKS.md).
        let words: Vec<u32> = ctx.read_words(self.a1.buffer(), 2 * cells * W)?;
        let slots: &[[u32; 2]] = bytemuck::cast_slice(&words);
        if slots.chunks(W).any(|row| row[0][0] == GALERKIN_OVERFLOW) {
            return Ok(None);
        }
        // Each row's slots in column order (the host product's order), as f64, written
        // straight into the matrix's arrays on all threads (one `Vec` per row, sorted, then
        // copied: 5 ms at 14 k cells).
        fn filled(row: &[[u32; 2]]) -> impl Iterator<Item = &[u32; 2]> {
            row.iter().filter(|e| e[0] != GALERKIN_EMPTY)
        }
        let lengths: Vec<usize> = slots.par_chunks(W).map(|row| filled(row).count()).collect();
        let product = CsrMatrix::from_row_fn(&lengths, |r, col, val| {
            let mut entries = [(0u32, 0f32); W];
            let mut len = 0;
            for e in filled(&slots[r * W..(r + 1) * W]) {
                entries[len] = (e[0], f32::from_bits(e[1]));
                len += 1;
            }
            let entries = &mut entries[..len];
            entries.sort_unstable_by_key(|e| e.0);
            for (k, &(c, v)) in entries.iter().enumerate() {
                col[k] = c;
                val[k] = v as f64;
            }
        });
        self.level1_products += 1;
        self.a1_ready = Some(product.row_start.clone());
        Ok(Some(product))
    }

    fn upload(
        &mut self,
        a: SystemMatrix<'_>,
        pre: &DevicePreconditioner<'_>,
        max_iter: usize,
    ) -> Result<(), GpuError> {
        let ctx = self.ctx.clone();
        let n = a.rows();
        match self.resolved_operator() {
            DeviceOperator::Auto | DeviceOperator::Assembled => {
                let a = a.host().ok_or_else(|| {
                    GpuError::Device(
                        "gpu.operator Assembled uploads the host's matrix, and the host formed \
                         none"
                            .into(),
                    )
                })?;
                // `level1_galerkin` uploaded this system's matrix already.
                if self.a0_ready.take() != Some((n, a.nnz())) {
                    self.a0.layout = self.spmv_layout;
                    self.a0.upload(&ctx, a)?;
                }
            }
            DeviceOperator::MatrixFree | DeviceOperator::DeviceAssembled => {
                if !self.particles_fresh || self.matrix_free.rows() != n {
                    return Err(GpuError::Device(format!(
                        "the matrix-free operator holds {} unknowns for a system of {n}: \
                         set_particles must be called with this system's particles",
                        self.matrix_free.rows()
                    )));
                }
                self.particles_fresh = false;
            }
        }
        match pre {
            // The CPU multigrid's D0^-1 leaves zero rows at 0 (the CG's Jacobi uses 1); its
            // set-up has it already.
            DevicePreconditioner::Multigrid(mg) if mg.inv_diag0.is_empty() => {
                self.d0.reserve(&ctx, n)?;
                let launches = self
                    .inverts_diagonal()
                    .then(|| self.a0.inverse_diagonal(&ctx, self.d0.view()))
                    .flatten()
                    .ok_or_else(|| {
                        GpuError::Device(
                            "the multigrid left its inverse diagonal to the device, which \
                             holds no CSR matrix (operator MatrixFree or spmv SlicedEll)"
                                .into(),
                        )
                    })?;
                submit_launches(&ctx, launches);
            }
            DevicePreconditioner::Multigrid(mg) => {
                if mg.inv_diag0.len() != n {
                    return Err(GpuError::Device(format!(
                        "the multigrid's inverse diagonal has {} rows for a system of {n}",
                        mg.inv_diag0.len()
                    )));
                }
                self.d0.upload_f64(&ctx, mg.inv_diag0)?
            }
            _ => match a {
                SystemMatrix::Host(a) => {
                    let inv: Vec<f64> = a
                        .diagonal()
                        .par_iter()
                        .map(|d| if *d > 0.0 { 1.0 / d } else { 1.0 })
                        .collect();
                    self.d0.upload_f64(&ctx, &inv)?;
                }
                // The device's own matrix: its inverse diagonal there (0, not 1, where a
                // diagonal is not positive: a row no solve can satisfy either way).
                SystemMatrix::OnDevice { .. } => {
                    self.d0.reserve(&ctx, n)?;
                    let launches = self
                        .a0
                        .inverse_diagonal(&ctx, self.d0.view())
                        .ok_or_else(|| GpuError::Device("the device's matrix is not CSR".into()))?;
                    submit_launches(&ctx, launches);
                }
            },
        }
        for v in [
            &mut self.x,
            &mut self.r,
            &mut self.z,
            &mut self.p,
            &mut self.q,
            &mut self.t0,
        ] {
            v.reserve(&ctx, n)?;
        }
        // The ones change only with the system's size.
        if self.closed_domain && self.ones.len_words != n {
            self.ones.upload(&ctx, &vec![1f32; n])?;
        }
        self.parts.reserve(&ctx, 256)?;
        self.sc.reserve(&ctx, SC_LEN)?;
        self.hist.reserve(&ctx, max_iter + 1)?;
        if let DevicePreconditioner::Multigrid(mg) = pre {
            self.t0.zero(&ctx, n)?;
            // `level1_galerkin` uploaded the cell maps of this hierarchy already.
            if self.cells_ready.take() != Some((mg.parent0.len(), mg.child_start0.len())) {
                self.cell_maps_formed += upload_cell_maps(
                    &ctx,
                    [&mut self.parent0, &mut self.cs0, &mut self.ch0],
                    mg.parent0,
                    mg.child_start0,
                    mg.child0,
                    self.form_hierarchy_on_device,
                )? as usize;
            }
            while self.levels.len() < mg.levels.len() {
                self.levels.push(LevelBuffers::new());
            }
            // Level 1's matrix is the product `level1_galerkin` formed on the device this
            // step where its row starts are those of the product it gave the host (the
            // multigrid takes that product as level 1 unchanged).
            let a1_slots = self.a1_ready.take().filter(|rs| {
                self.form_hierarchy_on_device
                    && self.spmv_layout != SpmvLayout::SlicedEll
                    && mg.levels.first().is_some_and(|lv| lv.a.row_start == *rs)
            });
            for (k, (lv, buf)) in mg.levels.iter().zip(self.levels.iter_mut()).enumerate() {
                buf.rows = lv.a.rows;
                let formed =
                    k == 0 && a1_slots.is_some() && form_level1(&ctx, &mut buf.a, lv.a, &self.a1)?;
                buf.a.layout = self.spmv_layout;
                if formed {
                    self.level1_formed_on_device += 1;
                } else {
                    buf.a.upload(&ctx, lv.a)?;
                }
                buf.d.upload_f64(&ctx, lv.inv_diag)?;
                self.cell_maps_formed += upload_cell_maps(
                    &ctx,
                    [&mut buf.parent, &mut buf.cs, &mut buf.ch],
                    lv.parent,
                    lv.child_start,
                    lv.child,
                    self.form_hierarchy_on_device,
                )? as usize;
                for v in [&mut buf.b, &mut buf.x, &mut buf.tmp] {
                    v.reserve(&ctx, lv.a.rows)?;
                }
            }
            if let Some(last) = mg.levels.last() {
                if last.a.rows <= mg.direct_solve_max.max(1) {
                    let constant = if self.closed_domain {
                        let d = last.a.diagonal();
                        d.iter().sum::<f64>() / (d.len() * d.len()).max(1) as f64
                    } else {
                        0.0
                    };
                    if let Some(inv) = dense_inverse_plus_constant(last.a, constant) {
                        self.coarse_inverse.upload_f64(&ctx, &inv)?;
                    } else {
                        self.coarse_inverse.len_words = 0;
                    }
                } else {
                    self.coarse_inverse.len_words = 0;
                }
            }
        }
        Ok(())
    }

    /// The launches of one solve: the start (z = M r, r.z, p = z) and one iteration, with
    /// their uniform buffers; the iteration list is replayed every CG step.
    fn record(&self, n: usize, pre: &DevicePreconditioner<'_>, jacobi: bool) -> Recorded {
        let ctx = &*self.ctx;
        let mut start = Vec::new();
        let mut iteration = Vec::new();
        let mut uniforms = Vec::new();
        let mut push = |list: &mut Vec<Launch>, (l, u): (Launch, wgpu::Buffer)| {
            list.push(l);
            uniforms.push(u);
        };
        fn v(a: &DeviceArray) -> View<'_> {
            a.view()
        }
        // z = M r
        let precondition = |list: &mut Vec<Launch>, push: &mut Push| match (pre, jacobi) {
            (DevicePreconditioner::Identity, false) => push(
                list,
                Launch::over(
                    ctx,
                    "axpy",
                    Params::n(n).with_a(1),
                    &[v(&self.r), v(&self.z)],
                    n,
                ),
            ),
            (DevicePreconditioner::Multigrid(mg), false) if !mg.levels.is_empty() => {
                self.record_multigrid(mg, n, list, push)
            }
            _ => push(
                list,
                Launch::over(
                    ctx,
                    "scale",
                    Params::n(n).with_f0(1.0),
                    &[v(&self.d0), v(&self.r), v(&self.z)],
                    n,
                ),
            ),
        };
        let dot = |list: &mut Vec<Launch>,
                   push: &mut Push,
                   a: &DeviceArray,
                   b: &DeviceArray,
                   slot: u32| {
            push(
                list,
                Launch::groups(
                    ctx,
                    "dot_partial",
                    Params::n(n).with_a(256 * 256),
                    &[a.view(), b.view(), self.parts.view()],
                    256,
                ),
            );
            push(
                list,
                Launch::groups(
                    ctx,
                    "dot_final",
                    Params::n(256).with_b(slot),
                    &[self.parts.view(), self.sc.view()],
                    1,
                ),
            );
        };
        // A closed domain iterates on the range of A: z loses its mean (see `closed_domain`).
        let project = |list: &mut Vec<Launch>, push: &mut Push| {
            if self.closed_domain {
                dot(list, push, &self.z, &self.ones, SC_SUM);
                push(
                    list,
                    Launch::over(
                        ctx,
                        "remove_mean",
                        Params::n(n).with_b(SC_SUM).with_f0(1.0 / n as f32),
                        &[v(&self.sc), v(&self.z)],
                        n,
                    ),
                );
            }
        };
        // Start: z = M r, rz = r.z, p = z.
        precondition(&mut start, &mut push);
        project(&mut start, &mut push);
        dot(&mut start, &mut push, &self.r, &self.z, SC_RZ);
        push(
            &mut start,
            Launch::over(
                ctx,
                "cg_direction",
                Params::n(n).with_a(1),
                &[v(&self.sc), v(&self.z), v(&self.p)],
                n,
            ),
        );
        push(
            &mut start,
            Launch::groups(
                ctx,
                "cg_scalars",
                Params::n(1).with_a(1),
                &[v(&self.sc), v(&self.hist)],
                1,
            ),
        );
        // One iteration.
        for l in self.particle_spmv(v(&self.p), v(&self.q)) {
            push(&mut iteration, l);
        }
        dot(&mut iteration, &mut push, &self.p, &self.q, SC_PQ);
        push(
            &mut iteration,
            Launch::over(
                ctx,
                "cg_update",
                Params::n(n),
                &[v(&self.sc), v(&self.p), v(&self.q), v(&self.x), v(&self.r)],
                n,
            ),
        );
        dot(&mut iteration, &mut push, &self.r, &self.r, SC_RR);
        precondition(&mut iteration, &mut push);
        project(&mut iteration, &mut push);
        dot(&mut iteration, &mut push, &self.r, &self.z, SC_RZ_NEW);
        push(
            &mut iteration,
            Launch::over(
                ctx,
                "cg_direction",
                Params::n(n),
                &[v(&self.sc), v(&self.z), v(&self.p)],
                n,
            ),
        );
        push(
            &mut iteration,
            Launch::groups(
                ctx,
                "cg_scalars",
                Params::n(1),
                &[v(&self.sc), v(&self.hist)],
                1,
            ),
        );
        Recorded {
            start,
            iteration,
            _uniforms: uniforms,
        }
    }

    fn record_multigrid(
        &self,
        mg: &DeviceMultigrid<'_>,
        n: usize,
        list: &mut Vec<Launch>,
        push: &mut Push,
    ) {
        let ctx = &*self.ctx;
        let omega = mg.omega as f32;
        let l0 = &self.levels[0];
        let spmv0 = |list: &mut Vec<Launch>, push: &mut Push| {
            for l in self.particle_spmv(self.z.view(), self.t0.view()) {
                push(list, l);
            }
        };
        let update0 = |list: &mut Vec<Launch>, push: &mut Push| {
            push(
                list,
                Launch::over(
                    ctx,
                    "jacobi_update",
                    Params::n(n).with_f0(omega),
                    &[self.d0.view(), self.r.view(), self.t0.view(), self.z.view()],
                    n,
                ),
            );
        };
        let cells = mg.levels[0].a.rows;
        if mg.multiplicative {
            push(
                list,
                Launch::over(
                    ctx,
                    "scale",
                    Params::n(n).with_f0(omega),
                    &[self.d0.view(), self.r.view(), self.z.view()],
                    n,
                ),
            );
            for _ in 1..mg.pre_smooth {
                spmv0(list, push);
                update0(list, push);
            }
            spmv0(list, push);
            push(
                list,
                Launch::over(
                    ctx,
                    "restrict",
                    Params::n(cells).with_a(1),
                    &[
                        self.cs0.view(),
                        self.ch0.view(),
                        self.r.view(),
                        self.t0.view(),
                        l0.b.view(),
                    ],
                    cells,
                ),
            );
        } else {
            push(
                list,
                Launch::over(
                    ctx,
                    "scale",
                    Params::n(n).with_f0(1.0),
                    &[self.d0.view(), self.r.view(), self.z.view()],
                    n,
                ),
            );
            push(
                list,
                Launch::over(
                    ctx,
                    "restrict",
                    Params::n(cells),
                    &[
                        self.cs0.view(),
                        self.ch0.view(),
                        self.r.view(),
                        self.r.view(),
                        l0.b.view(),
                    ],
                    cells,
                ),
            );
        }
        self.record_cycle(mg, 0, list, push);
        push(
            list,
            Launch::over(
                ctx,
                "prolong_add",
                Params::n(n),
                &[self.parent0.view(), l0.x.view(), self.z.view()],
                n,
            ),
        );
        if mg.multiplicative {
            for _ in 0..mg.post_smooth {
                spmv0(list, push);
                update0(list, push);
            }
        }
    }

    /// The cycle on level k (mgcg.rs `cycle`).
    fn record_cycle(
        &self,
        mg: &DeviceMultigrid<'_>,
        k: usize,
        list: &mut Vec<Launch>,
        push: &mut Push,
    ) {
        let ctx = &*self.ctx;
        let omega = mg.omega as f32;
        let lv = &self.levels[k];
        let m = lv.rows;
        let spmv = |list: &mut Vec<Launch>, push: &mut Push| {
            for l in lv.a.spmv(ctx, lv.x.view(), lv.tmp.view()) {
                push(list, l);
            }
        };
        let sweep = |list: &mut Vec<Launch>, push: &mut Push| {
            spmv(list, push);
            push(
                list,
                Launch::over(
                    ctx,
                    "jacobi_update",
                    Params::n(m).with_f0(omega),
                    &[lv.d.view(), lv.b.view(), lv.tmp.view(), lv.x.view()],
                    m,
                ),
            );
        };
        let from_zero = |list: &mut Vec<Launch>, push: &mut Push, sweeps: usize| {
            // x = omega D^-1 b is the first sweep from x = 0 (no sweeps: x = 0).
            let w = if sweeps == 0 { 0.0 } else { omega };
            push(
                list,
                Launch::over(
                    ctx,
                    "scale",
                    Params::n(m).with_f0(w),
                    &[lv.d.view(), lv.b.view(), lv.x.view()],
                    m,
                ),
            );
            for _ in 1..sweeps {
                sweep(list, push);
            }
        };
        if k + 1 == mg.levels.len() {
            if self.coarse_inverse.len_words == m * m && m > 0 {
                push(
                    list,
                    Launch::over(
                        ctx,
                        "dense_matvec",
                        Params::n(m),
                        &[self.coarse_inverse.view(), lv.b.view(), lv.x.view()],
                        m,
                    ),
                );
            } else {
                from_zero(list, push, COARSE_SWEEPS);
            }
            return;
        }
        let next = &self.levels[k + 1];
        let mc = next.rows;
        from_zero(list, push, mg.pre_smooth);
        for _ in 0..mg.cycle_index.max(1) {
            spmv(list, push);
            push(
                list,
                Launch::over(
                    ctx,
                    "restrict",
                    Params::n(mc).with_a(1),
                    &[
                        lv.cs.view(),
                        lv.ch.view(),
                        lv.b.view(),
                        lv.tmp.view(),
                        next.b.view(),
                    ],
                    mc,
                ),
            );
            self.record_cycle(mg, k + 1, list, push);
            push(
                list,
                Launch::over(
                    ctx,
                    "prolong_add",
                    Params::n(m),
                    &[lv.parent.view(), next.x.view(), lv.x.view()],
                    m,
                ),
            );
        }
        for _ in 0..mg.post_smooth {
            sweep(list, push);
        }
    }

    /// One f32 CG solve of A e = r_hat from e = 0, in batches of `sync_every` iterations.
    /// One f32 CG pass on A e = r_hat from e = 0: `r_hat` uploaded, or already in `r` on the
    /// device (None: the device refinement wrote it).
    #[allow(clippy::too_many_arguments)]
    fn run_pass(
        &mut self,
        rec: &Recorded,
        r_hat: Option<&[f32]>,
        n: usize,
        inner_tol: f64,
        budget: usize,
        scale: f64,
        info: &mut DeviceSolveInfo,
    ) -> Result<PassOutcome, DeviceSolveError> {
        let ctx = self.ctx.clone();
        if let Some(r_hat) = r_hat {
            ctx.write(self.r.buffer(), r_hat);
        }
        ctx.write(self.sc.buffer(), &[0f32; SC_LEN]);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        // Each pass starts its correction from zero, cleared on the device (not uploaded).
        enc.clear_buffer(self.x.buffer(), 0, Some((n.max(1) * 4) as u64));
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            encode(&ctx, &mut pass, &rec.start);
        }
        ctx.submit(enc);
        let mut done = 0usize;
        let batch = self.sync_every.max(1);
        while done < budget {
            let k = batch.min(budget - done);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                for _ in 0..k {
                    encode(&ctx, &mut pass, &rec.iteration);
                }
            }
            ctx.submit(enc);
            let sc: Vec<f32> = ctx.read_words(self.sc.buffer(), SC_LEN)?;
            let hist: Vec<f32> = ctx.read_words(self.hist.buffer(), done + k)?;
            let first_breakdown = sc[shaders::SC_BREAKDOWN as usize] != 0.0;
            for (j, rr) in hist[done..done + k].iter().enumerate() {
                let rel = (*rr as f64).max(0.0).sqrt();
                if !rel.is_finite() {
                    return Err(DeviceSolveError::NonFinite { what: "residual" });
                }
                info.residual_history.push(rel * scale);
                let _ = j;
            }
            done += k;
            info.iterations += k;
            if first_breakdown {
                return Ok(PassOutcome::Breakdown {
                    pq_failed: !(sc[SC_PQ as usize] > 0.0),
                    iteration: info.iterations,
                });
            }
            let last = (hist[done - 1] as f64).max(0.0).sqrt();
            if last <= inner_tol {
                break;
            }
        }
        let _ = SC_RR;
        Ok(PassOutcome::Done)
    }
}

struct Recorded {
    start: Vec<Launch>,
    iteration: Vec<Launch>,
    _uniforms: Vec<wgpu::Buffer>,
}

/// The device refinement's launches ([`DevicePcg::record_refinement`]).
struct RecordedRefinement {
    residual: Vec<Launch>,
    scale: Vec<Launch>,
    correct: Vec<Launch>,
    _uniforms: Vec<wgpu::Buffer>,
}

/// Record recorded launches into one compute pass and submit them, without waiting.
fn submit_recorded(ctx: &GpuContext, launches: &[Launch]) {
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        encode(ctx, &mut pass, launches);
    }
    ctx.submit(enc);
}

enum PassOutcome {
    Done,
    Breakdown { pq_failed: bool, iteration: usize },
}

/// Dense inverse of a small SPD matrix (Gauss-Jordan in f64, row-major), None if singular.
pub fn dense_inverse(a: &CsrMatrix) -> Option<Vec<f64>> {
    dense_inverse_plus_constant(a, 0.0)
}

/// The inverse of A + c 1 1^T (c added to every entry), by Gauss-Jordan elimination.
pub fn dense_inverse_plus_constant(a: &CsrMatrix, c: f64) -> Option<Vec<f64>> {
    let n = a.rows;
    let mut m = vec![c; n * n];
    for r in 0..n {
        for k in a.row_start[r]..a.row_start[r + 1] {
            m[r * n + a.col[k] as usize] += a.val[k];
        }
    }
    let mut inv = vec![0.0; n * n];
    for i in 0..n {
        inv[i * n + i] = 1.0;
    }
    for c in 0..n {
        let piv = (c..n).max_by(|&i, &j| m[i * n + c].abs().total_cmp(&m[j * n + c].abs()))?;
        if !(m[piv * n + c].abs() > 0.0) {
            return None;
        }
        for k in 0..n {
            m.swap(c * n + k, piv * n + k);
            inv.swap(c * n + k, piv * n + k);
        }
        let d = m[c * n + c];
        for k in 0..n {
            m[c * n + k] /= d;
            inv[c * n + k] /= d;
        }
        for i in 0..n {
            if i != c {
                let f = m[i * n + c];
                if f != 0.0 {
                    for k in 0..n {
                        m[i * n + k] -= f * m[c * n + k];
                        inv[i * n + k] -= f * inv[c * n + k];
                    }
                }
            }
        }
    }
    Some(inv)
}

/// Record `launches` into one compute pass and submit it (not waiting).
fn submit_launches(ctx: &GpuContext, launches: Vec<(Launch, wgpu::Buffer)>) {
    let (recorded, _uniforms): (Vec<Launch>, Vec<wgpu::Buffer>) = launches.into_iter().unzip();
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        encode(ctx, &mut pass, &recorded);
    }
    ctx.submit(enc);
}
