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
    pub peak_rss_bytes: u64,
    pub bytes_per_particle: f64,
    /// Wall time spent writing frames, time series and checkpoints (outside the stages), s.
    pub output_wall_time_s: f64,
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
        Summary {
            status,
            case: case_name.to_string(),
            dimension: sim.dimension,
            particles: counts,
            steps: clock.step,
            sim_time_s: clock.time_s,
            wall_time_s,
            stage_wall_time_s,
            ecs_bookkeeping_s: timers.ecs_sync_s,
            us_per_particle_step: timers.total_s() * 1e6 / particle_steps,
            solver: w.resource::<PressureSolverRes>().0.name(),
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
            peak_rss_bytes: peak_rss_bytes(),
            bytes_per_particle: sim.memory_bytes() as f64 / counts.total().max(1) as f64,
            output_wall_time_s: 0.0,
        }
    }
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
