//! Streaming attention layers (facts §4.3–4.4, spec §3.3–3.4, §3.6).
//!
//! Self-attention runs one query row at a time: the row's embeddings `r^p_i·`, `r^s_i·` come
//! from the [`Embedder`], and the per-layer projections `proj_p`, `proj_s` are folded into the
//! query (`q_h · (W_h e + b_h) = (W_hᵀ q_h) · e + q_h · b_h`; the last term is the same for every
//! key and cancels in the softmax, so it is dropped). Cross-attention runs in blocks of
//! [`CROSS_BLOCK`] query rows. Nothing of size L × L × d, or L × L, is ever held.

use crate::error::{Error, Result};
use crate::linalg::dense::linear;
use crate::linalg::{MatMut, MatRef, gemm};
use crate::model::layers::Linear;
use crate::nn::{axpy, dot, layer_norm, relu, softmax_strided};
use crate::tensor::TensorView;
use crate::transformer::embedding::{Embedder, TokenGeometry};
use crate::transformer::params::AttentionLayer;

/// Query rows of one cross-attention block.
pub const CROSS_BLOCK: usize = 64;

/// Working buffers of the attention layers (sizes in [`crate::transformer::plan`]).
#[derive(Debug)]
pub struct AttentionBuffers<'w> {
    /// Queries, `L × d`.
    pub q: &'w mut [f32],
    /// Keys, `L × d`.
    pub k: &'w mut [f32],
    /// Values, `L × d`.
    pub v: &'w mut [f32],
    /// Attention output (and the `X + E′` inputs of cross layers), `L × d`.
    pub attn: &'w mut [f32],
    /// Post-attention residual, `L × d`.
    pub z: &'w mut [f32],
    /// FFN hidden layer, `L × 2d`.
    pub hidden: &'w mut [f32],
    /// One row of `r^p`, `L × d` (cross layers: their output block).
    pub row_embedding: &'w mut [f32],
    /// One row of `r^s`, `L × d` (skeleton models).
    pub row_skeleton: &'w mut [f32],
    /// Scores of one query row (`L × H`) or one cross block (`CROSS_BLOCK × L`).
    pub scores: &'w mut [f32],
    /// Folded queries of one row: `W_pᵀ q_h`, `W_sᵀ q_h`, block query (`3 × H × d`).
    pub fold: &'w mut [f32],
    /// `proj_p` and `proj_s` weights widened from f16 (`2 d²`).
    pub layer_weights: &'w mut [f32],
    /// f16 widening block of the linear layers.
    pub widen: &'w mut [f32],
}

/// Heads and widths.
#[derive(Debug, Clone, Copy)]
pub struct Dims {
    /// Hidden width d.
    pub d: usize,
    /// Heads H.
    pub heads: usize,
}

impl Dims {
    fn dh(&self) -> usize {
        self.d / self.heads
    }
}

/// The weight matrix of `lin` as f32, in place or widened into `buf`.
fn f32_weight<'s>(lin: &Linear<'s>, buf: &'s mut [f32]) -> Result<&'s [f32]> {
    weight_f32(&lin.weight, buf)
}

fn weight_f32<'s>(w: &TensorView<'s>, buf: &'s mut [f32]) -> Result<&'s [f32]> {
    match w.as_f32() {
        Some(s) => Ok(s),
        None => {
            let n = w.widen_into(buf).ok_or(Error::Internal)?;
            Ok(&buf[..n])
        }
    }
}

/// `x ← LN_2(z + squeeze(ReLU(expand(z))))` with `z = LN_1(linear(o) + x)` (facts §4.3):
/// the output projection, residuals and feed-forward block shared by both layer kinds.
fn output_block(
    layer: &AttentionLayer<'_>,
    dims: Dims,
    rows: usize,
    o: &[f32],
    x: &mut [f32],
    z: &mut [f32],
    hidden: &mut [f32],
    widen: &mut [f32],
) -> Result<()> {
    let d = dims.d;
    let x = x.get_mut(..rows * d).ok_or(Error::Internal)?;
    let z = z.get_mut(..rows * d).ok_or(Error::Internal)?;
    let hidden = hidden.get_mut(..rows * 2 * d).ok_or(Error::Internal)?;
    linear(
        o,
        rows,
        d,
        &layer.linear.weight,
        &layer.linear.bias,
        d,
        z,
        widen,
    )?;
    for (zv, &xv) in z.iter_mut().zip(x.iter()) {
        *zv += xv;
    }
    layer_norm(z, d, &layer.norm)?;
    linear(
        z,
        rows,
        d,
        &layer.expand.weight,
        &layer.expand.bias,
        2 * d,
        hidden,
        widen,
    )?;
    relu(hidden);
    linear(
        hidden,
        rows,
        2 * d,
        &layer.squeeze.weight,
        &layer.squeeze.bias,
        d,
        x,
        widen,
    )?;
    for (xv, &zv) in x.iter_mut().zip(z.iter()) {
        *xv += zv;
    }
    layer_norm(x, d, &layer.output_norm)
}

/// `W_hᵀ q_h` for every head: `out[h·d..(h+1)·d] = Σ_c q[h·dh + c] · W[h·dh + c, :]`
/// (`W` is `[d_out = d, d_in = d]`, PyTorch layout).
fn fold_query(q: &[f32], w: &[f32], dims: Dims, out: &mut [f32]) {
    let (d, dh) = (dims.d, dims.dh());
    out[..dims.heads * d].fill(0.0);
    for h in 0..dims.heads {
        let u = &mut out[h * d..(h + 1) * d];
        for c in 0..dh {
            let r = h * dh + c;
            axpy(q[r], &w[r * d..(r + 1) * d], u);
        }
    }
}

/// One skeleton-aware geometric self-attention layer on one cloud (spec §3.3; facts §4.3 when
/// the skeleton branch is off). `x` (`L × d`) is updated in place; with a skeleton, `e_prime`
/// receives the layer's positional encoding `E′`.
#[allow(clippy::too_many_arguments)]
pub fn self_layer(
    layer: &AttentionLayer<'_>,
    dims: Dims,
    x: &mut [f32],
    mut e_prime: Option<&mut [f32]>,
    geo: &TokenGeometry<'_>,
    emb: &mut Embedder<'_, '_>,
    b: &mut AttentionBuffers<'_>,
) -> Result<()> {
    let l = geo.len();
    let Dims { d, heads } = dims;
    let dh = dims.dh();
    let proj = |lin: &Linear<'_>, x: &[f32], out: &mut [f32], widen: &mut [f32]| {
        linear(x, l, d, &lin.weight, &lin.bias, d, out, widen)
    };
    let xs = x.get(..l * d).ok_or(Error::Internal)?;
    proj(&layer.proj_q, xs, b.q, b.widen)?;
    proj(&layer.proj_k, xs, b.k, b.widen)?;
    proj(&layer.proj_v, xs, b.v, b.widen)?;
    let proj_p = layer.proj_p.as_ref().ok_or(Error::Internal)?;
    let (wp_buf, ws_buf) = b.layer_weights.split_at_mut(d * d);
    let wp = f32_weight(proj_p, wp_buf)?;
    let ws = match (&layer.proj_s, e_prime.is_some()) {
        (Some(p), true) => Some(f32_weight(p, ws_buf)?),
        (None, false) => None,
        _ => return Err(Error::Internal),
    };
    let scale = 1.0 / libm::sqrtf(dh as f32);
    let g = b.row_embedding.get_mut(..l * d).ok_or(Error::Internal)?;
    let s = b.row_skeleton.get_mut(..l * d);
    let mut s = if ws.is_some() {
        Some(s.ok_or(Error::Internal)?)
    } else {
        None
    };
    let scores = b.scores.get_mut(..l * heads).ok_or(Error::Internal)?;
    let (up, rest) = b.fold.split_at_mut(heads * d);
    let us = &mut rest[..heads * d];
    let k = &b.k[..l * d];
    let v = &b.v[..l * d];
    for i in 0..l {
        emb.rows(geo, i, g, s.as_deref_mut())?;
        let qi = &b.q[i * d..(i + 1) * d];
        // Scores: q_h·k_hj + (W_p,hᵀ q_h)·r^p_ij [+ (W_s,hᵀ q_h)·r^s_ij].
        for (j, sc) in scores.chunks_exact_mut(heads).enumerate() {
            let kj = &k[j * d..(j + 1) * d];
            for (h, v) in sc.iter_mut().enumerate() {
                *v = dot(&qi[h * dh..(h + 1) * dh], &kj[h * dh..(h + 1) * dh]);
            }
        }
        fold_query(qi, wp, dims, up);
        let gm = MatRef::row_major(g, l, d).ok_or(Error::Internal)?;
        let um = MatRef::row_major(up, heads, d).ok_or(Error::Internal)?.t();
        let mut sm = MatMut::row_major(scores, l, heads).ok_or(Error::Internal)?;
        if !gemm(1.0, gm, um, 1.0, &mut sm) {
            return Err(Error::Internal);
        }
        if let (Some(ws), Some(s)) = (ws, s.as_deref()) {
            fold_query(qi, ws, dims, us);
            let smat = MatRef::row_major(s, l, d).ok_or(Error::Internal)?;
            let um = MatRef::row_major(us, heads, d).ok_or(Error::Internal)?.t();
            let mut sm = MatMut::row_major(scores, l, heads).ok_or(Error::Internal)?;
            if !gemm(1.0, smat, um, 1.0, &mut sm) {
                return Err(Error::Internal);
            }
        }
        for v in scores.iter_mut() {
            *v *= scale;
        }
        for h in 0..heads {
            softmax_strided(scores, h, heads, l);
        }
        // o_i = Σ_j a_hij v_hj; E′_i = Σ_j a_hij r^s_ij (per head's channels).
        let oi = &mut b.attn[i * d..(i + 1) * d];
        oi.fill(0.0);
        for (j, a) in scores.chunks_exact(heads).enumerate() {
            let vj = &v[j * d..(j + 1) * d];
            for h in 0..heads {
                axpy(
                    a[h],
                    &vj[h * dh..(h + 1) * dh],
                    &mut oi[h * dh..(h + 1) * dh],
                );
            }
        }
        if let (Some(ep), Some(s)) = (e_prime.as_deref_mut(), s.as_deref()) {
            let ei = &mut ep[i * d..(i + 1) * d];
            ei.fill(0.0);
            for (j, a) in scores.chunks_exact(heads).enumerate() {
                let sj = &s[j * d..(j + 1) * d];
                for h in 0..heads {
                    axpy(
                        a[h],
                        &sj[h * dh..(h + 1) * dh],
                        &mut ei[h * dh..(h + 1) * dh],
                    );
                }
            }
        }
    }
    output_block(layer, dims, l, &b.attn[..l * d], x, b.z, b.hidden, b.widen)
}

/// One (skeleton-aware) cross-attention layer (spec §3.4; facts §4.4 without a skeleton):
/// queries from `xq + e_q`, keys and values from `xm + e_m` (`E′` of the preceding self layer,
/// absent without a skeleton); the residual adds the output to `xq` alone. `xq` (`Lq × d`) is
/// updated in place.
#[allow(clippy::too_many_arguments)]
pub fn cross_layer(
    layer: &AttentionLayer<'_>,
    dims: Dims,
    lq: usize,
    xq: &mut [f32],
    e_q: Option<&[f32]>,
    lm: usize,
    xm: &[f32],
    e_m: Option<&[f32]>,
    b: &mut AttentionBuffers<'_>,
) -> Result<()> {
    let Dims { d, heads } = dims;
    let dh = dims.dh();
    let sum_into = |out: &mut [f32], x: &[f32], e: Option<&[f32]>| {
        out.copy_from_slice(x);
        if let Some(e) = e {
            for (o, &e) in out.iter_mut().zip(e) {
                *o += e;
            }
        }
    };
    let input = b.attn.get_mut(..lq.max(lm) * d).ok_or(Error::Internal)?;
    let xq_in = xq.get(..lq * d).ok_or(Error::Internal)?;
    sum_into(&mut input[..lq * d], xq_in, e_q.map(|e| &e[..lq * d]));
    let w = &mut *b.widen;
    linear(
        &input[..lq * d],
        lq,
        d,
        &layer.proj_q.weight,
        &layer.proj_q.bias,
        d,
        b.q,
        w,
    )?;
    sum_into(
        &mut input[..lm * d],
        xm.get(..lm * d).ok_or(Error::Internal)?,
        e_m.map(|e| &e[..lm * d]),
    );
    let mem = &input[..lm * d];
    linear(
        mem,
        lm,
        d,
        &layer.proj_k.weight,
        &layer.proj_k.bias,
        d,
        b.k,
        w,
    )?;
    linear(
        mem,
        lm,
        d,
        &layer.proj_v.weight,
        &layer.proj_v.bias,
        d,
        b.v,
        w,
    )?;
    let scale = 1.0 / libm::sqrtf(dh as f32);
    let out = b.row_embedding.get_mut(..lq * d).ok_or(Error::Internal)?;
    let q = &b.q[..lq * d];
    let k = &b.k[..lm * d];
    let v = &b.v[..lm * d];
    let mut i0 = 0;
    while i0 < lq {
        let rows = CROSS_BLOCK.min(lq - i0);
        let sc = b.scores.get_mut(..rows * lm).ok_or(Error::Internal)?;
        for h in 0..heads {
            let qh = MatRef::new(&q[i0 * d + h * dh..], rows, dh, d, 1).ok_or(Error::Internal)?;
            let kh = MatRef::new(&k[h * dh..], lm, dh, d, 1)
                .ok_or(Error::Internal)?
                .t();
            let mut sm = MatMut::row_major(sc, rows, lm).ok_or(Error::Internal)?;
            if !gemm(scale, qh, kh, 0.0, &mut sm) {
                return Err(Error::Internal);
            }
            for r in 0..rows {
                softmax_strided(sc, r * lm, 1, lm);
            }
            let am = MatRef::row_major(sc, rows, lm).ok_or(Error::Internal)?;
            let vh = MatRef::new(&v[h * dh..], lm, dh, d, 1).ok_or(Error::Internal)?;
            let mut om =
                MatMut::new(&mut out[i0 * d + h * dh..], rows, dh, d, 1).ok_or(Error::Internal)?;
            if !gemm(1.0, am, vh, 0.0, &mut om) {
                return Err(Error::Internal);
            }
        }
        i0 += rows;
    }
    output_block(
        layer,
        dims,
        lq,
        &b.row_embedding[..lq * d],
        xq,
        b.z,
        b.hidden,
        b.widen,
    )
}
