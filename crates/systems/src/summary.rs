//! `summary.json`: what a run did, in figures.

use crate::pressure_solve::PressureSolverRes;
use crate::{ParticleCounts, Simulation};
use serde::Serialize;
use sim_core::prelude::*;
use std::collections::BTreeMap;

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// "completed", or what stopped the run.
    pub status: String,
    pub case: String,
    /// "isph" or "wcsph".
    pub scheme: String,
    pub dimension: usize,
    pub particles: ParticleCounts,
    pub steps: u64,
    pub sim_time_s: f64,
    pub wall_time_s: f64,
    pub stage_wall_time_s: BTreeMap<String, f64>,
    /// Gather, scatter and cell-entity updates (inside neighbour_search and output).
    pub ecs_bookkeeping_s: f64,
    pub us_per_particle_step: f64,
    pub solver: String,
    /// Where the kernels ran: "cpu", or `"gpu: <adapter> (<driver>, <API>, <device type>)"`.
    pub backend: String,
    /// Device memory held at the end by the pressure solver and the backend (the corrector's
    /// arrays), bytes (0 on the CPU).
    pub device_bytes: u64,
    /// GPU solves: where the pressure-solve time went (absent on the CPU).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub device_solve: Option<DeviceSolveSummary>,
    /// GPU backends: the bytes each stage wrote to the device and read back over the run
    /// (absent on the CPU). The device's count is one per process, so a process that runs
    /// other device work at the same time adds its bytes too.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_link_bytes: Option<BTreeMap<String, LinkBytes>>,
    /// GPU backends: of each stage's wall time, the seconds spent inside the device's
    /// submits and readback waits (absent on the CPU); the rest is the host's own work.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub device_wait_s: Option<BTreeMap<String, f64>>,
    pub solver_iterations_mean: f64,
    pub solver_iterations_max: u64,
    pub solver_failures: u64,
    /// Solves whose preconditioner lost positive definiteness and finished with Jacobi-PCG.
    pub preconditioner_fallbacks: u64,
    /// Wall time of the preconditioner builds (multigrid hierarchy, every step), s; part of
    /// the pressure_solve stage.
    pub preconditioner_setup_s: f64,
    pub last_dt_s: f64,
    /// Largest fluid speed and fluid kinetic energy after the last step.
    pub final_max_speed_m_s: f64,
    pub final_kinetic_energy_j: f64,
    pub wall_guard_events: u64,
    /// Smallest distance between two fluid neighbours after the last step, over the initial
    /// spacing: particle clumping (the pairing of tensile instability) shows as a small value.
    pub min_pair_distance_over_spacing: f64,
    /// Where that pair is (the midpoint, m), and whether one of the two is a free-surface
    /// particle: free-surface particles carry the Dirichlet pressure p = 0, so two of them
    /// that meet (splash drops, a jet closing over a cavity) feel no pressure between them.
    pub min_pair_midpoint_m: Vec<f64>,
    pub min_pair_on_free_surface: bool,
    /// The smallest distance between two fluid neighbours that are both off the free
    /// surface, where the pressure acts between them (the pairing of tensile instability),
    /// over the initial spacing.
    pub min_interior_pair_distance_over_spacing: f64,
    pub peak_rss_bytes: u64,
    pub bytes_per_particle: f64,
    /// Wall time spent writing frames, time series and checkpoints (outside the stages), s.
    pub output_wall_time_s: f64,
    /// Scalars that systems logged (`ParticleFields::set_scalar`), after the last step: the
    /// errors against closed forms among them.
    pub scalars: BTreeMap<String, f64>,
}

/// Bytes that crossed between host and device in one stage, summed over the run.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct LinkBytes {
    pub to_device: u64,
    pub to_host: u64,
}

/// Where a GPU pressure solve spends its time, summed over the run, s.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct DeviceSolveSummary {
    /// Matrix and hierarchy uploads.
    pub upload_s: f64,
    /// Device iterations with the scalar readbacks.
    pub iterate_s: f64,
    /// f64 residuals and corrections on the host.
    pub host_refinement_s: f64,
    pub refinement_passes_mean: f64,
}

impl Summary {
    pub fn collect(sim: &Simulation, case_name: &str, status: String, wall_time_s: f64) -> Summary {
        let w = &sim.world;
        let timers = w.resource::<StageTimers>();
        let stats = w.resource::<SolverStats>();
        let clock = w.resource::<SimClock>();
        let counts = sim.particle_counts;
        let stage_wall_time_s = Stage::ALL
            .iter()
            .map(|s| (s.name().to_string(), timers.seconds[*s as usize]))
            .collect();
        let particle_steps = (counts.fluid as f64) * (clock.step.max(1) as f64);
        let pairs = if sim.dimension == 2 {
            closest_pairs::<DVec2>(sim)
        } else {
            closest_pairs::<DVec3>(sim)
        };
        Summary {
            status,
            case: case_name.to_string(),
            scheme: if sim.dimension == 2 {
                w.resource::<SimParams<DVec2>>().scheme.name()
            } else {
                w.resource::<SimParams<DVec3>>().scheme.name()
            }
            .to_string(),
            dimension: sim.dimension,
            particles: counts,
            steps: clock.step,
            sim_time_s: clock.time_s,
            wall_time_s,
            stage_wall_time_s,
            ecs_bookkeeping_s: timers.ecs_sync_s,
            us_per_particle_step: timers.total_s() * 1e6 / particle_steps,
            solver: w.resource::<PressureSolverRes>().0.name(),
            backend: match w.resource::<gpu::Backend>().device() {
                Some(ctx) => format!("gpu: {}", ctx.describe()),
                None => w.resource::<gpu::Backend>().name().to_string(),
            },
            device_bytes: (w.resource::<PressureSolverRes>().0.device_bytes()
                + w.resource::<gpu::Backend>().device_bytes()) as u64,
            host_link_bytes: w.resource::<gpu::Backend>().device().map(|_| {
                Stage::ALL
                    .iter()
                    .map(|s| {
                        let [to_device, to_host] = timers.link_bytes[*s as usize];
                        (s.name().to_string(), LinkBytes { to_device, to_host })
                    })
                    .collect()
            }),
            device_wait_s: w.resource::<gpu::Backend>().device().map(|_| {
                Stage::ALL
                    .iter()
                    .map(|s| (s.name().to_string(), timers.device_wait_s[*s as usize]))
                    .collect()
            }),
            device_solve: (stats.refinement_passes > 0).then(|| DeviceSolveSummary {
                upload_s: stats.device_upload_s,
                iterate_s: stats.device_iterate_s,
                host_refinement_s: stats.host_refinement_s,
                refinement_passes_mean: stats.refinement_passes as f64 / stats.solves.max(1) as f64,
            }),
            solver_iterations_mean: if stats.solves > 0 {
                stats.iterations_total as f64 / stats.solves as f64
            } else {
                0.0
            },
            solver_iterations_max: stats.iterations_max,
            solver_failures: stats.failures,
            preconditioner_fallbacks: stats.preconditioner_fallbacks,
            preconditioner_setup_s: stats.preconditioner_setup_s,
            last_dt_s: clock.dt_s,
            final_max_speed_m_s: w.resource::<StepDiagnostics>().max_speed_m_s,
            final_kinetic_energy_j: w.resource::<StepDiagnostics>().kinetic_energy_j,
            wall_guard_events: w.resource::<WallGuard>().events,
            min_pair_distance_over_spacing: pairs.all_over_spacing,
            min_pair_midpoint_m: pairs.all_midpoint_m,
            min_pair_on_free_surface: pairs.all_on_free_surface,
            min_interior_pair_distance_over_spacing: pairs.interior_over_spacing,
            peak_rss_bytes: peak_rss_bytes(),
            bytes_per_particle: sim.memory_bytes() as f64 / counts.total().max(1) as f64,
            output_wall_time_s: 0.0,
            scalars: w
                .resource::<ParticleFields>()
                .scalars
                .iter()
                .cloned()
                .collect(),
        }
    }
}

/// The closest fluid pairs after the last step (see the `Summary` fields).
struct ClosestPairs {
    all_over_spacing: f64,
    all_midpoint_m: Vec<f64>,
    all_on_free_surface: bool,
    interior_over_spacing: f64,
}

fn closest_pairs<V: Vector>(sim: &Simulation) -> ClosestPairs {
    let w = &sim.world;
    let a = w.resource::<ParticleArrays<V>>();
    let list = w.resource::<NeighbourList>();
    let params = w.resource::<SimParams<V>>();
    let mut out = ClosestPairs {
        all_over_spacing: f64::NAN,
        all_midpoint_m: Vec::new(),
        all_on_free_surface: false,
        interior_over_spacing: f64::NAN,
    };
    if list.start.len() != a.len() + 1 {
        return out;
    }
    let (mut all, mut interior) = (f64::INFINITY, f64::INFINITY);
    let mut closest = None;
    for i in (0..a.len()).filter(|&i| a.kind[i].is_fluid()) {
        for &j in list.of(i) {
            let j = j as usize;
            if !a.kind[j].is_fluid() {
                continue;
            }
            let rij = params.separation(a.position[i], a.position[j]);
            let d = rij.norm();
            if d < all {
                all = d;
                closest = Some((i, j, rij));
            }
            if !a.free_surface[i] && !a.free_surface[j] {
                interior = interior.min(d);
            }
        }
    }
    out.all_over_spacing = all / params.spacing_m;
    out.interior_over_spacing = interior / params.spacing_m;
    if let Some((i, j, rij)) = closest {
        // r_ij = r_i - r_j (nearest image): the midpoint is r_i - r_ij / 2.
        out.all_midpoint_m = (a.position[i] - rij * 0.5).to_vec();
        out.all_on_free_surface = a.free_surface[i] || a.free_surface[j];
    }
    out
}

/// Peak resident set size of this process (Linux VmHWM), 0 where unavailable.
pub fn peak_rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|kb| kb.parse::<u64>().ok())
            })
        })
        .map_or(0, |kb| kb * 1024)
}
