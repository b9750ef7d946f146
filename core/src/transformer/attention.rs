//! Streaming attention layers (facts §4.3–4.4, spec §3.3–3.4, §3.6).
//!
//! Self-attention runs in blocks of [`CROSS_BLOCK`] query rows: the key scores `q_h·k_hj` and
//! the outputs `Σ_j a_hij v_hj` are matrix products per block, the structure-embedding terms
//! come one query row at a time from the [`Embedder`] (GSE) and, in the tabulated mode, from
//! [`crate::transformer::skeletal`] (skeleton terms, matrix products per block). The
//! per-layer projections `proj_p`, `proj_s` are folded into the query
//! (`q_h · (W_h e + b_h) = (W_hᵀ q_h) · e + q_h · b_h`; the last term is the same for every key
//! and cancels in the softmax, so it is dropped). Cross-attention runs in blocks of
//! [`CROSS_BLOCK`] query rows. Nothing of size L × L × d, or L × L, is ever held: a block's
//! scores are `CROSS_BLOCK × H × L`.

use crate::error::{Error, Result};
use crate::linalg::dense::linear;
use crate::linalg::{MatMut, MatRef, gemm};
use crate::model::layers::Linear;
use crate::nn::{axpy, layer_norm, relu, softmax_fast};
use crate::tensor::TensorView;
use crate::transformer::basis::LowRank;
use crate::transformer::embedding::{Embedder, TokenGeometry};
use crate::transformer::params::AttentionLayer;
use crate::transformer::skeletal::{add_angle_scores, angle_histogram, rotate};
use crate::transformer::tables::{DistanceScores, RowScores, Table};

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
    /// One row of `r^s`, `L × d` (exact mode, skeleton models).
    pub row_skeleton: &'w mut [f32],
    /// Key-major embedding scores of one query row (`L × H`), then the head-major scores and
    /// probabilities of a block of rows (`CROSS_BLOCK × H × L`); a cross block
    /// (`CROSS_BLOCK × L`).
    pub scores: &'w mut [f32],
    /// Folded queries `W_pᵀ q_h` of a block of rows, then `W_sᵀ q_h` of one row (exact
    /// mode), `(CROSS_BLOCK + 1) × H × d`.
    pub fold: &'w mut [f32],
    /// `proj_p`, `proj_s` and the skeleton distance projection widened from f16, the
    /// composite `W_s·A`, the projection's bias (`4 d² + d`).
    pub layer_weights: &'w mut [f32],
    /// Folded skeleton queries of a block of rows (`CROSS_BLOCK × H × d`, tabulated skeleton
    /// models).
    pub skel_fold: &'w mut [f32],
    /// Folded distance queries of a block of rows (`CROSS_BLOCK × H × d`, likewise).
    pub skel_z: &'w mut [f32],
    /// Scalar angle tables of a block of rows (`CROSS_BLOCK × ANGLE_TABLE_ENTRIES × H`,
    /// likewise).
    pub skel_tables: &'w mut [f32],
    /// Rank-`m` products of a block of rows (`CROSS_BLOCK × H × BASIS_MAX`, likewise).
    pub skel_basis: &'w mut [f32],
    /// `C_d up_h` of a block of rows (`CROSS_BLOCK × H × BASIS_MAX`, tabulated mode).
    pub dist_fold: &'w mut [f32],
    /// Scalar distance tables of one row (`H × DISTANCE_TABLE_ENTRIES`, tabulated mode).
    pub dist_row: &'w mut [f32],
    /// The GEMM packing panels of the linear layers.
    pub pack: &'w mut [f32],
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
    pack: &mut [f32],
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
        pack,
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
        pack,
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
        pack,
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

/// [`fold_query`] for the block of `rows` query rows from `b0`, as one product per head:
/// `out[row·H·d + h·d..][..d] = W_hᵀ q_{b0+row, h}`.
fn fold_block(
    q: &[f32],
    w: &[f32],
    dims: Dims,
    b0: usize,
    rows: usize,
    out: &mut [f32],
    pack: &mut [f32],
) -> Result<()> {
    let (d, dh, heads) = (dims.d, dims.dh(), dims.heads);
    for h in 0..heads {
        let qh = q.get(b0 * d + h * dh..).ok_or(Error::Internal)?;
        let qh = MatRef::new(qh, rows, dh, d, 1).ok_or(Error::Internal)?;
        let wh = w.get(h * dh * d..).ok_or(Error::Internal)?;
        let wh = MatRef::new(wh, dh, d, d, 1).ok_or(Error::Internal)?;
        let o = out.get_mut(h * d..).ok_or(Error::Internal)?;
        let mut o = MatMut::new(o, rows, d, heads * d, 1).ok_or(Error::Internal)?;
        gemm_into(qh, wh, 0.0, &mut o, pack)?;
    }
    Ok(())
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
    let proj = |lin: &Linear<'_>, x: &[f32], out: &mut [f32], pack: &mut [f32]| {
        linear(x, l, d, &lin.weight, &lin.bias, d, out, pack)
    };
    let xs = x.get(..l * d).ok_or(Error::Internal)?;
    proj(&layer.proj_q, xs, b.q, b.pack)?;
    proj(&layer.proj_k, xs, b.k, b.pack)?;
    proj(&layer.proj_v, xs, b.v, b.pack)?;
    let proj_p = layer.proj_p.as_ref().ok_or(Error::Internal)?;
    let (wp_buf, rest) = b
        .layer_weights
        .split_at_mut_checked(d * d)
        .ok_or(Error::Internal)?;
    let (ws_buf, rest) = rest.split_at_mut_checked(d * d).ok_or(Error::Internal)?;
    let wp = f32_weight(proj_p, wp_buf)?;
    let ws = match (&layer.proj_s, e_prime.is_some()) {
        (Some(p), true) => Some(f32_weight(p, ws_buf)?),
        (None, false) => None,
        _ => return Err(Error::Internal),
    };
    // The tabulated mode's skeleton terms (module `skeletal`): `A` and `b` of the skeleton
    // distance projection, and the composite `W_s·A` for the folded distance query.
    let separable = match (ws, emb.skeleton_angle_table()) {
        (Some(ws), Some(table)) => {
            let pd = emb.skeleton_distance_projection().ok_or(Error::Internal)?;
            let (a_buf, rest) = rest.split_at_mut_checked(d * d).ok_or(Error::Internal)?;
            let (c_buf, bias_buf) = rest.split_at_mut_checked(d * d).ok_or(Error::Internal)?;
            let a = f32_weight(&pd, a_buf)?;
            let bias = weight_f32(&pd.bias, bias_buf)?;
            let am = MatRef::row_major(a, d, d).ok_or(Error::Internal)?;
            let wm = MatRef::row_major(ws, d, d).ok_or(Error::Internal)?;
            let mut cm = MatMut::row_major(c_buf, d, d).ok_or(Error::Internal)?;
            if !gemm(1.0, wm, am, 0.0, &mut cm, &mut *b.pack) {
                return Err(Error::Internal);
            }
            let pe = geo.rho_pe.get(..l * d).ok_or(Error::Internal)?;
            Some(Separable {
                table,
                angle: emb.skeleton_angle_basis(),
                rho: geo.rho_basis,
                a,
                bias: bias.get(..d).ok_or(Error::Internal)?,
                composite: &c_buf[..d * d],
                pe,
            })
        }
        _ => None,
    };
    let scale = 1.0 / libm::sqrtf(dh as f32);
    let rows = SelfRows {
        dims,
        l,
        scale,
        q: &b.q[..l * d],
        k: &b.k[..l * d],
        v: &b.v[..l * d],
        wp,
        ws,
        separable,
        dist: emb.distance_basis(),
    };
    let s = if ws.is_some() && rows.separable.is_none() {
        Some(b.row_skeleton.get_mut(..l * d).ok_or(Error::Internal)?)
    } else {
        None
    };
    let n_a = rows.separable.as_ref().map_or(0, |s| s.table.entries());
    let mut rb = RowBuffers {
        g: b.row_embedding.get_mut(..l * d).ok_or(Error::Internal)?,
        s,
        scores: b
            .scores
            .get_mut(..(1 + CROSS_BLOCK) * l * heads)
            .ok_or(Error::Internal)?,
        fold: b
            .fold
            .get_mut(..(CROSS_BLOCK + 1) * heads * d)
            .ok_or(Error::Internal)?,
        attn: b.attn.get_mut(..l * d).ok_or(Error::Internal)?,
        e_prime: match e_prime {
            Some(e) => Some(e.get_mut(..l * d).ok_or(Error::Internal)?),
            None => None,
        },
        skel_fold: b
            .skel_fold
            .get_mut(..on(n_a, CROSS_BLOCK * heads * d))
            .ok_or(Error::Internal)?,
        skel_z: b
            .skel_z
            .get_mut(..on(n_a, CROSS_BLOCK * heads * d))
            .ok_or(Error::Internal)?,
        skel_tables: b
            .skel_tables
            .get_mut(..CROSS_BLOCK * n_a * heads)
            .ok_or(Error::Internal)?,
        skel_basis: &mut *b.skel_basis,
        dist_fold: &mut *b.dist_fold,
        dist_row: &mut *b.dist_row,
        pack: &mut *b.pack,
    };
    self_rows(&rows, geo, emb, &mut rb)?;
    output_block(layer, dims, l, &b.attn[..l * d], x, b.z, b.hidden, b.pack)
}

/// `n` when `gate > 0`, else 0.
const fn on(gate: usize, n: usize) -> usize {
    if gate > 0 { n } else { 0 }
}

/// The skeleton terms of the tabulated mode (module `skeletal`).
struct Separable<'a> {
    /// The skeleton angle table `T^s_a`.
    table: Table<'a>,
    /// Its rank-`m` form, when it has one (module `basis`).
    angle: Option<LowRank<'a>>,
    /// The rank-`m` form of the `PE(ρ_j)` rows, when they have one.
    rho: Option<LowRank<'a>>,
    /// `A`, the skeleton distance projection (`d × d`, out × in).
    a: &'a [f32],
    /// Its bias `b`.
    bias: &'a [f32],
    /// `W_s·A` (`d × d`).
    composite: &'a [f32],
    /// `PE(ρ_j / σ^s_d)` rows of the cloud (`L × d`).
    pe: &'a [f32],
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
    separable: Option<Separable<'a>>,
    /// The GSE distance table in rank-`m` form (`ℓ` transposed), when it has one.
    dist: Option<LowRank<'a>>,
}

/// Scratch and outputs of the self-attention row loop.
struct RowBuffers<'b> {
    /// One GSE row (`L × d` in the exact mode).
    g: &'b mut [f32],
    /// `r^s` rows of one query (exact mode, skeleton models).
    s: Option<&'b mut [f32]>,
    /// Key-major scores of one row, head-major probabilities, key scores of a block.
    scores: &'b mut [f32],
    /// Folded queries `W_p,hᵀ q_h` of a block of rows, `W_s,hᵀ q_h` of one row.
    fold: &'b mut [f32],
    /// Attention output.
    attn: &'b mut [f32],
    /// `E′` (skeleton models).
    e_prime: Option<&'b mut [f32]>,
    /// `W_s,hᵀ q_h` of a block of rows (separable skeleton terms).
    skel_fold: &'b mut [f32],
    /// Folded distance queries `z_h`, then `Σ_j a_hj PE(ρ_j)`, of a block of rows.
    skel_z: &'b mut [f32],
    /// Per-query scalar angle tables, then angle histograms, of a block of rows.
    skel_tables: &'b mut [f32],
    /// Rank-`m` products of a block of rows (`CROSS_BLOCK × H × BASIS_MAX`).
    skel_basis: &'b mut [f32],
    /// `C_d up_h` of a block of rows.
    dist_fold: &'b mut [f32],
    /// Scalar distance tables of one row.
    dist_row: &'b mut [f32],
    /// Packing panels of the row products.
    pack: &'b mut [f32],
}

/// The query-row loop of [`self_layer`], compiled for the host's widest vector unit (the
/// arithmetic is the same in every variant).
fn self_rows(
    r: &SelfRows<'_>,
    geo: &TokenGeometry<'_>,
    emb: &mut Embedder<'_, '_>,
    b: &mut RowBuffers<'_>,
) -> Result<()> {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F is present (checked just above).
            #[allow(unsafe_code)]
            return unsafe { wide::self_rows_avx512(r, geo, emb, b) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked just above).
            #[allow(unsafe_code)]
            return unsafe { wide::self_rows_avx2(r, geo, emb, b) };
        }
    }
    self_rows_generic(r, geo, emb, b)
}

/// `c[rows × cols] (+)= a·b` as a checked [`gemm`] (packing panels in `pack`).
fn gemm_into(
    a: MatRef<'_>,
    b: MatRef<'_>,
    beta: f32,
    c: &mut MatMut<'_>,
    pack: &mut [f32],
) -> Result<()> {
    gemm(1.0, a, b, beta, c, pack)
        .then_some(())
        .ok_or(Error::Internal)
}

/// For every query row `i`: head-major scores `q_h·k_hj + (W_p,hᵀ q_h)·r^p_ij
/// [+ (W_s,hᵀ q_h)·r^s_ij]`, scaled and softmaxed over `j`; then `o_i = Σ_j a_hij v_hj` and
/// `E′_i = Σ_j a_hij r^s_ij` (per head's channels). Rows run in blocks of [`CROSS_BLOCK`]:
/// the key scores, and in the tabulated mode the skeleton terms, are matrix products per
/// block.
#[inline(always)]
fn self_rows_generic(
    r: &SelfRows<'_>,
    geo: &TokenGeometry<'_>,
    emb: &mut Embedder<'_, '_>,
    b: &mut RowBuffers<'_>,
) -> Result<()> {
    let Dims { d, heads } = r.dims;
    let dh = r.dims.dh();
    let l = r.l;
    let hd = heads * d;
    let pack = &mut *b.pack;
    let (up_block, us) = b.fold.split_at_mut(CROSS_BLOCK * hd);
    let (scores, rest) = b.scores.split_at_mut(l * heads);
    let key_scores = &mut rest[..CROSS_BLOCK * l * heads];
    let sc = emb.scales();
    let n_a = r.separable.as_ref().map_or(0, |s| s.table.entries());
    let mut b0 = 0;
    while b0 < l {
        let rows = CROSS_BLOCK.min(l - b0);
        // q_h·k_hj for the block (one matrix product per head).
        for h in 0..heads {
            let qh = MatRef::new(&r.q[b0 * d + h * dh..], rows, dh, d, 1).ok_or(Error::Internal)?;
            let kh = MatRef::new(&r.k[h * dh..], l, dh, d, 1)
                .ok_or(Error::Internal)?
                .t();
            let mut c = MatMut::new(&mut key_scores[h * l..], rows, l, heads * l, 1)
                .ok_or(Error::Internal)?;
            gemm_into(qh, kh, 0.0, &mut c, pack)?;
        }
        fold_block(r.q, r.wp, r.dims, b0, rows, up_block, pack)?;
        if let Some(lr) = &r.dist {
            // v_h = C_d up_h for the block: the distance term's scalar tables (tables.rs).
            let rh = rows * heads;
            let m = lr.m;
            let u = MatRef::row_major(&up_block[..rh * d], rh, d).ok_or(Error::Internal)?;
            let nodes = MatRef::row_major(lr.nodes, m, d).ok_or(Error::Internal)?;
            let v = b.dist_fold.get_mut(..rh * m).ok_or(Error::Internal)?;
            let mut v = MatMut::row_major(v, rh, m).ok_or(Error::Internal)?;
            gemm_into(u, nodes.t(), 0.0, &mut v, pack)?;
        }
        if let (Some(sp), Some(ws)) = (&r.separable, r.ws) {
            // Distance terms z_h·PE(ρ_j) and the queries' scalar angle tables, per block.
            fold_block(r.q, ws, r.dims, b0, rows, b.skel_fold, pack)?;
            fold_block(r.q, sp.composite, r.dims, b0, rows, b.skel_z, pack)?;
            for row in 0..rows {
                let i = b0 + row;
                let pe_i = &sp.pe[i * d..(i + 1) * d];
                for zh in b.skel_z[row * hd..(row + 1) * hd].chunks_exact_mut(d) {
                    rotate(pe_i, zh);
                }
            }
            // Rows (row, h) throughout: one product for all heads of the block.
            let rh = rows * heads;
            let z = MatRef::row_major(&b.skel_z[..rh * d], rh, d).ok_or(Error::Internal)?;
            let mut c =
                MatMut::row_major(&mut key_scores[..rh * l], rh, l).ok_or(Error::Internal)?;
            match &sp.rho {
                // z·PE(ρ_j) = (z·C_ρᵀ)·ℓ(ρ_j).
                Some(lr) => {
                    let m = lr.m;
                    let nodes = MatRef::row_major(lr.nodes, m, d).ok_or(Error::Internal)?;
                    let zb = b.skel_basis.get_mut(..rh * m).ok_or(Error::Internal)?;
                    let mut zm = MatMut::row_major(zb, rh, m).ok_or(Error::Internal)?;
                    gemm_into(z, nodes.t(), 0.0, &mut zm, pack)?;
                    let zb =
                        MatRef::row_major(&b.skel_basis[..rh * m], rh, m).ok_or(Error::Internal)?;
                    let phi = MatRef::row_major(lr.phi, l, m).ok_or(Error::Internal)?;
                    gemm_into(zb, phi.t(), 1.0, &mut c, pack)?;
                }
                None => {
                    let pe_t = MatRef::row_major(sp.pe, l, d).ok_or(Error::Internal)?.t();
                    gemm_into(z, pe_t, 1.0, &mut c, pack)?;
                }
            }
            match &sp.angle {
                // f_h(t) = us_h·T[t] = (C_a us_h)·ℓ(x_t).
                Some(lr) => {
                    let m = lr.m;
                    let u =
                        MatRef::row_major(&b.skel_fold[..rh * d], rh, d).ok_or(Error::Internal)?;
                    let nodes = MatRef::row_major(lr.nodes, m, d).ok_or(Error::Internal)?;
                    let ub = b.skel_basis.get_mut(..rh * m).ok_or(Error::Internal)?;
                    let mut um = MatMut::row_major(ub, rh, m).ok_or(Error::Internal)?;
                    gemm_into(u, nodes.t(), 0.0, &mut um, pack)?;
                    let phi = MatRef::row_major(lr.phi, n_a, m).ok_or(Error::Internal)?;
                    for h in 0..heads {
                        let uh = MatRef::new(&b.skel_basis[h * m..], rows, m, heads * m, 1)
                            .ok_or(Error::Internal)?;
                        let mut f =
                            MatMut::new(&mut b.skel_tables[h..], rows, n_a, n_a * heads, heads)
                                .ok_or(Error::Internal)?;
                        gemm_into(uh, phi.t(), 0.0, &mut f, pack)?;
                    }
                }
                None => {
                    let table = MatRef::row_major(sp.table.data(), n_a, d)
                        .ok_or(Error::Internal)?
                        .t();
                    for h in 0..heads {
                        let u = MatRef::new(&b.skel_fold[h * d..], rows, d, hd, 1)
                            .ok_or(Error::Internal)?;
                        let mut f =
                            MatMut::new(&mut b.skel_tables[h..], rows, n_a, n_a * heads, heads)
                                .ok_or(Error::Internal)?;
                        gemm_into(u, table, 0.0, &mut f, pack)?;
                    }
                }
            }
        }
        for row in 0..rows {
            let i = b0 + row;
            let qi = &r.q[i * d..(i + 1) * d];
            scores.fill(0.0);
            let up = &up_block[row * hd..(row + 1) * hd];
            let exact_skeleton = r.ws.is_some() && r.separable.is_none();
            if let (Some(ws), true) = (r.ws, exact_skeleton) {
                fold_query(qi, ws, r.dims, us);
            }
            let dist = match &r.dist {
                Some(lr) => Some(DistanceScores {
                    m: lr.m,
                    v: b.dist_fold
                        .get(row * heads * lr.m..(row + 1) * heads * lr.m)
                        .ok_or(Error::Internal)?,
                    phi_t: lr.phi,
                    f: &mut *b.dist_row,
                }),
                None => None,
            };
            let mut rs = RowScores {
                up,
                dist,
                us: if exact_skeleton { Some(&*us) } else { None },
                heads,
                scores: &mut *scores,
            };
            let s = if exact_skeleton {
                b.s.as_deref_mut()
            } else {
                None
            };
            emb.scores(geo, i, b.g, s, &mut rs)?;
            let tables = &mut b.skel_tables[row * n_a * heads..(row + 1) * n_a * heads];
            if r.separable.is_some() {
                add_angle_scores(tables, &sc, &emb.row_cells(l), heads, scores);
            }
            // The key-major embedding terms join the head-major key scores, scaled; softmax
            // over the keys of each head, in place: the row's probabilities.
            let probs = &mut key_scores[row * heads * l..(row + 1) * heads * l];
            for (j, s) in scores.chunks_exact(heads).enumerate() {
                for (h, &v) in s.iter().enumerate() {
                    let x = &mut probs[h * l + j];
                    *x = (*x + v) * r.scale;
                }
            }
            for p in probs.chunks_exact_mut(l) {
                softmax_fast(p);
            }
            let probs = &*probs;
            if r.separable.is_some() {
                angle_histogram(&sc, &emb.row_cells(l), probs, heads, tables);
            } else if let (Some(ep), Some(s)) = (b.e_prime.as_deref_mut(), b.s.as_deref()) {
                weighted_rows(probs, s, r.dims, l, &mut ep[i * d..(i + 1) * d]);
            }
        }
        // o_i = Σ_j a_hij v_hj for the block, per head.
        for h in 0..heads {
            let p =
                MatRef::new(&key_scores[h * l..], rows, l, heads * l, 1).ok_or(Error::Internal)?;
            let vh = MatRef::new(&r.v[h * dh..], l, dh, d, 1).ok_or(Error::Internal)?;
            let mut o = MatMut::new(&mut b.attn[b0 * d + h * dh..], rows, dh, d, 1)
                .ok_or(Error::Internal)?;
            gemm_into(p, vh, 0.0, &mut o, pack)?;
        }
        if let (Some(sp), Some(ep)) = (&r.separable, b.e_prime.as_deref_mut()) {
            // E′ of the block: the histograms times the angle table, then the distance part
            // A_h·M(a_i)·Σ_j a_hij PE(ρ_j) + b.
            let rh = rows * heads;
            match &sp.angle {
                // hist_h·T = (hist_h·Φ_a)·C_a.
                Some(lr) => {
                    let m = lr.m;
                    let phi = MatRef::row_major(lr.phi, n_a, m).ok_or(Error::Internal)?;
                    for h in 0..heads {
                        let hist = MatRef::new(&b.skel_tables[h..], rows, n_a, n_a * heads, heads)
                            .ok_or(Error::Internal)?;
                        let w = b.skel_basis.get_mut(h * m..).ok_or(Error::Internal)?;
                        let mut w = MatMut::new(w, rows, m, heads * m, 1).ok_or(Error::Internal)?;
                        gemm_into(hist, phi, 0.0, &mut w, pack)?;
                    }
                    for h in 0..heads {
                        let w = MatRef::new(&b.skel_basis[h * m..], rows, m, heads * m, 1)
                            .ok_or(Error::Internal)?;
                        let ch =
                            MatRef::new(&lr.nodes[h * dh..], m, dh, d, 1).ok_or(Error::Internal)?;
                        let mut out = MatMut::new(&mut ep[b0 * d + h * dh..], rows, dh, d, 1)
                            .ok_or(Error::Internal)?;
                        gemm_into(w, ch, 0.0, &mut out, pack)?;
                    }
                }
                None => {
                    for h in 0..heads {
                        let hist = MatRef::new(&b.skel_tables[h..], rows, n_a, n_a * heads, heads)
                            .ok_or(Error::Internal)?;
                        let th = MatRef::new(&sp.table.data()[h * dh..], n_a, dh, d, 1)
                            .ok_or(Error::Internal)?;
                        let mut out = MatMut::new(&mut ep[b0 * d + h * dh..], rows, dh, d, 1)
                            .ok_or(Error::Internal)?;
                        gemm_into(hist, th, 0.0, &mut out, pack)?;
                    }
                }
            }
            let p = MatRef::row_major(&key_scores[..rh * l], rh, l).ok_or(Error::Internal)?;
            let mut y = MatMut::row_major(&mut b.skel_z[..rh * d], rh, d).ok_or(Error::Internal)?;
            match &sp.rho {
                // Σ_j a_j PE(ρ_j) = (Σ_j a_j ℓ(ρ_j))·C_ρ.
                Some(lr) => {
                    let m = lr.m;
                    let phi = MatRef::row_major(lr.phi, l, m).ok_or(Error::Internal)?;
                    let pb = b.skel_basis.get_mut(..rh * m).ok_or(Error::Internal)?;
                    let mut pm = MatMut::row_major(pb, rh, m).ok_or(Error::Internal)?;
                    gemm_into(p, phi, 0.0, &mut pm, pack)?;
                    let pb =
                        MatRef::row_major(&b.skel_basis[..rh * m], rh, m).ok_or(Error::Internal)?;
                    let nodes = MatRef::row_major(lr.nodes, m, d).ok_or(Error::Internal)?;
                    gemm_into(pb, nodes, 0.0, &mut y, pack)?;
                }
                None => {
                    let pe = MatRef::row_major(sp.pe, l, d).ok_or(Error::Internal)?;
                    gemm_into(p, pe, 0.0, &mut y, pack)?;
                }
            }
            for row in 0..rows {
                let pe_i = &sp.pe[(b0 + row) * d..(b0 + row + 1) * d];
                for y in b.skel_z[row * hd..(row + 1) * hd].chunks_exact_mut(d) {
                    rotate(pe_i, y);
                }
            }
            for h in 0..heads {
                let y = MatRef::new(&b.skel_z[h * d..], rows, d, hd, 1).ok_or(Error::Internal)?;
                let ah = MatRef::new(&sp.a[h * dh * d..], dh, d, d, 1)
                    .ok_or(Error::Internal)?
                    .t();
                let mut out = MatMut::new(&mut ep[b0 * d + h * dh..], rows, dh, d, 1)
                    .ok_or(Error::Internal)?;
                gemm_into(y, ah, 1.0, &mut out, pack)?;
            }
            for e in ep[b0 * d..(b0 + rows) * d].chunks_exact_mut(d) {
                for (v, &bv) in e.iter_mut().zip(sp.bias) {
                    *v += bv;
                }
            }
        }
        b0 += rows;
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

/// [`softmax_fast`] of every `len`-long row of `x`, compiled for the host's widest vector unit.
fn softmax_rows(x: &mut [f32], len: usize) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F is present (checked just above).
            #[allow(unsafe_code)]
            return unsafe { wide::softmax_rows_avx512(x, len) };
        }
    }
    softmax_rows_generic(x, len)
}

#[inline(always)]
fn softmax_rows_generic(x: &mut [f32], len: usize) {
    for row in x.chunks_exact_mut(len.max(1)) {
        softmax_fast(row);
    }
}

/// Wide-vector builds of the self-attention row loop for std x86-64 hosts.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod wide {
    use super::{
        Embedder, Result, RowBuffers, SelfRows, TokenGeometry, self_rows_generic,
        softmax_rows_generic,
    };

    #[target_feature(enable = "avx512f")]
    pub(super) fn softmax_rows_avx512(x: &mut [f32], len: usize) {
        softmax_rows_generic(x, len)
    }

    #[target_feature(enable = "avx512f")]
    pub(super) fn self_rows_avx512(
        r: &SelfRows<'_>,
        geo: &TokenGeometry<'_>,
        emb: &mut Embedder<'_, '_>,
        b: &mut RowBuffers<'_>,
    ) -> Result<()> {
        self_rows_generic(r, geo, emb, b)
    }

    #[target_feature(enable = "avx2")]
    pub(super) fn self_rows_avx2(
        r: &SelfRows<'_>,
        geo: &TokenGeometry<'_>,
        emb: &mut Embedder<'_, '_>,
        b: &mut RowBuffers<'_>,
    ) -> Result<()> {
        self_rows_generic(r, geo, emb, b)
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
    let w = &mut *b.pack;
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
    let pack = &mut *w;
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
            if !gemm(scale, qh, kh, 0.0, &mut sm, pack) {
                return Err(Error::Internal);
            }
            softmax_rows(sc, lm);
            let am = MatRef::row_major(sc, rows, lm).ok_or(Error::Internal)?;
            let vh = MatRef::new(&v[h * dh..], lm, dh, d, 1).ok_or(Error::Internal)?;
            let mut om =
                MatMut::new(&mut out[i0 * d + h * dh..], rows, dh, d, 1).ok_or(Error::Internal)?;
            if !gemm(1.0, am, vh, 0.0, &mut om, pack) {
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
        b.pack,
    )
}
