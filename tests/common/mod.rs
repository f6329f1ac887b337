//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod rrd;
mod temp_dir;

#[allow(unused_imports)]
pub use temp_dir::{temp_dir, TempDir};

use isph::prelude::*;
use std::path::{Path, PathBuf};

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn case_path(name: &str) -> PathBuf {
    repo_root().join("assets/cases").join(name)
}

/// `../shared/validation/FILE` beside the project checkout (read in place, never copied).
pub fn validation_file(name: &str) -> PathBuf {
    repo_root().join("../shared/validation").join(name)
}

pub fn load_case(name: &str, overrides: &[&str]) -> Case {
    let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    Case::load_with_overrides(&case_path(name), &o).expect("case loads")
}

/// Read a probes.csv: header names and rows.
pub fn read_probes(path: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(path).expect("probes.csv");
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .expect("header")
        .split(',')
        .map(String::from)
        .collect();
    let rows = lines
        .map(|l| {
            l.split(',')
                .map(|v| v.parse::<f64>().expect("number"))
                .collect()
        })
        .collect();
    (header, rows)
}

/// Linear interpolation of column `col` at time `t` (rows sorted by time).
pub fn interpolate(rows: &[Vec<f64>], col: usize, t: f64) -> Option<f64> {
    let k = rows.iter().position(|r| r[0] >= t)?;
    if k == 0 {
        return Some(rows[0][col]);
    }
    let (a, b) = (&rows[k - 1], &rows[k]);
    Some(a[col] + (b[col] - a[col]) * (t - a[0]) / (b[0] - a[0]))
}

/// Particles at `points` (`wall[i]`: a wall particle; `surface[i]`: flagged free surface)
/// with their neighbour list within `radius` by brute force (fluid particles only hold one,
/// as in the schedule).
pub fn anchor_scene(
    points: &[[f64; 2]],
    wall: &[bool],
    surface: &[bool],
    radius: f64,
) -> (ParticleArrays<DVec2>, NeighbourList) {
    let n = points.len();
    let a = ParticleArrays::<DVec2> {
        position: points.iter().map(|p| DVec2::new(p[0], p[1])).collect(),
        kind: wall
            .iter()
            .map(|&w| {
                if w {
                    ParticleKind::Wall
                } else {
                    ParticleKind::Fluid
                }
            })
            .collect(),
        free_surface: surface.to_vec(),
        ..Default::default()
    };
    let (mut start, mut index) = (vec![0u32], Vec::new());
    for i in 0..n {
        if !wall[i] {
            for j in 0..n {
                if j != i && a.position[i].distance(a.position[j]) < radius {
                    index.push(j as u32);
                }
            }
        }
        start.push(index.len() as u32);
    }
    (a, NeighbourList::from_parts(start, index))
}

/// Reproducible uniform numbers in [0, 1) from `seed` (xorshift64), without a dependency.
pub fn xorshift(seed: u64) -> impl FnMut() -> f64 {
    let mut state = seed;
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    }
}
