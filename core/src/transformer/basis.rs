//! Low-rank form of the sinusoidal encoding over an interval (spec §3.2, §3.6).
//!
//! On `[lo, hi]` every channel of `PE(x)` is `sin` or `cos` of `ω x` with `ω ≤ ω_max`, so
//! Lagrange interpolation on `m` Chebyshev nodes `x_n` reproduces it: `PE(x) ≈ Σ_n ℓ_n(x)
//! PE(x_n)`, with error at most `2 (ω_max R / 2)^m / m!` per channel (`R = (hi − lo) / 2`, the
//! Chebyshev remainder bound). [`nodes_needed`] picks the smallest `m` that brings the bound
//! under [`BASIS_EPS`], so that any product with `PE(x_j)` rows factors into rank-`m`
//! products: `u·PE(x_j) ≈ (Cu)·ℓ(x_j)` and
//! `Σ_j a_j PE(x_j) ≈ Cᵀ Σ_j a_j ℓ(x_j)` with `C = [PE(x_n)]`. Any fixed linear map of the
//! encoding (a projection, a bias: `Σ_n ℓ_n = 1`) factors the same way. The barycentric
//! weights are evaluated in f64 (the Chebyshev Lebesgue constant is below 4 for `m ≤ 64`).
//! In f32 the factorised encoding differs from the direct one by about 1e-6 (rounding of the
//! `m`-term sums; the unit test measures 1.1e-6 for `d = 256` on `[0, 12]`); on the final
//! features of the benchmark the tabulated mode stays 6.7e-8 from the exact one.

/// Most nodes of a basis.
pub const BASIS_MAX: usize = 64;

/// Bound on the interpolation error of one encoding channel.
pub const BASIS_EPS: f64 = 1e-8;

/// Nodes of the Chebyshev basis for frequencies up to `w_max` on `[lo, hi]`: the smallest `m`
/// whose remainder bound is at most [`BASIS_EPS`], or `None` beyond `limit` (or
/// [`BASIS_MAX`]).
pub fn nodes_needed(w_max: f32, lo: f32, hi: f32, limit: usize) -> Option<usize> {
    let limit = limit.min(BASIS_MAX);
    let half = (hi as f64 - lo as f64).abs() * 0.5 * (w_max as f64).abs();
    if !half.is_finite() {
        return None;
    }
    // 2 (ωR/2)^m / m!, built up one factor at a time.
    let mut bound = 2.0f64;
    for m in 1..=limit {
        bound *= half * 0.5 / m as f64;
        if bound <= BASIS_EPS {
            return Some(m);
        }
    }
    None
}

/// `m` Chebyshev nodes of the first kind on `[lo, hi]` and their barycentric weights.
#[derive(Debug, Clone, Copy)]
pub struct Basis {
    m: usize,
    nodes: [f64; BASIS_MAX],
    weights: [f64; BASIS_MAX],
}

impl Basis {
    /// The basis of `m` nodes (`1 ≤ m ≤ BASIS_MAX`) on `[lo, hi]`.
    pub fn new(lo: f32, hi: f32, m: usize) -> Option<Self> {
        if m == 0 || m > BASIS_MAX {
            return None;
        }
        let c = 0.5 * (lo as f64 + hi as f64);
        let r = 0.5 * (hi as f64 - lo as f64);
        let mut nodes = [0.0f64; BASIS_MAX];
        let mut weights = [0.0f64; BASIS_MAX];
        for n in 0..m {
            let t = (2 * n + 1) as f64 * core::f64::consts::PI / (2 * m) as f64;
            nodes[n] = c + r * libm::cos(t);
            let s = libm::sin(t);
            weights[n] = if n % 2 == 0 { s } else { -s };
        }
        Some(Basis { m, nodes, weights })
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.m
    }

    /// Whether the basis is empty (never, once built).
    pub fn is_empty(&self) -> bool {
        self.m == 0
    }

    /// Node `n` as f32.
    pub fn node(&self, n: usize) -> f32 {
        self.nodes[n] as f32
    }

    /// `out[n] = ℓ_n(x)` for every node (`m` floats).
    pub fn eval(&self, x: f32, out: &mut [f32]) {
        let x = x as f64;
        let out = &mut out[..self.m];
        let mut sum = 0.0f64;
        for n in 0..self.m {
            let dx = x - self.nodes[n];
            if dx == 0.0 {
                out.fill(0.0);
                out[n] = 1.0;
                return;
            }
            sum += self.weights[n] / dx;
        }
        for (n, o) in out.iter_mut().enumerate() {
            *o = (self.weights[n] / (x - self.nodes[n]) / sum) as f32;
        }
    }
}

/// A rank-`m` factorisation of `f(x_j)` rows: `phi` holds `ℓ(x_j)` (`rows × m`) and `nodes`
/// `f(x_n)` (`m × d`), so `f(x_j) ≈ Σ_n phi[j, n] · nodes[n]`.
#[derive(Debug, Clone, Copy)]
pub struct LowRank<'w> {
    /// Rank `m`.
    pub m: usize,
    /// `ℓ(x_j)` per row, `rows × m`.
    pub phi: &'w [f32],
    /// `f(x_n)` per node, `m × d`.
    pub nodes: &'w [f32],
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transformer::geometry::positional_encoding;

    #[test]
    fn the_basis_reproduces_the_encoding() {
        // KITTI-like frequencies (d = 256) over the skeleton angle range [0, 12].
        let d = 256;
        let div: [f32; 128] = core::array::from_fn(|i| {
            libm::expf(-(2.0 * i as f32) * libm::logf(10000.0) / d as f32)
        });
        let (lo, hi) = (0.0f32, 12.0f32);
        let m = nodes_needed(div[0], lo, hi, BASIS_MAX).unwrap();
        assert!(m <= 24, "{m} nodes");
        let b = Basis::new(lo, hi, m).unwrap();
        let mut c = [[0.0f32; 256]; BASIS_MAX];
        for (n, row) in c.iter_mut().enumerate().take(m) {
            positional_encoding(b.node(n), &div, row);
        }
        let mut phi = [0.0f32; BASIS_MAX];
        let mut want = [0.0f32; 256];
        let mut worst = 0.0f32;
        for t in 0..=997 {
            let x = lo + (hi - lo) * t as f32 / 997.0;
            b.eval(x, &mut phi);
            positional_encoding(x, &div, &mut want);
            for ch in 0..d {
                let got: f32 = (0..m).map(|n| phi[n] * c[n][ch]).sum();
                worst = worst.max((got - want[ch]).abs());
            }
        }
        // Truncation is below 1e-8 here; what remains is f32 rounding of the m-term sums.
        assert!(worst < 2e-6, "worst {worst:e}");
        // A node is reproduced exactly; too wide a range asks for too many nodes.
        b.eval(b.node(3), &mut phi);
        assert_eq!(phi[3], 1.0);
        assert_eq!(nodes_needed(1.0, 0.0, 1000.0, BASIS_MAX), None);
        assert_eq!(nodes_needed(1.0, 2.0, 2.0, BASIS_MAX), Some(1));
    }
}
