//! Tabulated structure embeddings (spec §3.6): `proj(PE(x))` on uniform grids, read by linear
//! interpolation, and the row kernels that turn one query row's scalars into embedding rows
//! and score terms. See [`super::embedding`] for the error analysis.

use crate::error::{Error, Result};
use crate::linalg::dense::{WeightLayout, linear, matmul_weight};
use crate::model::layers::Linear;
use crate::nn::dot;
use crate::transformer::embedding::Scales;
use crate::transformer::geometry::positional_encoding;

/// Rows of `PE` encoded at a time while a table is built.
pub const TABLE_CHUNK: usize = 64;

/// `proj(PE(x))` on a uniform grid `x_t = x0 + t·h`, `t < n`, read by linear interpolation.
#[derive(Debug, Clone, Copy)]
pub struct Table<'w> {
    x0: f32,
    inv_h: f32,
    n: usize,
    d: usize,
    data: &'w [f32],
}

impl<'w> Table<'w> {
    /// Grid cell of `x` (clamped to the grid): the entries `T[k]`, `T[k+1]` (adjacent, one
    /// contiguous read) and the fraction.
    #[inline(always)]
    fn at(&self, x: f32) -> (&'w [f32], &'w [f32], f32) {
        let last = (self.n - 1) as f32;
        let t = ((x - self.x0) * self.inv_h).clamp(0.0, last);
        let k = (t as usize).min(self.n - 2);
        let f = t - k as f32;
        let d = self.d;
        let (a, b) = self.data[k * d..(k + 2) * d].split_at(d);
        (a, b, f)
    }

    #[inline(always)]
    fn set(&self, x: f32, out: &mut [f32]) {
        let (a, b, f) = self.at(x);
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            *o = a + f * (b - a);
        }
    }

    #[inline(always)]
    fn add(&self, x: f32, out: &mut [f32]) {
        let (a, b, f) = self.at(x);
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            *o += a + f * (b - a);
        }
    }

    #[inline(always)]
    fn max(&self, x: f32, out: &mut [f32]) {
        let (a, b, f) = self.at(x);
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            let v = a + f * (b - a);
            if v > *o {
                *o = v;
            }
        }
    }
}

/// Builds `proj(PE(x))` over `[x0, x1]` with `n` entries into `data` (`n × d`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn build_table<'w>(
    x0: f32,
    x1: f32,
    n: usize,
    div_term: &[f32],
    proj: &Linear<'_>,
    chunk: &mut [f32],
    widen: &mut [f32],
    data: &'w mut [f32],
) -> Result<Table<'w>> {
    let d = 2 * div_term.len();
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    let h = (x1 - x0) / (n - 1) as f32;
    let data = data.get_mut(..n * d).ok_or(Error::Internal)?;
    let mut t0 = 0;
    while t0 < n {
        let t1 = (t0 + TABLE_CHUNK).min(n);
        let rows = t1 - t0;
        let pe = chunk.get_mut(..rows * d).ok_or(Error::Internal)?;
        for (r, row) in pe.chunks_exact_mut(d).enumerate() {
            positional_encoding(x0 + (t0 + r) as f32 * h, div_term, row);
        }
        linear(
            pe,
            rows,
            d,
            &proj.weight,
            &proj.bias,
            d,
            &mut data[t0 * d..t1 * d],
            widen,
        )?;
        t0 = t1;
    }
    Ok(Table {
        x0,
        inv_h: 1.0 / h,
        n,
        d,
        data,
    })
}

/// `proj(PE(x))` on a uniform grid read by cubic Hermite interpolation with exact slopes
/// (`slopes[t] = h · W PE'(x_t)`): error at most `h⁴/384 · max|f⁗|`. Used for the skeleton
/// distance difference `Δρ`, whose range (sums of `k_s` distances) is too wide for a linear
/// table of fixed size.
#[derive(Debug, Clone, Copy)]
pub struct HermiteTable<'w> {
    x0: f32,
    inv_h: f32,
    n: usize,
    d: usize,
    values: &'w [f32],
    slopes: &'w [f32],
}

/// One Hermite cell: the two values, the two scaled slopes and the four basis weights.
pub(crate) type HermiteCell<'a> = ([&'a [f32]; 4], [f32; 4]);

impl<'w> HermiteTable<'w> {
    #[inline(always)]
    pub(crate) fn at(&self, x: f32) -> HermiteCell<'w> {
        let last = (self.n - 1) as f32;
        let t = ((x - self.x0) * self.inv_h).clamp(0.0, last);
        let k = (t as usize).min(self.n - 2);
        let u = t - k as f32;
        let (u2, u3) = (u * u, u * u * u);
        let w = [
            2.0 * u3 - 3.0 * u2 + 1.0,
            u3 - 2.0 * u2 + u,
            -2.0 * u3 + 3.0 * u2,
            u3 - u2,
        ];
        let d = self.d;
        let row = |a: &'w [f32], k: usize| &a[k * d..(k + 1) * d];
        (
            [
                row(self.values, k),
                row(self.slopes, k),
                row(self.values, k + 1),
                row(self.slopes, k + 1),
            ],
            w,
        )
    }

    #[inline(always)]
    fn add(&self, x: f32, out: &mut [f32]) {
        let ([v0, m0, v1, m1], w) = self.at(x);
        for (c, o) in out.iter_mut().enumerate() {
            *o += ((w[0] * v0[c] + w[1] * m0[c]) + w[2] * v1[c]) + w[3] * m1[c];
        }
    }
}

/// Builds the [`HermiteTable`] of `proj` over `[x0, x1]` with `n` entries into `data`
/// (`2 n × d`: values, then slopes).
#[allow(clippy::too_many_arguments)]
pub(crate) fn build_hermite_table<'w>(
    x0: f32,
    x1: f32,
    n: usize,
    div_term: &[f32],
    proj: &Linear<'_>,
    chunk: &mut [f32],
    widen: &mut [f32],
    data: &'w mut [f32],
) -> Result<HermiteTable<'w>> {
    let d = 2 * div_term.len();
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    let h = (x1 - x0) / (n - 1) as f32;
    let data = data.get_mut(..2 * n * d).ok_or(Error::Internal)?;
    let (values, slopes) = data.split_at_mut(n * d);
    let mut t0 = 0;
    while t0 < n {
        let t1 = (t0 + TABLE_CHUNK).min(n);
        let rows = t1 - t0;
        let pe = chunk.get_mut(..rows * d).ok_or(Error::Internal)?;
        for (r, row) in pe.chunks_exact_mut(d).enumerate() {
            positional_encoding(x0 + (t0 + r) as f32 * h, div_term, row);
        }
        let out = &mut values[t0 * d..t1 * d];
        linear(pe, rows, d, &proj.weight, &proj.bias, d, out, widen)?;
        // h · PE'(x): d/dx sin(ωx) = ω cos(ωx), d/dx cos(ωx) = −ω sin(ωx).
        for (r, row) in pe.chunks_exact_mut(d).enumerate() {
            let x = x0 + (t0 + r) as f32 * h;
            for (pair, &w) in row.chunks_exact_mut(2).zip(div_term) {
                let (sin, cos) = (libm::sinf(x * w), libm::cosf(x * w));
                pair[0] = h * w * cos;
                pair[1] = -h * w * sin;
            }
        }
        let layout = WeightLayout::NxK { col0: 0, ld: d };
        let out = &mut slopes[t0 * d..t1 * d];
        matmul_weight(pe, rows, d, &proj.weight, layout, d, out, d, false, widen)?;
        t0 = t1;
    }
    Ok(HermiteTable {
        x0,
        inv_h: 1.0 / h,
        n,
        d,
        values,
        slopes,
    })
}

/// Sixteen lanes at `c` of a Hermite cell.
#[inline(always)]
fn hermite_lanes(cell: &HermiteCell<'_>, c: usize, out: &mut [f32; LANES]) {
    let ([v0, m0, v1, m1], w) = cell;
    let (v0, m0, v1, m1) = (
        &v0[c..c + LANES],
        &m0[c..c + LANES],
        &v1[c..c + LANES],
        &m1[c..c + LANES],
    );
    for l in 0..LANES {
        out[l] = ((w[0] * v0[l] + w[1] * m0[l]) + w[2] * v1[l]) + w[3] * m1[l];
    }
}

/// The four tables of the tabulated mode (the skeleton pair only for skeleton models).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tables<'w> {
    pub(crate) dist: Table<'w>,
    pub(crate) angle: Table<'w>,
    pub(crate) skel: Option<(HermiteTable<'w>, Table<'w>)>,
}

/// Tabulated rows of one query: `g[j] = T_d(ρ_j) + reduce_m T_a(θ_jm)` and, with a skeleton,
/// `s[j] = T^s_d(Δρ_j) + mean_x T^s_a(θ^s_jx)` for every key `j`.
///
/// With `rs`, every finished row is also dotted with the folded queries right away (while it
/// is in L1): `scores[j·H + h] += up_h · g[j]` and `+= us_h · s[j]`; `g` is then only one row
/// of scratch (its first `d` floats), as `r^p` is not needed afterwards.
#[inline(always)]
fn fill_rows_generic(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    g: &mut [f32],
    s: Option<&mut [f32]>,
    mut rs: Option<&mut RowScores<'_>>,
) {
    if let Some(rs) = rs.as_deref_mut()
        && fused_fits(sc, d, rs.heads)
    {
        fused_rows(t, sc, scalars, d, s, rs);
        return;
    }
    let st = sc.stride();
    let inv_k = 1.0 / sc.k as f32;
    for (j, x) in scalars.chunks_exact(st).enumerate() {
        // Scoring consumes each r^p row at once: one L1-resident slot serves every key.
        let slot = if rs.is_some() { 0 } else { j };
        let row = &mut g[slot * d..(slot + 1) * d];
        t.angle.set(x[1], row);
        for m in 1..sc.k {
            if sc.mean_a {
                t.angle.add(x[1 + m], row);
            } else {
                t.angle.max(x[1 + m], row);
            }
        }
        if sc.mean_a {
            for v in row.iter_mut() {
                *v *= inv_k;
            }
        }
        t.dist.add(x[0], row);
        if let Some(rs) = rs.as_deref_mut() {
            rs.accumulate(j, rs.up, row);
        }
    }
    if let (Some(s), Some((td, ta))) = (s, &t.skel) {
        let inv_ks = 1.0 / sc.ks as f32;
        let base = 1 + sc.k;
        for (j, (row, x)) in s
            .chunks_exact_mut(d)
            .zip(scalars.chunks_exact(st))
            .enumerate()
        {
            ta.set(x[base + 1], row);
            for xx in 1..sc.ks {
                ta.add(x[base + 1 + xx], row);
            }
            for v in row.iter_mut() {
                *v *= inv_ks;
            }
            td.add(x[base], row);
            if let Some(rs) = rs.as_deref_mut()
                && let Some(us) = rs.us
            {
                rs.accumulate(j, us, row);
            }
        }
    }
}

/// Lanes of the fused kernel (one AVX-512 register).
const LANES: usize = 16;
/// Most heads, angular neighbours and skeleton neighbours the fused kernel handles.
const FUSED_MAX: usize = 8;

fn fused_fits(sc: &Scales, d: usize, heads: usize) -> bool {
    d.is_multiple_of(LANES) && heads <= FUSED_MAX && sc.k <= FUSED_MAX && sc.ks <= FUSED_MAX
}

/// One interpolated table row: `a + f (b − a)` for the lanes at `c`.
#[inline(always)]
fn lerp_lanes(cell: &(&[f32], &[f32], f32), c: usize, out: &mut [f32; LANES]) {
    let (a, b, f) = (&cell.0[c..c + LANES], &cell.1[c..c + LANES], cell.2);
    for l in 0..LANES {
        out[l] = a[l] + f * (b[l] - a[l]);
    }
}

/// The scoring path of [`fill_rows_generic`] with every per-key step fused over one register
/// of channels: the interpolations, the reduction and the head dot products stay in
/// registers, and only `r^s` (needed for `E′`) is stored. Same operations in the same order
/// as the unfused path, so the same results. Dispatches on the head count so the per-head
/// accumulators are registers.
#[inline(always)]
fn fused_rows(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    s: Option<&mut [f32]>,
    rs: &mut RowScores<'_>,
) {
    match (rs.heads, sc.mean_a) {
        (1, false) => fused_gse::<1, false>(t, sc, scalars, d, rs),
        (2, false) => fused_gse::<2, false>(t, sc, scalars, d, rs),
        (4, false) => fused_gse::<4, false>(t, sc, scalars, d, rs),
        (8, false) => fused_gse::<8, false>(t, sc, scalars, d, rs),
        (1, true) => fused_gse::<1, true>(t, sc, scalars, d, rs),
        (2, true) => fused_gse::<2, true>(t, sc, scalars, d, rs),
        (4, true) => fused_gse::<4, true>(t, sc, scalars, d, rs),
        (8, true) => fused_gse::<8, true>(t, sc, scalars, d, rs),
        _ => fused_gse_any(t, sc, scalars, d, rs),
    }
    if let (Some(s), Some(_)) = (s, rs.us) {
        match rs.heads {
            1 => fused_skel::<1>(t, sc, scalars, d, s, rs),
            2 => fused_skel::<2>(t, sc, scalars, d, s, rs),
            4 => fused_skel::<4>(t, sc, scalars, d, s, rs),
            8 => fused_skel::<8>(t, sc, scalars, d, s, rs),
            _ => fused_skel_any(t, sc, scalars, d, s, rs),
        }
    }
}

/// Halving reduction of one lane register, the order of [`crate::nn::dot`].
#[inline(always)]
fn reduce_lanes(acc: &mut [f32; LANES]) -> f32 {
    let mut w = LANES;
    while w > 1 {
        w /= 2;
        for l in 0..w {
            acc[l] += acc[l + w];
        }
    }
    acc[0]
}

type Cell<'a> = (&'a [f32], &'a [f32], f32);

/// `e ← reduce_m lerp(cells[m])` over lanes at `c` (max, or mean when `MEAN`).
#[inline(always)]
fn reduce_cells<const MEAN: bool>(cells: &[Cell<'_>], c: usize, inv: f32, e: &mut [f32; LANES]) {
    let mut v = [0.0f32; LANES];
    lerp_lanes(&cells[0], c, e);
    for cell in &cells[1..] {
        lerp_lanes(cell, c, &mut v);
        for l in 0..LANES {
            if MEAN {
                e[l] += v[l];
            } else if v[l] > e[l] {
                e[l] = v[l];
            }
        }
    }
    if MEAN {
        for x in e.iter_mut() {
            *x *= inv;
        }
    }
}

#[inline(always)]
fn fused_gse<const H: usize, const MEAN: bool>(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    rs: &mut RowScores<'_>,
) {
    let st = sc.stride();
    let inv_k = 1.0 / sc.k as f32;
    let empty: Cell<'_> = (&[], &[], 0.0);
    let mut cells = [empty; FUSED_MAX];
    let up = &rs.up[..H * d];
    for (j, x) in scalars.chunks_exact(st).enumerate() {
        let dist = t.dist.at(x[0]);
        for m in 0..sc.k {
            cells[m] = t.angle.at(x[1 + m]);
        }
        let mut acc = [[0.0f32; LANES]; H];
        let mut e = [0.0f32; LANES];
        let mut v = [0.0f32; LANES];
        for c in (0..d).step_by(LANES) {
            reduce_cells::<MEAN>(&cells[..sc.k], c, inv_k, &mut e);
            lerp_lanes(&dist, c, &mut v);
            for l in 0..LANES {
                e[l] += v[l];
            }
            for (h, a) in acc.iter_mut().enumerate() {
                let u = &up[h * d + c..h * d + c + LANES];
                for l in 0..LANES {
                    a[l] += u[l] * e[l];
                }
            }
        }
        let out = &mut rs.scores[j * H..(j + 1) * H];
        for (o, a) in out.iter_mut().zip(acc.iter_mut()) {
            *o += reduce_lanes(a);
        }
    }
}

fn fused_gse_any(t: &Tables<'_>, sc: &Scales, scalars: &[f32], d: usize, rs: &mut RowScores<'_>) {
    // Rare layouts (more than 8 heads, or a head count not a power of two): one head at a
    // time through the same kernel.
    let heads = rs.heads;
    for h in 0..heads {
        let mut one = [0.0f32; 1];
        let l = scalars.len() / sc.stride();
        for j in 0..l {
            one[0] = rs.scores[j * heads + h];
            let mut sub = RowScores {
                up: &rs.up[h * d..(h + 1) * d],
                us: None,
                heads: 1,
                scores: &mut one,
            };
            let x = &scalars[j * sc.stride()..(j + 1) * sc.stride()];
            if sc.mean_a {
                fused_gse::<1, true>(t, sc, x, d, &mut sub);
            } else {
                fused_gse::<1, false>(t, sc, x, d, &mut sub);
            }
            rs.scores[j * heads + h] = one[0];
        }
    }
}

#[inline(always)]
fn fused_skel<const H: usize>(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    s: &mut [f32],
    rs: &mut RowScores<'_>,
) {
    let Some((td, ta)) = &t.skel else { return };
    let Some(us) = rs.us else { return };
    let us = &us[..H * d];
    let st = sc.stride();
    let inv_ks = 1.0 / sc.ks as f32;
    let base = 1 + sc.k;
    let empty: Cell<'_> = (&[], &[], 0.0);
    let mut cells = [empty; FUSED_MAX];
    for (j, (row, x)) in s
        .chunks_exact_mut(d)
        .zip(scalars.chunks_exact(st))
        .enumerate()
    {
        let dist = td.at(x[base]);
        for xx in 0..sc.ks {
            cells[xx] = ta.at(x[base + 1 + xx]);
        }
        let mut acc = [[0.0f32; LANES]; H];
        let mut e = [0.0f32; LANES];
        let mut v = [0.0f32; LANES];
        for c in (0..d).step_by(LANES) {
            reduce_cells::<true>(&cells[..sc.ks], c, inv_ks, &mut e);
            hermite_lanes(&dist, c, &mut v);
            for l in 0..LANES {
                e[l] += v[l];
            }
            row[c..c + LANES].copy_from_slice(&e);
            for (h, a) in acc.iter_mut().enumerate() {
                let u = &us[h * d + c..h * d + c + LANES];
                for l in 0..LANES {
                    a[l] += u[l] * e[l];
                }
            }
        }
        let out = &mut rs.scores[j * H..(j + 1) * H];
        for (o, a) in out.iter_mut().zip(acc.iter_mut()) {
            *o += reduce_lanes(a);
        }
    }
}

fn fused_skel_any(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    s: &mut [f32],
    rs: &mut RowScores<'_>,
) {
    let heads = rs.heads;
    let Some(us) = rs.us else { return };
    let st = sc.stride();
    for h in 0..heads {
        let mut one = [0.0f32; 1];
        for (j, row) in s.chunks_exact_mut(d).enumerate() {
            one[0] = rs.scores[j * heads + h];
            let mut sub = RowScores {
                up: &[],
                us: Some(&us[h * d..(h + 1) * d]),
                heads: 1,
                scores: &mut one,
            };
            fused_skel::<1>(t, sc, &scalars[j * st..(j + 1) * st], d, row, &mut sub);
            rs.scores[j * heads + h] = one[0];
        }
    }
}

/// Folded queries of one query row and the scores (`L × H`) they add to (see
/// [`Embedder::scores`]).
#[derive(Debug)]
pub struct RowScores<'r> {
    /// `W_p,hᵀ q_h` per head, `H × d`.
    pub up: &'r [f32],
    /// `W_s,hᵀ q_h` per head, `H × d` (skeleton models).
    pub us: Option<&'r [f32]>,
    /// Heads H.
    pub heads: usize,
    /// Scores, `L × H`, accumulated into.
    pub scores: &'r mut [f32],
}

impl RowScores<'_> {
    #[inline(always)]
    fn accumulate(&mut self, j: usize, u: &[f32], row: &[f32]) {
        let d = row.len();
        let sc = &mut self.scores[j * self.heads..(j + 1) * self.heads];
        for (h, v) in sc.iter_mut().enumerate() {
            *v += dot(&u[h * d..(h + 1) * d], row);
        }
    }
}

/// [`fill_rows_generic`] compiled for the widest vector unit the host has. The arithmetic is
/// the same expression tree in every variant (no contraction into fused multiply-adds), so
/// the results are bit-identical; only the vector width differs.
pub(crate) fn fill_rows(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    g: &mut [f32],
    s: Option<&mut [f32]>,
    rs: Option<&mut RowScores<'_>>,
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F is present (checked just above); the function has no other
            // precondition.
            #[allow(unsafe_code)]
            unsafe {
                wide::fill_rows_avx512(t, sc, scalars, d, g, s, rs)
            };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked just above); no other precondition.
            #[allow(unsafe_code)]
            unsafe {
                wide::fill_rows_avx2(t, sc, scalars, d, g, s, rs)
            };
            return;
        }
    }
    fill_rows_generic(t, sc, scalars, d, g, s, rs)
}

/// Wide-vector builds of the row kernel for std x86-64 hosts (selected at run time).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod wide {
    use super::{RowScores, Scales, Tables, fill_rows_generic};

    #[target_feature(enable = "avx512f")]
    pub(super) fn fill_rows_avx512(
        t: &Tables<'_>,
        sc: &Scales,
        scalars: &[f32],
        d: usize,
        g: &mut [f32],
        s: Option<&mut [f32]>,
        rs: Option<&mut RowScores<'_>>,
    ) {
        fill_rows_generic(t, sc, scalars, d, g, s, rs)
    }

    #[target_feature(enable = "avx2")]
    pub(super) fn fill_rows_avx2(
        t: &Tables<'_>,
        sc: &Scales,
        scalars: &[f32],
        d: usize,
        g: &mut [f32],
        s: Option<&mut [f32]>,
        rs: Option<&mut RowScores<'_>>,
    ) {
        fill_rows_generic(t, sc, scalars, d, g, s, rs)
    }
}
