//! One vector trait over `glam::DVec2` and `glam::DVec3`, so every physics loop is written once
//! and a 2D case runs 2D arithmetic (no hidden third component).

use glam::{DVec2, DVec3};
use std::fmt::Debug;
use std::ops::{Add, AddAssign, Mul, Neg, Sub, SubAssign};

/// A spatial vector of dimension [`Vector::DIM`] in f64.
pub trait Vector:
    Copy
    + Clone
    + Debug
    + Default
    + PartialEq
    + Send
    + Sync
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<f64, Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
{
    /// Number of spatial dimensions (2 or 3).
    const DIM: usize;
    fn zero() -> Self;
    fn dot(self, other: Self) -> f64;
    #[inline]
    fn norm_squared(self) -> f64 {
        self.dot(self)
    }
    #[inline]
    fn norm(self) -> f64 {
        self.norm_squared().sqrt()
    }
    /// Component `k` (0 = x, 1 = y, 2 = z).
    fn axis(self, k: usize) -> f64;
    fn set_axis(&mut self, k: usize, value: f64);
    /// The coordinates of a slice of vectors as one flat slice (DIM entries per vector).
    fn flatten(values: &[Self]) -> &[f64];
    /// Build from the first `DIM` entries of `values`.
    fn from_slice(values: &[f64]) -> Self;
    /// Build from the first `DIM` entries of `values`, widened to f64 (a device's results).
    #[inline]
    fn from_f32_slice(values: &[f32]) -> Self {
        let mut v = Self::zero();
        for (k, &x) in values.iter().take(Self::DIM).enumerate() {
            v.set_axis(k, f64::from(x));
        }
        v
    }
    #[inline]
    fn to_vec(self) -> Vec<f64> {
        (0..Self::DIM).map(|k| self.axis(k)).collect()
    }
    #[inline]
    fn is_finite(self) -> bool {
        (0..Self::DIM).all(|k| self.axis(k).is_finite())
    }
    /// Outer product `self ⊗ other` added to a row-major DIM×DIM matrix.
    #[inline]
    fn add_outer(self, other: Self, scale: f64, m: &mut [f64; 9]) {
        for r in 0..Self::DIM {
            for c in 0..Self::DIM {
                m[r * 3 + c] += scale * self.axis(r) * other.axis(c);
            }
        }
    }
    /// `(I - n ⊗ n) self`: the part of `self` normal to the unit vector `n` removed.
    #[inline]
    fn tangential_to(self, n: Self) -> Self {
        self - n * self.dot(n)
    }
}

impl Vector for DVec2 {
    const DIM: usize = 2;
    #[inline]
    fn zero() -> Self {
        DVec2::ZERO
    }
    #[inline]
    fn dot(self, other: Self) -> f64 {
        DVec2::dot(self, other)
    }
    #[inline]
    fn axis(self, k: usize) -> f64 {
        self[k]
    }
    #[inline]
    fn set_axis(&mut self, k: usize, value: f64) {
        self[k] = value;
    }
    #[inline]
    fn from_slice(values: &[f64]) -> Self {
        DVec2::new(values[0], values[1])
    }
    #[inline]
    fn flatten(values: &[Self]) -> &[f64] {
        bytemuck::cast_slice(values)
    }
}

impl Vector for DVec3 {
    const DIM: usize = 3;
    #[inline]
    fn zero() -> Self {
        DVec3::ZERO
    }
    #[inline]
    fn dot(self, other: Self) -> f64 {
        DVec3::dot(self, other)
    }
    #[inline]
    fn axis(self, k: usize) -> f64 {
        self[k]
    }
    #[inline]
    fn set_axis(&mut self, k: usize, value: f64) {
        self[k] = value;
    }
    #[inline]
    fn from_slice(values: &[f64]) -> Self {
        DVec3::new(values[0], values[1], values[2])
    }
    #[inline]
    fn flatten(values: &[Self]) -> &[f64] {
        bytemuck::cast_slice(values)
    }
}

/// Solve `m x = b` for a row-major DIM×DIM matrix (DIM = 2 or 3) by Cramer's rule.
/// Returns `None` when `det(m)` is below `min_det` (an ill-conditioned correction matrix).
#[inline]
pub fn solve_small<V: Vector>(m: &[f64; 9], b: V, min_det: f64) -> Option<V> {
    let e = |r: usize, c: usize| m[r * 3 + c];
    if V::DIM == 2 {
        let det = e(0, 0) * e(1, 1) - e(0, 1) * e(1, 0);
        if !(det > min_det) {
            return None;
        }
        let (b0, b1) = (b.axis(0), b.axis(1));
        Some(V::from_slice(&[
            (e(1, 1) * b0 - e(0, 1) * b1) / det,
            (e(0, 0) * b1 - e(1, 0) * b0) / det,
        ]))
    } else {
        let det = e(0, 0) * (e(1, 1) * e(2, 2) - e(1, 2) * e(2, 1))
            - e(0, 1) * (e(1, 0) * e(2, 2) - e(1, 2) * e(2, 0))
            + e(0, 2) * (e(1, 0) * e(2, 1) - e(1, 1) * e(2, 0));
        if !(det > min_det) {
            return None;
        }
        let (b0, b1, b2) = (b.axis(0), b.axis(1), b.axis(2));
        let x0 = b0 * (e(1, 1) * e(2, 2) - e(1, 2) * e(2, 1))
            - e(0, 1) * (b1 * e(2, 2) - e(1, 2) * b2)
            + e(0, 2) * (b1 * e(2, 1) - e(1, 1) * b2);
        let x1 = e(0, 0) * (b1 * e(2, 2) - e(1, 2) * b2)
            - b0 * (e(1, 0) * e(2, 2) - e(1, 2) * e(2, 0))
            + e(0, 2) * (e(1, 0) * b2 - b1 * e(2, 0));
        let x2 = e(0, 0) * (e(1, 1) * b2 - b1 * e(2, 1)) - e(0, 1) * (e(1, 0) * b2 - b1 * e(2, 0))
            + b0 * (e(1, 0) * e(2, 1) - e(1, 1) * e(2, 0));
        Some(V::from_slice(&[x0 / det, x1 / det, x2 / det]))
    }
}
