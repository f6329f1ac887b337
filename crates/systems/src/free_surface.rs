//! Kernel-sum density and free-surface detection: a fluid particle whose density is below
//! `free_surface_threshold` times the lattice reference density misses part of its kernel
//! support, so it lies on the free surface and gets the Dirichlet condition p = 0.

use bevy_ecs::prelude::*;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::time::Instant;

pub fn detect_free_surface<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    mut diag: ResMut<StepDiagnostics>,
    mut timers: ResMut<StageTimers>,
) {
    let start = Instant::now();
    let a = &mut *arrays;
    let kernel = params.kernel;
    let rho0 = params.rest_density_kg_m3;
    let threshold = if params.fills_closed_domain {
        f64::NEG_INFINITY
    } else {
        params.free_surface_threshold * params.lattice_density_kg_m3
    };
    let (pos, kind) = (&a.position, &a.kind);
    // Under WCSPH the density is the continuity equation's state: the kernel sum only
    // flags the surface (for shifting and diagnostics) and is not kept.
    let keep_kernel_density = matches!(params.scheme, Scheme::Isph);
    let mut scratch = if keep_kernel_density {
        Vec::new()
    } else {
        vec![0.0; a.len()]
    };
    let density_out = if keep_kernel_density {
        &mut a.density
    } else {
        &mut scratch
    };
    density_out
        .par_iter_mut()
        .zip(a.free_surface.par_iter_mut())
        .enumerate()
        .for_each(|(i, (rho, fs))| {
            if !kind[i].is_fluid() {
                *rho = rho0;
                *fs = false;
                return;
            }
            let mut sum = kernel.w(0.0);
            for &j in list.of(i) {
                sum += kernel.w(params.separation(pos[i], pos[j as usize]).norm());
            }
            // Uniform mass: rho = m sum_j W_ij.
            *rho = rho0 * params.particle_volume_m * sum;
            *fs = *rho < threshold;
        });
    anchor_detached_groups(a, &list);
    diag.free_surface_particles = a.free_surface.iter().filter(|f| **f).count();
    timers.add(Stage::PpeAssembly, start);
}

/// Breadth-first search from the free-surface particles through fluid neighbours; every fluid
/// particle it does not reach is marked free surface. Returns how many were marked.
pub fn anchor_detached_groups<V: Vector>(a: &mut ParticleArrays<V>, list: &NeighbourList) -> usize {
    let n = a.len();
    let mut reached: Vec<bool> = (0..n)
        .map(|i| a.kind[i].is_fluid() && a.free_surface[i])
        .collect();
    let mut queue: std::collections::VecDeque<usize> = (0..n).filter(|&i| reached[i]).collect();
    if queue.is_empty() {
        // No free surface anywhere: a closed domain (periodic box, filled tank). The PPE
        // then has no Dirichlet condition and is solved up to a constant (see ppe_assembly).
        return 0;
    }
    while let Some(i) = queue.pop_front() {
        for &j in list.of(i) {
            let j = j as usize;
            if !reached[j] && a.kind[j].is_fluid() {
                reached[j] = true;
                queue.push_back(j);
            }
        }
    }
    let mut marked = 0;
    for i in 0..n {
        if a.kind[i].is_fluid() && !reached[i] {
            a.free_surface[i] = true;
            marked += 1;
        }
    }
    marked
}
