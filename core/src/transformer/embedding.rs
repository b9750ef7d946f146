//! Structure embeddings, one query row at a time (facts §4.2, spec §3.1–3.2, §3.6).
//!
//! For query token `i` the engine needs `r^p_ij` (GSE) and `r^s_ij` (skeleton-aware) for every
//! key `j`: an `L × d` row each, never the `L × L × d` tensor. Every entry is a projection of the
//! sinusoidal encoding of one scalar (a distance, an angle, a distance difference), so there are
//! two ways to produce a row:
//!
//! * [`EmbeddingMode::Exact`]: evaluate `PE` with `sin`/`cos` and project it with the layer's
//!   weights, as the official code does (a matrix product per row).
//! * [`EmbeddingMode::Tabulated`]: `proj(PE(x))` (bias included) is tabulated once per forward
//!   pass on a uniform grid over the range the input needs, and rows are read by linear
//!   interpolation ([`crate::transformer::tables`]) for distances ([`DISTANCE_TABLE_ENTRIES`])
//!   and angles ([`ANGLE_TABLE_ENTRIES`]), error ≤ `h²/8 · max|f''|`. The reduction over
//!   angular neighbours (max or mean) is applied to the interpolated projections, exactly where
//!   the official code applies it; angles use a polynomial `atan2` (≤ 3e-7 rad). The skeleton
//!   terms never form per-pair rows at all ([`crate::transformer::skeletal`]): the distance
//!   difference is evaluated exactly through the separable form of `PE(ρ_i − ρ_j)`, the angles
//!   through per-query scalar tables.
//! * **Rank-`m` forms** ([`crate::transformer::basis`]). Over a bounded range, `PE(x)` is
//!   reproduced by Lagrange interpolation on `m` Chebyshev nodes (truncation ≤ 1e-8 per
//!   channel), so products with tabulated rows or `PE(ρ_j)` rows factor into rank-`m`
//!   products when `m ≤ d / 2`: the GSE distance term becomes per-query scalar tables
//!   (`up_h·T_d[t]`), and the skeleton terms' products with `PE(ρ_j)` and `T^s_a` shrink from
//!   `d` to `m` inner terms. Ranges that need more nodes keep the full products.
//! * **Lookups** ([`crate::transformer::tables`]). The GSE angle table is stored by cells,
//!   `T[k]` beside `S[k] = T[k+1] − T[k]` (`SlopeTable`), so an interpolated row costs one
//!   multiply-add per channel and equals the plain table's bit for bit. The row-scalar pass
//!   also writes every lookup's grid cell and fraction (`Cells`) sixteen keys at a time, with
//!   the keys' coordinates read from per-axis lanes ([`TokenGeometry::lanes`]); the fused GSE
//!   kernel then scores two keys per pass over the channels. None of this changes a result:
//!   the same operations run in the same order.
//!
//! Measured error of the tabulated mode: ≤ 2.8e-5 on the structure embedding of the golden cases;
//! over every transformer output 1.13e-6 from the official outputs (the exact mode: 1.07e-6),
//! and on the final features 4.5e-8 (N_s = 0) / 6.7e-8 (N_s = 64) from the exact mode on the
//! full KITTI layout of the benchmark (`benches/transformer.rs`). The property tests hold both modes to 1e-4 against the
//! reference on random layouts, clouds up to 150 m across and duplicated points.

use crate::config::{ModelConfig, Reduction};
use crate::error::{Error, Result};
use crate::input::Point;
use crate::linalg::dense::linear;
use crate::linalg::{MatMut, MatRef, gemm};
use crate::model::layers::Linear;
use crate::transformer::basis::{BASIS_MAX, Basis, LowRank, nodes_needed};
use crate::transformer::geometry::{
    angle, angle_factor, angle_fast, angle_neighbors, expanded_distance, positional_encoding,
    skeleton_neighbors, sq_norms, sub,
};
use crate::transformer::params::TransformerWeights;
use crate::transformer::tables::{
    Cells, RowScores, SlopeTable, Table, TableSpec, Tables, add_skeleton_angle_rows, build_table,
    fill_rows,
};

/// Entries of the GSE distance table.
pub const DISTANCE_TABLE_ENTRIES: usize = 1024;
/// Entries of each angle table (angles span `[0, 180° / σ_a]`).
pub const ANGLE_TABLE_ENTRIES: usize = 512;

/// How the engine evaluates structure embeddings (spec §3.6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u8)]
pub enum EmbeddingMode {
    /// `sin`/`cos` and a matrix product per query row: the official computation, slow.
    Exact = 0,
    /// Interpolated projection tables built once per forward pass: fast, with an error well
    /// under 1e-4 on the final features (measured: module docs).
    #[default]
    Tabulated = 1,
}

/// Per-token geometry of one cloud, computed once per forward pass (O(L) memory).
#[derive(Debug)]
pub struct TokenGeometry<'w> {
    /// Token positions `Y = [P̂; S]` (L).
    pub tokens: &'w [Point],
    /// Superpoints among them (the first rows).
    pub superpoints: usize,
    /// `‖y‖²` per token (expanded distances).
    pub sq: &'w [f32],
    /// Angular reference neighbours, `L × angle_k` (facts §4.2).
    pub angle_knn: &'w [u32],
    /// Skeleton neighbours `K_j`, `L × k_s` indices into the skeleton points (spec §3.2).
    pub skel_knn: &'w [u32],
    /// `ρ_j = Σ_{s∈K_j} ‖s − y_j‖` per token (spec §3.2).
    pub rho: &'w [f32],
    /// `PE(ρ_j / σ^s_d)` per token, `L × d` (skeleton models; empty otherwise): the factors of
    /// the separable skeleton distance term ([`crate::transformer::skeletal`]).
    pub rho_pe: &'w [f32],
    /// The same rows in rank-`m` form ([`crate::transformer::basis`]): `ℓ(ρ_j / σ^s_d)` per
    /// token and `PE` at the nodes, when `m ≤ d / 2` nodes span the cloud's `ρ` range.
    pub rho_basis: Option<LowRank<'w>>,
    /// The keys' inputs of the tabulated row scalars as contiguous lanes: the token
    /// coordinates by axis (`3 × L`), then with a skeleton the skeleton directions
    /// `s_{K_j[x]} − y_j` by neighbour and axis (`k_s × 3 × L`).
    pub lanes: &'w [f32],
}

/// Buffers of [`TokenGeometry::build`].
#[derive(Debug)]
pub struct GeometryBuffers<'w> {
    /// `L` squared norms.
    pub sq: &'w mut [f32],
    /// `L × angle_k`.
    pub angle_knn: &'w mut [u32],
    /// `L × k_s`.
    pub skel_knn: &'w mut [u32],
    /// `L`.
    pub rho: &'w mut [f32],
    /// `L × d` (skeleton models).
    pub rho_pe: &'w mut [f32],
    /// `(3 + 3·k_s) × L` ([`TokenGeometry::lanes`]).
    pub lanes: &'w mut [f32],
}

impl<'w> TokenGeometry<'w> {
    /// Computes the neighbour structure of `tokens` (the first `superpoints` are superpoints,
    /// the rest skeleton points). `div_term` is the embedding's frequency vector (`d / 2`).
    /// `select` is scratch of `max(angle_k + 1, k_s)` indices and keys.
    pub fn build(
        config: &ModelConfig,
        tokens: &'w [Point],
        superpoints: usize,
        div_term: &[f32],
        b: GeometryBuffers<'w>,
        select: (&mut [u32], &mut [f32]),
    ) -> Result<Self> {
        let l = tokens.len();
        let k = config.transformer.angle_k as usize;
        let ks = if config.has_skeleton() {
            config.skeleton.k_s as usize
        } else {
            0
        };
        let sq = b.sq.get_mut(..l).ok_or(Error::Internal)?;
        sq_norms(tokens, sq);
        let knn = b.angle_knn.get_mut(..l * k).ok_or(Error::Internal)?;
        let (idx, keys) = select;
        for (i, out) in knn.chunks_exact_mut(k).enumerate() {
            if !angle_neighbors(tokens, sq, i, out, (&mut *idx, &mut *keys)) {
                return Err(Error::Internal);
            }
        }
        let skel = b.skel_knn.get_mut(..l * ks).ok_or(Error::Internal)?;
        let rho = b.rho.get_mut(..l).ok_or(Error::Internal)?;
        if ks > 0 {
            let skeleton = &tokens[superpoints..];
            for (j, (out, r)) in skel.chunks_exact_mut(ks).zip(rho.iter_mut()).enumerate() {
                let exclude = j.checked_sub(superpoints);
                *r = skeleton_neighbors(&tokens[j], skeleton, exclude, out, &mut *keys)
                    .ok_or(Error::Internal)?;
            }
        } else {
            rho.fill(0.0);
        }
        let d = 2 * div_term.len();
        let rho_pe = b.rho_pe.get_mut(..if ks > 0 { l * d } else { 0 });
        let rho_pe = rho_pe.ok_or(Error::Internal)?;
        let sigma = config.skeleton.sigma_d;
        for (row, &r) in rho_pe.chunks_exact_mut(d.max(1)).zip(rho.iter()) {
            positional_encoding(r / sigma, div_term, row);
        }
        let lanes = b.lanes.get_mut(..(3 + 3 * ks) * l).ok_or(Error::Internal)?;
        let (axes, dirs) = lanes.split_at_mut(3 * l);
        for (a, axis) in axes.chunks_exact_mut(l.max(1)).enumerate() {
            for (v, p) in axis.iter_mut().zip(tokens) {
                *v = p[a];
            }
        }
        let skeleton = &tokens[superpoints..];
        for (x, dir) in dirs.chunks_exact_mut(3 * l.max(1)).enumerate() {
            for (j, y) in tokens.iter().enumerate() {
                let e = sub(&skeleton[skel[j * ks + x] as usize], y);
                for (a, &v) in e.iter().enumerate() {
                    dir[a * l + j] = v;
                }
            }
        }
        Ok(TokenGeometry {
            tokens,
            superpoints,
            sq,
            angle_knn: knn,
            skel_knn: skel,
            rho,
            rho_pe,
            rho_basis: None,
            lanes,
        })
    }

    /// Adds the rank-`m` form of the `PE(ρ_j / σ^s_d)` rows (skeleton models; `phi` holds
    /// `L × BASIS_MAX` floats, `nodes` `BASIS_MAX × d`). Left out when the cloud's `ρ` range
    /// needs more than `d / 2` nodes.
    pub fn factor_rho(
        &mut self,
        config: &ModelConfig,
        div_term: &[f32],
        phi: &'w mut [f32],
        nodes: &'w mut [f32],
    ) -> Result<()> {
        self.rho_basis = if config.has_skeleton() {
            low_rank_rho(self.rho, config.skeleton.sigma_d, div_term, phi, nodes)?
        } else {
            None
        };
        Ok(())
    }

    /// Number of tokens L.
    pub fn len(&self) -> usize {
        self.tokens.len()
    }

    /// Whether there are no tokens.
    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }

    /// Half the diagonal of the tokens' bounding box, doubled: an upper bound of every
    /// pairwise distance.
    fn diameter(&self) -> f32 {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in self.tokens {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let d = sub(&hi, &lo);
        libm::sqrtf(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    }
}

/// Largest frequency of `div_term`.
fn max_frequency(div_term: &[f32]) -> f32 {
    div_term.iter().fold(0.0f32, |a, &w| a.max(w.abs()))
}

/// The rank-`m` form of the `PE(ρ_j / σ)` rows (spec §3.2, [`crate::transformer::basis`]), or
/// `None` when the range needs more than `d / 2` nodes (the full rows are then cheaper).
fn low_rank_rho<'w>(
    rho: &[f32],
    sigma: f32,
    div_term: &[f32],
    phi: &'w mut [f32],
    nodes: &'w mut [f32],
) -> Result<Option<LowRank<'w>>> {
    let d = 2 * div_term.len();
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for &r in rho {
        let x = r / sigma;
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if rho.is_empty() || !(lo.is_finite() && hi.is_finite()) {
        return Ok(None);
    }
    let Some(m) = nodes_needed(max_frequency(div_term), lo, hi, d / 2) else {
        return Ok(None);
    };
    let basis = Basis::new(lo, hi, m).ok_or(Error::Internal)?;
    let phi = phi.get_mut(..rho.len() * m).ok_or(Error::Internal)?;
    for (row, &r) in phi.chunks_exact_mut(m).zip(rho) {
        basis.eval(r / sigma, row);
    }
    let nodes = nodes.get_mut(..m * d).ok_or(Error::Internal)?;
    for (n, row) in nodes.chunks_exact_mut(d).enumerate() {
        positional_encoding(basis.node(n), div_term, row);
    }
    Ok(Some(LowRank { m, phi, nodes }))
}

/// Scalar parameters of the embeddings.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Scales {
    pub(crate) sigma_d: f32,
    pub(crate) factor_a: f32,
    pub(crate) sigma_sd: f32,
    pub(crate) factor_sa: f32,
    pub(crate) k: usize,
    pub(crate) ks: usize,
    pub(crate) mean_a: bool,
}

impl Scales {
    fn new(config: &ModelConfig) -> Self {
        let t = &config.transformer;
        let s = &config.skeleton;
        Scales {
            sigma_d: t.sigma_d,
            factor_a: angle_factor(t.sigma_a),
            sigma_sd: s.sigma_d,
            factor_sa: angle_factor(s.sigma_a),
            k: t.angle_k as usize,
            ks: if config.has_skeleton() {
                s.k_s as usize
            } else {
                0
            },
            mean_a: t.reduction_a == Reduction::Mean,
        }
    }

    /// Scalars per key in a row: `ρ, θ_1..θ_k` and, with a skeleton, `Δρ, θ^s_1..θ^s_ks`.
    pub(crate) fn stride(&self) -> usize {
        1 + self.k + if self.ks > 0 { 1 + self.ks } else { 0 }
    }
}

/// Writes the embedding scalars of query `i` against every key `j` into `out` (`L × stride`):
/// `ρ_ij = D_ij / σ_d` (expanded distance), `θ_ijm` (angle at `y_i` between its m-th
/// reference neighbour and `y_j`, in units of σ_a), and with a skeleton
/// `Δρ_ij = (ρ_i − ρ_j) / σ^s_d` and `θ^s_ijx` (angle at `y_j` between its x-th skeleton
/// neighbour and `y_i`, in units of σ^s_a).
#[inline(always)]
fn row_scalars(geo: &TokenGeometry<'_>, sc: &Scales, i: usize, out: &mut [f32]) -> Result<()> {
    let l = geo.len();
    let st = sc.stride();
    let out = out.get_mut(..l * st).ok_or(Error::Internal)?;
    let yi = &geo.tokens[i];
    let sqi = geo.sq[i];
    let mut refs = [[0.0f32; 3]; 256];
    let knn = &geo.angle_knn[i * sc.k..(i + 1) * sc.k];
    for (r, &n) in refs.iter_mut().zip(knn) {
        *r = sub(&geo.tokens[n as usize], yi);
    }
    let skeleton = &geo.tokens[geo.superpoints..];
    for (j, row) in out.chunks_exact_mut(st).enumerate() {
        let yj = &geo.tokens[j];
        row[0] = expanded_distance(yi, yj, sqi, geo.sq[j]) / sc.sigma_d;
        let a = sub(yj, yi);
        for m in 0..sc.k {
            row[1 + m] = angle(&refs[m], &a) * sc.factor_a;
        }
        if sc.ks > 0 {
            let base = 1 + sc.k;
            row[base] = (geo.rho[i] - geo.rho[j]) / sc.sigma_sd;
            let b = sub(yi, yj);
            for x in 0..sc.ks {
                let s = &skeleton[geo.skel_knn[j * sc.ks + x] as usize];
                row[base + 1 + x] = angle(&sub(s, yj), &b) * sc.factor_sa;
            }
        }
    }
    Ok(())
}

/// Keys per block of [`row_scalars_lanes`].
const LANES: usize = 16;

/// [`row_scalars`] of the tabulated mode, sixteen keys at a time: the keys' coordinates are
/// gathered into lane arrays so the distance and angle arithmetic runs on whole vector
/// registers; the angles use [`angle_fast`] (branch-free, so it vectorises).
#[inline(always)]
fn row_scalars_lanes(
    geo: &TokenGeometry<'_>,
    sc: &Scales,
    i: usize,
    out: &mut [f32],
    mut cells: Option<CellsOut<'_, '_>>,
) -> Result<()> {
    let l = geo.len();
    let st = sc.stride();
    let out = out.get_mut(..l * st).ok_or(Error::Internal)?;
    let columns = 1 + sc.k + sc.ks;
    if let Some(c) = &mut cells {
        let n = columns * l;
        if c.k.len() < n || c.f.len() < n || (sc.ks > 0 && c.tables.skel.is_none()) {
            return Err(Error::Internal);
        }
    }
    let mut cell = |j0: usize, n: usize, col: usize, v: &[f32; LANES], table: Lookup| {
        if let Some(c) = &mut cells {
            write_cells(c, l, j0, n, col, v, table);
        }
    };
    let yi = *geo.tokens.get(i).ok_or(Error::Internal)?;
    let sqi = geo.sq[i];
    let knn = &geo.angle_knn[i * sc.k..(i + 1) * sc.k];
    let store = |out: &mut [f32], j0: usize, n: usize, col: usize, v: &[f32; LANES]| {
        store_column(out, st, j0, n, col, v)
    };
    let (axes, dirs) = geo.lanes.split_at(3 * l);
    let load = |lanes: &[f32], r: usize, j0: usize, n: usize| load_lanes(lanes, r * l + j0, n);
    let mut j0 = 0;
    while j0 < l {
        let n = LANES.min(l - j0);
        let p = [
            load(axes, 0, j0, n),
            load(axes, 1, j0, n),
            load(axes, 2, j0, n),
        ];
        let sqj = load(geo.sq, 0, j0, n);
        let at = |t: usize| [p[0][t], p[1][t], p[2][t]];
        let mut v = [0.0f32; LANES];
        for (t, v) in v.iter_mut().enumerate() {
            *v = expanded_distance(&yi, &at(t), sqi, sqj[t]) / sc.sigma_d;
        }
        store(out, j0, n, 0, &v);
        cell(j0, n, 0, &v, Lookup::Distance);
        for (m, &nb) in knn.iter().enumerate() {
            let r = sub(&geo.tokens[nb as usize], &yi);
            for (t, v) in v.iter_mut().enumerate() {
                *v = angle_fast(&r, &sub(&at(t), &yi)) * sc.factor_a;
            }
            store(out, j0, n, 1 + m, &v);
            cell(j0, n, 1 + m, &v, Lookup::Angle);
        }
        if sc.ks > 0 {
            let base = 1 + sc.k;
            let rho = load(geo.rho, 0, j0, n);
            for (t, v) in v.iter_mut().enumerate() {
                *v = (geo.rho[i] - rho[t]) / sc.sigma_sd;
            }
            store(out, j0, n, base, &v);
            for x in 0..sc.ks {
                let e = [
                    load(dirs, 3 * x, j0, n),
                    load(dirs, 3 * x + 1, j0, n),
                    load(dirs, 3 * x + 2, j0, n),
                ];
                for (t, v) in v.iter_mut().enumerate() {
                    let y = at(t);
                    *v = angle_fast(&[e[0][t], e[1][t], e[2][t]], &sub(&yi, &y)) * sc.factor_sa;
                }
                store(out, j0, n, base + 1 + x, &v);
                cell(j0, n, 1 + sc.k + x, &v, Lookup::SkeletonAngle);
            }
        }
        j0 += n;
    }
    Ok(())
}

/// `src[at..at + n]` in lanes, zero-padded (`n ≤ LANES`).
#[inline(always)]
fn load_lanes(src: &[f32], at: usize, n: usize) -> [f32; LANES] {
    let mut v = [0.0f32; LANES];
    if n == LANES {
        v.copy_from_slice(&src[at..at + LANES]);
    } else {
        v[..n].copy_from_slice(&src[at..at + n]);
    }
    v
}

/// The cells of column `col` (a lookup of `table`) for keys `j0..j0 + n` (`n ≤ LANES`).
#[inline(always)]
fn write_cells(
    c: &mut CellsOut<'_, '_>,
    l: usize,
    j0: usize,
    n: usize,
    col: usize,
    v: &[f32; LANES],
    table: Lookup,
) {
    let (mut k, mut f) = ([0u32; LANES], [0.0f32; LANES]);
    match table {
        Lookup::Distance => c.tables.dist.cells(v, &mut k, &mut f),
        Lookup::Angle => c.tables.angle.cells(v, &mut k, &mut f),
        Lookup::SkeletonAngle => {
            if let Some(t) = &c.tables.skel {
                t.cells(v, &mut k, &mut f)
            }
        }
    }
    let at = col * l + j0;
    if n == LANES {
        c.k[at..at + LANES].copy_from_slice(&k);
        c.f[at..at + LANES].copy_from_slice(&f);
    } else {
        c.k[at..at + n].copy_from_slice(&k[..n]);
        c.f[at..at + n].copy_from_slice(&f[..n]);
    }
}

/// Which table a column of row scalars is looked up in.
#[derive(Clone, Copy)]
enum Lookup {
    Distance,
    Angle,
    SkeletonAngle,
}

/// Where [`row_scalars_lanes`] writes the row's [`Cells`]: the tables and the cell and
/// fraction columns (`(1 + k + k_s) × L` each).
struct CellsOut<'t, 'c> {
    tables: &'t Tables<'t>,
    k: &'c mut [u32],
    f: &'c mut [f32],
}

/// `out[(j0 + t)·st + col] = v[t]` for `t < n`: one column of a block of keys' scalars.
#[inline(always)]
fn store_column(out: &mut [f32], st: usize, j0: usize, n: usize, col: usize, v: &[f32; LANES]) {
    let rows = out[j0 * st..(j0 + n) * st].chunks_exact_mut(st);
    for (row, &x) in rows.zip(v) {
        row[col] = x;
    }
}

/// [`row_scalars`] for a mode: the exact mode uses libm's `atan2f` (the official angles), the
/// tabulated mode the polynomial one, compiled for the host's widest vector unit.
fn row_scalars_for(
    mode: EmbeddingMode,
    geo: &TokenGeometry<'_>,
    sc: &Scales,
    i: usize,
    out: &mut [f32],
    cells: Option<CellsOut<'_, '_>>,
) -> Result<()> {
    match mode {
        EmbeddingMode::Exact => row_scalars(geo, sc, i, out),
        EmbeddingMode::Tabulated => {
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            {
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: AVX-512F is present (checked just above).
                    #[allow(unsafe_code)]
                    return unsafe { wide::row_scalars_avx512(geo, sc, i, out, cells) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: AVX2 is present (checked just above).
                    #[allow(unsafe_code)]
                    return unsafe { wide::row_scalars_avx2(geo, sc, i, out, cells) };
                }
            }
            row_scalars_lanes(geo, sc, i, out, cells)
        }
    }
}

/// Wide-vector builds of [`row_scalars`] for std x86-64 hosts (selected at run time).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod wide {
    use super::{CellsOut, Result, Scales, TokenGeometry, row_scalars_lanes};

    #[target_feature(enable = "avx512f")]
    pub(super) fn row_scalars_avx512(
        geo: &TokenGeometry<'_>,
        sc: &Scales,
        i: usize,
        out: &mut [f32],
        cells: Option<CellsOut<'_, '_>>,
    ) -> Result<()> {
        row_scalars_lanes(geo, sc, i, out, cells)
    }

    #[target_feature(enable = "avx2")]
    pub(super) fn row_scalars_avx2(
        geo: &TokenGeometry<'_>,
        sc: &Scales,
        i: usize,
        out: &mut [f32],
        cells: Option<CellsOut<'_, '_>>,
    ) -> Result<()> {
        row_scalars_lanes(geo, sc, i, out, cells)
    }
}

/// Scratch of the exact mode: `PE` rows, one projected row, the reduction accumulator
/// (`L × d` each).
#[derive(Debug)]
pub struct ExactBuffers<'w> {
    /// `PE` of one scalar per key.
    pub pe: &'w mut [f32],
    /// Projection of `pe`.
    pub proj: &'w mut [f32],
    /// Angular reduction accumulator.
    pub acc: &'w mut [f32],
}

/// Produces embedding rows in either mode.
#[derive(Debug)]
pub struct Embedder<'a, 'w> {
    mode: EmbeddingMode,
    sc: Scales,
    d: usize,
    div_term: &'w [f32],
    weights: &'a TransformerWeights<'a>,
    tables: Option<Tables<'w>>,
    skel_basis: Option<LowRank<'w>>,
    dist_basis: Option<LowRank<'w>>,
    scalars: &'w mut [f32],
    cells: &'w mut [u32],
    fractions: &'w mut [f32],
    exact: ExactBuffers<'w>,
    pack: &'w mut [f32],
}

/// Buffers of an [`Embedder`].
#[derive(Debug)]
pub struct EmbedderBuffers<'w> {
    /// `div_term` widened (`d / 2`, see [`widen_div_term`]).
    pub div_term: &'w [f32],
    /// Table storage, [`table_elems`] floats.
    pub tables: &'w mut [f32],
    /// Row scalars, `L × stride`.
    pub scalars: &'w mut [f32],
    /// Grid cells of the row's lookups, `(1 + k + k_s) × L` ([`Embedder::row_cells`]).
    pub cells: &'w mut [u32],
    /// Their fractions, `(1 + k + k_s) × L`.
    pub fractions: &'w mut [f32],
    /// Exact-mode scratch (also the chunk buffer of table building).
    pub exact: ExactBuffers<'w>,
    /// The GEMM packing panels.
    pub pack: &'w mut [f32],
}

/// Floats of the table storage for `config` (zero rows are never allocated without a
/// skeleton).
pub const fn table_elems(config: &ModelConfig) -> usize {
    let d = config.transformer.hidden_dim as usize;
    let per = DISTANCE_TABLE_ENTRIES * d + SlopeTable::elems(ANGLE_TABLE_ENTRIES, d);
    if config.skeleton.num_skeleton > 0 {
        per + ANGLE_TABLE_ENTRIES * d
    } else {
        per
    }
}

/// The rank-`m` form of `table` (`proj(PE(x))` on its grid, [`crate::transformer::basis`]),
/// or `None` when its range needs more than `d / 2` nodes. `chunk` is scratch of
/// `BASIS_MAX × d`; with `transposed`, `phi` is stored `m × entries`.
fn low_rank_table<'w>(
    table: &Table<'_>,
    div_term: &[f32],
    proj: &Linear<'_>,
    chunk: &mut [f32],
    pack: &mut [f32],
    store: &'w mut [f32],
    transposed: bool,
) -> Result<Option<LowRank<'w>>> {
    let d = 2 * div_term.len();
    let n = table.entries();
    let (lo, hi) = (table.grid(0), table.grid(n - 1));
    let Some(m) = nodes_needed(max_frequency(div_term), lo, hi, d / 2) else {
        return Ok(None);
    };
    let basis = Basis::new(lo, hi, m).ok_or(Error::Internal)?;
    let (phi, rest) = store.split_at_mut_checked(n * m).ok_or(Error::Internal)?;
    let mut l = [0.0f32; BASIS_MAX];
    for t in 0..n {
        basis.eval(table.grid(t), &mut l);
        for (k, &v) in l[..m].iter().enumerate() {
            phi[if transposed { k * n + t } else { t * m + k }] = v;
        }
    }
    let pe = chunk.get_mut(..m * d).ok_or(Error::Internal)?;
    for (k, row) in pe.chunks_exact_mut(d).enumerate() {
        positional_encoding(basis.node(k), div_term, row);
    }
    let nodes = rest.get_mut(..m * d).ok_or(Error::Internal)?;
    linear(pe, m, d, &proj.weight, &proj.bias, d, nodes, pack)?;
    Ok(Some(LowRank { m, phi, nodes }))
}

/// Widens the embedding's `div_term` into `out` (`d / 2` floats) and returns it.
pub fn widen_div_term<'o>(
    weights: &TransformerWeights<'_>,
    d: usize,
    out: &'o mut [f32],
) -> Result<&'o [f32]> {
    let div = out.get_mut(..d / 2).ok_or(Error::Internal)?;
    weights
        .embedding
        .div_term
        .widen_into(div)
        .ok_or(Error::Internal)?;
    Ok(div)
}

/// Scalars per key of a row (`ρ`, the angles, and with a skeleton `Δρ` and its angles).
pub const fn scalar_stride(config: &ModelConfig) -> usize {
    let k = config.transformer.angle_k as usize;
    if config.skeleton.num_skeleton > 0 {
        2 + k + config.skeleton.k_s as usize
    } else {
        1 + k
    }
}

impl<'a, 'w> Embedder<'a, 'w> {
    /// Prepares the embedder for the clouds `geos`; in the tabulated mode this builds the
    /// tables over the ranges both clouds need.
    pub fn new(
        config: &ModelConfig,
        mode: EmbeddingMode,
        weights: &'a TransformerWeights<'a>,
        geos: [&TokenGeometry<'_>; 2],
        b: EmbedderBuffers<'w>,
    ) -> Result<Self> {
        let sc = Scales::new(config);
        let d = config.transformer.hidden_dim as usize;
        let div = b.div_term.get(..d / 2).ok_or(Error::Internal)?;
        let EmbedderBuffers {
            tables: tstore,
            scalars,
            cells,
            fractions,
            exact,
            pack,
            ..
        } = b;
        let tables = match mode {
            EmbeddingMode::Exact => None,
            EmbeddingMode::Tabulated => {
                let (dist_store, rest) = tstore
                    .split_at_mut_checked(DISTANCE_TABLE_ENTRIES * d)
                    .ok_or(Error::Internal)?;
                let (angle_store, rest) = rest
                    .split_at_mut_checked(SlopeTable::elems(ANGLE_TABLE_ENTRIES, d))
                    .ok_or(Error::Internal)?;
                let diam = geos[0].diameter().max(geos[1].diameter());
                let rho_max = diam / sc.sigma_d * (1.0 + 1e-4) + 1e-6;
                let pi = core::f32::consts::PI;
                let e = &weights.embedding;
                let spec = |x1: f32, n: usize, proj| TableSpec {
                    x0: 0.0,
                    x1,
                    n,
                    div_term: div,
                    proj,
                };
                let dist_spec = spec(rho_max, DISTANCE_TABLE_ENTRIES, &e.proj_d);
                let dist = build_table(&dist_spec, exact.pe, pack, dist_store)?;
                let angle_spec = spec(
                    pi * sc.factor_a * (1.0 + 1e-6),
                    ANGLE_TABLE_ENTRIES,
                    &e.proj_a,
                );
                let angle = SlopeTable::build(&angle_spec, exact.pe, pack, angle_store)?;
                let skel = match &weights.skeleton_embedding {
                    Some(s) => {
                        let sa = rest
                            .get_mut(..ANGLE_TABLE_ENTRIES * d)
                            .ok_or(Error::Internal)?;
                        let skel_spec = spec(
                            pi * sc.factor_sa * (1.0 + 1e-6),
                            ANGLE_TABLE_ENTRIES,
                            &s.proj_a,
                        );
                        Some(build_table(&skel_spec, exact.pe, pack, sa)?)
                    }
                    None => None,
                };
                Some(Tables { dist, angle, skel })
            }
        };
        Ok(Embedder {
            mode,
            sc,
            d,
            div_term: div,
            weights,
            tables,
            skel_basis: None,
            dist_basis: None,
            scalars,
            cells,
            fractions,
            exact,
            pack,
        })
    }

    /// The embedding rows of query `i`: `g` ← `r^p_i·` (`L × d`) and, for skeleton models,
    /// `s` ← `r^s_i·` (`L × d`).
    pub fn rows(
        &mut self,
        geo: &TokenGeometry<'_>,
        i: usize,
        g: &mut [f32],
        s: Option<&mut [f32]>,
    ) -> Result<()> {
        let l = geo.len();
        let d = self.d;
        let st = self.sc.stride();
        let sc = self.sc;
        row_scalars_for(self.mode, geo, &sc, i, self.scalars, None)?;
        let g = g.get_mut(..l * d).ok_or(Error::Internal)?;
        match (self.mode, &self.tables) {
            (EmbeddingMode::Tabulated, Some(t)) => {
                let t = *t;
                fill_rows(&t, &sc, &self.scalars[..l * st], None, d, g, None);
                match (s, t.skel) {
                    (Some(s), Some(ta)) => {
                        let s = s.get_mut(..l * d).ok_or(Error::Internal)?;
                        // The distance part exactly, the angular part from the table.
                        self.skeleton_distance_rows(l, s)?;
                        add_skeleton_angle_rows(&ta, &sc, &self.scalars[..l * st], s);
                        Ok(())
                    }
                    (None, _) => Ok(()),
                    _ => Err(Error::Internal),
                }
            }
            (EmbeddingMode::Exact, _) => self.exact_rows(l, g, s),
            _ => Err(Error::Internal),
        }
    }

    /// The GSE score terms of query `i` added to `rs.scores`: `scores[j·H + h] += up_h ·
    /// r^p_ij` (spec §3.3 with the projections folded into the query). In the exact mode
    /// (`rs.us` and `s` given for skeleton models) also `+= us_h · r^s_ij`, and `s` receives
    /// `r^s_i·` (needed for `E′`); the tabulated mode takes the skeleton terms from
    /// [`crate::transformer::skeletal`] instead and wants neither.
    pub fn scores(
        &mut self,
        geo: &TokenGeometry<'_>,
        i: usize,
        g: &mut [f32],
        s: Option<&mut [f32]>,
        rs: &mut RowScores<'_>,
    ) -> Result<()> {
        let l = geo.len();
        let d = self.d;
        let h = rs.heads;
        if rs.up.len() < h * d
            || rs.scores.len() < l * h
            || rs.us.is_some_and(|u| u.len() < h * d)
            || rs.us.is_some() != s.is_some()
        {
            return Err(Error::Internal);
        }
        if let (EmbeddingMode::Tabulated, Some(t)) = (self.mode, &self.tables) {
            if s.is_some() {
                return Err(Error::Internal);
            }
            let st = self.sc.stride();
            let out = CellsOut {
                tables: t,
                k: &mut *self.cells,
                f: &mut *self.fractions,
            };
            row_scalars_for(self.mode, geo, &self.sc, i, self.scalars, Some(out))?;
            let g = g.get_mut(..l * d).ok_or(Error::Internal)?;
            let sc = self.sc;
            let cells = Cells::new(self.cells, self.fractions, l);
            fill_rows(
                t,
                &sc,
                &self.scalars[..l * st],
                Some(&cells),
                d,
                g,
                Some(rs),
            );
            return Ok(());
        }
        let mut s = s;
        self.rows(geo, i, g, s.as_deref_mut())?;
        let pack = &mut *self.pack;
        let add = |rows: &[f32], u: &[f32], scores: &mut [f32], pack: &mut [f32]| -> Result<()> {
            let a = MatRef::row_major(rows, l, d).ok_or(Error::Internal)?;
            let b = MatRef::row_major(u, h, d).ok_or(Error::Internal)?.t();
            let mut c = MatMut::row_major(scores, l, h).ok_or(Error::Internal)?;
            gemm(1.0, a, b, 1.0, &mut c, pack)
                .then_some(())
                .ok_or(Error::Internal)
        };
        add(&g[..l * d], &rs.up[..h * d], &mut rs.scores[..l * h], pack)?;
        if let (Some(s), Some(us)) = (s, rs.us) {
            add(&s[..l * d], &us[..h * d], &mut rs.scores[..l * h], pack)?;
        }
        Ok(())
    }

    /// The skeleton angle table of the tabulated mode (skeleton models), which
    /// [`crate::transformer::skeletal`] reads; `None` in the exact mode.
    pub(crate) fn skeleton_angle_table(&self) -> Option<Table<'w>> {
        match self.mode {
            EmbeddingMode::Tabulated => self.tables.and_then(|t| t.skel),
            EmbeddingMode::Exact => None,
        }
    }

    /// Adds the rank-`m` form of the skeleton angle table (tabulated mode, skeleton models;
    /// `store` holds `(ANGLE_TABLE_ENTRIES + d) × BASIS_MAX` floats). Left out when its range
    /// needs more than `d / 2` nodes.
    pub fn factor_skeleton_angles(&mut self, store: &'w mut [f32]) -> Result<()> {
        let (Some(table), Some(se)) = (
            self.skeleton_angle_table(),
            &self.weights.skeleton_embedding,
        ) else {
            return Ok(());
        };
        self.skel_basis = low_rank_table(
            &table,
            self.div_term,
            &se.proj_a,
            self.exact.pe,
            self.pack,
            store,
            false,
        )?;
        Ok(())
    }

    /// Adds the rank-`m` form of the GSE distance table (tabulated mode; `store` holds
    /// `(DISTANCE_TABLE_ENTRIES + d) × BASIS_MAX` floats), with `ℓ` stored transposed
    /// (`m × entries`, [`crate::transformer::tables::DistanceScores`]). Left out when its
    /// range needs more than `d / 2` nodes.
    pub fn factor_distances(&mut self, store: &'w mut [f32]) -> Result<()> {
        let Some(t) = self.tables else {
            return Ok(());
        };
        self.dist_basis = low_rank_table(
            &t.dist,
            self.div_term,
            &self.weights.embedding.proj_d,
            self.exact.pe,
            self.pack,
            store,
            true,
        )?;
        Ok(())
    }

    /// The rank-`m` form of the GSE distance table (`ℓ` transposed), when it has one.
    pub(crate) fn distance_basis(&self) -> Option<LowRank<'w>> {
        match self.mode {
            EmbeddingMode::Tabulated => self.dist_basis,
            EmbeddingMode::Exact => None,
        }
    }

    /// The rank-`m` form of [`Embedder::skeleton_angle_table`] when `m ≤ d / 2` nodes span
    /// its range: `ℓ` at every grid entry (`entries × m`) and the projected encoding at the
    /// nodes (`m × d`).
    pub(crate) fn skeleton_angle_basis(&self) -> Option<LowRank<'w>> {
        match self.mode {
            EmbeddingMode::Tabulated => self.skel_basis,
            EmbeddingMode::Exact => None,
        }
    }

    /// The skeleton distance projection `proj^s_d` (skeleton models).
    pub(crate) fn skeleton_distance_projection(&self) -> Option<Linear<'a>> {
        self.weights.skeleton_embedding.as_ref().map(|s| s.proj_d)
    }

    /// The scalar parameters.
    pub(crate) fn scales(&self) -> Scales {
        self.sc
    }

    /// The grid cells of the query row last handed to [`Embedder::scores`] in the tabulated
    /// mode (`l` keys).
    pub(crate) fn row_cells(&self, l: usize) -> Cells<'_> {
        Cells::new(self.cells, self.fractions, l)
    }

    /// `s ← proj^s_d(PE(Δρ_ij))` for every key, computed exactly.
    fn skeleton_distance_rows(&mut self, l: usize, s: &mut [f32]) -> Result<()> {
        let d = self.d;
        let st = self.sc.stride();
        let se = self
            .weights
            .skeleton_embedding
            .as_ref()
            .ok_or(Error::Internal)?;
        let pe = self.exact.pe.get_mut(..l * d).ok_or(Error::Internal)?;
        let col = 1 + self.sc.k;
        for (row, x) in pe.chunks_exact_mut(d).zip(self.scalars.chunks_exact(st)) {
            positional_encoding(x[col], self.div_term, row);
        }
        linear(
            pe,
            l,
            d,
            &se.proj_d.weight,
            &se.proj_d.bias,
            d,
            s,
            self.pack,
        )
    }

    /// Exact rows: `PE` of every key's scalars, projected with the layer weights.
    fn exact_rows(&mut self, l: usize, g: &mut [f32], s: Option<&mut [f32]>) -> Result<()> {
        let d = self.d;
        let sc = self.sc;
        let st = sc.stride();
        let e = &self.weights.embedding;
        let ExactBuffers { pe, proj, acc } = &mut self.exact;
        let pe = pe.get_mut(..l * d).ok_or(Error::Internal)?;
        let proj = proj.get_mut(..l * d).ok_or(Error::Internal)?;
        let acc = acc.get_mut(..l * d).ok_or(Error::Internal)?;
        let scalars = &self.scalars[..l * st];
        let encode = |pe: &mut [f32], col: usize| {
            for (row, x) in pe.chunks_exact_mut(d).zip(scalars.chunks_exact(st)) {
                positional_encoding(x[col], self.div_term, row);
            }
        };
        // r^p = proj_d(PE(ρ)) + reduce_m proj_a(PE(θ_m)).
        encode(pe, 0);
        linear(pe, l, d, &e.proj_d.weight, &e.proj_d.bias, d, g, self.pack)?;
        for m in 0..sc.k {
            encode(pe, 1 + m);
            let out: &mut [f32] = if m == 0 { acc } else { proj };
            linear(
                pe,
                l,
                d,
                &e.proj_a.weight,
                &e.proj_a.bias,
                d,
                out,
                self.pack,
            )?;
            if m > 0 {
                for (a, &p) in acc.iter_mut().zip(proj.iter()) {
                    if sc.mean_a {
                        *a += p;
                    } else if p > *a {
                        *a = p;
                    }
                }
            }
        }
        let inv_k = if sc.mean_a { 1.0 / sc.k as f32 } else { 1.0 };
        for (gv, &a) in g.iter_mut().zip(acc.iter()) {
            *gv += if sc.mean_a { a * inv_k } else { a };
        }
        // r^s = proj_d(PE(Δρ)) + mean_x proj_a(PE(θ^s_x)).
        if let (Some(s), Some(se)) = (s, &self.weights.skeleton_embedding) {
            let s = s.get_mut(..l * d).ok_or(Error::Internal)?;
            let base = 1 + sc.k;
            encode(pe, base);
            linear(
                pe,
                l,
                d,
                &se.proj_d.weight,
                &se.proj_d.bias,
                d,
                s,
                self.pack,
            )?;
            for x in 0..sc.ks {
                encode(pe, base + 1 + x);
                let out: &mut [f32] = if x == 0 { acc } else { proj };
                linear(
                    pe,
                    l,
                    d,
                    &se.proj_a.weight,
                    &se.proj_a.bias,
                    d,
                    out,
                    self.pack,
                )?;
                if x > 0 {
                    for (a, &p) in acc.iter_mut().zip(proj.iter()) {
                        *a += p;
                    }
                }
            }
            let inv = 1.0 / sc.ks as f32;
            for (sv, &a) in s.iter_mut().zip(acc.iter()) {
                *sv += a * inv;
            }
        }
        Ok(())
    }
}
