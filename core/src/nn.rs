//! Neural-network operators shared by the SEM and the transformer (spec §2, facts §4.3–4.4):
//! LayerNorm, ReLU, softmax, row L2 normalisation and the small vector kernels of streaming
//! attention. Row-major f32 slices throughout.

use crate::error::{Error, Result};
use crate::model::layers::Norm;

/// LayerNorm epsilon of the transformer and the SEM (facts §4.3, spec §2).
pub const LAYER_NORM_EPS: f64 = 1e-5;
/// Floor of the row norm in the final L2 normalisation (facts §4.1 step 5).
pub const L2_EPS: f32 = 1e-12;

/// LayerNorm over the last dimension of `x[rows × c]` in place: biased variance, eps 1e-5,
/// affine. Statistics in f64 (no order-dependent drift against the reference).
pub fn layer_norm(x: &mut [f32], c: usize, norm: &Norm<'_>) -> Result<()> {
    if c == 0 || norm.weight.len() != c || norm.bias.len() != c {
        return Err(Error::Internal);
    }
    let gamma = norm.weight.as_f32();
    let beta = norm.bias.as_f32();
    for row in x.chunks_exact_mut(c) {
        let mut sum = 0.0f64;
        for &v in row.iter() {
            sum += v as f64;
        }
        let mean = sum / c as f64;
        let mut sq = 0.0f64;
        for &v in row.iter() {
            let d = v as f64 - mean;
            sq += d * d;
        }
        let inv = 1.0 / libm::sqrt(sq / c as f64 + LAYER_NORM_EPS);
        match (gamma, beta) {
            (Some(g), Some(b)) => {
                for ((v, &g), &b) in row.iter_mut().zip(g).zip(b) {
                    *v = (((*v as f64 - mean) * inv) as f32) * g + b;
                }
            }
            _ => {
                for (j, v) in row.iter_mut().enumerate() {
                    let g = norm.weight.get(j).ok_or(Error::Internal)?;
                    let b = norm.bias.get(j).ok_or(Error::Internal)?;
                    *v = (((*v as f64 - mean) * inv) as f32) * g + b;
                }
            }
        }
    }
    Ok(())
}

/// In-place ReLU.
pub fn relu(x: &mut [f32]) {
    for v in x {
        if *v < 0.0 {
            *v = 0.0;
        }
    }
}

/// `x / max(‖x‖₂, 1e-12)` for every row of `x[rows × c]`.
pub fn l2_normalise_rows(x: &mut [f32], c: usize) {
    if c == 0 {
        return;
    }
    for row in x.chunks_exact_mut(c) {
        let n = sqrt(dot(row, row));
        let n = if n > L2_EPS { n } else { L2_EPS };
        for v in row {
            *v /= n;
        }
    }
}

/// Softmax of the strided sequence `x[offset + t·stride]`, `t < count`, in place (max
/// subtracted, f64 sum).
pub fn softmax_strided(x: &mut [f32], offset: usize, stride: usize, count: usize) {
    if count == 0 {
        return;
    }
    let idx = |t: usize| offset + t * stride;
    let mut max = f32::NEG_INFINITY;
    for t in 0..count {
        max = max.max(x[idx(t)]);
    }
    let mut sum = 0.0f64;
    for t in 0..count {
        let e = libm::expf(x[idx(t)] - max);
        x[idx(t)] = e;
        sum += e as f64;
    }
    let inv = (1.0 / sum) as f32;
    for t in 0..count {
        x[idx(t)] *= inv;
    }
}

/// `eˣ` for `x ≤ 88` without a libm call, branch-free and vectorisable: Cody–Waite reduction
/// by ln 2 and a degree-6 polynomial on `[−ln2/2, ln2/2]`; within 2.1 f32 epsilons (relative)
/// of the exact value over `[−87, 88]`, and `e⁻⁸⁷` below.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    const LOG2E: f32 = core::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5·2²³: adding it rounds |t| < 2²² to an integer held in the low mantissa bits.
    const SHIFT: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest without `floor` (not in `core`) or a float-to-int conversion (whose
    // saturating form does not vectorise).
    let y = x * LOG2E + SHIFT;
    let n = y - SHIFT;
    let ni = (y.to_bits() as i32).wrapping_sub(SHIFT.to_bits() as i32);
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Taylor terms up to r⁶/720 (|r| ≤ 0.347: truncation < 1e-8 relative).
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let bits = (ni.wrapping_add(127) as u32) << 23;
    p * f32::from_bits(bits)
}

/// Softmax of a contiguous row in place with [`exp_fast`] (max subtracted; sixteen partial
/// sums): the vectorisable variant of [`softmax_strided`] on a contiguous row.
#[inline(always)]
pub fn softmax_fast(x: &mut [f32]) {
    const W: usize = 16;
    if x.is_empty() {
        return;
    }
    let mut m = [f32::NEG_INFINITY; W];
    let mut chunks = x.chunks_exact(W);
    for c in &mut chunks {
        for l in 0..W {
            m[l] = if c[l] > m[l] { c[l] } else { m[l] };
        }
    }
    let mut max = f32::NEG_INFINITY;
    for &v in m.iter().chain(chunks.remainder()) {
        max = if v > max { v } else { max };
    }
    let mut acc = [0.0f32; W];
    let mut chunks = x.chunks_exact_mut(W);
    for c in &mut chunks {
        for l in 0..W {
            c[l] = exp_fast(c[l] - max);
            acc[l] += c[l];
        }
    }
    let mut sum = 0.0f64;
    for v in chunks.into_remainder() {
        *v = exp_fast(*v - max);
        sum += *v as f64;
    }
    for a in acc {
        sum += a as f64;
    }
    let inv = (1.0 / sum) as f32;
    for v in x.iter_mut() {
        *v *= inv;
    }
}

/// `a · b` with sixteen partial sums (one AVX-512 register, or four SSE ones; the order is
/// fixed, so results are deterministic and equal across vector widths).
#[inline(always)]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    const W: usize = 16;
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; W];
    let mut ca = a.chunks_exact(W);
    let mut cb = b.chunks_exact(W);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for l in 0..W {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        tail += x * y;
    }
    let mut w = W;
    while w > 1 {
        w /= 2;
        for l in 0..w {
            acc[l] += acc[l + w];
        }
    }
    acc[0] + tail
}

/// IEEE square root, correctly rounded in every build: the compiler's intrinsic on std hosts
/// (it vectorises; libm's x86 version is an opaque `sqrtss`), libm's otherwise.
#[inline(always)]
pub fn sqrt(x: f32) -> f32 {
    #[cfg(feature = "std")]
    {
        x.sqrt()
    }
    #[cfg(not(feature = "std"))]
    {
        libm::sqrtf(x)
    }
}

/// `y += alpha · x`.
#[inline(always)]
pub fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_sums_to_one_and_is_shift_invariant() {
        let mut a = [1.0f32, 2.0, 3.0, -50.0];
        let mut b = [101.0f32, 102.0, 103.0, 50.0];
        softmax_strided(&mut a, 0, 1, 4);
        softmax_strided(&mut b, 0, 1, 4);
        assert!((a.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6);
        }
    }

    #[test]
    fn exp_fast_is_within_2_ulp() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 + i as f32 * (95.0 / 200_000.0);
            if x > 88.0 {
                break;
            }
            let want = libm::exp(x as f64);
            let got = exp_fast(x) as f64;
            let ulp = (libm::exp(x as f64) as f32).abs() as f64 * f32::EPSILON as f64;
            worst = worst.max((got - want).abs() / ulp);
        }
        assert!(worst <= 2.1, "{worst} ulp");
        assert_eq!(exp_fast(-1000.0), exp_fast(-87.0));
        let mut a = [
            1.0f32, 2.0, 3.0, -50.0, 0.5, 7.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 1.0,
            2.0,
        ];
        let mut b = a;
        let n = a.len();
        softmax_strided(&mut a, 0, 1, n);
        softmax_fast(&mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-6 * x.max(1e-30), "{x} vs {y}");
        }
    }

    #[test]
    fn dot_matches_naive() {
        let a: [f32; 19] = core::array::from_fn(|i| i as f32 * 0.5 - 3.0);
        let b: [f32; 19] = core::array::from_fn(|i| 1.0 / (i as f32 + 1.0));
        let naive: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((dot(&a, &b) - naive).abs() < 1e-5);
    }

    #[test]
    fn l2_rows_are_unit_and_zero_rows_stay_zero() {
        let mut x = [3.0f32, 4.0, 0.0, 0.0];
        l2_normalise_rows(&mut x, 2);
        assert_eq!(x, [0.6, 0.8, 0.0, 0.0]);
    }
}
