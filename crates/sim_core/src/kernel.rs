//! SPH smoothing kernels. The support radius equals the background-cell size, so the neighbours
//! of a particle lie in its own cell and the 3^D cells around it.

/// Wendland C2 kernel (Wendland 1995; Dehnen & Aly 2012, Table 1), written in the support
/// radius `R`: with `q = r / R`, `W = alpha_d (1 - q)^4 (1 + 4 q)` for `q < 1`.
/// Normalisation: `alpha_2 = 7 / (pi R^2)`, `alpha_3 = 21 / (2 pi R^3)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WendlandC2 {
    pub support_m: f64,
    alpha: f64,
}

impl WendlandC2 {
    pub fn new(support_m: f64, dim: usize) -> Self {
        let pi = std::f64::consts::PI;
        let alpha = match dim {
            2 => 7.0 / (pi * support_m * support_m),
            3 => 21.0 / (2.0 * pi * support_m.powi(3)),
            _ => panic!("WendlandC2: dimension {dim} is not 2 or 3"),
        };
        Self { support_m, alpha }
    }

    /// Kernel value `W(r)` in 1/m^D.
    #[inline]
    pub fn w(&self, r_m: f64) -> f64 {
        let q = r_m / self.support_m;
        if q >= 1.0 {
            return 0.0;
        }
        let t = 1.0 - q;
        let t2 = t * t;
        self.alpha * t2 * t2 * (1.0 + 4.0 * q)
    }

    /// `dW/dr / r` in 1/m^(D+2): multiply by the separation vector `r_i - r_j` to get
    /// `grad_i W_ij`. Finite at r = 0 (the kernel is C2), so no special case is needed there.
    #[inline]
    pub fn dw_dr_over_r(&self, r_m: f64) -> f64 {
        let q = r_m / self.support_m;
        if q >= 1.0 {
            return 0.0;
        }
        let t = 1.0 - q;
        // dW/dq = -20 q (1-q)^3 alpha; dW/dr = dW/dq / R; divide by r = q R.
        -20.0 * self.alpha * t * t * t / (self.support_m * self.support_m)
    }
}
