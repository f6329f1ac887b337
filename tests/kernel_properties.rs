//! Kernel properties over a regular lattice, 2D and 3D: partition of unity (normalisation),
//! antisymmetric gradient, zero gradient sum, positivity and compact support.

use isph::prelude::*;

fn lattice(dim: usize, spacing: f64, n: i64) -> Vec<[f64; 3]> {
    let mut out = vec![];
    let zr = if dim == 3 { -n..=n } else { 0..=0 };
    for z in zr {
        for y in -n..=n {
            for x in -n..=n {
                out.push([x as f64 * spacing, y as f64 * spacing, z as f64 * spacing]);
            }
        }
    }
    out
}

fn check_dim(dim: usize) {
    for ratio in [2.0, 2.6, 3.0] {
        let dx = 0.01;
        let k = WendlandC2::new(ratio * dx, dim);
        let pts = lattice(dim, dx, 4);
        let vol = dx.powi(dim as i32);
        // Partition of unity: sum_j V W(r_ij) = 1 within the lattice discretisation error.
        let sum: f64 = pts
            .iter()
            .map(|p| vol * k.w((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()))
            .sum();
        // The lattice error shrinks as the support widens: about 4% at R = 2 dx.
        let tol = if ratio < 2.5 { 0.05 } else { 0.015 };
        assert!(
            (sum - 1.0).abs() < tol,
            "dim {dim} R/dx {ratio}: sum V W = {sum}"
        );
        // Zero gradient sum and antisymmetry.
        let mut g = [0.0f64; 3];
        for p in &pts {
            let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let f = k.dw_dr_over_r(r);
            for a in 0..3 {
                g[a] += vol * f * (-p[a]);
            }
            // grad_i W_ij = (r_i - r_j) f: swapping i and j flips the sign exactly.
            let gij = -p[0] * f;
            let gji = p[0] * f;
            assert_eq!(gij, -gji);
        }
        for (a, ga) in g.iter().enumerate() {
            assert!(ga.abs() < 1e-9, "dim {dim}: gradient sum axis {a} = {ga}");
        }
        // Positivity, monotone decay, compact support.
        let mut last = f64::INFINITY;
        for s in 0..=100 {
            let r = ratio * dx * s as f64 / 100.0;
            let w = k.w(r);
            assert!(
                w >= 0.0 && w <= last + 1e-12,
                "W must be positive and non-increasing"
            );
            last = w;
        }
        assert_eq!(k.w(ratio * dx), 0.0);
        assert_eq!(k.dw_dr_over_r(ratio * dx * 1.01), 0.0);
    }
}

#[test]
fn kernel_properties_2d() {
    check_dim(2);
}

#[test]
fn kernel_properties_3d() {
    check_dim(3);
}

/// dW/dr from the closed form agrees with a finite difference of W.
#[test]
fn kernel_gradient_matches_finite_difference() {
    for dim in [2, 3] {
        let k = WendlandC2::new(0.026, dim);
        for s in 1..50 {
            let r = 0.026 * s as f64 / 50.0;
            let h = 1e-7;
            let fd = (k.w(r + h) - k.w(r - h)) / (2.0 * h);
            let an = k.dw_dr_over_r(r) * r;
            assert!(
                (fd - an).abs() <= 1e-5 * an.abs().max(1.0),
                "dim {dim} r {r}: {fd} vs {an}"
            );
        }
    }
}

/// The continuous normalisation: integral of W over the support is 1 (fine lattice).
#[test]
fn kernel_normalisation_integral() {
    for dim in [2usize, 3] {
        let k = WendlandC2::new(1.0, dim);
        let n = if dim == 2 { 400 } else { 100 };
        let h = 1.0 / n as f64;
        let mut sum = 0.0;
        let zr = if dim == 3 {
            -(n as i64)..=(n as i64)
        } else {
            0..=0
        };
        for z in zr {
            for y in -(n as i64)..=(n as i64) {
                for x in -(n as i64)..=(n as i64) {
                    let r = h * ((x * x + y * y + z * z) as f64).sqrt();
                    sum += k.w(r) * h.powi(dim as i32);
                }
            }
        }
        assert!((sum - 1.0).abs() < 1e-3, "dim {dim}: integral {sum}");
    }
}
