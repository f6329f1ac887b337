//! GPU benchmark report (not a pass/fail test): dam_break_3d at 1M, 4M and the largest
//! fluid-particle count that fits the device, with CG and MGCG, on the GPU and the CPU
//! backend of the same machine. Prints per-stage time, microseconds per particle-step,
//! solver iterations per step and device memory per particle.
//!
//! `cargo run --release --bin gpu_bench [-- --particles 1e6,4e6,max] [--steps N]
//!  [--backends cpu,gpu] [--solvers cg,mgcg] [--spmv csr|sell|vector]
//!  [--operator auto|assembled|matrix-free|device-assembled] [--stages device|host]
//!  [--refinement device|host] [--sync-submits]`
//!
//! `--spmv` is the device solve's matrix layout (`gpu.spmv`); the product of every layout
//! is timed either way, on the PPE matrix of one step after the timed ones (at every count
//! but "max"). `--operator matrix-free` runs the device solve without the particle matrix
//! on the device (`gpu.operator: MatrixFree`).
//! `--stages host` computes the corrector's pressure gradient, the viscosity, the
//! shifting, the free-surface detection's kernel-sum density, the PPE assembly's pair
//! loops and the multigrid's level-1 Galerkin product on the host under the GPU backend
//! (`gpu.corrector`, `gpu.viscosity`, `gpu.shifting`, `gpu.free_surface`,
//! `gpu.ppe_assembly`, `gpu.galerkin`, `gpu.refinement: Host`; the default is the device).
//! `--refinement host` moves only the solve's f64 refinement residual to the host (which
//! then forms the PPE rows). The operator comparison runs on the system of one more step
//! after the timed ones, which keeps its PPE system (a dump: that step forms the host's rows
//! and copies the matrix), so that the row's memory figures are a run's without the dump;
//! not at "max", where the dump's matrix and its copy would not fit beside the run.
//!
//! Each row's host memory is the peak over that configuration alone (its set-up, warm-up and
//! timed steps; the process's high-water mark is reset before it): the peak resident set
//! (`peak RSS`, which on a software adapter includes the device's memory, since lavapipe's
//! device memory is host memory) and the peak of the Rust heap (`peak host heap`, counted by
//! this binary's allocator: the host's own arrays on any adapter, without the driver's).
//!
//! "max" is the largest count that fits both memories, from the bytes per particle measured
//! at the last GPU MGCG count before it: 90 % of the device memory (`--device-memory-gb`,
//! else what `nvidia-smi` reports) and 80 % of the host memory (/proc/meminfo, or the
//! control group's limit where lower), the host's share being that configuration's peak
//! resident memory per particle (or its heap's peak, where larger).
//! Timings from a software adapter (lavapipe) prove correctness only; the adapter is named
//! in the output.
//!
//! Each GPU row also splits the stages' time into the host's own work and the time spent
//! in the device's submits and readback waits: the host's share is what a faster device
//! does not shorten (the step's floor on a GPU machine, at that machine's host speed).
//! `--sync-submits` makes every submit wait, so the split is exact; a software adapter
//! always waits (its device work runs on the host's cores, and would otherwise be counted
//! as the host's wherever it overlaps host work).

use isph::gpu::{Backend, CpuBackend, WgpuBackend};
use isph::prelude::*;
use std::path::PathBuf;
use std::time::Instant;

/// The Rust heap's bytes in use and their peak, counted at every allocation (two relaxed
/// atomics each; a step allocates little, so this costs nothing the report can see).
mod heap {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

    pub struct Counting;
    static LIVE: AtomicUsize = AtomicUsize::new(0);
    static PEAK: AtomicUsize = AtomicUsize::new(0);

    fn grew(bytes: usize) {
        let live = LIVE.fetch_add(bytes, Relaxed) + bytes;
        PEAK.fetch_max(live, Relaxed);
    }

    // SAFETY: every call goes to the system allocator unchanged; the counts are only read
    // for the report.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            let p = unsafe { System.alloc(layout) };
            if !p.is_null() {
                grew(layout.size());
            }
            p
        }
        unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
            let p = unsafe { System.alloc_zeroed(layout) };
            if !p.is_null() {
                grew(layout.size());
            }
            p
        }
        unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
            LIVE.fetch_sub(layout.size(), Relaxed);
            unsafe { System.dealloc(p, layout) }
        }
        unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            let q = unsafe { System.realloc(p, layout, new_size) };
            if !q.is_null() {
                LIVE.fetch_sub(layout.size(), Relaxed);
                grew(new_size);
            }
            q
        }
    }

    /// The peak from now on starts at what is in use now.
    pub fn reset_peak() {
        PEAK.store(LIVE.load(Relaxed), Relaxed);
    }

    /// The most bytes in use at once since the last reset.
    pub fn peak_bytes() -> usize {
        PEAK.load(Relaxed)
    }
}

#[global_allocator]
static HEAP: heap::Counting = heap::Counting;

/// Fluid volume of dam_break_3d: a x 2a x a/2 with a = 0.146 m.
const FLUID_VOLUME_M3: f64 = 0.146 * 0.292 * 0.073;

fn case(
    spacing_m: f64,
    solver: &str,
    spmv: &str,
    operator: &str,
    stages: &str,
    refinement: &str,
) -> Case {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/cases/dam_break_3d.ron");
    let solver = match solver {
        "cg" => "Cg(tol: 1.0e-8, max_iter: 20000)",
        _ => "Mgcg(tol: 1.0e-8, max_iter: 1000, levels: 6)",
    };
    Case::load_with_overrides(
        &path,
        &[
            format!("spacing_m={spacing_m}"),
            format!("solver={solver}"),
            format!("gpu.spmv={spmv}"),
            format!("gpu.operator={operator}"),
            format!("gpu.corrector={stages}"),
            format!("gpu.viscosity={stages}"),
            format!("gpu.shifting={stages}"),
            format!("gpu.free_surface={stages}"),
            format!("gpu.ppe_assembly={stages}"),
            format!("gpu.galerkin={stages}"),
            format!("gpu.refinement={refinement}"),
        ],
    )
    .unwrap_or_else(|e| {
        // A count too small for the tank's geometry, say.
        eprintln!("error: {e}");
        std::process::exit(2)
    })
}

struct Row {
    device_bytes_per_particle: f64,
    host_bytes_per_particle: f64,
}

/// One configuration's timed steps, printed as a row; `None` (with the fault printed) where
/// a step stopped, as a count too large for the device's memory does.
/// `compare_operators`: after the row, one more step whose system the operator comparison
/// times (not at "max", which the dump's host matrix and its copy would not fit beside).
fn run(
    label: &str,
    case: &Case,
    backend: Backend,
    warmup: usize,
    steps: usize,
    compare_operators: bool,
) -> Option<Row> {
    let on_gpu = backend.device().is_some();
    // This configuration's peaks alone: the earlier ones' memory has been freed.
    heap::reset_peak();
    let rss_reset = reset_peak_rss();
    // The set-up (spawning the particles and cells, the schedule) is timed apart: at the
    // largest counts it is minutes of the device check's time limit.
    let setup = Instant::now();
    let mut sim = Simulation::with_backend(case, backend);
    sim.initialize().expect("schedule");
    let setup_s = setup.elapsed().as_secs_f64();
    let fluid_count = sim.particle_counts.fluid;
    let stopped = |f: Fault| {
        println!(
            "{label:<16} fluid {fluid_count:>9}  stopped at step {} in {}: {}",
            f.step, f.stage, f.message
        );
    };
    let warm = Instant::now();
    for _ in 0..warmup {
        if let Err(f) = sim.step() {
            stopped(f);
            return None;
        }
    }
    let warmup_s = warm.elapsed().as_secs_f64();
    let t0 = sim.world.resource::<StageTimers>().clone();
    let it0 = sim.world.resource::<SolverStats>().iterations_total;
    let wall = Instant::now();
    let mut detached_passes = 0;
    for _ in 0..steps {
        if let Err(f) = sim.step() {
            stopped(f);
            return None;
        }
        detached_passes += sim
            .world
            .resource::<StepDiagnostics>()
            .detached_search_passes;
    }
    let wall_s = wall.elapsed().as_secs_f64();
    let t1 = sim.world.resource::<StageTimers>().clone();
    let its = sim.world.resource::<SolverStats>().iterations_total - it0;
    let fluid = sim.particle_counts.fluid as f64;
    let total: f64 = Stage::ALL
        .iter()
        .map(|&s| t1.seconds[s as usize] - t0.seconds[s as usize])
        .sum();
    let solver = sim
        .world
        .resource::<isph::systems::pressure_solve::PressureSolverRes>();
    // The solver's arrays and the backend's (the corrector's gradient).
    let device_bytes = (solver.0.device_bytes()
        + sim.world.resource::<isph::gpu::Backend>().device_bytes()) as f64;
    let host_bytes = sim.memory_bytes() as f64;
    // This configuration's peak resident memory: what the host really needs per particle
    // (the resources' own count misses the transient buffers of the step; 3.6 kB against
    // 1.7 kB per particle at 1 M 3D). The largest count is sized from this one. Where the
    // high-water mark could not be reset, it is the process's since it started.
    let peak_rss = peak_rss_bytes().unwrap_or(host_bytes);
    let peak_heap = heap::peak_bytes() as f64;
    let stats = sim.world.resource::<SolverStats>();
    print!(
        "{label:<16} fluid {:>9}  us/particle-step {:>8.3}  it/step {:>7.1}  device B/particle {:>6.0}  host B/particle {:>6.0}  peak RSS B/particle {:>6.0}{}  peak host heap B/particle {:>6.0} |",
        fluid as usize,
        total * 1e6 / (fluid * steps as f64),
        its as f64 / steps as f64,
        device_bytes / fluid,
        host_bytes / fluid,
        peak_rss / fluid,
        if rss_reset { "" } else { " (process's)" },
        peak_heap / fluid,
    );
    // What crossed the host link in the timed steps, by stage: device-independent, so
    // lavapipe's count is a GPU's (a floor on the step's time at the link's bandwidth).
    let per = fluid * steps as f64;
    let link: Vec<[f64; 2]> = Stage::ALL
        .iter()
        .map(|&s| {
            [0, 1]
                .map(|k| (t1.link_bytes[s as usize][k] - t0.link_bytes[s as usize][k]) as f64 / per)
        })
        .collect();
    // Of each stage's time, the host's own work: the stage's wall less the time spent in
    // the device's submits and readback waits. A faster device does not shorten it, so on a
    // GPU machine it is the step's floor (on lavapipe the device's work is the same cores').
    let host_s: Vec<f64> = Stage::ALL
        .iter()
        .map(|&s| {
            let i = s as usize;
            let wall = t1.seconds[i] - t0.seconds[i];
            let wait = t1.device_wait_s[i] - t0.device_wait_s[i];
            (wall - wait).max(0.0)
        })
        .collect();
    if on_gpu {
        print!(
            " to device B/particle-step {:.0}  to host B/particle-step {:.0}  host's own work us/particle-step {:.3} |",
            link.iter().map(|l| l[0]).sum::<f64>(),
            link.iter().map(|l| l[1]).sum::<f64>(),
            host_s.iter().sum::<f64>() * 1e6 / per,
        );
    }
    if detached_passes > 0 {
        print!(
            " detached-fluid search: {:.1} passes/step |",
            detached_passes as f64 / steps as f64
        );
    }
    if stats.refinement_passes > 0 {
        // Over warm-up and timed steps alike.
        let solves = stats.solves.max(1) as f64;
        print!(
            " solve: set-up {:.1}ms upload {:.1}ms device {:.1}ms host-refine {:.1}ms passes {:.1} |",
            1e3 * stats.preconditioner_setup_s / solves,
            1e3 * stats.device_upload_s / solves,
            1e3 * stats.device_iterate_s / solves,
            1e3 * stats.host_refinement_s / solves,
            stats.refinement_passes as f64 / solves
        );
    }
    for s in Stage::ALL {
        print!(
            " {} {:.1}ms",
            s.name(),
            1e3 * (t1.seconds[s as usize] - t0.seconds[s as usize]) / steps as f64
        );
    }
    // Of the stages' time, the copies between the ECS components and the arrays (the
    // gather, the cells' update and the scatter).
    print!(
        " | ECS sync {:.1}ms",
        1e3 * (t1.ecs_sync_s - t0.ecs_sync_s) / steps as f64
    );
    println!(
        "  (wall {wall_s:.1} s, {steps} steps; set-up {setup_s:.1} s, warm-up {warmup_s:.1} s)"
    );
    if on_gpu {
        print!("  host link, B per particle-step to device / to host:");
        for (s, [up, down]) in Stage::ALL.iter().zip(&link) {
            print!(" {} {up:.0}/{down:.0}", s.name());
        }
        println!();
        print!("  host's own work, ms per step:");
        for (s, h) in Stage::ALL.iter().zip(&host_s) {
            print!(" {} {:.1}", s.name(), 1e3 * h / steps as f64);
        }
        println!();
        diagnostic_divergence_bytes(&sim);
    }
    if on_gpu && !compare_operators {
        println!("  operator comparison: not at max (the dump's host matrix would not fit beside the run)");
    } else if on_gpu {
        // One more step keeps its PPE system for the operator comparison: a dump forms the
        // host's rows, which a step of the device refinement does not, so it is not one of
        // the timed steps, and it comes after the row's memory was read.
        let next = sim.world.resource::<SimClock>().step + 1;
        sim.world
            .resource_mut::<isph::systems::ppe_assembly::PpeDumpRequest>()
            .0 = Some(next);
        match sim.step() {
            Ok(()) => operator_comparison(&sim),
            Err(f) => println!(
                "  operator comparison skipped: step {} stopped in {}: {}",
                f.step, f.stage, f.message
            ),
        }
    }
    Some(Row {
        device_bytes_per_particle: device_bytes / fluid,
        host_bytes_per_particle: peak_rss.max(peak_heap).max(host_bytes) / fluid,
    })
}

/// The report's options: every value is checked before anything runs, and a bad one stops
/// with clap's message naming the option and a non-zero exit.
#[derive(clap::Parser)]
#[command(
    about = "GPU benchmark report: dam_break_3d with CG and MGCG on the GPU and CPU backends"
)]
struct Args {
    /// Fluid-particle counts, comma-separated numbers, or `max` (the largest that fits,
    /// from the bytes per particle of a GPU MGCG count before it).
    #[arg(long, value_delimiter = ',', default_value = "1e6,4e6,max", value_parser = parse_count)]
    particles: Vec<String>,
    /// Timed steps per row.
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Untimed steps before them.
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    #[arg(long, value_delimiter = ',', default_value = "gpu,cpu", value_parser = ["gpu", "cpu"])]
    backends: Vec<String>,
    #[arg(long, value_delimiter = ',', default_value = "mgcg,cg", value_parser = ["mgcg", "cg"])]
    solvers: Vec<String>,
    /// The device solve's matrix layout (`gpu.spmv`; every layout's product is timed anyway).
    #[arg(long, default_value = "csr", value_parser = ["csr", "sell", "vector"])]
    spmv: String,
    /// The device solve's particle-level operator (`gpu.operator`; `auto`, the case's
    /// default, is `device-assembled` where the adapter and layout allow).
    #[arg(long, default_value = "auto", value_parser = ["auto", "assembled", "matrix-free", "device-assembled"])]
    operator: String,
    /// Where the corrector's gradient, the viscosity and the shifting run under the GPU
    /// backend (`gpu.corrector`, `gpu.viscosity`, `gpu.shifting`).
    #[arg(long, default_value = "device", value_parser = ["device", "host"])]
    stages: String,
    /// Where the device solve's f64 refinement takes its residual (`gpu.refinement`; also
    /// `host` under `--stages host`).
    #[arg(long, default_value = "device", value_parser = ["device", "host"])]
    refinement: String,
    /// Device memory for `max`, GB (else what nvidia-smi reports).
    #[arg(long, value_name = "GB")]
    device_memory_gb: Option<f64>,
    /// Make every device submit wait for its work, so that each stage's time splits exactly
    /// into the device's and the host's own (`GpuContext::set_sync_submits`). Always on for
    /// a software adapter, whose device work runs on the host's cores.
    #[arg(long)]
    sync_submits: bool,
}

/// A count: `max` or a positive number of fluid particles.
fn parse_count(s: &str) -> Result<String, String> {
    match s.parse::<f64>() {
        _ if s == "max" => Ok(s.to_string()),
        Ok(n) if n >= 1.0 && n.is_finite() => Ok(s.to_string()),
        _ => Err(format!(
            "`{s}` is neither a positive number of particles nor `max`"
        )),
    }
}

fn main() {
    let args = <Args as clap::Parser>::parse();
    let (steps, warmup) = (args.steps, args.warmup);
    let (backends, solvers) = (&args.backends, &args.solvers);
    let spmv = match args.spmv.as_str() {
        "sell" => "SlicedEll",
        "vector" => "VectorCsr",
        _ => "Csr",
    };
    let operator = match args.operator.as_str() {
        "matrix-free" => "MatrixFree",
        "device-assembled" => "DeviceAssembled",
        "assembled" => "Assembled",
        _ => "Auto",
    };
    let stages = match args.stages.as_str() {
        "host" => "Host",
        _ => "Device",
    };
    let refinement = match (stages, args.refinement.as_str()) {
        ("Host", _) | (_, "host") => "Host",
        _ => "Device",
    };
    let gpu = WgpuBackend::shared();
    match &gpu {
        Ok(g) => {
            let c = g.context();
            c.set_sync_submits(args.sync_submits || c.is_software());
            println!(
                "device: {}; largest storage binding {:.2} GB{}",
                c.describe(),
                c.max_binding_bytes() as f64 / 1e9,
                if c.is_software() {
                    " (software adapter: timings prove correctness only)"
                } else {
                    ""
                }
            );
        }
        Err(e) => println!("device: none ({e}); CPU rows only"),
    }
    println!("CPU threads: {}", rayon::current_num_threads());
    let device_memory_gb: Option<f64> = args.device_memory_gb.or_else(nvidia_smi_memory_gb);
    let mut measured: Option<Row> = None;
    let mut stopped = 0;
    for count in &args.particles {
        let n = if count == "max" {
            let (Some(row), Some(gb)) = (&measured, device_memory_gb) else {
                println!("max: needs a measured GPU MGCG count before it and the device memory (--device-memory-gb G)");
                continue;
            };
            let by_device = 0.9 * gb * 1e9 / row.device_bytes_per_particle.max(1.0);
            let host_gb = host_memory_bytes() / 1e9;
            let by_host = 0.8 * host_gb * 1e9 / row.host_bytes_per_particle.max(1.0);
            let n = by_device.min(by_host);
            println!(
                "max: {n:.3e} fluid particles (device {gb:.1} GB allows {by_device:.3e}, host {host_gb:.1} GB allows {by_host:.3e})"
            );
            n
        } else {
            count.parse::<f64>().expect("checked by parse_count")
        };
        let spacing_m = (FLUID_VOLUME_M3 / n).cbrt();
        for solver in solvers {
            let c = case(spacing_m, solver, spmv, operator, stages, refinement);
            for backend in backends {
                let label = format!("{backend} {solver}");
                let b = match backend.as_str() {
                    "gpu" => match &gpu {
                        Ok(_) => Backend(Box::new(WgpuBackend::shared().expect("device"))),
                        Err(_) => continue,
                    },
                    _ => Backend(Box::new(CpuBackend)),
                };
                let Some(row) = run(&label, &c, b, warmup, steps, count != "max") else {
                    stopped += 1;
                    continue;
                };
                // "max" is sized from the largest GPU MGCG count measured before it.
                if backend == "gpu" && solver == "mgcg" {
                    measured = Some(row);
                }
            }
        }
    }
    if stopped > 0 {
        eprintln!(
            "error: {stopped} configuration(s) stopped before their timed steps ended (above)"
        );
        std::process::exit(1);
    }
}

/// Total memory of the first NVIDIA GPU, GB, if nvidia-smi answers.
fn nvidia_smi_memory_gb() -> Option<f64> {
    let out = std::process::Command::new("nvidia-smi")
        .args(["--query-gpu=memory.total", "--format=csv,noheader,nounits"])
        .output()
        .ok()?;
    let mib: f64 = String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()?
        .trim()
        .parse()
        .ok()?;
    Some(mib * 1024.0 * 1024.0 / 1e9)
}

/// Reset this process's peak resident set to what it holds now (`/proc/self/clear_refs`,
/// Linux 4.0 and later); false where that is refused.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// VmHWM (peak resident set) of this process from /proc/self/status, bytes.
fn peak_rss_bytes() -> Option<f64> {
    std::fs::read_to_string("/proc/self/status")
        .ok()?
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse::<f64>()
        .ok()
        .map(|kb| kb * 1024.0)
}

/// The host memory this process may fill, bytes: MemTotal from /proc/meminfo (64 GB if
/// unreadable), or less where the process's control group has a lower limit (a container's:
/// cgroup v2 `memory.max`, v1 `memory.limit_in_bytes`), which "max" would otherwise overrun.
fn host_memory_bytes() -> f64 {
    let total = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("MemTotal:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(64e9, |kb| kb * 1024.0);
    // "max" (v2) and v1's unlimited value (near 2^63) do not parse or exceed the total.
    [
        "/sys/fs/cgroup/memory.max",
        "/sys/fs/cgroup/memory/memory.limit_in_bytes",
    ]
    .iter()
    .filter_map(|path| {
        std::fs::read_to_string(path)
            .ok()?
            .trim()
            .parse::<f64>()
            .ok()
    })
    .fold(total, f64::min)
}

/// What the run's per-step diagnostic max |div u| (the Rerun recording's scalar) moves
/// across the host link after the last step: on the device while the list's index is there,
/// against the index the host would fetch to sum it.
fn diagnostic_divergence_bytes(sim: &Simulation) {
    let ctx = isph::gpu::GpuContext::shared().expect("device");
    let list = sim.world.resource::<NeighbourList>();
    if list.index_on_host() {
        println!("  max |div u|: summed on the host (the step's index is already there)");
        return;
    }
    let fluid = sim.particle_counts.fluid as f64;
    let index_bytes = 4.0 * list.entries() as f64;
    let before = ctx.transferred();
    let div = isph::output::max_velocity_divergence::<DVec3>(sim);
    let moved = ctx.transferred() - before;
    println!(
        "  max |div u| {div:.3e} 1/s on the device: {:.0} B/fluid particle to device, {:.0} to host (the index it leaves there: {:.0} B/fluid particle)",
        moved.to_device_bytes as f64 / fluid,
        moved.to_host_bytes as f64 / fluid,
        index_bytes / fluid
    );
}

/// The PPE operator on the device, assembled (CSR, f32 values) against matrix-free (from
/// the particles and the neighbour list), on the system of the step after the timed ones
/// (its neighbour list and volumes are that step's too): time per product and the bytes
/// each keeps on the device.
fn operator_comparison(sim: &Simulation) {
    use isph::gpu::device::operator::{MatrixFreeOperator, PpeParticles};
    use isph::gpu::device::{time_launches, DeviceArray, DeviceMatrix, GpuContext, SpmvLayout};
    let ctx = GpuContext::shared().expect("device");
    let snap = sim
        .world
        .resource::<isph::systems::ppe_assembly::PpeSnapshot>();
    let params = sim.world.resource::<SimParams<DVec3>>();
    let a = &snap.matrix;
    let particle_of_unknown: Vec<u32> = (0..snap.unknown_of_particle.len() as u32)
        .filter(|&i| snap.unknown_of_particle[i as usize] != u32::MAX)
        .collect();
    let is_fluid: Vec<bool> = snap.kinds.iter().map(|k| k.is_fluid()).collect();
    let particles = PpeParticles {
        dim: 3,
        positions_m: &snap.positions_m,
        origin_m: sim.world.resource::<GridIndex>().grid.origin_m,
        volumes_m3: &sim.arrays::<DVec3>().volume,
        is_fluid: &is_fluid,
        unknown_of_particle: &snap.unknown_of_particle,
        particle_of_unknown: &particle_of_unknown,
        neighbours: sim.world.resource::<NeighbourList>(),
        resident_list: None,
        resident_records: None,
        support_m: params.kernel.support_m,
        kernel_c20: -params.kernel.dw_dr_over_r(0.0),
        eta2_m2: sim.world.resource::<PpeSystem>().eta2_m2,
        diagonal_shift: sim.world.resource::<PpeSystem>().diagonal_shift,
        host_matrix: true,
        periodic: params.periodic,
    };
    let mut op = MatrixFreeOperator::new();
    let layouts = [
        SpmvLayout::Csr,
        SpmvLayout::SlicedEll,
        SpmvLayout::VectorCsr,
    ];
    let mut matrices: Vec<DeviceMatrix> = layouts
        .iter()
        .map(|&l| DeviceMatrix::with_layout(l))
        .collect();
    let mut x = DeviceArray::new("x");
    let mut y = DeviceArray::new("y");
    let free_ready = op.upload(&ctx, &particles);
    let mut ready = x
        .upload_f64(&ctx, &vec![1.0; a.rows])
        .and_then(|_| y.reserve(&ctx, a.rows));
    let mut upload_ms = Vec::new();
    for m in &mut matrices {
        let t = Instant::now();
        ready = ready.and_then(|_| m.upload(&ctx, a));
        upload_ms.push(1e3 * t.elapsed().as_secs_f64());
    }
    if let Err(e) = ready {
        println!("  operator comparison skipped: {e}");
        return;
    }
    let repeats = 20;
    print!(
        "  PPE operator on the device, {} rows, {} nonzeros: ",
        a.rows,
        a.col.len()
    );
    match &free_ready {
        Ok(()) => {
            let (free, _u2): (Vec<_>, Vec<_>) =
                op.apply(&ctx, x.view(), y.view()).into_iter().unzip();
            // Once first: flushes the uploads and warms the pipeline.
            time_launches(&ctx, &free, 1).expect("matrix-free");
            let t_f = time_launches(&ctx, &free, repeats).expect("matrix-free");
            println!(
                "matrix-free {:.3} ms ({:.0} B/row held, {} index blocks)",
                1e3 * t_f,
                op.bytes() as f64 / a.rows as f64,
                op.block_count()
            );
        }
        Err(e) => println!("matrix-free not timed: {e}"),
    }
    if free_ready.is_ok() {
        // The same matrix formed on the device from the particles and the list (what
        // `gpu.operator: DeviceAssembled` does each step instead of the CSR upload below).
        let mut formed = DeviceMatrix::new();
        let t = Instant::now();
        let done = op
            .assemble(&ctx, &particles, &mut formed, None)
            .and_then(|()| time_launches(&ctx, &[], 1).map(|_| ()));
        match done {
            Ok(()) => println!(
                "    device-assembled CSR formed in {:.1} ms ({} nonzeros stored)",
                1e3 * t.elapsed().as_secs_f64(),
                formed.stored_entries()
            ),
            Err(e) => println!("    device-assembled not formed: {e}"),
        }
    }
    for ((m, layout), up_ms) in matrices.iter().zip(layouts).zip(upload_ms) {
        let (launches, _u): (Vec<_>, Vec<_>) = m.spmv(&ctx, x.view(), y.view()).into_iter().unzip();
        time_launches(&ctx, &launches, 1).expect("assembled");
        let t = time_launches(&ctx, &launches, repeats).expect("assembled");
        // The matrix's own traffic: values and columns of every stored entry, and the row
        // (or slice) starts; the vector reads hit the cache as far as the ordering allows.
        let stored = m.stored_entries() as f64;
        let starts = match layout {
            SpmvLayout::SlicedEll => a.rows.div_ceil(32),
            _ => a.rows,
        } as f64;
        let matrix_gb_s = (8.0 * stored + 4.0 * starts) / t / 1e9;
        println!(
            "    assembled {:<9} {:.3} ms  {:.1} GB/s of matrix  stored/nonzeros {:.3}  {:.0} B/row held  upload {:.1} ms",
            format!("{layout:?}"),
            1e3 * t,
            matrix_gb_s,
            stored / a.col.len() as f64,
            m.bytes() as f64 / a.rows as f64,
            up_ms
        );
    }
}
