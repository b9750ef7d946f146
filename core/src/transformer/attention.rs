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
use crate::nn::{axpy, layer_norm, relu, softmax_fast};
use crate::tensor::TensorView;
use crate::transformer::embedding::{Embedder, TokenGeometry};
use crate::transformer::params::AttentionLayer;
use crate::transformer::tables::RowScores;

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
#[allow(clippy::too_many_arguments)]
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
#[inline(always)]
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
    e_prime: Option<&mut [f32]>,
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
    let s = if ws.is_some() {
        Some(s.ok_or(Error::Internal)?)
    } else {
        None
    };
    let rows = SelfRows {
        dims,
        l,
        scale,
        q: &b.q[..l * d],
        k: &b.k[..l * d],
        v: &b.v[..l * d],
        wp,
        ws,
    };
    let scores = b
        .scores
        .get_mut(..(2 + CROSS_BLOCK) * l * heads)
        .ok_or(Error::Internal)?;
    let attn = b.attn.get_mut(..l * d).ok_or(Error::Internal)?;
    let e_prime = match e_prime {
        Some(e) => Some(e.get_mut(..l * d).ok_or(Error::Internal)?),
        None => None,
    };
    self_rows(&rows, geo, emb, g, s, scores, b.fold, attn, e_prime)?;
    output_block(layer, dims, l, &b.attn[..l * d], x, b.z, b.hidden, b.widen)
}

/// Per-layer inputs of the self-attention row loop.
struct SelfRows<'a> {
    dims: Dims,
    l: usize,
    scale: f32,
    q: &'a [f32],
    k: &'a [f32],
    v: &'a [f32],
    wp: &'a [f32],
    ws: Option<&'a [f32]>,
}

/// The query-row loop of [`self_layer`], compiled for the host's widest vector unit (the
/// arithmetic is the same in every variant).
#[allow(clippy::too_many_arguments)]
fn self_rows(
    r: &SelfRows<'_>,
    geo: &TokenGeometry<'_>,
    emb: &mut Embedder<'_, '_>,
    g: &mut [f32],
    s: Option<&mut [f32]>,
    scores: &mut [f32],
    fold: &mut [f32],
    attn: &mut [f32],
    e_prime: Option<&mut [f32]>,
) -> Result<()> {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F is present (checked just above).
            #[allow(unsafe_code)]
            return unsafe {
                wide::self_rows_avx512(r, geo, emb, g, s, scores, fold, attn, e_prime)
            };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked just above).
            #[allow(unsafe_code)]
            return unsafe { wide::self_rows_avx2(r, geo, emb, g, s, scores, fold, attn, e_prime) };
        }
    }
    self_rows_generic(r, geo, emb, g, s, scores, fold, attn, e_prime)
}

/// For every query row `i`: head-major scores `q_h·k_hj + (W_p,hᵀ q_h)·r^p_ij
/// [+ (W_s,hᵀ q_h)·r^s_ij]`, scaled and softmaxed over `j`; then `o_i = Σ_j a_hij v_hj` and
/// `E′_i = Σ_j a_hij r^s_ij` (per head's channels).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn self_rows_generic(
    r: &SelfRows<'_>,
    geo: &TokenGeometry<'_>,
    emb: &mut Embedder<'_, '_>,
    g: &mut [f32],
    mut s: Option<&mut [f32]>,
    scores: &mut [f32],
    fold: &mut [f32],
    attn: &mut [f32],
    mut e_prime: Option<&mut [f32]>,
) -> Result<()> {
    let Dims { d, heads } = r.dims;
    let dh = r.dims.dh();
    let l = r.l;
    let (up, rest) = fold.split_at_mut(heads * d);
    let us = &mut rest[..heads * d];
    let (scores, rest) = scores.split_at_mut(l * heads);
    let (heads_major, key_scores) = rest.split_at_mut(l * heads);
    let key_scores = &mut key_scores[..CROSS_BLOCK * l * heads];
    for i in 0..l {
        let qi = &r.q[i * d..(i + 1) * d];
        // q_h·k_hj for a block of query rows at a time (one matrix product per head).
        let (b0, row) = (i - i % CROSS_BLOCK, i % CROSS_BLOCK);
        if row == 0 {
            let rows = CROSS_BLOCK.min(l - b0);
            for h in 0..heads {
                let qh =
                    MatRef::new(&r.q[b0 * d + h * dh..], rows, dh, d, 1).ok_or(Error::Internal)?;
                let kh = MatRef::new(&r.k[h * dh..], l, dh, d, 1)
                    .ok_or(Error::Internal)?
                    .t();
                let out = &mut key_scores[h * CROSS_BLOCK * l..][..rows * l];
                let mut c = MatMut::row_major(out, rows, l).ok_or(Error::Internal)?;
                if !gemm(1.0, qh, kh, 0.0, &mut c) {
                    return Err(Error::Internal);
                }
            }
        }
        for (j, sc) in scores.chunks_exact_mut(heads).enumerate() {
            for (h, v) in sc.iter_mut().enumerate() {
                *v = key_scores[h * CROSS_BLOCK * l + row * l + j];
            }
        }
        fold_query(qi, r.wp, r.dims, up);
        if let Some(ws) = r.ws {
            fold_query(qi, ws, r.dims, us);
        }
        let mut rs = RowScores {
            up,
            us: r.ws.map(|_| &*us),
            heads,
            scores: &mut *scores,
        };
        emb.scores(geo, i, g, s.as_deref_mut(), &mut rs)?;
        // Key-major scores to head-major rows, scaled; softmax over the keys of each head.
        for (j, sc) in scores.chunks_exact(heads).enumerate() {
            for (h, &v) in sc.iter().enumerate() {
                heads_major[h * l + j] = v * r.scale;
            }
        }
        let scores = &mut *heads_major;
        for h in 0..heads {
            softmax_fast(&mut scores[h * l..(h + 1) * l]);
        }
        weighted_rows(scores, r.v, r.dims, l, &mut attn[i * d..(i + 1) * d]);
        if let (Some(ep), Some(s)) = (e_prime.as_deref_mut(), s.as_deref()) {
            weighted_rows(scores, s, r.dims, l, &mut ep[i * d..(i + 1) * d]);
        }
    }
    Ok(())
}

/// `out[h-channels] = Σ_j a[h·L + j] · rows[j][h-channels]` with the sums held in registers
/// (sixteen channels at a time) rather than in `out`.
#[inline(always)]
fn weighted_rows(a: &[f32], rows: &[f32], dims: Dims, l: usize, out: &mut [f32]) {
    const W: usize = 16;
    let Dims { d, heads } = dims;
    let dh = dims.dh();
    for h in 0..heads {
        let a = &a[h * l..(h + 1) * l];
        let mut c = h * dh;
        let end = (h + 1) * dh;
        while c + W <= end {
            let mut acc = [0.0f32; W];
            for (j, &w) in a.iter().enumerate() {
                let v = &rows[j * d + c..j * d + c + W];
                for t in 0..W {
                    acc[t] += w * v[t];
                }
            }
            out[c..c + W].copy_from_slice(&acc);
            c += W;
        }
        if c < end {
            let o = &mut out[c..end];
            o.fill(0.0);
            for (j, &w) in a.iter().enumerate() {
                axpy(w, &rows[j * d + c..j * d + end], o);
            }
        }
    }
}

/// Wide-vector builds of the self-attention row loop for std x86-64 hosts.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod wide {
    use super::{Embedder, Result, SelfRows, TokenGeometry, self_rows_generic};

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(super) fn self_rows_avx512(
        r: &SelfRows<'_>,
        geo: &TokenGeometry<'_>,
        emb: &mut Embedder<'_, '_>,
        g: &mut [f32],
        s: Option<&mut [f32]>,
        scores: &mut [f32],
        fold: &mut [f32],
        attn: &mut [f32],
        e_prime: Option<&mut [f32]>,
    ) -> Result<()> {
        self_rows_generic(r, geo, emb, g, s, scores, fold, attn, e_prime)
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2")]
    pub(super) fn self_rows_avx2(
        r: &SelfRows<'_>,
        geo: &TokenGeometry<'_>,
        emb: &mut Embedder<'_, '_>,
        g: &mut [f32],
        s: Option<&mut [f32]>,
        scores: &mut [f32],
        fold: &mut [f32],
        attn: &mut [f32],
        e_prime: Option<&mut [f32]>,
    ) -> Result<()> {
        self_rows_generic(r, geo, emb, g, s, scores, fold, attn, e_prime)
    }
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
            for row in sc.chunks_exact_mut(lm) {
                softmax_fast(row);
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
