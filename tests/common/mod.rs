//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod rrd;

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

pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("isph-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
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
