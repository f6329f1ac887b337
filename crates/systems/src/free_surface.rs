//! Kernel-sum density and free-surface detection: a fluid particle whose density is below
//! `free_surface_threshold` times the lattice reference density misses part of its kernel
//! support, so it lies on the free surface and gets the Dirichlet condition p = 0.

use bevy_ecs::prelude::*;
use gpu::Backend;
use rayon::prelude::*;
use sim_core::case::{GpuOptions, StagePlace};
use sim_core::prelude::*;
use std::time::Instant;

#[allow(clippy::too_many_arguments)]
pub fn detect_free_surface<V: Vector>(
    mut arrays: ResMut<ParticleArrays<V>>,
    list: Res<NeighbourList>,
    params: Res<SimParams<V>>,
    backend: Res<Backend>,
    gpu_options: Res<GpuOptions>,
    grid: Res<GridIndex>,
    clock: Res<SimClock>,
    mut fault: ResMut<RunFault>,
    mut diag: ResMut<StepDiagnostics>,
    mut timers: ResMut<StageTimers>,
    mut kept_sums: Local<Vec<f64>>,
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
    // The neighbours' kernel sum from the device (`gpu.free_surface`), in units of the
    // kernel's normalisation W(0); `None`: the host sums in f64.
    let device_sums = if gpu_options.free_surface == StagePlace::Device {
        backend_kernel_sums(
            &backend,
            a,
            &list,
            &params,
            grid.grid.origin_m,
            &mut kept_sums,
        )
    } else {
        None
    };
    let device_sums = match device_sums {
        Some(Ok(())) => Some(&*kept_sums),
        Some(Err(e)) => {
            let what = "kernel-sum density";
            crate::fault::report_device(&mut fault, &clock, "free surface", what, &e);
            return;
        }
        None => None,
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
    let w0 = kernel.w(0.0);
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
            let sum = match &device_sums {
                // W_ij = W(0) (1 - q)^4 (1 + 4 q) for the Wendland C2 kernel.
                Some(s) => w0 + w0 * s[i],
                None => {
                    let mut sum = w0;
                    for &j in list.of(i) {
                        sum += kernel.w(params.separation(pos[i], pos[j as usize]).norm());
                    }
                    sum
                }
            };
            // Uniform mass: rho = m sum_j W_ij.
            *rho = rho0 * params.particle_volume_m * sum;
            *fs = *rho < threshold;
        });
    // The search for detached fluid goes with the kernel sum: on the device where it ran
    // there (it reads the device's list, so the list's index stays there), else here.
    let on_device = device_sums.is_some();
    match anchor_on_backend(a, &list, &backend, on_device) {
        Ok(anchored) => diag.detached_search_passes = anchored.device_passes,
        Err(e) => {
            let what = "detached fluid";
            crate::fault::report_device(&mut fault, &clock, "free surface", what, &e);
            return;
        }
    }
    diag.free_surface_particles = a.free_surface.iter().filter(|f| **f).count();
    timers.add(Stage::PpeAssembly, start);
}

/// The neighbours' kernel sums sum_j (1 - q_ij)^4 (1 + 4 q_ij) of every particle from the
/// backend where it computes them (the GPU backend, kernel `kernel_density`) into `out`
/// (the caller's, kept between steps), or `None` where the host does.
pub fn backend_kernel_sums<V: Vector>(
    backend: &Backend,
    a: &ParticleArrays<V>,
    list: &NeighbourList,
    params: &SimParams<V>,
    origin_m: [f64; 3],
    out: &mut Vec<f64>,
) -> Option<Result<(), gpu::GpuError>> {
    let q = gpu::DensityQuery {
        particles: crate::device_stages::pair_particles(a, list, params, origin_m),
    };
    backend.kernel_sums_into(&q, out)
}

/// What [`anchor_on_backend`] did: the particles it marked, and the device search's sweep
/// passes (0 where the host searched).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Anchored {
    pub marked: usize,
    pub device_passes: usize,
}

/// [`anchor_detached_groups`] on the backend where `on_device` and the backend searches
/// (the GPU backend: [`gpu::ComputeBackend::detached_fluid`]), else on the host. Both mark
/// the same particles.
pub fn anchor_on_backend<V: Vector>(
    a: &mut ParticleArrays<V>,
    list: &NeighbourList,
    backend: &Backend,
    on_device: bool,
) -> Result<Anchored, gpu::GpuError> {
    let kind = &a.kind;
    let any_surface = a
        .free_surface
        .par_iter()
        .enumerate()
        .any(|(i, &fs)| fs && kind[i].is_fluid());
    if !any_surface {
        // A closed domain: nothing is anchored (see anchor_detached_groups).
        return Ok(Anchored {
            marked: 0,
            device_passes: 0,
        });
    }
    let found = if on_device {
        backend.detached_fluid(&gpu::DetachedQuery {
            kind: &a.kind,
            free_surface: &a.free_surface,
            neighbours: list,
        })
    } else {
        None
    };
    match found {
        Some(found) => {
            let found = found?;
            for &i in &found.particles {
                a.free_surface[i as usize] = true;
            }
            Ok(Anchored {
                marked: found.particles.len(),
                device_passes: found.passes,
            })
        }
        None => Ok(Anchored {
            marked: anchor_detached_groups(a, list),
            device_passes: 0,
        }),
    }
}

/// The fluid particles joined to a free-surface particle by a path of fluid neighbours are
/// found; every fluid particle that is not is marked free surface. Returns how many were
/// marked.
///
/// The set reached is the closure of the free surface, so any order of search gives the
/// same one. It is found in two parts:
/// - a sweep against the Morton order, on all threads in chunks: a particle is reached
///   when a neighbour already is, and its list is read backwards (the neighbour cells
///   above it first), so it stops at the first reached neighbour. The Morton code grows
///   with each coordinate, so the sweep carries the surface down paths along which no
///   coordinate grows from cell to cell: a water column in one pass, a few entries read
///   per particle (a breadth-first search reads every reached particle's whole list);
/// - what the sweep missed (paths that rise again, chunks swept before the chunk above
///   them was done, detached groups): every particle still unreached that has a reached
///   neighbour seeds a breadth-first search, level by level, each level's frontier on all
///   threads (a particle is claimed by whichever thread first swaps its flag). A particle
///   next to a reached one is then reached: either it had the neighbour when it was
///   checked, or the neighbour was reached after that, as a seed or in the search, and
///   read its list.
pub fn anchor_detached_groups<V: Vector>(a: &mut ParticleArrays<V>, list: &NeighbourList) -> usize {
    use std::sync::atomic::{AtomicBool, Ordering::Relaxed};
    let n = a.len();
    let kind = &a.kind;
    let reached: Vec<AtomicBool> = (0..n)
        .into_par_iter()
        .map(|i| AtomicBool::new(kind[i].is_fluid() && a.free_surface[i]))
        .collect();
    if !reached.par_iter().any(|r| r.load(Relaxed)) {
        // No free surface anywhere: a closed domain (periodic box, filled tank). The PPE
        // then has no Dirichlet condition and is solved up to a constant (see ppe_assembly).
        return 0;
    }
    let fluid_reached = |j: u32| kind[j as usize].is_fluid() && reached[j as usize].load(Relaxed);
    (0..n)
        .into_par_iter()
        .rev()
        .with_min_len(4096)
        .for_each(|i| {
            if kind[i].is_fluid()
                && !reached[i].load(Relaxed)
                && list.of(i).iter().rev().any(|&j| fluid_reached(j))
            {
                reached[i].store(true, Relaxed);
            }
        });
    let mut frontier: Vec<u32> = (0..n as u32)
        .into_par_iter()
        .filter(|&i| {
            let i = i as usize;
            kind[i].is_fluid()
                && !reached[i].load(Relaxed)
                && list.of(i).iter().any(|&j| fluid_reached(j))
        })
        .collect();
    frontier
        .iter()
        .for_each(|&i| reached[i as usize].store(true, Relaxed));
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
