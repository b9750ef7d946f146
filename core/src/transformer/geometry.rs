//! Pure geometry of the structure embeddings (facts §4.2, spec §3.1–3.2): pairwise distances,
//! angular reference neighbours, skeleton neighbours, angles and the sinusoidal encoding.
//!
//! These are the scalar building blocks shared by the engine and the std reference, so the two
//! take the same discrete decisions (which neighbours) on the same inputs.

use crate::input::Point;
use crate::nn::sqrt;

/// `‖p‖²` of every point, the row/column terms of the expanded distance formula.
pub fn sq_norms(points: &[Point], out: &mut [f32]) {
    for (o, p) in out.iter_mut().zip(points) {
        *o = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
    }
}

/// GeoTransformer's pairwise distance, the *expanded* formula
/// `sqrt(max((‖a‖² − 2a·b) + ‖b‖², 0))` (facts §4.2, §8 item 22): not exactly 0 on the diagonal.
/// `aa`, `bb` are the squared norms from [`sq_norms`].
///
/// The official `a·b` comes from a matrix product whose kernel accumulates with fused
/// multiply-adds, `fma(a₂, b₂, fma(a₁, b₁, a₀b₀))`; this is reproduced (through an exact f64
/// product), because on the diagonal the result is pure cancellation noise — centimetres at
/// KITTI scales — that enters the embedding directly. Checked against the stored official
/// embedding rows.
#[inline(always)]
pub fn expanded_distance(a: &Point, b: &Point, aa: f32, bb: f32) -> f32 {
    sqrt(expanded_sq_distance(a, b, aa, bb))
}

/// The clamped expanded square `max((‖a‖² − 2a·b) + ‖b‖², 0)` of [`expanded_distance`]: what
/// the official point-to-node partition ranks (facts §5.2). Its square root can merge two
/// squares one ulp apart, so rankings use this.
#[inline(always)]
pub fn expanded_sq_distance(a: &Point, b: &Point, aa: f32, bb: f32) -> f32 {
    let dot = fma(a[2], b[2], fma(a[1], b[1], a[0] * b[0]));
    let sq = (aa - 2.0 * dot) + bb;
    if sq > 0.0 { sq } else { 0.0 }
}

/// `x·y + z` rounded once to f32 (the product is exact in f64; the sum rounds to f64 first,
/// which differs from a true fused operation only in rare double-rounding cases).
#[inline(always)]
fn fma(x: f32, y: f32, z: f32) -> f32 {
    (x as f64 * y as f64 + z as f64) as f32
}

/// Euclidean distance by direct differences.
#[inline]
pub fn distance(a: &Point, b: &Point) -> f32 {
    let d = sub(a, b);
    sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
}

/// `a − b`.
#[inline]
pub fn sub(a: &Point, b: &Point) -> Point {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// The angle between `r` and `a` in radians, `atan2(‖r × a‖, r · a)` ∈ [0, π]; 0 when either is
/// the zero vector (facts §4.2).
#[inline]
pub fn angle(r: &Point, a: &Point) -> f32 {
    let (sin, cos) = sin_cos_terms(r, a);
    libm::atan2f(sin, cos)
}

/// [`angle`] through a branch-free polynomial `atan2` (vectorisable): Abramowitz & Stegun
/// 4.4.49 on `[0, 1]` (error ≤ 2e-8) with octant reduction; in f32 the result is within
/// 3e-7 rad of the correctly rounded angle. Used by the tabulated embedding mode only.
#[inline(always)]
pub fn angle_fast(r: &Point, a: &Point) -> f32 {
    let (sin, cos) = sin_cos_terms(r, a);
    atan2_nonneg(sin, cos)
}

/// `atan2(y, x)` for `y ≥ 0` (see [`angle_fast`]); 0 for `(0, +0)`, π for `(0, x < 0)`.
#[inline(always)]
pub fn atan2_nonneg(y: f32, x: f32) -> f32 {
    const C: [f32; 9] = [
        1.0,
        -0.333_331_45,
        0.199_935_51,
        -0.142_089,
        0.106_562_64,
        -0.075_289_64,
        0.042_909_614,
        -0.016_165_737,
        0.002_866_225_7,
    ];
    let ax = x.abs();
    let swap = y > ax;
    let (num, den) = if swap { (ax, y) } else { (y, ax) };
    let r = if den > 0.0 { num / den } else { 0.0 };
    let z = r * r;
    let mut p = C[8];
    for &c in C[..8].iter().rev() {
        p = p * z + c;
    }
    let mut t = r * p;
    if swap {
        t = core::f32::consts::FRAC_PI_2 - t;
    }
    if x < 0.0 {
        t = core::f32::consts::PI - t;
    }
    t
}

/// `(‖r × a‖, r · a)`, the two arguments of [`angle`].
#[inline(always)]
pub fn sin_cos_terms(r: &Point, a: &Point) -> (f32, f32) {
    let c = [
        r[1] * a[2] - r[2] * a[1],
        r[2] * a[0] - r[0] * a[2],
        r[0] * a[1] - r[1] * a[0],
    ];
    let sin = sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]);
    // A sum reduction starts from +0, so a dot product of (signed) zeros is +0, never −0:
    // atan2(0, −0) would be π instead of the angle 0 the official code gets for j = i.
    let cos = 0.0 + r[0] * a[0] + r[1] * a[1] + r[2] * a[2];
    (sin, cos)
}

/// Factor turning radians into the embedding's angle unit: degrees divided by σ_a
/// (`180 / (σ_a π)`, facts §4.2, §8 item 23).
pub fn angle_factor(sigma_a: f32) -> f32 {
    (180.0 / (sigma_a as f64 * core::f64::consts::PI)) as f32
}

/// Keeps the `idx.len()` smallest `(key(j), j)` over `j ∈ 0..n` with `j ≠ exclude`, ascending
/// by key and then by index (a total order, so exact ties are broken the same way everywhere).
/// `keys` must be as long as `idx`. Returns how many were found (fewer when `n` is small).
pub fn select_smallest(
    n: usize,
    exclude: Option<usize>,
    mut key: impl FnMut(usize) -> f32,
    idx: &mut [u32],
    keys: &mut [f32],
) -> usize {
    let k = idx.len().min(keys.len());
    if k == 0 {
        return 0;
    }
    let mut len = 0;
    for j in 0..n {
        if Some(j) == exclude {
            continue;
        }
        let v = key(j);
        // Position of (v, j) among the kept entries; j is larger than every kept index.
        if len == k && v >= keys[k - 1] {
            continue;
        }
        let mut pos = if len < k { len } else { k - 1 };
        while pos > 0 && v < keys[pos - 1] {
            keys[pos] = keys[pos - 1];
            idx[pos] = idx[pos - 1];
            pos -= 1;
        }
        keys[pos] = v;
        idx[pos] = j as u32;
        if len < k {
            len += 1;
        }
    }
    len
}

/// The `out.len()` angular reference neighbours of point `i` (facts §4.2): the `k + 1` smallest
/// expanded distances of row `i`, ascending, with the first dropped (it is `i` itself unless a
/// point coincides with `i`; ties are broken by index). `sq` are the squared norms, `scratch`
/// holds `k + 1` keys and `k + 1` indices. Returns `false` when there are fewer than `k + 1`
/// points or the scratch is short.
pub fn angle_neighbors(
    points: &[Point],
    sq: &[f32],
    i: usize,
    out: &mut [u32],
    scratch: (&mut [u32], &mut [f32]),
) -> bool {
    let k = out.len();
    let (idx, keys) = scratch;
    if points.len() < k + 1 || idx.len() < k + 1 || keys.len() < k + 1 || sq.len() < points.len() {
        return false;
    }
    let p = &points[i];
    let found = select_smallest(
        points.len(),
        None,
        |j| expanded_distance(p, &points[j], sq[i], sq[j]),
        &mut idx[..k + 1],
        &mut keys[..k + 1],
    );
    out.copy_from_slice(&idx[1..k + 1]);
    found == k + 1
}

/// The `out.len()` skeleton points nearest to `y` (Euclidean, ascending, ties by index),
/// skipping skeleton point `exclude` (a skeleton token's own point, spec §3.2). Returns
/// `ρ = Σ ‖s − y‖` over them, or `None` when there are too few skeleton points or `keys` is
/// shorter than `out`.
pub fn skeleton_neighbors(
    y: &Point,
    skeleton: &[Point],
    exclude: Option<usize>,
    out: &mut [u32],
    keys: &mut [f32],
) -> Option<f32> {
    let k = out.len();
    let keys = keys.get_mut(..k)?;
    let found = select_smallest(
        skeleton.len(),
        exclude,
        |j| distance(y, &skeleton[j]),
        out,
        keys,
    );
    (found == k).then(|| keys.iter().sum())
}

/// The sinusoidal encoding PE(x) (facts §4.2): `out[2i] = sin(x ω_i)`, `out[2i+1] = cos(x ω_i)`
/// with `ω = div_term` (interleaved, not concatenated halves).
pub fn positional_encoding(x: f32, div_term: &[f32], out: &mut [f32]) {
    for (pair, &w) in out.chunks_exact_mut(2).zip(div_term) {
        let t = x * w;
        pair[0] = libm::sinf(t);
        pair[1] = libm::cosf(t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn select_smallest_orders_by_key_then_index() {
        let keys_in = [3.0, 1.0, 2.0, 1.0, 0.5, 2.0];
        let mut idx = [0u32; 4];
        let mut keys = [0f32; 4];
        let n = select_smallest(6, None, |j| keys_in[j], &mut idx, &mut keys);
        assert_eq!(n, 4);
        assert_eq!(idx, [4, 1, 3, 2]);
        let n = select_smallest(6, Some(1), |j| keys_in[j], &mut idx, &mut keys);
        assert_eq!(n, 4);
        assert_eq!(idx, [4, 3, 2, 5]);
        let mut idx = [0u32; 8];
        let mut keys = [0f32; 8];
        assert_eq!(
            select_smallest(6, None, |j| keys_in[j], &mut idx, &mut keys),
            6
        );
    }

    #[test]
    fn angle_is_zero_for_zero_vectors_and_pi_for_opposite() {
        assert_eq!(angle(&[0.0; 3], &[1.0, 2.0, 3.0]), 0.0);
        assert_eq!(angle(&[1.0, 0.0, 0.0], &[0.0; 3]), 0.0);
        let a = angle(&[1.0, 0.0, 0.0], &[-2.0, 0.0, 0.0]);
        assert!((a - core::f32::consts::PI).abs() < 1e-6);
        assert_eq!(angle(&[-1.0, -2.0, -3.0], &[0.0; 3]), 0.0, "−0 dot is +0");
        let a = angle(&[1.0, 0.0, 0.0], &[0.0, 3.0, 0.0]);
        assert!((a - core::f32::consts::FRAC_PI_2).abs() < 1e-6);
    }

    #[test]
    fn fast_atan2_is_within_3e7_of_libm() {
        let mut worst = 0.0f32;
        for i in 0..=2000 {
            for &x in &[-3.0f32, -1.0, -0.25, 0.0, 0.5, 1.0, 7.0] {
                let y = i as f32 * 0.003;
                let e = (atan2_nonneg(y, x) - libm::atan2f(y, x)).abs();
                worst = worst.max(e);
            }
        }
        assert!(worst <= 3e-7, "{worst}");
        assert_eq!(atan2_nonneg(0.0, 0.0), 0.0);
        assert_eq!(atan2_nonneg(0.0, -2.0), core::f32::consts::PI);
    }

    #[test]
    fn angle_neighbors_drop_the_nearest() {
        let pts = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.0, 0.0, 3.0],
            [4.0, 0.0, 0.0],
        ];
        let mut sq = [0f32; 5];
        sq_norms(&pts, &mut sq);
        let mut out = [0u32; 3];
        let (mut i, mut k) = ([0u32; 4], [0f32; 4]);
        assert!(angle_neighbors(&pts, &sq, 0, &mut out, (&mut i, &mut k)));
        assert_eq!(out, [1, 2, 3]);
        assert!(!angle_neighbors(
            &pts[..3],
            &sq,
            0,
            &mut out,
            (&mut i, &mut k)
        ));
    }

    #[test]
    fn skeleton_neighbors_skip_self_and_sum_distances() {
        let s = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 3.0, 0.0]];
        let mut out = [0u32; 2];
        let mut keys = [0f32; 2];
        let rho = skeleton_neighbors(&[0.0; 3], &s, Some(0), &mut out, &mut keys).unwrap();
        assert_eq!(out, [1, 2]);
        assert!((rho - 4.0).abs() < 1e-6);
        let mut out3 = [0u32; 3];
        let mut keys3 = [0f32; 3];
        assert!(skeleton_neighbors(&[0.0; 3], &s, Some(0), &mut out3, &mut keys3).is_none());
    }

    #[test]
    fn positional_encoding_is_interleaved() {
        let div = [1.0f32, 0.5];
        let mut out = [0f32; 4];
        positional_encoding(0.5, &div, &mut out);
        assert!((out[0] - libm::sinf(0.5)).abs() < 1e-7);
        assert!((out[1] - libm::cosf(0.5)).abs() < 1e-7);
        assert!((out[2] - libm::sinf(0.25)).abs() < 1e-7);
        assert!((out[3] - libm::cosf(0.25)).abs() < 1e-7);
    }
}
