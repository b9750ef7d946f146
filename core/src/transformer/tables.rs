//! Tabulated structure embeddings (spec §3.6): `proj(PE(x))` on uniform grids, read by linear
//! interpolation, and the row kernels that turn one query row's scalars into embedding rows
//! and score terms. See [`super::embedding`] for the error analysis.

use crate::error::{Error, Result};
use crate::linalg::dense::linear;
use crate::model::layers::Linear;
use crate::nn::dot;
use crate::transformer::embedding::Scales;
use crate::transformer::geometry::positional_encoding;

/// Rows of `PE` encoded at a time while a table is built.
pub const TABLE_CHUNK: usize = 64;

/// `a·b + c` as the fused row kernel evaluates it (spec §3.6): rounded twice (`Unfused`,
/// every target) or once (`Fused`, std x86-64 hosts with FMA). The two differ by rounding
/// alone.
pub(crate) trait MulAdd {
    /// `a·b + c`.
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

/// `a·b + c` with the product rounded before the sum.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Unfused;

impl MulAdd for Unfused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// `a·b + c` rounded once (a fused multiply-add instruction where the caller enables FMA).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[derive(Debug, Clone, Copy)]
pub(crate) struct Fused;

#[cfg(all(feature = "std", target_arch = "x86_64"))]
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

/// `proj(PE(x))` on a uniform grid `x_t = x0 + t·h`, `t < n`, read by linear interpolation.
#[derive(Debug, Clone, Copy)]
pub struct Table<'w> {
    x0: f32,
    h: f32,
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
        let (k, f) = self.cell(x);
        let d = self.d;
        let (a, b) = self.data[k * d..(k + 2) * d].split_at(d);
        (a, b, f)
    }

    /// Grid cell of `x` (clamped to the grid): `k` with `k + 1 < n`, and the fraction `f`;
    /// the interpolated value is `(1 − f)·T[k] + f·T[k+1]`.
    #[inline(always)]
    pub(crate) fn cell(&self, x: f32) -> (usize, f32) {
        let last = (self.n - 1) as f32;
        let t = ((x - self.x0) * self.inv_h).clamp(0.0, last);
        let k = (t as usize).min(self.n - 2);
        (k, t - k as f32)
    }

    /// Grid point `t`, as the table was built on.
    pub(crate) fn grid(&self, t: usize) -> f32 {
        self.x0 + t as f32 * self.h
    }

    /// Entries of the grid.
    pub(crate) fn entries(&self) -> usize {
        self.n
    }

    /// The tabulated rows, `entries × d`.
    pub(crate) fn data(&self) -> &'w [f32] {
        self.data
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
        h,
        inv_h: 1.0 / h,
        n,
        d,
        data,
    })
}

/// The tables of the tabulated mode: GSE distance and angle, and for skeleton models the
/// skeleton angle table (the skeleton distance difference needs none: see
/// [`crate::transformer::skeletal`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tables<'w> {
    pub(crate) dist: Table<'w>,
    pub(crate) angle: Table<'w>,
    pub(crate) skel: Option<Table<'w>>,
}

/// Tabulated GSE rows of one query: `g[j] = T_d(ρ_j) + reduce_m T_a(θ_jm)` for every key `j`.
///
/// With `rs`, every finished row is also dotted with the folded queries right away (while it
/// is in L1): `scores[j·H + h] += up_h · g[j]`; `g` is then only one row of scratch (its first
/// `d` floats), as `r^p` is not needed afterwards.
#[inline(always)]
fn fill_rows_generic<M: MulAdd>(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    g: &mut [f32],
    mut rs: Option<&mut RowScores<'_>>,
) {
    if let Some(rs) = rs.as_deref_mut()
        && fused_fits(sc, d, rs.heads)
    {
        fused_rows::<M>(t, sc, scalars, d, rs, g);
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
}

/// `s[j] += mean_x T^s_a(θ^s_jx)` for every key `j` (the angular part of `r^s`, spec §3.2).
pub(crate) fn add_skeleton_angle_rows(t: &Table<'_>, sc: &Scales, scalars: &[f32], s: &mut [f32]) {
    let st = sc.stride();
    let d = t.d;
    let inv_ks = 1.0 / sc.ks as f32;
    let base = 2 + sc.k;
    let mut acc = [0.0f32; 1024];
    for (row, x) in s.chunks_exact_mut(d).zip(scalars.chunks_exact(st)) {
        for c0 in (0..d).step_by(acc.len()) {
            let c1 = (c0 + acc.len()).min(d);
            let a = &mut acc[..c1 - c0];
            a.fill(0.0);
            for xx in 0..sc.ks {
                let (lo, hi, f) = t.at(x[base + xx]);
                for ((o, &lo), &hi) in a.iter_mut().zip(&lo[c0..c1]).zip(&hi[c0..c1]) {
                    *o += lo + f * (hi - lo);
                }
            }
            for (o, &a) in row[c0..c1].iter_mut().zip(a.iter()) {
                *o += a * inv_ks;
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
/// registers. Same operations in the same order as the unfused path, so the same results up
/// to the rounding of `M`'s multiply-adds (the three-neighbour kernel [`fused_gse3`] and the
/// distance tables). Dispatches on the head count so the per-head accumulators are registers.
#[inline(always)]
fn fused_rows<M: MulAdd>(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    rs: &mut RowScores<'_>,
    spare: &mut [f32],
) {
    match (rs.heads, sc.mean_a) {
        (1, false) => fused_gse::<1, false, M>(t, sc, scalars, d, rs, spare),
        (2, false) => fused_gse::<2, false, M>(t, sc, scalars, d, rs, spare),
        (4, false) => fused_gse::<4, false, M>(t, sc, scalars, d, rs, spare),
        (8, false) => fused_gse::<8, false, M>(t, sc, scalars, d, rs, spare),
        (1, true) => fused_gse::<1, true, M>(t, sc, scalars, d, rs, spare),
        (2, true) => fused_gse::<2, true, M>(t, sc, scalars, d, rs, spare),
        (4, true) => fused_gse::<4, true, M>(t, sc, scalars, d, rs, spare),
        (8, true) => fused_gse::<8, true, M>(t, sc, scalars, d, rs, spare),
        _ => fused_gse_any::<M>(t, sc, scalars, d, rs),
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

/// `out[(c·H + h)·LANES + l] = up[h·d + c·LANES + l]`: the folded queries with the heads of
/// each register of channels adjacent, read in order by [`fused_gse3`].
#[inline(always)]
fn interleave<const H: usize>(up: &[f32], d: usize, out: &mut [f32]) {
    for (c, o) in out.chunks_exact_mut(H * LANES).enumerate() {
        for (h, o) in o.chunks_exact_mut(LANES).enumerate() {
            o.copy_from_slice(&up[h * d + c * LANES..h * d + (c + 1) * LANES]);
        }
    }
}

/// [`fused_gse`] with three angular neighbours (every preset) and the distance term from the
/// scalar tables `f` (`H × entries`): the three interpolated rows, their reduction and the
/// head products run over lock-step chunk iterators, with the heads' folded queries
/// interleaved per register (`upi`, [`interleave`]).
#[inline(always)]
fn fused_gse3<const H: usize, const MEAN: bool, M: MulAdd>(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    upi: &[f32],
    f: &[f32],
    scores: &mut [f32],
) {
    let st = sc.stride();
    let inv_k = 1.0 / 3.0;
    let n = t.dist.n;
    let data = t.angle.data;
    for (x, out) in scalars.chunks_exact(st).zip(scores.chunks_exact_mut(H)) {
        let cell = |v: f32| {
            let (k, fr) = t.angle.cell(v);
            let (a, b) = data[k * d..(k + 2) * d].split_at(d);
            (a, b, fr)
        };
        let (a0, b0, f0) = cell(x[1]);
        let (a1, b1, f1) = cell(x[2]);
        let (a2, b2, f2) = cell(x[3]);
        let mut acc = [[0.0f32; LANES]; H];
        let rows = a0
            .chunks_exact(LANES)
            .zip(b0.chunks_exact(LANES))
            .zip(a1.chunks_exact(LANES).zip(b1.chunks_exact(LANES)))
            .zip(a2.chunks_exact(LANES).zip(b2.chunks_exact(LANES)))
            .zip(upi.chunks_exact(H * LANES));
        for ((((a0, b0), (a1, b1)), (a2, b2)), u) in rows {
            let mut e = [0.0f32; LANES];
            for l in 0..LANES {
                let v0 = M::mul_add(f0, b0[l] - a0[l], a0[l]);
                let v1 = M::mul_add(f1, b1[l] - a1[l], a1[l]);
                let v2 = M::mul_add(f2, b2[l] - a2[l], a2[l]);
                e[l] = if MEAN {
                    (v0 + v1 + v2) * inv_k
                } else {
                    let m = if v1 > v0 { v1 } else { v0 };
                    if v2 > m { v2 } else { m }
                };
            }
            for (a, u) in acc.iter_mut().zip(u.chunks_exact(LANES)) {
                for l in 0..LANES {
                    a[l] = M::mul_add(u[l], e[l], a[l]);
                }
            }
        }
        let (k, fr) = t.dist.cell(x[0]);
        for (h, (o, a)) in out.iter_mut().zip(acc.iter_mut()).enumerate() {
            let (lo, hi) = (f[h * n + k], f[h * n + k + 1]);
            *o += reduce_lanes(a) + (lo + fr * (hi - lo));
        }
    }
}

/// `f[h·n + t] = Σ_k phi_t[k·n + t] · v[h·m + k]` for the grid entries `t < len`: the per-head
/// scalar distance tables of one query row ([`DistanceScores`]), [`SPAN`] grid entries at a
/// time (then sixteen), each entry's sum in the order of `k`.
#[inline(always)]
fn scalar_tables<const H: usize, M: MulAdd>(ds: &mut DistanceScores<'_>, n: usize, len: usize) {
    let m = ds.m;
    let phi = &ds.phi_t[..m * n];
    let v = &ds.v[..H * m];
    let f = &mut ds.f[..H * n];
    let len = len.min(n);
    let wide = len - len % SPAN;
    for t0 in (0..wide).step_by(SPAN) {
        let mut acc = [[0.0f32; SPAN]; H];
        for k in 0..m {
            let p = &phi[k * n + t0..k * n + t0 + SPAN];
            for (h, a) in acc.iter_mut().enumerate() {
                let c = v[h * m + k];
                for l in 0..SPAN {
                    a[l] = M::mul_add(p[l], c, a[l]);
                }
            }
        }
        for (h, a) in acc.iter().enumerate() {
            f[h * n + t0..h * n + t0 + SPAN].copy_from_slice(a);
        }
    }
    let full = wide + (len - wide).div_ceil(LANES) * LANES;
    let full = if full > n { n - n % LANES } else { full };
    for t0 in (wide..full).step_by(LANES) {
        let mut acc = [[0.0f32; LANES]; H];
        for k in 0..m {
            let p = &phi[k * n + t0..k * n + t0 + LANES];
            for (h, a) in acc.iter_mut().enumerate() {
                let c = v[h * m + k];
                for l in 0..LANES {
                    a[l] = M::mul_add(p[l], c, a[l]);
                }
            }
        }
        for (h, a) in acc.iter().enumerate() {
            f[h * n + t0..h * n + t0 + LANES].copy_from_slice(a);
        }
    }
    for t in full.max(wide)..len {
        for h in 0..H {
            let mut a = 0.0f32;
            for k in 0..m {
                a = M::mul_add(phi[k * n + t], v[h * m + k], a);
            }
            f[h * n + t] = a;
        }
    }
}

/// Grid entries per step of [`scalar_tables`].
const SPAN: usize = 4 * LANES;

#[inline(always)]
fn fused_gse<const H: usize, const MEAN: bool, M: MulAdd>(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    rs: &mut RowScores<'_>,
    spare: &mut [f32],
) {
    if let Some(ds) = rs.dist.as_mut() {
        // Only the entries this row's distances read: up to the cell of the largest one
        // (`cell` is monotone; a NaN reads cell 0).
        let st = sc.stride();
        let far = scalars.chunks_exact(st).fold(0.0f32, |a, x| a.max(x[0]));
        let used = t.dist.cell(far).0 + 2;
        scalar_tables::<H, M>(ds, t.dist.n, used);
    }
    let dist_f = rs.dist.as_ref().map(|ds| &ds.f[..H * t.dist.n]);
    let st = sc.stride();
    let inv_k = 1.0 / sc.k as f32;
    let empty: Cell<'_> = (&[], &[], 0.0);
    let mut cells = [empty; FUSED_MAX];
    let up = &rs.up[..H * d];
    if let Some(f) = dist_f
        && sc.k == 3
        && spare.len() >= H * d
    {
        interleave::<H>(up, d, &mut spare[..H * d]);
        fused_gse3::<H, MEAN, M>(t, sc, scalars, d, &spare[..H * d], f, rs.scores);
        return;
    }
    if let Some(f) = dist_f {
        // The distance term from the scalar tables, the angular rows as below.
        let n = t.dist.n;
        for (j, x) in scalars.chunks_exact(st).enumerate() {
            for m in 0..sc.k {
                cells[m] = t.angle.at(x[1 + m]);
            }
            let mut acc = [[0.0f32; LANES]; H];
            let mut e = [0.0f32; LANES];
            for c in (0..d).step_by(LANES) {
                reduce_cells::<MEAN>(&cells[..sc.k], c, inv_k, &mut e);
                for (h, a) in acc.iter_mut().enumerate() {
                    let u = &up[h * d + c..h * d + c + LANES];
                    for l in 0..LANES {
                        a[l] += u[l] * e[l];
                    }
                }
            }
            let (k, fr) = t.dist.cell(x[0]);
            let out = &mut rs.scores[j * H..(j + 1) * H];
            for (h, (o, a)) in out.iter_mut().zip(acc.iter_mut()).enumerate() {
                let (lo, hi) = (f[h * n + k], f[h * n + k + 1]);
                *o += reduce_lanes(a) + (lo + fr * (hi - lo));
            }
        }
        return;
    }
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

fn fused_gse_any<M: MulAdd>(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    rs: &mut RowScores<'_>,
) {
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
                dist: None,
                heads: 1,
                scores: &mut one,
            };
            let x = &scalars[j * sc.stride()..(j + 1) * sc.stride()];
            if sc.mean_a {
                fused_gse::<1, true, M>(t, sc, x, d, &mut sub, &mut []);
            } else {
                fused_gse::<1, false, M>(t, sc, x, d, &mut sub, &mut []);
            }
            rs.scores[j * heads + h] = one[0];
        }
    }
}

/// The GSE distance term of one query row as per-head scalar tables (spec §3.6): with the
/// distance table in rank-`m` form `T_d[t] ≈ Σ_n ℓ_n(x_t) C_n`
/// ([`crate::transformer::basis`]), `up_h·T_d[t] = ℓ(x_t)·v_h` with `v_h = C up_h`, so a key
/// reads two scalars per head instead of two rows of `d`.
#[derive(Debug)]
pub struct DistanceScores<'r> {
    /// Rank `m`.
    pub m: usize,
    /// `v_h = C up_h`, `H × m`.
    pub v: &'r [f32],
    /// `ℓ(x_t)` at every grid entry, transposed: `m × entries`.
    pub phi_t: &'r [f32],
    /// The tables, `H × entries` (scratch).
    pub f: &'r mut [f32],
}

/// Folded queries of one query row and the scores (`L × H`) they add to (see
/// [`Embedder::scores`]).
#[derive(Debug)]
pub struct RowScores<'r> {
    /// `W_p,hᵀ q_h` per head, `H × d`.
    pub up: &'r [f32],
    /// The distance term in scalar-table form, when the distance table has a rank-`m` form
    /// (used by the fused kernel; every other path reads the rows).
    pub dist: Option<DistanceScores<'r>>,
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
/// the same expression tree in every variant, except that hosts with FMA evaluate the fused
/// kernel's multiply-adds with one rounding (`Fused`); elsewhere the results are
/// bit-identical and only the vector width differs.
pub(crate) fn fill_rows(
    t: &Tables<'_>,
    sc: &Scales,
    scalars: &[f32],
    d: usize,
    g: &mut [f32],
    rs: Option<&mut RowScores<'_>>,
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        let fma = std::arch::is_x86_feature_detected!("fma");
        if fma && std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F and FMA are present (checked just above); the function has no
            // other precondition.
            #[allow(unsafe_code)]
            unsafe {
                wide::fill_rows_avx512(t, sc, scalars, d, g, rs)
            };
            return;
        }
        if fma && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 and FMA are present (checked just above); no other precondition.
            #[allow(unsafe_code)]
            unsafe {
                wide::fill_rows_avx2(t, sc, scalars, d, g, rs)
            };
            return;
        }
    }
    fill_rows_generic::<Unfused>(t, sc, scalars, d, g, rs)
}

/// Wide-vector builds of the row kernel for std x86-64 hosts (selected at run time).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod wide {
    use super::{Fused, RowScores, Scales, Tables, fill_rows_generic};

    #[target_feature(enable = "avx512f,fma")]
    pub(super) fn fill_rows_avx512(
        t: &Tables<'_>,
        sc: &Scales,
        scalars: &[f32],
        d: usize,
        g: &mut [f32],
        rs: Option<&mut RowScores<'_>>,
    ) {
        fill_rows_generic::<Fused>(t, sc, scalars, d, g, rs)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn fill_rows_avx2(
        t: &Tables<'_>,
        sc: &Scales,
        scalars: &[f32],
        d: usize,
        g: &mut [f32],
        rs: Option<&mut RowScores<'_>>,
    ) {
        fill_rows_generic::<Fused>(t, sc, scalars, d, g, rs)
    }
}
