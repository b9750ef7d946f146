//! Weighted Kabsch (`weighted_procrustes`, facts §5.6 and §8 item 34).
//!
//! For ref points x_c, src points y_c and weights w_c (negative weights count as 0, as in the
//! original with `weight_thresh = 0`; NaN weights count as 0 too):
//! w̄_c = w_c / (Σw + 1e-5), ȳ = Σ w̄_c y_c, x̄ = Σ w̄_c x_c, H = Σ w̄_c (y_c − ȳ)(x_c − x̄)ᵀ,
//! H = U Σ Vᵀ, R = V diag(1, 1, sign det(V Uᵀ)) Uᵀ, t = x̄ − R ȳ. The eps shrinks both centroids
//! toward the origin by Σw / (Σw + 1e-5), exactly as the original.
//!
//! Sums, H and its SVD are computed in f64 (nalgebra), the result is rounded to f32 once.
//! Edge cases, all without NaN:
//! * no correspondences or all weights 0: H = 0 and both centroids are 0, so T = identity
//!   (facts §5.6, verified there, and §8 item 36);
//! * sign(det(V Uᵀ)) = 0 cannot occur with orthogonal factors; a determinant that is not
//!   negative counts as +1, so R is always a proper rotation;
//! * a rank-deficient H (collinear or coincident points) has no unique optimum: R is the
//!   rotation the SVD's factors give, which is one of the optimal rotations;
//! * a non-finite H (impossible for finite f32 inputs, whose products and sums fit f64, but
//!   guarded) or an SVD that does not converge within its iteration limit yields R = identity.

use nalgebra::Matrix3;

use crate::input::Point;

/// A rigid transform `[R t; 0 1]` as a row-major 4×4 matrix, mapping src into ref:
/// x ≈ R y + t (facts, conventions).
pub type Transform = [[f32; 4]; 4];

/// The identity transform.
pub const IDENTITY: Transform = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// The eps of the weight normalisation `w / (Σw + eps)`.
pub const WEIGHT_EPS: f64 = 1e-5;

/// Iteration limit handed to the SVD (it converges in a handful on any finite 3×3 matrix).
const SVD_MAX_ITERATIONS: usize = 1000;

/// `R y + t` in f32, each coordinate summed as `((y0 R_k0 + y1 R_k1) + y2 R_k2) + t_k`, the
/// order of the original's `points @ Rᵀ + t`.
pub fn apply(t: &Transform, y: &Point) -> Point {
    let mut out = [0.0f32; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let r = &t[k];
        *o = y[0] * r[0] + y[1] * r[1] + y[2] * r[2] + r[3];
    }
    out
}

/// Squared residual ‖x − (R y + t)‖₂² in f32.
pub fn squared_residual(t: &Transform, x: &Point, y: &Point) -> f32 {
    let a = apply(t, y);
    let d = [x[0] - a[0], x[1] - a[1], x[2] - a[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Euclidean residual ‖x − (R y + t)‖₂ in f32.
pub fn residual(t: &Transform, x: &Point, y: &Point) -> f32 {
    libm::sqrtf(squared_residual(t, x, y))
}

/// The smallest f32 `b ≥ 0` with `sqrt(b) ≥ radius` (correctly rounded sqrt), so that for
/// every squared residual `d2`, `sqrt(d2) < radius` exactly when `d2 < b`: the inlier test of
/// the original (Euclidean, strict, facts §8 item 32) without a square root per pair. For a
/// radius that is not positive and finite, 0 (nothing is an inlier) or +∞.
pub fn inlier_bound(radius: f32) -> f32 {
    if radius.is_nan() || radius <= 0.0 {
        return 0.0;
    }
    if !radius.is_finite() {
        return f32::INFINITY;
    }
    let mut b = radius * radius;
    // r² is within an ulp or two of the boundary: step down while still at or above it, then up
    // while below it.
    while b > 0.0 && libm::sqrtf(b) >= radius {
        b = f32::from_bits(b.to_bits() - 1);
    }
    while libm::sqrtf(b) < radius {
        b = f32::from_bits(b.to_bits() + 1);
    }
    b
}

fn weight(w: f32) -> f64 {
    // `w < 0 → 0` as the original; NaN also counts as 0 (documented in the module).
    if w > 0.0 { w as f64 } else { 0.0 }
}

/// The weighted Kabsch estimate of the transform mapping `src_points` onto `ref_points`
/// (facts §5.6). The three slices are read pairwise up to the shortest of them.
pub fn weighted_kabsch(ref_points: &[Point], src_points: &[Point], weights: &[f32]) -> Transform {
    let rows = || ref_points.iter().zip(src_points).zip(weights);
    let sum: f64 = rows().map(|(_, &w)| weight(w)).sum();
    let denom = sum + WEIGHT_EPS;
    let mut xc = [0.0f64; 3];
    let mut yc = [0.0f64; 3];
    for ((x, y), &w) in rows() {
        let wn = weight(w) / denom;
        for k in 0..3 {
            xc[k] += wn * x[k] as f64;
            yc[k] += wn * y[k] as f64;
        }
    }
    // H = Σ (y − ȳ)(w̄ (x − x̄))ᵀ, row index from src, column index from ref.
    let mut h = [[0.0f64; 3]; 3];
    for ((x, y), &w) in rows() {
        let wn = weight(w) / denom;
        let dy = [
            y[0] as f64 - yc[0],
            y[1] as f64 - yc[1],
            y[2] as f64 - yc[2],
        ];
        let dx = [
            wn * (x[0] as f64 - xc[0]),
            wn * (x[1] as f64 - xc[1]),
            wn * (x[2] as f64 - xc[2]),
        ];
        for (hk, &a) in h.iter_mut().zip(&dy) {
            for (hkl, &b) in hk.iter_mut().zip(&dx) {
                *hkl += a * b;
            }
        }
    }
    let r = rotation(&h);
    let mut out = IDENTITY;
    for k in 0..3 {
        let ry = r[k][0] * yc[0] + r[k][1] * yc[1] + r[k][2] * yc[2];
        let tk = xc[k] - ry;
        for l in 0..3 {
            out[k][l] = r[k][l] as f32;
        }
        out[k][3] = if tk.is_finite() { tk as f32 } else { 0.0 };
    }
    out
}

/// R = V diag(1, 1, d) Uᵀ from the SVD H = U Σ Vᵀ (singular values descending), d = −1 when
/// det(V Uᵀ) < 0 and +1 otherwise; the identity for H = 0, a non-finite H or no convergence
/// (facts §5.6). Pure geometry: the burn reference solves its batched problems with it too.
pub fn rotation(h: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let flat = h.iter().flatten();
    if flat.clone().all(|&x| x == 0.0) || !flat.clone().all(|x| x.is_finite()) {
        return eye;
    }
    let m = Matrix3::new(
        h[0][0], h[0][1], h[0][2], h[1][0], h[1][1], h[1][2], h[2][0], h[2][1], h[2][2],
    );
    let Some(svd) = m.try_svd(true, true, 5.0 * f64::EPSILON, SVD_MAX_ITERATIONS) else {
        return eye;
    };
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return eye;
    };
    let v = v_t.transpose();
    let d = if (v * u.transpose()).determinant() < 0.0 {
        -1.0
    } else {
        1.0
    };
    let r = v * Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, d)) * u.transpose();
    let mut out = [[0.0f64; 3]; 3];
    for (k, row) in out.iter_mut().enumerate() {
        for (l, x) in row.iter_mut().enumerate() {
            *x = r[(k, l)];
        }
    }
    if out.iter().flatten().all(|x| x.is_finite()) {
        out
    } else {
        eye
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `d2 < inlier_bound(r)` decides exactly as `sqrt(d2) < r`, next to the boundary too.
    #[test]
    fn inlier_bound_is_exact() {
        for r in [0.6f32, 0.1, 1.0, 0.05, 3.3, 1e-3, 123.456] {
            let b = inlier_bound(r);
            let centre = (r * r).to_bits();
            for bits in centre - 64..centre + 64 {
                let d2 = f32::from_bits(bits);
                assert_eq!(d2 < b, libm::sqrtf(d2) < r, "r {r}, d2 {d2}");
            }
        }
        assert_eq!(inlier_bound(0.0), 0.0);
        assert_eq!(inlier_bound(f32::NAN), 0.0);
    }
}
