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
///
/// The search goes level by level, each level's frontier on all threads (a particle is
/// claimed by whichever thread first swaps its flag): the set reached, and so the result,
/// does not depend on the order, and no serial pass over the neighbour list is left.
pub fn anchor_detached_groups<V: Vector>(a: &mut ParticleArrays<V>, list: &NeighbourList) -> usize {
    use std::sync::atomic::{AtomicBool, Ordering::Relaxed};
    let n = a.len();
    let kind = &a.kind;
    let reached: Vec<AtomicBool> = (0..n)
        .into_par_iter()
        .map(|i| AtomicBool::new(kind[i].is_fluid() && a.free_surface[i]))
        .collect();
    let mut frontier: Vec<u32> = (0..n as u32)
        .into_par_iter()
        .filter(|&i| reached[i as usize].load(Relaxed))
        .collect();
    if frontier.is_empty() {
        // No free surface anywhere: a closed domain (periodic box, filled tank). The PPE
        // then has no Dirichlet condition and is solved up to a constant (see ppe_assembly).
        return 0;
    }
    // Each chunk of the frontier collects what it claims; the chunks' lists are then joined
    // in order (a flat parallel collect was a fifth slower).
    let mut next: Vec<u32> = Vec::new();
    while !frontier.is_empty() {
        let parts: Vec<Vec<u32>> = frontier
            .par_chunks(1024)
            .map(|chunk| {
                let mut out = Vec::new();
                for &i in chunk {
                    for &j in list.of(i as usize) {
                        let r = &reached[j as usize];
                        if kind[j as usize].is_fluid() && !r.load(Relaxed) && !r.swap(true, Relaxed)
                        {
                            out.push(j);
                        }
                    }
                }
                out
            })
            .collect();
        next.clear();
        for p in &parts {
            next.extend_from_slice(p);
        }
        std::mem::swap(&mut frontier, &mut next);
    }
    a.free_surface
        .par_iter_mut()
        .enumerate()
        .filter(|(i, fs)| kind[*i].is_fluid() && !**fs && !reached[*i].load(Relaxed))
        .map(|(_, fs)| *fs = true)
        .count()
}
