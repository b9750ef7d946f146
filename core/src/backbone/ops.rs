//! Backbone operators on row-major f32 buffers (facts §2, §3.1–3.2).

use crate::error::{Error, Result};
use crate::input::Point;
use crate::pyramid::Table;
use crate::tensor::TensorView;

pub use crate::linalg::dense::{WeightLayout, add_bias, linear, matmul_weight};

/// LeakyReLU negative slope of the backbone (facts §3.1).
pub const LEAKY_SLOPE: f32 = 0.1;
/// GroupNorm epsilon (facts §3.1).
pub const GROUP_NORM_EPS: f64 = 1e-5;

/// In-place LeakyReLU with slope 0.1.
pub fn leaky_relu(x: &mut [f32]) {
    for v in x {
        if *v < 0.0 {
            *v *= LEAKY_SLOPE;
        }
    }
}

/// GroupNorm over all rows of `x[rows × c]` (both stacked clouds), `groups` groups of
/// consecutive channels, biased variance, eps 1e-5, affine (facts §3.1). Statistics in f64;
/// `stats` needs `2·c` entries.
pub fn group_norm(
    x: &mut [f32],
    c: usize,
    groups: usize,
    gamma: &TensorView<'_>,
    beta: &TensorView<'_>,
    stats: &mut [f64],
) -> Result<()> {
    let rows = x.len() / c.max(1);
    let (sum, sq) = stats
        .get_mut(..2 * c)
        .ok_or(Error::Internal)?
        .split_at_mut(c);
    sum.fill(0.0);
    sq.fill(0.0);
    for row in x.chunks_exact(c) {
        for ((s, q), &v) in sum.iter_mut().zip(sq.iter_mut()).zip(row) {
            let v = v as f64;
            *s += v;
            *q += v * v;
        }
    }
    let per = c / groups.max(1);
    let count = (rows * per) as f64;
    // Reuse the buffers: sum[j] ← scale of channel j, sq[j] ← shift of channel j.
    for g in 0..groups {
        let ch = g * per..(g + 1) * per;
        let mean = sum[ch.clone()].iter().sum::<f64>() / count;
        let var = (sq[ch.clone()].iter().sum::<f64>() / count - mean * mean).max(0.0);
        let inv = 1.0 / libm::sqrt(var + GROUP_NORM_EPS);
        for j in ch {
            let ga = gamma.get(j).ok_or(Error::Internal)? as f64;
            let be = beta.get(j).ok_or(Error::Internal)? as f64;
            sum[j] = ga * inv;
            sq[j] = be - mean * ga * inv;
        }
    }
    // Apply in f32: y = x·scale + shift (scale, shift rounded once from f64).
    let (scale, shift) = (&mut sum[..], &mut sq[..]);
    let mut s32 = [0.0f32; 512];
    let mut b32 = [0.0f32; 512];
    let mut c0 = 0;
    while c0 < c {
        let c1 = (c0 + s32.len()).min(c);
        for j in c0..c1 {
            s32[j - c0] = scale[j] as f32;
            b32[j - c0] = shift[j] as f32;
        }
        for row in x.chunks_exact_mut(c) {
            for ((v, &a), &b) in row[c0..c1].iter_mut().zip(&s32).zip(&b32) {
                *v = *v * a + b;
            }
        }
        c0 = c1;
    }
    Ok(())
}

/// Max over each table row of the support features, the padding entry counting as a zero row
/// (facts §3.2 step 5, §8 item 9): `out[rows × c]`.
pub fn max_pool(feats: &[f32], c: usize, table: &Table<'_>, out: &mut [f32]) -> Result<()> {
    for (i, o) in out.chunks_exact_mut(c).enumerate().take(table.rows()) {
        o.fill(f32::NEG_INFINITY);
        for n in table.row(i) {
            if n == table.pad {
                for v in o.iter_mut() {
                    *v = v.max(0.0);
                }
            } else {
                let f = feats
                    .get(n as usize * c..(n as usize + 1) * c)
                    .ok_or(Error::Internal)?;
                for (v, &x) in o.iter_mut().zip(f) {
                    *v = v.max(x);
                }
            }
        }
        if table.width == 0 {
            o.fill(0.0);
        }
    }
    Ok(())
}

/// Scratch a [`kpconv`] call uses.
#[derive(Debug)]
pub struct KpScratch<'s> {
    /// `chunk × K × C_in` rows of influence-weighted features.
    pub gathered: &'s mut [f32],
    /// Per-support feature sums (≥ support count).
    pub row_sums: &'s mut [f32],
    /// The GEMM packing panels.
    pub pack: &'s mut [f32],
}

/// Query rows processed per GEMM in [`kpconv`].
pub const KPCONV_CHUNK: usize = 128;

/// Geometry and parameters of one KPConv call.
#[derive(Debug, Clone, Copy)]
pub struct KpConvArgs<'a, 'p> {
    /// Query points (stacked).
    pub queries: &'p [Point],
    /// Support points (stacked).
    pub supports: &'p [Point],
    /// Neighbour table (queries × width), padded with the support count.
    pub table: &'p Table<'p>,
    /// Kernel points `[K, 3]`.
    pub kernel_points: &'a TensorView<'a>,
    /// Weights `[K, C_in, C_out]`.
    pub weights: &'a TensorView<'a>,
    /// Bias `[C_out]`.
    pub bias: &'a TensorView<'a>,
    /// Influence extent σ.
    pub sigma: f32,
    /// Input width.
    pub c_in: usize,
    /// Output width.
    pub c_out: usize,
}

/// Rigid KPConv with linear influence (facts §2): for query i,
/// `o_i = (Σ_k Σ_h max(0, 1 − ‖s_h − q_i − x_k‖/σ) f_h W_k) / max(c_i, 1) + b`, where `c_i`
/// counts neighbours whose feature vector has a strictly positive sum. Padding (the shadow
/// neighbour) has influence 0 and a zero feature, so it is skipped.
pub fn kpconv(
    args: &KpConvArgs<'_, '_>,
    feats: &[f32],
    out: &mut [f32],
    scratch: &mut KpScratch<'_>,
) -> Result<()> {
    let a = args;
    let k = a.kernel_points.len() / 3;
    let (cin, cout) = (a.c_in, a.c_out);
    let mut kp = [[0.0f32; 3]; 64];
    if k > kp.len() {
        return Err(Error::Internal);
    }
    for (i, p) in kp.iter_mut().enumerate().take(k) {
        for (d, v) in p.iter_mut().enumerate() {
            *v = a.kernel_points.get(i * 3 + d).ok_or(Error::Internal)?;
        }
    }
    let kp = &kp[..k];
    let nsup = a.supports.len();
    let sums = scratch.row_sums.get_mut(..nsup).ok_or(Error::Internal)?;
    for (s, f) in sums.iter_mut().zip(feats.chunks_exact(cin)) {
        *s = f.iter().sum();
    }
    let nq = a.table.rows();
    let kc = k * cin;
    // Slightly above σ² so that rounding never skips a point with positive influence.
    let sigma2 = a.sigma * a.sigma * (1.0 + 1e-5);
    let mut divisor = [0.0f32; KPCONV_CHUNK];
    let mut q0 = 0;
    while q0 < nq {
        let q1 = (q0 + KPCONV_CHUNK).min(nq);
        let rows = q1 - q0;
        let g = scratch
            .gathered
            .get_mut(..rows * kc)
            .ok_or(Error::Internal)?;
        g.fill(0.0);
        for (qi, i) in (q0..q1).enumerate() {
            let q = a.queries.get(i).ok_or(Error::Internal)?;
            let acc = &mut g[qi * kc..(qi + 1) * kc];
            let mut count = 0u32;
            for n in a.table.row(i) {
                if n == a.table.pad {
                    continue;
                }
                let n = n as usize;
                let s = a.supports.get(n).ok_or(Error::Internal)?;
                let f = feats.get(n * cin..(n + 1) * cin).ok_or(Error::Internal)?;
                if sums[n] > 0.0 {
                    count += 1;
                }
                let y = [s[0] - q[0], s[1] - q[1], s[2] - q[2]];
                for (kk, x) in kp.iter().enumerate() {
                    let d = [y[0] - x[0], y[1] - x[1], y[2] - x[2]];
                    let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                    // Influence is zero beyond σ; the squared test only skips work (a point
                    // just inside is still decided by the exact formula below).
                    if d2 > sigma2 {
                        continue;
                    }
                    let w = 1.0 - crate::nn::sqrt(d2) / a.sigma;
                    if w > 0.0 {
                        let dst = &mut acc[kk * cin..(kk + 1) * cin];
                        for (o, &v) in dst.iter_mut().zip(f) {
                            *o += w * v;
                        }
                    }
                }
            }
            divisor[qi] = count.max(1) as f32;
        }
        let o = out.get_mut(q0 * cout..q1 * cout).ok_or(Error::Internal)?;
        matmul_weight(
            g,
            rows,
            kc,
            a.weights,
            WeightLayout::KxN,
            cout,
            o,
            cout,
            false,
            scratch.pack,
        )?;
        for (row, &dv) in o.chunks_exact_mut(cout).zip(&divisor[..rows]) {
            for (j, v) in row.iter_mut().enumerate() {
                *v = *v / dv + a.bias.get(j).ok_or(Error::Internal)?;
            }
        }
        q0 = q1;
    }
    Ok(())
}
