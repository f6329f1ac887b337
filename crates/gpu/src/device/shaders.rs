//! WGSL compute kernels of the device backend, one module per kernel (each entry point gets
//! its own bind-group layout from its bindings). All arithmetic is f32 (the portable WGSL
//! type: Metal has no f64); where f32 is not enough the host takes over (see `pcg.rs`),
//! or, on an adapter with `SHADER_F64`, the five f64 kernels of the refinement do
//! ([`KernelSource::needs_f64`]: compiled only there).
//!
//! Every kernel is launched over a 2D grid of 256-thread workgroups, because one dispatch
//! axis holds at most 65,535 workgroups (16.7 M threads) and a 30 M-particle system needs
//! more: `index()` folds the two axes back into one thread index.

/// Threads per workgroup of every kernel.
pub const WORKGROUP: u32 = 256;
/// Workgroups along the first dispatch axis (the WebGPU limit is 65,535).
pub const MAX_GROUPS_X: u32 = 32768;

/// Common header: the launch parameters and the folded thread index.
const HEADER: &str = r#"
struct Params { n: u32, a: u32, b: u32, c: u32, f0: f32, f1: f32, f2: f32, f3: f32 };
@group(0) @binding(0) var<uniform> prm: Params;
fn index(g: vec3<u32>, nw: vec3<u32>) -> u32 { return g.x + g.y * nw.x * 256u; }
"#;

/// Scalar slots of the CG state buffer `sc` (f32).
pub const SC_RZ: u32 = 0;
pub const SC_PQ: u32 = 1;
pub const SC_RR: u32 = 2;
pub const SC_RZ_NEW: u32 = 3;
/// Slot counting the iterations recorded in the history buffer (stored as f32 bits of u32).
pub const SC_COUNT: u32 = 4;
/// Set to 1 when p.Ap <= 0 or r.z <= 0 was met (a breakdown the host must handle).
pub const SC_BREAKDOWN: u32 = 5;
/// The sum of a vector's entries, for removing its mean (closed domains).
pub const SC_SUM: u32 = 6;
pub const SC_LEN: usize = 8;

pub struct KernelSource {
    pub name: &'static str,
    pub body: &'static str,
}

impl KernelSource {
    /// Storage buffers the kernel binds (an adapter may bind as few as 8 per kernel).
    pub fn storage_buffers(&self) -> u32 {
        self.body.matches("var<storage").count() as u32
    }

    /// Whether the kernel uses f64 (WGSL's `f64` needs the adapter's `SHADER_F64`).
    pub fn needs_f64(&self) -> bool {
        self.body.contains("f64")
    }
}

/// y = A x for a CSR matrix, one thread per row. A matrix larger than one storage binding is
/// split into row blocks: `prm.c` is the block's first row, its `row_start` counts from the
/// block's first nonzero, and `col`/`vals` hold only the block.
pub const SPMV: KernelSource = KernelSource {
    name: "spmv",
    body: r#"
@group(0) @binding(1) var<storage, read> row_start: array<u32>;
@group(0) @binding(2) var<storage, read> col: array<u32>;
@group(0) @binding(3) var<storage, read> vals: array<f32>;
@group(0) @binding(4) var<storage, read> x: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let r = index(g, nw);
    if (r >= prm.n) { return; }
    var s = 0.0;
    for (var k = row_start[r]; k < row_start[r + 1u]; k = k + 1u) {
        s = s + vals[k] * x[col[k]];
    }
    y[r + prm.c] = s;
}
"#,
};

/// Rows per slice of the sliced-ELL layout (a warp on NVIDIA; half a wavefront on AMD).
pub const SELL_SLICE: usize = 32;
/// Threads per row of the vector-CSR product.
pub const VECTOR_CSR_LANES: usize = 8;

/// y = A x for a sliced-ELL matrix (SELL-32; Kreutzer et al. 2014): rows in slices of 32,
/// each slice padded to its longest row and stored column-major, so entry j of the slice's
/// row `lane` sits at `slice_start[s] + 32 j + lane` and the 32 threads of a slice read
/// consecutive words. Padding holds column 0 and value 0. Row blocks as for `spmv`.
pub const SPMV_SELL: KernelSource = KernelSource {
    name: "spmv_sell",
    body: r#"
@group(0) @binding(1) var<storage, read> slice_start: array<u32>;
@group(0) @binding(2) var<storage, read> col: array<u32>;
@group(0) @binding(3) var<storage, read> vals: array<f32>;
@group(0) @binding(4) var<storage, read> x: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let r = index(g, nw);
    if (r >= prm.n) { return; }
    let s = r / 32u;
    var acc = 0.0;
    for (var k = slice_start[s] + r % 32u; k < slice_start[s + 1u]; k = k + 32u) {
        acc = acc + vals[k] * x[col[k]];
    }
    y[r + prm.c] = acc;
}
"#,
};

/// y = A x for a CSR matrix with 8 threads per row (vector CSR; Bell & Garland 2009): the
/// threads of a row read consecutive entries, then sum their 8 partials as a tree in
/// workgroup memory. A workgroup of 256 threads takes 32 rows. Row blocks as for `spmv`.
pub const SPMV_VECTOR: KernelSource = KernelSource {
    name: "spmv_vector",
    body: r#"
@group(0) @binding(1) var<storage, read> row_start: array<u32>;
@group(0) @binding(2) var<storage, read> col: array<u32>;
@group(0) @binding(3) var<storage, read> vals: array<f32>;
@group(0) @binding(4) var<storage, read> x: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
var<workgroup> part: array<f32, 256>;
@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>,
        @builtin(local_invocation_index) l: u32) {
    let r = (wg.x + wg.y * nw.x) * 32u + l / 8u;
    let lane = l % 8u;
    var acc = 0.0;
    if (r < prm.n) {
        for (var k = row_start[r] + lane; k < row_start[r + 1u]; k = k + 8u) {
            acc = acc + vals[k] * x[col[k]];
        }
    }
    part[l] = acc;
    workgroupBarrier();
    if (lane < 4u) { part[l] = part[l] + part[l + 4u]; }
    workgroupBarrier();
    if (lane < 2u) { part[l] = part[l] + part[l + 2u]; }
    workgroupBarrier();
    if (lane == 0u && r < prm.n) { y[r + prm.c] = part[l] + part[l + 1u]; }
}
"#,
};

/// The end of a partial-sum kernel: the workgroup's 256 sums `s` added as a tree in `acc`,
/// and workgroup w's total written to `parts[w]` (f32 or f64 alike).
macro_rules! tree_sum_into_parts {
    () => {
        r#"    acc[l] = s;
    workgroupBarrier();
    for (var h = 128u; h > 0u; h = h >> 1u) {
        if (l < h) { acc[l] = acc[l] + acc[l + h]; }
        workgroupBarrier();
    }
    if (l == 0u) { parts[w.x] = acc[0]; }
}
"#
    };
}

/// First stage of a dot product: each workgroup sums a grid-stride share of a . b and writes
/// one partial sum (a tree reduction in workgroup memory). `prm.a` = number of threads.
pub const DOT_PARTIAL: KernelSource = KernelSource {
    name: "dot_partial",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> parts: array<f32>;
var<workgroup> acc: array<f32, 256>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(local_invocation_index) l: u32,
        @builtin(workgroup_id) w: vec3<u32>) {
    var s = 0.0;
    for (var i = g.x; i < prm.n; i = i + prm.a) { s = s + a[i] * b[i]; }
"#,
        tree_sum_into_parts!()
    ),
};

/// Second stage: one workgroup sums `prm.n` partials into `sc[prm.b]`.
pub const DOT_FINAL: KernelSource = KernelSource {
    name: "dot_final",
    body: r#"
@group(0) @binding(1) var<storage, read> parts: array<f32>;
@group(0) @binding(2) var<storage, read_write> sc: array<f32>;
var<workgroup> acc: array<f32, 256>;
@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) l: u32) {
    var s = 0.0;
    for (var i = l; i < prm.n; i = i + 256u) { s = s + parts[i]; }
    acc[l] = s;
    workgroupBarrier();
    for (var h = 128u; h > 0u; h = h >> 1u) {
        if (l < h) { acc[l] = acc[l] + acc[l + h]; }
        workgroupBarrier();
    }
    if (l == 0u) { sc[prm.b] = acc[0]; }
}
"#,
};

/// CG step: alpha = rz / pq; x += alpha p; r -= alpha q. A non-positive p.Ap (breakdown)
/// gives alpha = 0, and the scalar kernel flags it.
pub const CG_UPDATE: KernelSource = KernelSource {
    name: "cg_update",
    body: r#"
@group(0) @binding(1) var<storage, read> sc: array<f32>;
@group(0) @binding(2) var<storage, read> p: array<f32>;
@group(0) @binding(3) var<storage, read> q: array<f32>;
@group(0) @binding(4) var<storage, read_write> x: array<f32>;
@group(0) @binding(5) var<storage, read_write> r: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    var alpha = 0.0;
    if (sc[1] > 0.0) { alpha = sc[0] / sc[1]; }
    x[i] = x[i] + alpha * p[i];
    r[i] = r[i] - alpha * q[i];
}
"#,
};

/// CG direction: p = z + beta p with beta = rz_new / rz (prm.a = 1: p = z, the first step).
pub const CG_DIRECTION: KernelSource = KernelSource {
    name: "cg_direction",
    body: r#"
@group(0) @binding(1) var<storage, read> sc: array<f32>;
@group(0) @binding(2) var<storage, read> z: array<f32>;
@group(0) @binding(3) var<storage, read_write> p: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    if (prm.a == 1u) { p[i] = z[i]; return; }
    var beta = 0.0;
    if (sc[0] > 0.0) { beta = sc[3] / sc[0]; }
    p[i] = z[i] + beta * p[i];
}
"#,
};

/// One thread: record r.r of this iteration in the history, move rz_new to rz, flag a
/// breakdown (p.Ap <= 0 or r.z <= 0). prm.a = 1 at the start (rz only, no record).
pub const CG_SCALARS: KernelSource = KernelSource {
    name: "cg_scalars",
    body: r#"
@group(0) @binding(1) var<storage, read_write> sc: array<f32>;
@group(0) @binding(2) var<storage, read_write> hist: array<f32>;
@compute @workgroup_size(1)
fn main() {
    if (prm.a == 1u) {
        if (!(sc[0] > 0.0)) { sc[5] = 1.0; }
        return;
    }
    let k = bitcast<u32>(sc[4]);
    if (k < arrayLength(&hist)) { hist[k] = sc[2]; }
    sc[4] = bitcast<f32>(k + 1u);
    if (!(sc[1] > 0.0) || !(sc[3] > 0.0)) { sc[5] = 1.0; }
    sc[0] = sc[3];
}
"#,
};

/// x -= sc[prm.b] * prm.f0 (prm.f0 = 1 / n): the mean removed, with the sum from `dot_final`.
pub const REMOVE_MEAN: KernelSource = KernelSource {
    name: "remove_mean",
    body: r#"
@group(0) @binding(1) var<storage, read> sc: array<f32>;
@group(0) @binding(2) var<storage, read_write> x: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    x[i] = x[i] - sc[prm.b] * prm.f0;
}
"#,
};

/// y = d . x (elementwise), scaled by prm.f0.
pub const SCALE: KernelSource = KernelSource {
    name: "scale",
    body: r#"
@group(0) @binding(1) var<storage, read> d: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    y[i] = prm.f0 * d[i] * x[i];
}
"#,
};

/// Damped Jacobi update: x += omega d (b - t), omega = prm.f0.
pub const JACOBI_UPDATE: KernelSource = KernelSource {
    name: "jacobi_update",
    body: r#"
@group(0) @binding(1) var<storage, read> d: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> t: array<f32>;
@group(0) @binding(4) var<storage, read_write> x: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    x[i] = x[i] + prm.f0 * d[i] * (b[i] - t[i]);
}
"#,
};

/// Restriction R (sum over a cell's children): `out[i] = sum (b[c] - t[c])`; prm.a = 0 leaves
/// t out (out = R b).
pub const RESTRICT: KernelSource = KernelSource {
    name: "restrict",
    body: r#"
@group(0) @binding(1) var<storage, read> child_start: array<u32>;
@group(0) @binding(2) var<storage, read> child: array<u32>;
@group(0) @binding(3) var<storage, read> b: array<f32>;
@group(0) @binding(4) var<storage, read> t: array<f32>;
@group(0) @binding(5) var<storage, read_write> dst: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    var s = 0.0;
    for (var k = child_start[i]; k < child_start[i + 1u]; k = k + 1u) {
        let c = child[k];
        if (prm.a == 1u) { s = s + b[c] - t[c]; } else { s = s + b[c]; }
    }
    dst[i] = s;
}
"#,
};

/// Prolongation P = R^T, added: `x[i] += xc[parent[i]]` (no parent: no correction).
pub const PROLONG_ADD: KernelSource = KernelSource {
    name: "prolong_add",
    body: r#"
@group(0) @binding(1) var<storage, read> parent: array<u32>;
@group(0) @binding(2) var<storage, read> xc: array<f32>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    let p = parent[i];
    if (p < arrayLength(&xc)) { x[i] = x[i] + xc[p]; }
}
"#,
};

/// The multigrid's particle-level inverse diagonal from the device's CSR matrix: d_r =
/// 1 / A_rr, 0 where A_rr <= 0 or the row has no diagonal entry (the CPU multigrid's rule).
/// Row blocks as for `spmv` (`prm.c` the block's first row).
pub const INVERSE_DIAGONAL: KernelSource = KernelSource {
    name: "inverse_diagonal",
    body: r#"
@group(0) @binding(1) var<storage, read> row_start: array<u32>;
@group(0) @binding(2) var<storage, read> col: array<u32>;
@group(0) @binding(3) var<storage, read> vals: array<f32>;
@group(0) @binding(4) var<storage, read_write> d: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let r = index(g, nw);
    if (r >= prm.n) { return; }
    var a = 0.0;
    for (var k = row_start[r]; k < row_start[r + 1u]; k = k + 1u) {
        if (col[k] == r + prm.c) { a = vals[k]; break; }
    }
    d[r + prm.c] = select(0.0, 1.0 / a, a > 0.0);
}
"#,
};

/// Slots of a coarse row of the level-1 Galerkin product: a cell whose size is at least the
/// support radius (the neighbour-search cells) couples to its 3^3 neighbours at most.
pub const GALERKIN_WIDTH: usize = 27;
/// Column word of an unused slot of a coarse row.
pub const GALERKIN_EMPTY: u32 = 0xffff_ffff;
/// Written to a coarse row's first column word when two of its columns' cells fell in one
/// slot (cells that are not neighbours): the host then takes the product itself.
pub const GALERKIN_OVERFLOW: u32 = 0xffff_fffe;

/// Level-1 Galerkin product A1 = R A0 R^T for piecewise-constant aggregation (R sums a
/// cell's particles): one thread per cell I sums A0's entries of its particles' rows into
/// the slots of their columns' cells, A1[I, parent(j)] += A0[i, j], in the order of the
/// children and of each row's entries (the host's order, `mgcg.rs` `galerkin`), so only the
/// f32 rounding differs from the host's f64 product. A column's cell J has its slot from
/// where it lies, J - I in {-1, 0, 1}^3 (a difference beyond 1 is the periodic image), so
/// no slot is searched for; a run of columns in one cell is summed in a register. 64
/// threads per workgroup, their slots in workgroup memory (a thread's own array, indexed by
/// a variable, is spilled or turned into selects by some compilers). Out: 27 slots per row,
/// (column, f32 bits), unused columns `GALERKIN_EMPTY`. A matrix in row blocks is taken one
/// block per launch: `prm.a` the block's first row, `prm.b` its rows, and `prm.c` = 1 on the
/// first block (the slots start empty; later blocks add to them).
pub const GALERKIN_LEVEL1: KernelSource = KernelSource {
    name: "galerkin_level1",
    body: r#"
@group(0) @binding(1) var<storage, read> row_start: array<u32>;
@group(0) @binding(2) var<storage, read> col: array<u32>;
@group(0) @binding(3) var<storage, read> vals: array<f32>;
@group(0) @binding(4) var<storage, read> parent: array<u32>;
@group(0) @binding(5) var<storage, read> child_start: array<u32>;
@group(0) @binding(6) var<storage, read> child: array<u32>;
@group(0) @binding(7) var<storage, read> cell: array<i32>;
@group(0) @binding(8) var<storage, read_write> out: array<vec2<u32>>;
const W: u32 = 27u;
const EMPTY: u32 = 0xffffffffu;
const OVERFLOW: u32 = 0xfffffffeu;
// 64 threads x 27 slots x 8 bytes = 13.8 KB, inside WebGPU's 16 KB minimum.
var<workgroup> cols: array<u32, 1728>;
var<workgroup> sums: array<f32, 1728>;
@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>,
        @builtin(local_invocation_index) l: u32) {
    let i = g.x + g.y * nw.x * 64u;
    if (i >= prm.n) { return; }
    let c0 = child_start[i];
    let c1 = child_start[i + 1u];
    let r0 = prm.a;
    let r1 = prm.a + prm.b;
    // Children ascend: a cell with none in this block has nothing to add.
    if (c0 == c1 || child[c1 - 1u] < r0 || child[c0] >= r1) {
        if (prm.c == 1u) {
            for (var s = 0u; s < W; s = s + 1u) { out[i * W + s] = vec2<u32>(EMPTY, 0u); }
        }
        return;
    }
    let base = l * W;
    if (prm.c == 1u) {
        for (var s = 0u; s < W; s = s + 1u) { cols[base + s] = EMPTY; sums[base + s] = 0.0; }
    } else {
        if (out[i * W].x == OVERFLOW) { return; }
        for (var s = 0u; s < W; s = s + 1u) {
            let e = out[i * W + s];
            cols[base + s] = e.x;
            sums[base + s] = bitcast<f32>(e.y);
        }
    }
    let me = vec3<i32>(cell[3u * i], cell[3u * i + 1u], cell[3u * i + 2u]);
    var last = EMPTY;
    var at = 0u;
    var run = 0.0;
    for (var c = c0; c < c1; c = c + 1u) {
        let r = child[c];
        if (r < r0) { continue; }
        if (r >= r1) { break; }
        for (var k = row_start[r - r0]; k < row_start[r - r0 + 1u]; k = k + 1u) {
            let p = parent[col[k]];
            if (p == EMPTY) { continue; }
            if (p != last) {
                if (last != EMPTY) { sums[base + at] = run; }
                let d = vec3<i32>(cell[3u * p], cell[3u * p + 1u], cell[3u * p + 2u]) - me;
                let w = select(select(d, vec3<i32>(-1), d > vec3<i32>(1)), vec3<i32>(1), d < vec3<i32>(-1));
                let s = u32((w.x + 1) * 9 + (w.y + 1) * 3 + (w.z + 1));
                if (cols[base + s] != p) {
                    if (cols[base + s] != EMPTY) {
                        out[i * W] = vec2<u32>(OVERFLOW, 0u);
                        return;
                    }
                    cols[base + s] = p;
                }
                last = p;
                at = s;
                run = sums[base + s];
            }
            run = run + vals[k];
        }
    }
    if (last != EMPTY) { sums[base + at] = run; }
    for (var s = 0u; s < W; s = s + 1u) {
        out[i * W + s] = vec2<u32>(cols[base + s], bitcast<u32>(sums[base + s]));
    }
}
"#,
};

/// The level-1 Galerkin product's slots ([`GALERKIN_LEVEL1`]' `out`, `GALERKIN_WIDTH`
/// (column, f32 bits) per cell) written into the CSR arrays of the level-1 matrix on the
/// device: each row's filled slots in column order, at its start in `row_start` (the rows'
/// lengths are the host's, from the same slots read back), so the matrix is the one the
/// host forms from them (`DevicePcg::level1_galerkin`) bit for bit, and it does not go
/// back up (8 B per nonzero). A row's columns are distinct, so the order is unique: an
/// insertion sort of at most 27. prm.n = the rows (one block).
pub const GALERKIN_ROWS: KernelSource = KernelSource {
    name: "galerkin_rows",
    body: r#"
@group(0) @binding(1) var<storage, read> slots: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read> row_start: array<u32>;
@group(0) @binding(3) var<storage, read_write> col: array<u32>;
@group(0) @binding(4) var<storage, read_write> vals: array<f32>;
const W: u32 = 27u;
const EMPTY: u32 = 0xffffffffu;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let r = index(g, nw);
    if (r >= prm.n) { return; }
    var e: array<vec2<u32>, 27>;
    var len = 0u;
    for (var s = 0u; s < W; s = s + 1u) {
        let v = slots[r * W + s];
        if (v.x == EMPTY) { continue; }
        var at = len;
        while (at > 0u && e[at - 1u].x > v.x) {
            e[at] = e[at - 1u];
            at = at - 1u;
        }
        e[at] = v;
        len = len + 1u;
    }
    let k0 = row_start[r];
    for (var k = 0u; k < len; k = k + 1u) {
        col[k0 + k] = e[k].x;
        vals[k0 + k] = bitcast<f32>(e[k].y);
    }
}
"#,
};

/// A multigrid level's cell maps where each cell's rows are one run in the rows' order and
/// the cells are numbered in that order (the particle unknowns of the cell-sorted
/// particles; a cell level's Morton-numbered cells): `child` is then the identity and
/// `parent` follows from the cells' starts `child_start`, which is all that goes up (4 B
/// per cell instead of 8 B per row more). One thread per cell, which writes its rows.
/// prm.n = the cells.
pub const CELL_MAPS: KernelSource = KernelSource {
    name: "cell_maps",
    body: r#"
@group(0) @binding(1) var<storage, read> child_start: array<u32>;
@group(0) @binding(2) var<storage, read_write> parent: array<u32>;
@group(0) @binding(3) var<storage, read_write> child: array<u32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let c = index(g, nw);
    if (c >= prm.n) { return; }
    for (var r = child_start[c]; r < child_start[c + 1u]; r = r + 1u) {
        parent[r] = c;
        child[r] = r;
    }
}
"#,
};

/// Coarsest level: x = A^-1 b with the dense inverse (at most a few hundred cells).
pub const DENSE_MATVEC: KernelSource = KernelSource {
    name: "dense_matvec",
    body: r#"
@group(0) @binding(1) var<storage, read> m: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    var s = 0.0;
    for (var k = 0u; k < prm.n; k = k + 1u) { s = s + m[i * prm.n + k] * b[k]; }
    x[i] = s;
}
"#,
};

/// y += alpha x (alpha = prm.f0), or y = x + beta y with prm.a = 1 (beta = prm.f0).
pub const AXPY: KernelSource = KernelSource {
    name: "axpy",
    body: r#"
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    if (prm.a == 1u) { y[i] = x[i] + prm.f0 * y[i]; } else { y[i] = y[i] + prm.f0 * x[i]; }
}
"#,
};

/// Neighbour count or fill (prm.a = 0: count, 1: fill at `start`). Each position is relative
/// to the lower corner of its own cell (`cell[i]`), and a pair's separation is rebuilt as
/// (cell i's corner - the corner of the neighbour cell's image) + (offset i - offset j): the
/// corners' difference is -1, 0 or 1 cell (a periodic grid spans exactly one period, so an
/// image cell's corner is its unwrapped coordinate times the cell size), so f32 keeps about
/// 1e-7 of a cell, where coordinates relative to the grid origin kept 1e-7 of the grid. Cell ranges are (first,
/// end) pairs of the cell-sorted particles. The fill runs over particle blocks whose lists
/// fit one binding: thread t handles particle t + prm.c and writes at `start[i] -
/// start[prm.c]` of the block's output. prm.b = dimension, prm.f0 = radius^2; `grid` holds
/// the 3 dims, 3 periodic flags and, as f32 bits, the 3 periods and the cell size; `wants`
/// one bit per particle (bit i % 32 of word i / 32): whether particle i's list is built.
pub const NEIGHBOURS: KernelSource = KernelSource {
    name: "neighbours",
    body: r#"
@group(0) @binding(1) var<storage, read> pos: array<f32>;
@group(0) @binding(2) var<storage, read> cell: array<u32>;
@group(0) @binding(3) var<storage, read> wants: array<u32>;
@group(0) @binding(4) var<storage, read> ranges: array<vec2<u32>>;
@group(0) @binding(5) var<storage, read> grid: array<u32>;
@group(0) @binding(6) var<storage, read> start: array<u32>;
@group(0) @binding(7) var<storage, read_write> dst: array<u32>;
fn comp(i: u32, k: u32) -> f32 { return pos[i * prm.b + k]; }
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n + prm.c) { return; }
    var count = 0u;
    var w = 0u;
    if (prm.a == 1u) { w = start[i] - start[prm.c]; }
    if (((wants[i >> 5u] >> (i & 31u)) & 1u) != 0u) {
        let dims = vec3<i32>(i32(grid[0]), i32(grid[1]), i32(grid[2]));
        let per = vec3<bool>(grid[3] != 0u, grid[4] != 0u, grid[5] != 0u);
        let len = vec3<f32>(bitcast<f32>(grid[6]), bitcast<f32>(grid[7]), bitcast<f32>(grid[8]));
        let cs = bitcast<f32>(grid[9]);
        let ci = i32(cell[i]);
        let c = vec3<i32>(ci % dims.x, (ci / dims.x) % dims.y, ci / (dims.x * dims.y));
        var lo = vec3<i32>(0, 0, 0);
        var hi = vec3<i32>(0, 0, 0);
        for (var k = 0u; k < prm.b; k = k + 1u) {
            if (per[k]) { lo[k] = c[k] - 1; hi[k] = c[k] + 1; }
            else { lo[k] = max(c[k] - 1, 0); hi[k] = min(c[k] + 1, dims[k] - 1); }
        }
        // The neighbour cells' particle ranges, sorted by their first particle (insertion
        // sort of at most 27): the particles are sorted by cell, so the list comes out in
        // ascending particle order, as the CPU backend's does.
        // Beside each range, the separation of cell i's corner from the corner of the
        // neighbour cell's image (u: the cell before wrapping).
        var rs: array<vec2<u32>, 27>;
        var rd: array<vec3<f32>, 27>;
        var nr = 0u;
        for (var z = lo.z; z <= hi.z; z = z + 1) {
            for (var y = lo.y; y <= hi.y; y = y + 1) {
                for (var x = lo.x; x <= hi.x; x = x + 1) {
                    let u = vec3<i32>(x, y, z);
                    let wc = (u + dims) % dims;
                    let lin = u32(wc.x + dims.x * (wc.y + dims.y * wc.z));
                    let rg = ranges[lin];
                    if (rg.x < rg.y) {
                        let base = vec3<f32>(c - u) * cs;
                        var at = nr;
                        while (at > 0u && rs[at - 1u].x > rg.x) {
                            rs[at] = rs[at - 1u];
                            rd[at] = rd[at - 1u];
                            at = at - 1u;
                        }
                        rs[at] = rg;
                        rd[at] = base;
                        nr = nr + 1u;
                    }
                }
            }
        }
        for (var r = 0u; r < nr; r = r + 1u) {
            let rg = rs[r];
            let base = rd[r];
            for (var j = rg.x; j < rg.y; j = j + 1u) {
                if (j == i) { continue; }
                var d2 = 0.0;
                for (var k = 0u; k < prm.b; k = k + 1u) {
                    var d = base[k] + (comp(i, k) - comp(j, k));
                    // A grid of fewer than 3 cells on a periodic axis meets a cell twice:
                    // the nearest image, as before.
                    if (per[k]) { d = d - len[k] * round(d / len[k]); }
                    d2 = d2 + d * d;
                }
                if (d2 < prm.f0) {
                    if (prm.a == 1u) { dst[w + count] = j; }
                    count = count + 1u;
                }
            }
        }
    }
    if (prm.a == 0u) { dst[i] = count; }
}
"#,
};

/// The neighbour search's cell-relative coordinates ([`NEIGHBOURS`]' `pos`) formed on the
/// device from the pair stages' records (`xhi`, `xlo`: the position relative to the grid
/// origin split into its f32 rounding and the remainder), where the search uploaded those
/// for the stages that follow instead of f32 coordinates of its own. `corner` holds each
/// axis's cell corners relative to the origin, c times the cell size, split the same way
/// (`grid[0]` of x, then `grid[1]` of y, then `grid[2]` of z). A particle lies in or next
/// to its cell, so its rounded coordinate and its corner's are within a factor 2 of each
/// other (or the corner is 0): their difference is exact in f32 (Sterbenz), and the
/// remainders' difference is a few ulps of the position's own, so the one rounding left is
/// that of the sum, as the host's f32 rounding of its f64 difference. The corners taken
/// in f32 alone would be off by up to 1e-7 of the grid. prm.b = dimension.
pub const CELL_OFFSETS: KernelSource = KernelSource {
    name: "cell_offsets",
    body: r#"
@group(0) @binding(1) var<storage, read> xhi: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> xlo: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> cell: array<u32>;
@group(0) @binding(4) var<storage, read> grid: array<u32>;
@group(0) @binding(5) var<storage, read> corner: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read_write> pos: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    let dims = vec3<u32>(max(grid[0], 1u), max(grid[1], 1u), max(grid[2], 1u));
    let ci = cell[i];
    let c = vec3<u32>(ci % dims.x, (ci / dims.x) % dims.y, ci / (dims.x * dims.y));
    let first = vec3<u32>(0u, dims.x, dims.x + dims.y);
    let hi = xhi[i];
    let lo = xlo[i];
    for (var k = 0u; k < prm.b; k = k + 1u) {
        let cc = corner[first[k] + c[k]];
        pos[i * prm.b + k] = (hi[k] - cc.x) + (lo[k] - cc.y);
    }
}
"#,
};

/// The neighbour search's cells of the particles and the cells' particle ranges
/// ([`NEIGHBOURS`]' `cell` and `ranges`) formed on the device from each occupied cell's run
/// of the cell-sorted particles, in the particles' order: `runs[k]` = (the cell, the end of
/// its run), the run starting where the one before ends (0 for the first). 8 B per occupied
/// cell go up where the cells (4 B per particle) and the ranges (8 B per cell of the grid,
/// most of them empty) did; `ranges` is cleared on the device before (an empty cell is
/// (0, 0), as the host's). One thread per run, which writes its particles' cells (a few to
/// a few tens). prm.n = the runs.
pub const CELL_RUNS: KernelSource = KernelSource {
    name: "cell_runs",
    body: r#"
@group(0) @binding(1) var<storage, read> runs: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read_write> ranges: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read_write> cell: array<u32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let k = index(g, nw);
    if (k >= prm.n) { return; }
    let run = runs[k];
    var first = 0u;
    if (k > 0u) { first = runs[k - 1u].y; }
    ranges[run.x] = vec2<u32>(first, run.y);
    for (var i = first; i < run.y; i = i + 1u) {
        cell[i] = run.x;
    }
}
"#,
};

/// Counting sort by cell, pass 1: count the particles of every cell (atomics).
pub const CELL_COUNT: KernelSource = KernelSource {
    name: "cell_count",
    body: r#"
@group(0) @binding(1) var<storage, read> key: array<u32>;
@group(0) @binding(2) var<storage, read_write> count: array<atomic<u32>>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    atomicAdd(&count[key[i]], 1u);
}
"#,
};

/// Counting sort, pass 3: scatter each particle to its cell's next free slot (`offset` holds
/// the exclusive prefix sum of the counts on entry). The order within a cell is the order
/// the atomics were won; the host sorts each cell's run by particle index afterwards to make
/// it deterministic (`backend.rs`).
pub const CELL_SCATTER: KernelSource = KernelSource {
    name: "cell_scatter",
    body: r#"
@group(0) @binding(1) var<storage, read> key: array<u32>;
@group(0) @binding(2) var<storage, read_write> next_slot: array<atomic<u32>>;
@group(0) @binding(3) var<storage, read_write> order: array<u32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    let slot = atomicAdd(&next_slot[key[i]], 1u);
    order[slot] = i;
}
"#,
};

/// Exclusive prefix sum of `prm.n` counts in one workgroup (each thread scans a contiguous
/// block, then the block totals are scanned in workgroup memory). Cell counts are at most a
/// few million, so one workgroup is enough for a step that runs once per time step.
pub const SCAN: KernelSource = KernelSource {
    name: "scan",
    body: r#"
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
var<workgroup> tot: array<u32, 256>;
@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) l: u32) {
    let per = (prm.n + 255u) / 256u;
    let lo = min(l * per, prm.n);
    let hi = min(lo + per, prm.n);
    var s = 0u;
    for (var i = lo; i < hi; i = i + 1u) { s = s + data[i]; }
    tot[l] = s;
    workgroupBarrier();
    if (l == 0u) {
        var run = 0u;
        for (var k = 0u; k < 256u; k = k + 1u) { let t = tot[k]; tot[k] = run; run = run + t; }
    }
    workgroupBarrier();
    var run = tot[l];
    for (var i = lo; i < hi; i = i + 1u) { let v = data[i]; data[i] = run; run = run + v; }
}
"#,
};

/// F_ij of the PPE operator (see [`PPE_MATRIX_FREE`]) from the separation r_ij, the two
/// volumes, the support radius, 20 alpha / R^2 of the kernel and eta^2; 0 at and past the
/// support radius. Shared by the matrix-free product and the device assembly.
macro_rules! ppe_coefficient {
    () => {
        r#"
fn ppe_coefficient(d: vec3<f32>, vi: f32, vj: f32, support: f32, c20: f32, eta2: f32) -> f32 {
    let r2 = dot(d, d);
    let q = sqrt(r2) / support;
    if (q >= 1.0) { return 0.0; }
    let t = 1.0 - q;
    let dwr = -c20 * t * t * t;
    return -(vi + vj) * dwr * r2 / (r2 + eta2);
}
"#
    };
}

/// The PPE operator without a matrix: y = A x from the particles, for the unknowns
/// (Cummins & Rudman 1999 eq. 13 / Shao & Lo 2003, as `ppe_assembly.rs` assembles it):
///   (A x)_u = sum_j F_ij (x_u - x_j),  F_ij = -(V_i + V_j) (dW/dr / r) r^2 / (r^2 + eta^2),
/// over fluid neighbours j, with x_j = 0 for free-surface (Dirichlet) particles; wall
/// neighbours enter only the right-hand side. `code[j]` is j's unknown index, DIRICHLET or
/// WALL; `pv` holds position (relative to the grid origin) and volume; `op` holds eta^2, the
/// diagonal shift of a closed domain, the support radius, 20 alpha / R^2 of the Wendland C2
/// kernel, the periods and the periodic flags (1.0 = periodic). A launch covers one block of
/// unknowns [`prm.c`, `prm.n`), whose neighbour entries `nindex` holds from entry `prm.b` of
/// the whole list (`nstart` counts from the list's start).
pub const PPE_MATRIX_FREE: KernelSource = KernelSource {
    name: "ppe_matrix_free",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> op: array<f32>;
@group(0) @binding(2) var<storage, read> pv: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> code: array<u32>;
@group(0) @binding(4) var<storage, read> part_of: array<u32>;
@group(0) @binding(5) var<storage, read> nstart: array<u32>;
@group(0) @binding(6) var<storage, read> nindex: array<u32>;
@group(0) @binding(7) var<storage, read> x: array<f32>;
@group(0) @binding(8) var<storage, read_write> y: array<f32>;
"#,
        ppe_coefficient!(),
        r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let u = index(g, nw) + prm.c;
    if (u >= prm.n) { return; }
    let i = part_of[u];
    let pi = pv[i];
    let period = vec3<f32>(op[4], op[5], op[6]);
    let per = vec3<bool>(op[7] != 0.0, op[8] != 0.0, op[9] != 0.0);
    var diag = 0.0;
    var off = 0.0;
    for (var k = nstart[i] - prm.b; k < nstart[i + 1u] - prm.b; k = k + 1u) {
        let j = nindex[k];
        let c = code[j];
        if (c == 0xFFFFFFFEu) { continue; }
        let pj = pv[j];
        var d = pi.xyz - pj.xyz;
        for (var a = 0u; a < 3u; a = a + 1u) {
            if (per[a]) { d[a] = d[a] - period[a] * round(d[a] / period[a]); }
        }
        let f = ppe_coefficient(d, pi.w, pj.w, op[2], op[3], op[0]);
        if (f == 0.0) { continue; }
        diag = diag + f;
        if (c != 0xFFFFFFFFu) { off = off - f * x[c]; }
    }
    y[u] = (diag + op[1]) * x[u] + off;
}
"#
    ),
};

/// r_i - r_j from positions split into two f32 (`xhi`, `xlo`; see [`PRESSURE_GRADIENT`]),
/// the minimum image on periodic axes: the periods split likewise in `op[4..7]` (hi) and
/// `op[7..10]` (lo), the periodic flags in `op[10..13]`. Shared by the pair kernels.
macro_rules! split_separation {
    () => {
        r#"
// r_i - r_j from the split positions, the minimum image on periodic axes. Across a
// periodic boundary the hi parts are far apart (0.01 and 0.99) and their difference is not
// exact, so the period is first taken off the one near it (exact by Sterbenz: 0.99 - 1.0),
// and the two hi parts then differ by about r_ij.
fn separation(i: u32, j: u32) -> vec3<f32> {
    var hi_i = xhi[i].xyz;
    var hi_j = xhi[j].xyz;
    var dl = xlo[i].xyz - xlo[j].xyz;
    for (var a = 0u; a < 3u; a = a + 1u) {
        if (op[10u + a] != 0.0) {
            let k = round(((hi_i[a] - hi_j[a]) + dl[a]) / (op[4u + a] + op[7u + a]));
            if (k > 0.5) {
                hi_i[a] = hi_i[a] - k * op[4u + a];
            } else if (k < -0.5) {
                hi_j[a] = hi_j[a] + k * op[4u + a];
            }
            dl[a] = dl[a] - k * op[7u + a];
        }
    }
    return (hi_i - hi_j) + dl;
}


"#
    };
}

/// The length of each PPE matrix row that [`PPE_ASSEMBLE`] writes: 1 (the diagonal) plus
/// the particle's unknown neighbours, into `lengths[u]` for the unknown u of each particle
/// in [`prm.c`, `prm.n`) (list entries from `prm.b`, as in the assembly).
pub const PPE_ROW_LENGTHS: KernelSource = KernelSource {
    name: "ppe_row_lengths",
    body: r#"
@group(0) @binding(1) var<storage, read> code: array<u32>;
@group(0) @binding(2) var<storage, read> nstart: array<u32>;
@group(0) @binding(3) var<storage, read> nindex: array<u32>;
@group(0) @binding(4) var<storage, read_write> lengths: array<u32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n) { return; }
    let u = code[i];
    if (u >= 0xFFFFFFFEu) { return; }
    var n = 1u;
    for (var k = nstart[i] - prm.b; k < nstart[i + 1u] - prm.b; k = k + 1u) {
        if (code[nindex[k]] < 0xFFFFFFFEu) { n = n + 1u; }
    }
    lengths[u] = n;
}
"#,
};

/// The source of [`PPE_ASSEMBLE`], with a binding, and the f64 diagonal's start, sum and
/// store for [`PPE_ASSEMBLE_F64`] (empty for the f32 kernel).
macro_rules! ppe_assemble_source {
    ($binding:literal, $init:literal, $add:literal, $store:literal) => {
        concat!(
            r#"
@group(0) @binding(1) var<storage, read> op: array<f32>;
@group(0) @binding(2) var<storage, read> xhi: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> xlo: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> code: array<u32>;
@group(0) @binding(5) var<storage, read> nstart: array<u32>;
@group(0) @binding(6) var<storage, read> nindex: array<u32>;
@group(0) @binding(7) var<storage, read> rs: array<u32>;
@group(0) @binding(8) var<storage, read_write> col: array<u32>;
@group(0) @binding(9) var<storage, read_write> val: array<f32>;
"#,
            $binding,
            ppe_coefficient!(),
            split_separation!(),
            r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n) { return; }
    let u = code[i];
    if (u >= 0xFFFFFFFEu) { return; }
    let first = rs[u - prm.a];
    let vi = xhi[i].w;
    var diag = 0.0;
"#,
            $init,
            r#"    var e = first + 1u;
    for (var k = nstart[i] - prm.b; k < nstart[i + 1u] - prm.b; k = k + 1u) {
        let j = nindex[k];
        let c = code[j];
        if (c == 0xFFFFFFFEu) { continue; }
        let f = ppe_coefficient(separation(i, j), vi, xhi[j].w, op[0], op[1], op[2]);
        diag = diag + f;
"#,
            $add,
            r#"        if (c != 0xFFFFFFFFu) {
            col[e] = c;
            val[e] = -f;
            e = e + 1u;
        }
    }
    col[first] = u;
    val[first] = diag + op[3];
"#,
            $store,
            "}\n"
        )
    };
}

/// The PPE matrix of [`PPE_MATRIX_FREE`]'s operator, formed on the device in CSR: the row
/// of each unknown holds its diagonal first, then one entry per unknown neighbour in the
/// neighbour list's order (zero where the pair is past the support), as many as
/// [`PPE_ROW_LENGTHS`] counted into the row starts `rs` (relative to the matrix block's
/// first entry; the block starts at row `prm.a`). The separations come from positions
/// split into two f32 (`xhi` with the volume in w, `xlo`; see `split_separation!`), so
/// each coefficient keeps about 1e-7 of itself, as an uploaded f32 copy of the host's f64
/// matrix does. `op` is in the pair stages' layout (0 the support radius, 1 20 alpha / R^2,
/// 2 eta^2, 3 the diagonal shift, 4..13 the split periods and the periodic flags). A
/// launch covers the particles [`prm.c`, `prm.n`) of one block of the list (entries from
/// `prm.b`); walls and free-surface particles own no row.
pub const PPE_ASSEMBLE: KernelSource = KernelSource {
    name: "ppe_assemble",
    body: ppe_assemble_source!("", "", "", ""),
};

/// [`PPE_ASSEMBLE`] that also writes each row's diagonal summed in f64 (`diag64[u]`: the
/// same f32 coefficients as the row's, in the same order, summed as the host sums its rows'
/// diagonals in `ppe_assembly.rs`, so the device's f64 operator is the host's matrix), for
/// the refinement on the device, where the adapter has f64 and binds its 10 storage
/// buffers. No closed domain's shift (closed domains refine on the host).
pub const PPE_ASSEMBLE_F64: KernelSource = KernelSource {
    name: "ppe_assemble_f64",
    body: ppe_assemble_source!(
        "@group(0) @binding(10) var<storage, read_write> diag64: array<f64>;\n",
        "    var d64 = f64(0.0);\n",
        "        d64 = d64 + f64(f);\n",
        "    diag64[u] = d64;\n"
    ),
};

/// The refinement's residual r = b - A x in f64 for one row block of a CSR matrix (row
/// starts relative to the block, its first row `prm.c`): the off-diagonal entries are the
/// matrix's f32 values, the diagonal is `diag` (f64, [`PPE_ASSEMBLE_F64`]) and x, b and r
/// are f64.
pub const RESIDUAL_F64: KernelSource = KernelSource {
    name: "residual_f64",
    body: r#"
@group(0) @binding(1) var<storage, read> row_start: array<u32>;
@group(0) @binding(2) var<storage, read> col: array<u32>;
@group(0) @binding(3) var<storage, read> vals: array<f32>;
@group(0) @binding(4) var<storage, read> diag: array<f64>;
@group(0) @binding(5) var<storage, read> x: array<f64>;
@group(0) @binding(6) var<storage, read> b: array<f64>;
@group(0) @binding(7) var<storage, read_write> r: array<f64>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let l = index(g, nw);
    if (l >= prm.n) { return; }
    let row = l + prm.c;
    var s = diag[row] * x[row];
    for (var k = row_start[l]; k < row_start[l + 1u]; k = k + 1u) {
        let c = col[k];
        if (c != row) { s = s + f64(vals[k]) * x[c]; }
    }
    r[row] = b[row] - s;
}
"#,
};

/// Partial sums of r . r in f64: `prm.a` threads in all (256 workgroups) stride over the
/// `prm.n` entries, and workgroup w writes `parts[w]`; the host adds the 256 partials.
pub const DOT_F64_PARTIAL: KernelSource = KernelSource {
    name: "dot_f64_partial",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> r: array<f64>;
@group(0) @binding(2) var<storage, read_write> parts: array<f64>;
var<workgroup> acc: array<f64, 256>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(local_invocation_index) l: u32,
        @builtin(workgroup_id) w: vec3<u32>) {
    var s = f64(0.0);
    for (var i = g.x; i < prm.n; i = i + prm.a) { s = s + r[i] * r[i]; }
"#,
        tree_sum_into_parts!()
    ),
};

/// The f32 right-hand side of a refinement pass from the f64 residual: `y = f32(r s[0])`
/// (`s[0]` = 1 / |r|, written by the host as f64).
pub const SCALE_F64_TO_F32: KernelSource = KernelSource {
    name: "scale_f64_to_f32",
    body: r#"
@group(0) @binding(1) var<storage, read> s: array<f64>;
@group(0) @binding(2) var<storage, read> r: array<f64>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    y[i] = f32(r[i] * s[0]);
}
"#,
};

/// A refinement pass's correction added in f64: `x += s[1] f64(e)` (`s[1]` = |r|).
pub const AXPY_F32_INTO_F64: KernelSource = KernelSource {
    name: "axpy_f32_into_f64",
    body: r#"
@group(0) @binding(1) var<storage, read> s: array<f64>;
@group(0) @binding(2) var<storage, read> e: array<f32>;
@group(0) @binding(3) var<storage, read_write> x: array<f64>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    x[i] = x[i] + s[1] * f64(e[i]);
}
"#,
};

/// The renormalised gradient's solve M x = s for M's rows m0, m1, m2 by Cramer's rule,
/// in `prm.b` dimensions; the plain sum s where det M is not above `min_det` (as
/// `sim_core::vector::solve_small`). Shared by the pair kernels.
macro_rules! renormalised_solve {
    () => {
        r#"
fn solve_renormalised(m0: vec3<f32>, m1: vec3<f32>, m2: vec3<f32>, s: vec3<f32>, min_det: f32) -> vec3<f32> {
    if (prm.b == 2u) {
        let det2 = m0.x * m1.y - m0.y * m1.x;
        if (!(det2 > min_det)) { return s; }
        return vec3<f32>((m1.y * s.x - m0.y * s.y) / det2, (m0.x * s.y - m1.x * s.x) / det2, 0.0);
    }
    let c0 = cross(m1, m2);
    let c1 = cross(m2, m0);
    let c2 = cross(m0, m1);
    let det3 = dot(m0, c0);
    if (!(det3 > min_det)) { return s; }
    return (c0 * s.x + c1 * s.y + c2 * s.z) / det3;
}
"#
    };
}

/// The corrector's pressure gradient of every fluid particle (`corrector.rs`,
/// `isph_pressure_gradient`): the difference form sum_j V_j (p_j - p_i) grad_i W_ij,
/// renormalised by M = sum_j V_j grad_i W_ij (x) (r_j - r_i) (Bonet & Lok 1999, eq. 36),
/// with the walls' ghost pressures: the wall-normal jump of the PPE's Neumann condition,
/// rho0/dt ((u*_i - u_b) . n_b)(n_b . (r_b - r_i)), plus the tangential part from a first,
/// fluid-only estimate of the gradient. M is inverted by Cramer's rule when its determinant
/// exceeds `min_det`, as on the host.
///
/// Precision: positions and pressures come split into two f32 (`hi` the f32 rounding, `lo`
/// the rest), and every difference is taken as (hi_i - hi_j) + (lo_i - lo_j). The hi parts
/// of two neighbours differ exactly (Sterbenz), so r_ij and p_j - p_i keep about 1e-7 of
/// their own size, where single f32 values would keep 1e-7 of the tank size and of the
/// pressure (1e-4 of a 15 Pa neighbour difference at 1e4 Pa).
///
/// `xhi`: position relative to the grid origin, hi (xyz), and volume (w); `xlo`: position
/// lo (xyz) and 1 for fluid, 0 for wall (w), the records every pair stage shares; `uv`: u*
/// of a fluid particle or the velocity of a wall particle, hi (xyz), and pressure hi (w);
/// `aux`, two records per particle in the PPE's pair terms' layout (so that the gradient
/// reuses their u* on the device and sends only the pressures): `aux[2i]` u* lo or the
/// wall's velocity lo (xyz) and pressure lo (w), `aux[2i + 1]` the wall normal (xyz).
/// `op`: support radius, 20 alpha / R^2,
/// rho0 / dt of the kick, min_det, the periods split hi (4..7) and lo (7..10), the
/// periodic flags (10..13). `prm.b` is the dimension; a launch covers particles
/// [`prm.c`, `prm.n`), whose neighbour entries `nindex` holds from entry `prm.a` of the
/// whole list.
pub const PRESSURE_GRADIENT: KernelSource = KernelSource {
    name: "pressure_gradient",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> op: array<f32>;
@group(0) @binding(2) var<storage, read> xhi: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> xlo: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> uv: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> aux: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> nstart: array<u32>;
@group(0) @binding(7) var<storage, read> nindex: array<u32>;
@group(0) @binding(8) var<storage, read_write> grad: array<vec4<f32>>;
"#,
        split_separation!(),
        renormalised_solve!(),
        r#"
// The renormalised gradient of particle i over entries [k0, k1): fluid neighbours only, or
// all with the walls' ghost jumps (whose tangential part is `fo`).
fn renormalised(i: u32, k0: u32, k1: u32, walls: bool, fo: vec3<f32>) -> vec3<f32> {
    let support = op[0];
    let c20 = op[1];
    let rho0_over_dt = op[2];
    let p_hi = uv[i].w;
    let p_lo = aux[2u * i].w;
    let usi = uv[i].xyz;
    var m0 = vec3<f32>(0.0);
    var m1 = vec3<f32>(0.0);
    var m2 = vec3<f32>(0.0);
    var s = vec3<f32>(0.0);
    for (var k = k0; k < k1; k = k + 1u) {
        let j = nindex[k];
        let fluid = xlo[j].w != 0.0;
        if (!walls && !fluid) { continue; }
        let d = separation(i, j);
        let q = length(d) / support;
        if (q >= 1.0) { continue; }
        let t = 1.0 - q;
        let gw = d * (xhi[j].w * (-c20 * t * t * t));
        m0 = m0 - gw.x * d;
        m1 = m1 - gw.y * d;
        m2 = m2 - gw.z * d;
        var jump = (uv[j].w - p_hi) + (aux[2u * j].w - p_lo);
        if (!fluid) {
            let n = aux[2u * j + 1u].xyz;
            let db = -d;
            jump = rho0_over_dt * dot(usi - uv[j].xyz, n) * dot(n, db)
                + dot(fo, db - n * dot(db, n));
        }
        s = s + gw * jump;
    }
    return solve_renormalised(m0, m1, m2, s, op[3]);
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n) { return; }
    if (xlo[i].w == 0.0) { grad[i] = vec4<f32>(0.0); return; }
    let k0 = nstart[i] - prm.a;
    let k1 = nstart[i + 1u] - prm.a;
    var near_wall = false;
    for (var k = k0; k < k1; k = k + 1u) {
        if (xlo[nindex[k]].w == 0.0) { near_wall = true; break; }
    }
    var fo = vec3<f32>(0.0);
    if (near_wall) { fo = renormalised(i, k0, k1, false, fo); }
    grad[i] = vec4<f32>(renormalised(i, k0, k1, true, fo), 0.0);
}
"#
    ),
};

/// The laminar viscosity of Morris, Fox & Zhu (1997, eq. 8) for uniform nu and rest
/// density, as `forces/morris1997_viscosity.rs` computes it on the host:
///   a_i = sum_j 2 nu V_j F_ij u_ij,  F_ij = (dW/dr / r) r^2 / (r^2 + eta^2),
/// boundary particles entering with their wall velocity; with the extrapolated no-slip a
/// tank-wall particle b at depth d_b outside the tank enters with u_ab = beta (u_a - u_w),
/// beta = min(1 + d_b / d_a, 2), d_a = |(r_b - r_a) . n_b| - d_b; with the normalised
/// Laplacian the sum is divided by max(s_i / d, 1/2), s_i = -sum_j V_j F_ij r^2.
/// Positions and velocities come split into two f32 (as for the pressure gradient), so
/// r_ij and u_ij keep about 1e-7 of their own size.
///
/// `xhi`: position hi (xyz) and volume (w); `xlo`: position lo (xyz) and 1 for fluid, 0
/// for boundary (w); `uhi`: velocity hi; `aux[2i]`: velocity lo, `aux[2i + 1]`: the wall
/// normal (xyz) and d_b (w, 0 inside the tank or for fluid). `op`: support radius,
/// 20 alpha / R^2, eta^2, 2 nu, the split periods and periodic flags (4..13), the
/// extrapolated no-slip flag (13), the normalised flag (14). Launched as the gradient.
pub const VISCOSITY: KernelSource = KernelSource {
    name: "viscosity",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> op: array<f32>;
@group(0) @binding(2) var<storage, read> xhi: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> xlo: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> uhi: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> aux: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> nstart: array<u32>;
@group(0) @binding(7) var<storage, read> nindex: array<u32>;
@group(0) @binding(8) var<storage, read_write> acc: array<vec4<f32>>;
"#,
        split_separation!(),
        r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n) { return; }
    if (xlo[i].w == 0.0) { acc[i] = vec4<f32>(0.0); return; }
    let support = op[0];
    let c20 = op[1];
    let eta2 = op[2];
    let two_nu = op[3];
    let extrapolate = op[13] != 0.0;
    let ui_hi = uhi[i].xyz;
    let ui_lo = aux[2u * i].xyz;
    var s = vec3<f32>(0.0);
    var moment = 0.0;
    for (var k = nstart[i] - prm.a; k < nstart[i + 1u] - prm.a; k = k + 1u) {
        let j = nindex[k];
        let d = separation(i, j);
        let r2 = dot(d, d);
        let q = sqrt(r2) / support;
        if (q >= 1.0) { continue; }
        let t = 1.0 - q;
        let f = -c20 * t * t * t * r2 / (r2 + eta2);
        var uij = (ui_hi - uhi[j].xyz) + (ui_lo - aux[2u * j].xyz);
        if (extrapolate && xlo[j].w == 0.0) {
            let wall = aux[2u * j + 1u];
            let d_b = wall.w;
            if (d_b > 0.0) {
                let d_a = abs(dot(-d, wall.xyz)) - d_b;
                var beta = 2.0;
                if (d_a > 0.0) { beta = min(1.0 + d_b / d_a, 2.0); }
                uij = uij * beta;
            }
        }
        let vj = xhi[j].w;
        s = s + uij * (two_nu * vj * f);
        moment = moment - vj * f * r2;
    }
    if (op[14] != 0.0) { s = s / max(moment / f32(prm.b), 0.5); }
    acc[i] = vec4<f32>(s, 0.0);
}
"#
    ),
};

/// The kernel-sum density's pair sum (`free_surface.rs`): for each fluid particle i,
///   s_i = sum_j (1 - q_ij)^4 (1 + 4 q_ij),  q_ij = |r_i - r_j| / R < 1,
/// the Wendland C2 kernel's shape over its neighbours (the host multiplies by the kernel's
/// normalisation and adds W(0)); 0 for boundary particles. `xhi`/`xlo`: the split
/// positions, and 1 for fluid in `xlo`'s w; `op`: the support radius and the split periods
/// and periodic flags (4..13). Launched as the gradient. Every term is positive, so the
/// sum keeps f32's relative precision (about 1e-7 per term).
pub const KERNEL_DENSITY: KernelSource = KernelSource {
    name: "kernel_density",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> op: array<f32>;
@group(0) @binding(2) var<storage, read> xhi: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> xlo: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> nstart: array<u32>;
@group(0) @binding(5) var<storage, read> nindex: array<u32>;
@group(0) @binding(6) var<storage, read_write> sums: array<f32>;
"#,
        split_separation!(),
        r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n) { return; }
    if (xlo[i].w == 0.0) { sums[i] = 0.0; return; }
    let support = op[0];
    // Eight terms at a time are summed apart and then added to the total: the rounding of
    // a sum of n positive terms grows with the terms added to each partial sum, so about
    // n / 8 + 8 of them instead of n (5.2e-7 of the sum in 3D became 2e-7).
    var s = 0.0;
    var part = 0.0;
    var in_part = 0u;
    for (var k = nstart[i] - prm.a; k < nstart[i + 1u] - prm.a; k = k + 1u) {
        let q = length(separation(i, nindex[k])) / support;
        if (q >= 1.0) { continue; }
        let t = 1.0 - q;
        let t2 = t * t;
        part = part + t2 * t2 * (1.0 + 4.0 * q);
        in_part = in_part + 1u;
        if (in_part == 8u) {
            s = s + part;
            part = 0.0;
            in_part = 0u;
        }
    }
    sums[i] = s + part;
}
"#
    ),
};

/// The PPE's pair coefficients (`ppe_assembly.rs`, Cummins & Rudman 1999 eq. 13 / Shao &
/// Lo 2003): for every neighbour entry k = (i, j) of a fluid particle i,
///   `coef[k]` = F_ij = -(V_i + V_j) (dW/dr / r) r^2 / (r^2 + eta^2),
/// 0 past the support. The host takes them as the matrix's off-diagonal entries -F_ij and
/// sums each diagonal from them in f64, so every row keeps the Laplacian's row sum. The
/// separations come from the split positions, so each coefficient keeps about 1e-7 of
/// itself. `xhi`: position hi and volume (w); `xlo`: position lo and 1 for fluid (w); `op`
/// as for [`PPE_SOURCE`]. A launch covers one block of the list; `coef` is that block's
/// (entry k at k - `prm.a`).
pub const PPE_COEFFICIENTS: KernelSource = KernelSource {
    name: "ppe_coefficients",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> op: array<f32>;
@group(0) @binding(2) var<storage, read> xhi: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> xlo: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> nstart: array<u32>;
@group(0) @binding(5) var<storage, read> nindex: array<u32>;
@group(0) @binding(6) var<storage, read_write> coef: array<f32>;
"#,
        ppe_coefficient!(),
        split_separation!(),
        r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n) { return; }
    // A boundary particle owns no row: its entries (if it has any) are zero.
    let fluid = xlo[i].w != 0.0;
    let vi = xhi[i].w;
    for (var k = nstart[i] - prm.a; k < nstart[i + 1u] - prm.a; k = k + 1u) {
        let j = nindex[k];
        var f = 0.0;
        if (fluid) { f = ppe_coefficient(separation(i, j), vi, xhi[j].w, op[0], op[1], op[2]); }
        coef[k] = f;
    }
}
"#
    ),
};

/// The PPE source's pair sums (`ppe_assembly.rs`) of every fluid particle i, two words:
///   `src[2i]` = div u*_i = sum_j V_j (u*_j - u*_i) . grad_i W_ij over fluid j (or, with
///                 the renormalised flag and no wall neighbour, the trace of M^-1 sum_j
///                 V_j grad_i W_ij (x) (u*_j - u*_i), M = sum_j V_j grad_i W_ij (x)
///                 (r_j - r_i), Bonet & Lok 1999 eq. 36, where det M > min_det);
///   `src[2i + 1]` = sum_b F_ib ((u*_i - u_b) . n_b) (n_b . (r_b - r_i)) over wall particles
///                 b: the Neumann ghost pressures' term without its factor rho0 / dt.
/// The host forms b_i = rho0/dt (`src[2i + 1] - src[2i]`) + the relaxation term in f64.
/// Positions and velocities come split into two f32, so the differences keep about 1e-7
/// of their own size. `xhi`: position hi and volume; `xlo`: position lo and 1 for fluid;
/// `uhi`: u* (fluid) or the wall's velocity, hi; `aux[2i]`: the same, lo; `aux[2i + 1]`:
/// the wall normal. `op`: support radius, 20 alpha / R^2, eta^2, min_det, the split periods
/// and periodic flags (4..13), the renormalised flag (13). Launched as the gradient.
pub const PPE_SOURCE: KernelSource = KernelSource {
    name: "ppe_source",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> op: array<f32>;
@group(0) @binding(2) var<storage, read> xhi: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> xlo: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> uhi: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> aux: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> nstart: array<u32>;
@group(0) @binding(7) var<storage, read> nindex: array<u32>;
@group(0) @binding(8) var<storage, read_write> src: array<f32>;
"#,
        ppe_coefficient!(),
        split_separation!(),
        renormalised_solve!(),
        r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n) { return; }
    if (xlo[i].w == 0.0) { src[2u * i] = 0.0; src[2u * i + 1u] = 0.0; return; }
    let support = op[0];
    let c20 = op[1];
    let eta2 = op[2];
    let renormalise = op[13] != 0.0;
    let vi = xhi[i].w;
    let u_hi = uhi[i].xyz;
    let u_lo = aux[2u * i].xyz;
    var div = 0.0;
    var wall = 0.0;
    var near_wall = false;
    var m0 = vec3<f32>(0.0);
    var m1 = vec3<f32>(0.0);
    var m2 = vec3<f32>(0.0);
    var g0 = vec3<f32>(0.0);
    var g1 = vec3<f32>(0.0);
    var g2 = vec3<f32>(0.0);
    for (var k = nstart[i] - prm.a; k < nstart[i + 1u] - prm.a; k = k + 1u) {
        let j = nindex[k];
        let d = separation(i, j);
        let r2 = dot(d, d);
        let q = sqrt(r2) / support;
        let fluid = xlo[j].w != 0.0;
        if (!fluid) { near_wall = true; }
        if (q >= 1.0) { continue; }
        let t = 1.0 - q;
        let dwr = -c20 * t * t * t;
        let vj = xhi[j].w;
        if (fluid) {
            let du = (uhi[j].xyz - u_hi) + (aux[2u * j].xyz - u_lo);
            div = div + vj * dot(du, d) * dwr;
            if (renormalise) {
                let gw = d * (vj * dwr);
                m0 = m0 - gw.x * d;
                m1 = m1 - gw.y * d;
                m2 = m2 - gw.z * d;
                g0 = g0 + gw * du.x;
                g1 = g1 + gw * du.y;
                g2 = g2 + gw * du.z;
            }
        } else {
            let f = ppe_coefficient(d, vi, vj, support, c20, eta2);
            let n = aux[2u * j + 1u].xyz;
            let dus = (u_hi - uhi[j].xyz) + (u_lo - aux[2u * j].xyz);
            wall = wall + f * dot(dus, n) * dot(n, -d);
        }
    }
    if (renormalise && !near_wall) {
        // A splash particle whose M is near-singular keeps the difference form.
        var det = m0.x * m1.y - m0.y * m1.x;
        if (prm.b == 3u) { det = dot(m0, cross(m1, m2)); }
        if (det > op[3]) {
            var trace = solve_renormalised(m0, m1, m2, g0, op[3]).x
                + solve_renormalised(m0, m1, m2, g1, op[3]).y;
            if (prm.b == 3u) { trace = trace + solve_renormalised(m0, m1, m2, g2, op[3]).z; }
            div = trace;
        }
    }
    src[2u * i] = div;
    src[2u * i + 1u] = wall;
}
"#
    ),
};

/// Particle shifting (Lind, Xu, Stansby & Rogers 2012, eqs. 13-16 and 21-24), as
/// `lind2012_shifting.rs` computes it on the host: dr_i = -D_i grad_shift_i, with
/// grad C_i = sum_j V_j grad_i W_ij and grad_shift_i the same sum with the tensile weight
/// 1 + R (W_ij / W(dx))^4; near the surface only the part tangential to grad C; with the
/// tensile term, no part against a wall's normal within one spacing of it; capped at
/// `max_shift`. With the velocity correction, du_i = (dr_i . grad) u_i with grad u_i the
/// renormalised difference form. D_i = A h max(|u_i|, u_max) dt comes from the host.
///
/// `xhi`: position hi and volume; `xlo`: position lo and 1 for fluid (w); `uhi`: velocity
/// hi and D_i (w); `aux[2i]`: velocity lo and 1 near the surface (w), `aux[2i + 1]`: the
/// wall normal; `out[2i]` = dr, `out[2i + 1]` = du. `op`: support radius, 20 alpha / R^2,
/// the spacing, the cap, the split periods and flags (4..13), R (13),
/// (1 - q_dx)^4 (1 + 4 q_dx) (14), min_det (15), the velocity-correction flag (16).
pub const SHIFTING: KernelSource = KernelSource {
    name: "shifting",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> op: array<f32>;
@group(0) @binding(2) var<storage, read> xhi: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> xlo: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> uhi: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> aux: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> nstart: array<u32>;
@group(0) @binding(7) var<storage, read> nindex: array<u32>;
@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>;
"#,
        split_separation!(),
        renormalised_solve!(),
        r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n) { return; }
    out[2u * i] = vec4<f32>(0.0);
    out[2u * i + 1u] = vec4<f32>(0.0);
    if (xlo[i].w == 0.0) { return; }
    let support = op[0];
    let c20 = op[1];
    let tensile = op[13];
    let k0 = nstart[i] - prm.a;
    let k1 = nstart[i + 1u] - prm.a;
    var grad_c = vec3<f32>(0.0);
    var grad_shift = vec3<f32>(0.0);
    for (var k = k0; k < k1; k = k + 1u) {
        let j = nindex[k];
        let d = separation(i, j);
        let q = length(d) / support;
        if (q >= 1.0) { continue; }
        let t = 1.0 - q;
        let gw = d * (xhi[j].w * (-c20 * t * t * t));
        grad_c = grad_c + gw;
        var weight = 1.0;
        if (tensile > 0.0) {
            let t2 = t * t;
            let ratio = t2 * t2 * (1.0 + 4.0 * q) / op[14];
            let r2 = ratio * ratio;
            weight = 1.0 + tensile * r2 * r2;
        }
        grad_shift = grad_shift + gw * weight;
    }
    var dr = grad_shift * (-uhi[i].w);
    if (aux[2u * i].w != 0.0) {
        let gn = length(grad_c);
        if (gn > 0.0) {
            let nn = grad_c * (1.0 / gn);
            dr = dr - nn * dot(dr, nn);
        }
    }
    if (tensile > 0.0) {
        for (var k = k0; k < k1; k = k + 1u) {
            let j = nindex[k];
            if (xlo[j].w != 0.0) { continue; }
            let r = length(separation(i, j));
            let n = aux[2u * j + 1u].xyz;
            let into_wall = dot(dr, n);
            if (r < op[2] && into_wall < 0.0) { dr = dr - n * into_wall; }
        }
    }
    let len = length(dr);
    if (len > op[3]) { dr = dr * (op[3] / len); }
    out[2u * i] = vec4<f32>(dr, 0.0);
    if (op[16] == 0.0 || all(dr == vec3<f32>(0.0))) { return; }
    // The velocity correction: column c of grad u solves M g_c = sum_j V_j (u_j - u_i)_c grad_i W_ij.
    let ui_hi = uhi[i].xyz;
    let ui_lo = aux[2u * i].xyz;
    var m0 = vec3<f32>(0.0);
    var m1 = vec3<f32>(0.0);
    var m2 = vec3<f32>(0.0);
    var col0 = vec3<f32>(0.0);
    var col1 = vec3<f32>(0.0);
    var col2 = vec3<f32>(0.0);
    for (var k = k0; k < k1; k = k + 1u) {
        let j = nindex[k];
        let d = separation(i, j);
        let q = length(d) / support;
        if (q >= 1.0) { continue; }
        let t = 1.0 - q;
        let gw = d * (xhi[j].w * (-c20 * t * t * t));
        m0 = m0 - gw.x * d;
        m1 = m1 - gw.y * d;
        m2 = m2 - gw.z * d;
        let du = (uhi[j].xyz - ui_hi) + (aux[2u * j].xyz - ui_lo);
        col0 = col0 + gw * du.x;
        col1 = col1 + gw * du.y;
        col2 = col2 + gw * du.z;
    }
    let min_det = op[15];
    var du = vec3<f32>(
        dot(dr, solve_renormalised(m0, m1, m2, col0, min_det)),
        dot(dr, solve_renormalised(m0, m1, m2, col1, min_det)),
        0.0
    );
    if (prm.b == 3u) { du.z = dot(dr, solve_renormalised(m0, m1, m2, col2, min_det)); }
    out[2u * i + 1u] = vec4<f32>(du, 0.0);
}
"#
    ),
};

/// Labels of the search for detached fluid ([`ANCHOR_SWEEP`]): a boundary particle, a fluid
/// particle not (yet) reached from the free surface, and one reached.
pub const LABEL_BOUNDARY: u32 = 0;
pub const LABEL_UNREACHED: u32 = 1;
pub const LABEL_REACHED: u32 = 2;
// `ANCHOR_LABELS` forms these values as fluid * (1 + surface).
const _: () = assert!(LABEL_BOUNDARY == 0 && LABEL_UNREACHED == 1 && LABEL_REACHED == 2);

/// The search's labels (see [`LABEL_BOUNDARY`]) from two bits per particle, `bits[0..prm.a)`
/// fluid and `bits[prm.a..2 prm.a)` on the free surface (bit i % 32 of word i / 32): a
/// boundary particle, an unreached fluid particle, or a reached one (a free-surface
/// particle, where the search starts).
pub const ANCHOR_LABELS: KernelSource = KernelSource {
    name: "anchor_labels",
    body: r#"
@group(0) @binding(1) var<storage, read> bits: array<u32>;
@group(0) @binding(2) var<storage, read_write> label: array<u32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    let fluid = (bits[i >> 5u] >> (i & 31u)) & 1u;
    let surface = (bits[prm.a + (i >> 5u)] >> (i & 31u)) & 1u;
    // 0 boundary, 1 unreached fluid, 2 reached (LABEL_BOUNDARY, _UNREACHED, _REACHED).
    label[i] = fluid * (1u + surface);
}
"#,
};

/// One pass of the search for fluid joined to the free surface by a path of fluid neighbours
/// (the host's `anchor_detached_groups`): an unreached fluid particle with a reached
/// neighbour is reached, and the pass's counter `changed[prm.b]` counts it. Labels as
/// [`LABEL_BOUNDARY`]; updated in place, so a particle reached early in a pass carries the
/// surface on within it. The threads take the block's particles from its last down, and the
/// host launches the blocks from the last: the Morton code grows with each coordinate, so
/// where the device runs workgroups roughly in order a pass carries the surface down a
/// water column, as the host's sweep does, and reads each list from its end (the cells
/// above first). Any order reaches the same set (the closure of the surface); a pass that
/// reaches nothing means every later one would not either.
pub const ANCHOR_SWEEP: KernelSource = KernelSource {
    name: "anchor_sweep",
    body: r#"
@group(0) @binding(1) var<storage, read_write> label: array<atomic<u32>>;
@group(0) @binding(2) var<storage, read> nstart: array<u32>;
@group(0) @binding(3) var<storage, read> nindex: array<u32>;
@group(0) @binding(4) var<storage, read_write> changed: array<atomic<u32>>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let t = index(g, nw);
    if (t >= prm.n - prm.c) { return; }
    let i = prm.n - 1u - t;
    if (atomicLoad(&label[i]) != 1u) { return; }
    let k0 = nstart[i] - prm.a;
    var k = nstart[i + 1u] - prm.a;
    loop {
        if (k == k0) { break; }
        k = k - 1u;
        if (atomicLoad(&label[nindex[k]]) == 2u) {
            atomicStore(&label[i], 2u);
            atomicAdd(&changed[prm.b], 1u);
            return;
        }
    }
}
"#,
};

/// The fluid particles [`ANCHOR_SWEEP`] left unreached, appended to `marked` in any order;
/// `counts[prm.b]` counts them.
pub const ANCHOR_COLLECT: KernelSource = KernelSource {
    name: "anchor_collect",
    body: r#"
@group(0) @binding(1) var<storage, read> label: array<u32>;
@group(0) @binding(2) var<storage, read_write> counts: array<atomic<u32>>;
@group(0) @binding(3) var<storage, read_write> marked: array<u32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw);
    if (i >= prm.n) { return; }
    if (label[i] == 1u) {
        let slot = atomicAdd(&counts[prm.b], 1u);
        marked[slot] = i;
    }
}
"#,
};

/// The velocity divergence of each fluid particle (the run's per-step diagnostic
/// `max_velocity_divergence_1_s`, `src/output/mod.rs`),
///   div u_i = sum_j V_j (u_j - u_i) . grad_i W_ij,  grad_i W_ij = r_ij dW/dr / r,
/// over all its neighbours (walls with their own velocity); 0 for boundary particles.
/// `uhi`/`aux`: the velocities split into two f32 (`aux` one record per particle), so the
/// differences keep f64's digits; otherwise launched as the kernel sum.
pub const VELOCITY_DIVERGENCE: KernelSource = KernelSource {
    name: "velocity_divergence",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> op: array<f32>;
@group(0) @binding(2) var<storage, read> xhi: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> xlo: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> uhi: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> aux: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> nstart: array<u32>;
@group(0) @binding(7) var<storage, read> nindex: array<u32>;
@group(0) @binding(8) var<storage, read_write> div: array<f32>;
"#,
        split_separation!(),
        r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let i = index(g, nw) + prm.c;
    if (i >= prm.n) { return; }
    if (xlo[i].w == 0.0) { div[i] = 0.0; return; }
    let support = op[0];
    let c20 = op[1];
    let ui_hi = uhi[i].xyz;
    let ui_lo = aux[i].xyz;
    var s = 0.0;
    for (var k = nstart[i] - prm.a; k < nstart[i + 1u] - prm.a; k = k + 1u) {
        let j = nindex[k];
        let d = separation(i, j);
        let q = length(d) / support;
        if (q >= 1.0) { continue; }
        let t = 1.0 - q;
        let du = (uhi[j].xyz - ui_hi) + (aux[j].xyz - ui_lo);
        s = s + xhi[j].w * (-c20 * t * t * t) * dot(du, d);
    }
    div[i] = s;
}
"#
    ),
};

/// The inclusive prefix sum of a workgroup's 256 values in workgroup memory (Hillis-Steele,
/// 8 steps): each thread stores its value in `part[l]` and calls `scan_workgroup(l)`, after
/// which `part[l]` holds the sum of threads 0..=l's values. Every thread of the workgroup
/// calls it (it holds barriers). Shared by [`FLUID_INDEX`] and [`PREFIX_SUM`].
macro_rules! workgroup_scan {
    () => {
        r#"
var<workgroup> part: array<u32, 256>;
fn scan_workgroup(l: u32) {
    workgroupBarrier();
    for (var s = 1u; s < 256u; s = s * 2u) {
        var add = 0u;
        if (l >= s) { add = part[l - s]; }
        workgroupBarrier();
        part[l] = part[l] + add;
        workgroupBarrier();
    }
}
"#
    };
}

/// The fluid particles' index and the boundary particles' index, rank to particle, in the
/// particles' order, from one bit per particle (`kinds`: 1 fluid, 0 boundary, 32 particles a
/// word), in two launches over the particles: with `prm.a == 0` each workgroup writes its
/// count of fluid particles to `group`; [`SCAN`] turns the counts into offsets; with
/// `prm.a == 1` each particle writes its index at its rank among its kind (the fluid
/// particles before it from its workgroup's offset and an inclusive Hillis-Steele scan of
/// the workgroup's 256 bits in workgroup memory; a boundary particle's rank is its index
/// less those). [`SCATTER_RECORDS`], [`SCATTER_INPUTS`] and [`GATHER_FLUID`] read them.
pub const FLUID_INDEX: KernelSource = KernelSource {
    name: "fluid_index",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> kinds: array<u32>;
@group(0) @binding(2) var<storage, read_write> group: array<u32>;
@group(0) @binding(3) var<storage, read_write> fluid: array<u32>;
@group(0) @binding(4) var<storage, read_write> wall: array<u32>;
"#,
        workgroup_scan!(),
        r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>,
        @builtin(local_invocation_index) l: u32) {
    let i = index(g, nw);
    // index() runs along the workgroups in order: thread i is in workgroup i / 256.
    let w = i / 256u;
    var f = 0u;
    if (i < prm.n) { f = (kinds[i >> 5u] >> (i & 31u)) & 1u; }
    part[l] = f;
    scan_workgroup(l);
    if (prm.a == 0u) {
        if (l == 255u) { group[w] = part[255]; }
        return;
    }
    if (i >= prm.n) { return; }
    let before = group[w] + part[l] - f;
    if (f == 1u) { fluid[before] = i; } else { wall[i - before] = i; }
}
"#
    ),
};

/// The PPE operator's particle codes (`code`: each particle's unknown, or `DIRICHLET`
/// (0xffffffff) for a fluid particle that is not one, or `WALL` (0xfffffffe)) from the
/// unknowns' index (`unknown`, rank to particle: [`FLUID_INDEX`] over one bit per particle
/// that says whether it is an unknown) and the others' (`other`), with one fluid bit per
/// particle (`fluid`). Where the unknowns are numbered in the particles' order (the PPE
/// assembly numbers them so), the unknowns' index is the operator's `part_of` and these
/// codes are the host's, from 2 bits per particle instead of 4 B per particle and 4 B per
/// unknown. prm.n = the particles, prm.a = the unknowns.
pub const UNKNOWN_CODES: KernelSource = KernelSource {
    name: "unknown_codes",
    body: r#"
@group(0) @binding(1) var<storage, read> unknown: array<u32>;
@group(0) @binding(2) var<storage, read> other: array<u32>;
@group(0) @binding(3) var<storage, read> fluid: array<u32>;
@group(0) @binding(4) var<storage, read_write> code: array<u32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let t = index(g, nw);
    if (t >= prm.n) { return; }
    if (t < prm.a) {
        code[unknown[t]] = t;
        return;
    }
    let j = other[t - prm.a];
    let f = (fluid[j >> 5u] >> (j & 31u)) & 1u;
    code[j] = select(0xfffffffeu, 0xffffffffu, f == 1u);
}
"#,
};

/// The neighbour list's starts from its counts on the device: `dst[0]` = 0 and `dst[i + 1]`
/// = `src[0]` + ... + `src[i]` for the `prm.n` counts, in two launches as [`FLUID_INDEX`]
/// (`prm.a == 0`: each workgroup's total into `group`; [`SCAN`]; `prm.a == 1`: each
/// workgroup's inclusive Hillis-Steele scan plus its offset). So the starts are formed where
/// the list's fill reads them, and only they come back: the host neither sums them nor
/// uploads them.
pub const PREFIX_SUM: KernelSource = KernelSource {
    name: "prefix_sum",
    body: concat!(
        r#"
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read_write> group: array<u32>;
@group(0) @binding(3) var<storage, read_write> dst: array<u32>;
"#,
        workgroup_scan!(),
        r#"
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>,
        @builtin(local_invocation_index) l: u32) {
    let i = index(g, nw);
    let w = i / 256u;
    var v = 0u;
    if (i < prm.n) { v = src[i]; }
    part[l] = v;
    scan_workgroup(l);
    if (prm.a == 0u) {
        if (l == 255u) { group[w] = part[255]; }
        return;
    }
    if (i == 0u) { dst[0] = 0u; }
    if (i < prm.n) { dst[i + 1u] = group[w] + part[l]; }
}
"#
    ),
};

/// The pair stages' shared records `xhi`/`xlo` (see [`PRESSURE_GRADIENT`]) of every
/// particle, from the fluid particles' own (`pin`, two per fluid particle in their order,
/// uploaded) and the boundary particles' kept on the device (`wrec`, two per boundary
/// particle in theirs, uploaded only when they change): threads [0, `prm.a`) place the
/// fluid particles' and threads [`prm.a`, `prm.n`) the boundary particles'.
pub const SCATTER_RECORDS: KernelSource = KernelSource {
    name: "scatter_records",
    body: r#"
@group(0) @binding(1) var<storage, read> fluid: array<u32>;
@group(0) @binding(2) var<storage, read> wall: array<u32>;
@group(0) @binding(3) var<storage, read> pin: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> wrec: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> xhi: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> xlo: array<vec4<f32>>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let t = index(g, nw);
    if (t >= prm.n) { return; }
    if (t < prm.a) {
        let i = fluid[t];
        xhi[i] = pin[2u * t];
        xlo[i] = pin[2u * t + 1u];
        return;
    }
    let r = t - prm.a;
    let i = wall[r];
    xhi[i] = wrec[2u * r];
    xlo[i] = wrec[2u * r + 1u];
}
"#,
};

/// A pair stage's own inputs `uhi` and `aux` (`prm.b` records per particle) of every
/// particle, from the fluid particles' (`pin`, two records each in their order, uploaded:
/// `uhi` and the first of `aux`; a fluid particle's further records of `aux` are read by no
/// kernel and are cleared) and the boundary particles' data kept on the device (`winp`,
/// three records each in their order: the velocity's f32 rounding, its remainder, and the
/// wall normal with the depth outside the tank in w), laid out as the stage's kernel reads
/// a wall (`prm.c`): 0, the velocity's remainder in `aux[b i]`; 1, the remainder there and
/// the normal and depth in `aux[b i + 1]`. A wall's `uhi` is its velocity's rounding, and
/// every slot not named is zero.
pub const SCATTER_INPUTS: KernelSource = KernelSource {
    name: "scatter_inputs",
    body: r#"
@group(0) @binding(1) var<storage, read> fluid: array<u32>;
@group(0) @binding(2) var<storage, read> wall: array<u32>;
@group(0) @binding(3) var<storage, read> pin: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> winp: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> uhi: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> aux: array<vec4<f32>>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let t = index(g, nw);
    if (t >= prm.n) { return; }
    let per = prm.b;
    if (t < prm.a) {
        let i = fluid[t];
        uhi[i] = pin[2u * t];
        aux[per * i] = pin[2u * t + 1u];
        for (var k = 1u; k < per; k = k + 1u) { aux[per * i + k] = vec4<f32>(0.0); }
        return;
    }
    let r = t - prm.a;
    let i = wall[r];
    uhi[i] = vec4<f32>(winp[3u * r].xyz, 0.0);
    for (var k = 0u; k < per; k = k + 1u) { aux[per * i + k] = vec4<f32>(0.0); }
    aux[per * i] = vec4<f32>(winp[3u * r + 1u].xyz, 0.0);
    if (prm.c == 1u) { aux[per * i + 1u] = winp[3u * r + 2u]; }
}
"#,
};

/// The fourth words of the fluid particles' two input records (`pin`: one pair per fluid
/// particle in their order), written into `uhi` and the first of `prm.b` records of `aux`
/// where the rest of the stage's inputs are on the device already
/// (`PairArrays::upload_inputs`: the gradient's pressures beside the PPE's u*).
pub const SCATTER_W: KernelSource = KernelSource {
    name: "scatter_w",
    body: r#"
@group(0) @binding(1) var<storage, read> fluid: array<u32>;
@group(0) @binding(2) var<storage, read> pin: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read_write> uhi: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> aux: array<vec4<f32>>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let t = index(g, nw);
    if (t >= prm.n) { return; }
    let i = fluid[t];
    uhi[i].w = pin[t].x;
    aux[prm.b * i].w = pin[t].y;
}
"#,
};

/// The fluid particles' results of a pair stage, `src` (`prm.a` words per particle), packed
/// into `dst` in the fluid particles' order ([`FLUID_INDEX`]): every pair stage's result is
/// zero for a boundary particle, so only the fluid particles' come back (`prm.n` of them),
/// and of each, the first `prm.b` words of each of its first `prm.c` four-word records (a
/// vector's `dim` words, without the padding; `prm.c` = 1 and `prm.b` = `prm.a`: all of a
/// scalar stage's words).
pub const GATHER_FLUID: KernelSource = KernelSource {
    name: "gather_fluid",
    body: r#"
@group(0) @binding(1) var<storage, read> fluid: array<u32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;
@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(num_workgroups) nw: vec3<u32>) {
    let r = index(g, nw);
    if (r >= prm.n) { return; }
    let i = fluid[r];
    let per = prm.b * prm.c;
    for (var q = 0u; q < prm.c; q = q + 1u) {
        for (var k = 0u; k < prm.b; k = k + 1u) {
            dst[r * per + q * prm.b + k] = src[i * prm.a + 4u * q + k];
        }
    }
}
"#,
};

pub const ALL: [&KernelSource; 50] = [
    &SPMV,
    &SPMV_SELL,
    &SPMV_VECTOR,
    &DOT_PARTIAL,
    &DOT_FINAL,
    &CG_UPDATE,
    &CG_DIRECTION,
    &CG_SCALARS,
    &SCALE,
    &REMOVE_MEAN,
    &JACOBI_UPDATE,
    &RESTRICT,
    &PROLONG_ADD,
    &GALERKIN_LEVEL1,
    &GALERKIN_ROWS,
    &CELL_MAPS,
    &INVERSE_DIAGONAL,
    &DENSE_MATVEC,
    &AXPY,
    &NEIGHBOURS,
    &CELL_OFFSETS,
    &CELL_RUNS,
    &CELL_COUNT,
    &CELL_SCATTER,
    &SCAN,
    &PPE_MATRIX_FREE,
    &PPE_ROW_LENGTHS,
    &PPE_ASSEMBLE,
    &PPE_ASSEMBLE_F64,
    &RESIDUAL_F64,
    &DOT_F64_PARTIAL,
    &SCALE_F64_TO_F32,
    &AXPY_F32_INTO_F64,
    &PPE_COEFFICIENTS,
    &PPE_SOURCE,
    &PRESSURE_GRADIENT,
    &KERNEL_DENSITY,
    &VISCOSITY,
    &SHIFTING,
    &ANCHOR_LABELS,
    &ANCHOR_SWEEP,
    &ANCHOR_COLLECT,
    &VELOCITY_DIVERGENCE,
    &FLUID_INDEX,
    &UNKNOWN_CODES,
    &PREFIX_SUM,
    &SCATTER_RECORDS,
    &SCATTER_INPUTS,
    &GATHER_FLUID,
    &SCATTER_W,
];

pub fn source(k: &KernelSource) -> String {
    format!("{HEADER}\n{}", k.body)
}
