//! Pressure solve: the case's solver on the assembled PPE, warm-started from the pressure of
//! the previous step (carried by each particle through the renumbering).

use crate::solver::{CellGeometry, PressureSolver, SolveError};
use bevy_ecs::prelude::*;
use gpu::Backend;
use rayon::prelude::*;
use sim_core::linalg::SystemMatrix;
use sim_core::prelude::*;
use std::time::Instant;

/// The pressure solver as a resource (chosen from the case; MGCG plugs in here).
#[derive(Resource)]
pub struct PressureSolverRes(pub Box<dyn PressureSolver>);

#[allow(clippy::too_many_arguments)]
pub fn solve_pressure<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    mut ppe: ResMut<PpeSystem>,
    mut solver: ResMut<PressureSolverRes>,
    list: Res<NeighbourList>,
    backend: Res<Backend>,
    grid_index: Res<GridIndex>,
    params: Res<SimParams<V>>,
    clock: Res<SimClock>,
    mut stats: ResMut<SolverStats>,
    mut fault: ResMut<RunFault>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let ppe = &mut *ppe;
    let a = &mut *arrays;
    ppe.solution.clear();
    ppe.solution.extend(
        ppe.particle_of_unknown
            .iter()
            .map(|&i| a.pressure[i as usize]),
    );
    if solver.0.wants_cells() {
        solver
            .0
            .set_geometry(cell_geometry(a, ppe, &grid_index.grid));
    }
    solver.0.set_closed_domain(ppe.closed_domain);
    // The positions are still those the system was assembled from (the corrector moves
    // them later), so a matrix-free operator sees the same pairs as the matrix.
    let result = if solver.0.wants_particles() {
        // The backend's device copy of the list, where it keeps one: the operator reads it
        // instead of uploading the list again.
        let resident = backend.resident_list(&list);
        // And the pair stages' records of these particles, where the PPE assembly left
        // them: the operator reads them instead of uploading its own positions.
        let records = backend.resident_records(&crate::device_stages::pair_particles(
            a,
            &list,
            &params,
            grid_index.grid.origin_m,
        ));
        with_ppe_particles(
            a,
            ppe,
            &list,
            resident.as_ref(),
            records.as_ref(),
            &grid_index.grid,
            &params,
            |p| solver.0.set_particles(p),
        )
    } else {
        Ok(())
    };
    // The host's matrix, or only the size of the one the device formed.
    let system = if ppe.host_matrix {
        SystemMatrix::Host(&ppe.matrix)
    } else {
        SystemMatrix::OnDevice {
            rows: ppe.rhs.len(),
        }
    };
    let result = result.and_then(|()| {
        solver
            .0
            .solve_system(system, &ppe.rhs, &mut ppe.solution, &**backend)
    });
    stats.solves += 1;
    stats.unknowns_last = ppe.rhs.len();
    if let Ok(info) | Err(SolveError::NoConvergence { info, .. }) = &result {
        stats.preconditioner_setup_s += info.preconditioner_setup_s;
        stats.device_upload_s += info.device_upload_s;
        stats.device_iterate_s += info.device_iterate_s;
        stats.host_refinement_s += info.host_refinement_s;
        stats.refinement_passes += info.refinement_passes as u64;
        stats.operator_list_uploads += info.operator_list_uploaded as u64;
        stats.operator_position_uploads += info.operator_positions_uploaded as u64;
        if info.fell_back_to_jacobi {
            stats.preconditioner_fallbacks += 1;
            eprintln!(
                "warning: step {}: the {} preconditioner lost positive definiteness; this step finished with Jacobi-PCG",
                clock.step + 1,
                solver.0.name()
            );
        }
    }
    let info = match result {
        Ok(info) => info,
        Err(SolveError::NoConvergence { info, tol }) => {
            stats.failures += 1;
            if params.on_solver_failure == FailurePolicy::Abort && fault.0.is_none() {
                fault.0 = Some(Fault {
                    step: clock.step + 1,
                    stage: "pressure_solve",
                    message: format!(
                        "pressure solve did not converge: relative residual {:.3e} after {} iterations (tolerance {tol:.1e}); \
                         raise solver.max_iter or set on_solver_failure: Warn",
                        info.relative_residual, info.iterations
                    ),
                });
            }
            info
        }
        Err(e) => {
            stats.failures += 1;
            if fault.0.is_none() {
                fault.0 = Some(Fault {
                    step: clock.step + 1,
                    stage: "pressure_solve",
                    message: e.to_string(),
                });
            }
            timers.add(Stage::PressureSolve, start);
            return;
        }
    };
    stats.iterations_total += info.iterations as u64;
    stats.iterations_max = stats.iterations_max.max(info.iterations as u64);
    stats.last_iterations = info.iterations as u64;
    stats.last_relative_residual = info.relative_residual;
    let offset = if ppe.closed_domain {
        // Pressure up to a constant: report the zero-mean one.
        ppe.solution.iter().sum::<f64>() / ppe.solution.len().max(1) as f64
    } else {
        0.0
    };
    // Each fluid particle takes its unknown's pressure, or the free surface's Dirichlet
    // p = 0, on all threads (one pass over every particle: 4 ms per step at 1 M serially).
    let (kind, unknown_of, solution) = (&a.kind, &ppe.unknown_of_particle, &ppe.solution);
    a.pressure.par_iter_mut().enumerate().for_each(|(i, p)| {
        if kind[i].is_fluid() {
            *p = match unknown_of[i] {
                crate::ppe_assembly::NOT_UNKNOWN => 0.0,
                u => solution[u as usize] - offset,
            };
        }
    });
    if let Some(i) = crate::fault::first_non_finite(&a.pressure) {
        crate::fault::report(&mut fault, &clock, "pressure_solve", a, i, "pressure");
    }
    timers.add(Stage::PressureSolve, start);
}

/// What an operator applied from the particles needs of the assembled system (the device's
/// matrix-free PPE operator): the sorted particles, the neighbour list and the unknowns.
pub fn with_ppe_particles<V: Vector, R>(
    a: &ParticleArrays<V>,
    ppe: &PpeSystem,
    list: &NeighbourList,
    resident_list: Option<&gpu::device::list::DeviceList>,
    resident_records: Option<&[gpu::device::DeviceArray; 2]>,
    grid: &CellGrid,
    params: &SimParams<V>,
    f: impl FnOnce(&gpu::device::operator::PpeParticles<'_>) -> R,
) -> R {
    let is_fluid: Vec<bool> = a.kind.iter().map(|k| k.is_fluid()).collect();
    f(&gpu::device::operator::PpeParticles {
        dim: V::DIM,
        positions_m: V::flatten(&a.position),
        origin_m: grid.origin_m,
        volumes_m3: &a.volume,
        is_fluid: &is_fluid,
        unknown_of_particle: &ppe.unknown_of_particle,
        particle_of_unknown: &ppe.particle_of_unknown,
        neighbours: list,
        resident_list,
        resident_records,
        support_m: params.kernel.support_m,
        kernel_c20: -params.kernel.dw_dr_over_r(0.0),
        eta2_m2: ppe.eta2_m2,
        diagonal_shift: ppe.diagonal_shift,
        host_matrix: ppe.host_matrix,
        periodic: params.periodic,
    })
}

/// Particles per task of [`cell_geometry`]. A fixed size, not the thread pool's splits, so
/// that the mean volume's partial sums and the runs of the cell lists (and so the result,
/// to the bit) do not depend on the thread count.
pub const GEOMETRY_CHUNK: usize = 8192;

/// The background cells of the unknowns, of the free-surface fluid and of the walls, on all
/// threads (it was one serial loop).
///
/// The free-surface and wall lists hold one (cell, particles) entry per run of such
/// particles in one cell within a task, in the particles' order: the particles are sorted
/// by cell, so a cell is one run, or two where a task's boundary splits it. At 240 k fluid
/// particles that is 25.5 k wall entries for 376 k wall and free-surface particles.
pub fn cell_geometry<V: Vector>(
    a: &ParticleArrays<V>,
    ppe: &PpeSystem,
    grid: &CellGrid,
) -> CellGeometry {
    // A particle mostly shares the last one's cell: keeping its coordinates saves the two
    // integer divisions of `coord_of_linear`.
    let coord = |last: &mut Option<(u32, [i32; 3])>, cell: u32| match *last {
        Some((c, xyz)) if c == cell => xyz,
        _ => {
            let xyz = grid.coord_of_linear(cell as usize);
            *last = Some((cell, xyz));
            xyz
        }
    };
    let mut g = CellGeometry {
        dimension: V::DIM,
        cell_size_m: grid.cell_size_m,
        ..Default::default()
    };
    let unknowns = &ppe.particle_of_unknown;
    unknowns
        .par_iter()
        .with_min_len(GEOMETRY_CHUNK)
        .map_init(|| None, |last, &i| coord(last, a.cell[i as usize]))
        .collect_into_vec(&mut g.cell_of_unknown);
    let partial_volumes: Vec<f64> = unknowns
        .par_chunks(GEOMETRY_CHUNK)
        .map(|c| c.iter().map(|&i| a.volume[i as usize]).sum::<f64>())
        .collect();
    g.particle_volume_m3 = partial_volumes.iter().sum::<f64>() / unknowns.len().max(1) as f64;

    type Runs = Vec<([i32; 3], u32)>;
    let n = a.len();
    let per_task: Vec<(Runs, Runs)> = (0..n.div_ceil(GEOMETRY_CHUNK))
        .into_par_iter()
        .map(|k| {
            let (mut free, mut walls) = (Vec::new(), Vec::new());
            let (mut free_cell, mut wall_cell) = (None, None);
            for i in k * GEOMETRY_CHUNK..((k + 1) * GEOMETRY_CHUNK).min(n) {
                if ppe.unknown_of_particle[i] != crate::ppe_assembly::NOT_UNKNOWN {
                    continue;
                }
                let (runs, last): (&mut Runs, _) = if a.kind[i].is_fluid() {
                    (&mut free, &mut free_cell)
                } else {
                    (&mut walls, &mut wall_cell)
                };
                match runs.last_mut() {
                    Some((_, count)) if *last == Some(a.cell[i]) => *count += 1,
                    _ => {
                        runs.push((grid.coord_of_linear(a.cell[i] as usize), 1));
                        *last = Some(a.cell[i]);
                    }
                }
            }
            (free, walls)
        })
        .collect();
    for (free, walls) in per_task {
        g.free_surface_cells.extend(free);
        g.wall_cells.extend(walls);
    }
    g
}
