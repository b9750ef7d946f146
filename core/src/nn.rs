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
        let n = libm::sqrtf(dot(row, row));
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

/// Softmax of a contiguous row in place.
pub fn softmax(x: &mut [f32]) {
    let n = x.len();
    softmax_strided(x, 0, 1, n);
}

/// `a · b` with eight partial sums (vectorisable; the order is fixed, so results are
/// deterministic).
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        tail += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// `y += alpha · x`.
#[inline]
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
        softmax(&mut a);
        softmax(&mut b);
        assert!((a.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6);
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
