//! Conditioning of weighted Kabsch problems (facts §5.6), for comparing two solvers.

use speal_core::input::Point;

/// Weighted RMS residual in f64 with the facts' weight normalisation.
pub fn rms(t: &[[f32; 4]; 4], x: &[Point], y: &[Point], w: &[f32]) -> f64 {
    let sum: f64 = w.iter().map(|&v| v as f64).sum();
    let (mut num, mut den) = (0.0, 0.0);
    for ((xc, yc), &wc) in x.iter().zip(y).zip(w) {
        let wn = wc as f64 / (sum + 1e-5);
        let d2: f64 = (0..3)
            .map(|r| {
                let m: f64 =
                    (0..3).map(|c| t[r][c] as f64 * yc[c] as f64).sum::<f64>() + t[r][3] as f64;
                (xc[r] as f64 - m).powi(2)
            })
            .sum();
        num += wn * d2;
        den += wn;
    }
    (num / den).sqrt()
}

/// `H = Σ w̄ (y − ȳ)(x − x̄)ᵀ` (facts §5.6 normalisation) and `Σ w̄ ‖y − ȳ‖ ‖x − x̄‖`, the size
/// a relative perturbation of the weights can move `H` by.
fn weighted_h(x: &[Point], y: &[Point], w: &[f32]) -> ([[f64; 3]; 3], f64) {
    let sum: f64 = w.iter().map(|&v| (v as f64).max(0.0)).sum();
    let wn: Vec<f64> = w
        .iter()
        .map(|&v| (v as f64).max(0.0) / (sum + 1e-5))
        .collect();
    let centroid = |p: &[Point]| -> [f64; 3] {
        std::array::from_fn(|c| p.iter().zip(&wn).map(|(q, &v)| v * q[c] as f64).sum())
    };
    let (xc, yc) = (centroid(x), centroid(y));
    let mut h = [[0.0f64; 3]; 3];
    let mut size = 0.0;
    for ((xp, yp), &v) in x.iter().zip(y).zip(&wn) {
        let a: [f64; 3] = std::array::from_fn(|r| yp[r] as f64 - yc[r]);
        let b: [f64; 3] = std::array::from_fn(|c| xp[c] as f64 - xc[c]);
        for r in 0..3 {
            for c in 0..3 {
                h[r][c] += a[r] * v * b[c];
            }
        }
        let norm = |u: &[f64; 3]| u.iter().map(|e| e * e).sum::<f64>().sqrt();
        size += v * norm(&a) * norm(&b);
    }
    (h, size)
}

/// Singular values σ₁ ≥ σ₂ ≥ σ₃ of `h` (square roots of the eigenvalues of `hᵀh` by cyclic
/// Jacobi sweeps) and `sign det h`.
fn singular_values(h: &[[f64; 3]; 3]) -> ([f64; 3], f64) {
    let mut a: [[f64; 3]; 3] =
        std::array::from_fn(|r| std::array::from_fn(|c| (0..3).map(|k| h[k][r] * h[k][c]).sum()));
    // A ← Jᵀ A J with J the rotation that zeroes a_pq.
    for _ in 0..50 {
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q].abs() <= 1e-300 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            let mut j = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
            (j[p][p], j[q][q], j[p][q], j[q][p]) = (c, c, s, -s);
            let aj: [[f64; 3]; 3] = std::array::from_fn(|r| {
                std::array::from_fn(|col| (0..3).map(|m| a[r][m] * j[m][col]).sum())
            });
            a = std::array::from_fn(|r| {
                std::array::from_fn(|col| (0..3).map(|m| j[m][r] * aj[m][col]).sum())
            });
        }
    }
    let det = h[0][0] * (h[1][1] * h[2][2] - h[1][2] * h[2][1])
        - h[0][1] * (h[1][0] * h[2][2] - h[1][2] * h[2][0])
        + h[0][2] * (h[1][0] * h[2][1] - h[1][1] * h[2][0]);
    let mut s = [a[0][0], a[1][1], a[2][2]].map(|e| e.max(0.0).sqrt());
    s.sort_by(|a, b| b.total_cmp(a));
    (s, det.signum())
}

/// Whether weighted correspondences pin their Kabsch rotation down: with the singular values
/// σ₁ ≥ σ₂ ≥ σ₃ of `H = Σ w̄ (y − ȳ)(x − x̄)ᵀ` and `d = sign det H`, `σ₂ + d σ₃ ≥ 0.1 σ₁`. The
/// rotation moves by about `‖δH‖ / (σ₂ + d σ₃)` under a perturbation `δH`; nearly collinear or
/// coincident points leave it free, and two correct solvers may then disagree.
pub fn determined(x: &[Point], y: &[Point], w: &[f32]) -> bool {
    let (s, d) = singular_values(&weighted_h(x, y, w).0);
    s[0] > 0.0 && (s[1] + d * s[2]) >= 0.1 * s[0]
}

/// First-order bound of the Kabsch rotation's change (radians) when every weight changes by a
/// relative `eps`: `eps · Σ w̄ ‖y − ȳ‖ ‖x − x̄‖ / (σ₂ + d σ₃)`; ∞ for an undetermined rotation.
pub fn rotation_sensitivity(x: &[Point], y: &[Point], w: &[f32], eps: f64) -> f64 {
    let (h, size) = weighted_h(x, y, w);
    let (s, d) = singular_values(&h);
    let gap = s[1] + d * s[2];
    if s[0] > 0.0 && gap > 0.0 {
        eps * size / gap
    } else {
        f64::INFINITY
    }
}
