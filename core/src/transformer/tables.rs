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

/// A uniform grid `x_t = x0 + t·h`, `t < n`, and the cell lookup of linear interpolation.
#[derive(Debug, Clone, Copy)]
struct Grid {
    x0: f32,
    h: f32,
    inv_h: f32,
    n: usize,
}

impl Grid {
    /// Grid cell of `x` (clamped to the grid): `k` with `k + 1 < n`, and the fraction `f`;
    /// the interpolated value is `(1 − f)·T[k] + f·T[k+1]`.
    #[inline(always)]
    fn cell(&self, x: f32) -> (usize, f32) {
        let last = (self.n - 1) as f32;
        let t = ((x - self.x0) * self.inv_h).clamp(0.0, last);
        let k = (t as usize).min(self.n - 2);
        (k, t - k as f32)
    }

    /// [`Grid::cell`] of sixteen values at once (the same arithmetic, so the same cells).
    #[inline(always)]
    fn cells(&self, x: &[f32; LANES], k: &mut [u32; LANES], f: &mut [f32; LANES]) {
        // Whole-register arithmetic only: `floor` by the 2²³ rounding trick (exact for
        // `0 ≤ t < 2²²`, and `n ≤ 2²²`), the index from the bits of `k + 2²³`. A NaN `t`
        // reads cell 0 with a NaN fraction, as in `cell`.
        const MAGIC: f32 = 8_388_608.0;
        let last = (self.n - 1) as f32;
        let top = (self.n - 2) as f32;
        for l in 0..LANES {
            let t = ((x[l] - self.x0) * self.inv_h).clamp(0.0, last);
            let tc = if t >= 0.0 { t } else { 0.0 };
            let r = (tc + MAGIC) - MAGIC;
            let fl = if r > tc { r - 1.0 } else { r };
            let c = if fl < top { fl } else { top };
            k[l] = (c + MAGIC).to_bits() - MAGIC.to_bits();
            f[l] = t - c;
        }
    }
}

/// Grid cells of one query row's table lookups (tabulated mode, spec §3.6), column-major:
/// lookup column `c` of key `j` has cell `k[c·L + j]` and fraction `f[c·L + j]`
/// ([`Grid::cell`] of the row scalar). Columns: the distance, the `k` angles, then the `k_s`
/// skeleton angles. The row scalars' pass computes them sixteen keys at a time, so the
/// kernels only load them.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Cells<'r> {
    k: &'r [u32],
    f: &'r [f32],
    l: usize,
}

impl<'r> Cells<'r> {
    /// The cells of `l` keys in `k`, `f` (`columns × l` each).
    pub(crate) fn new(k: &'r [u32], f: &'r [f32], l: usize) -> Self {
        Cells { k, f, l }
    }

    /// Keys L.
    #[inline(always)]
    pub(crate) fn len(&self) -> usize {
        self.l
    }

    /// Cell and fraction of column `c`, key `j`.
    #[inline(always)]
    pub(crate) fn at(&self, c: usize, j: usize) -> (usize, f32) {
        let i = c * self.l + j;
        (self.k[i] as usize, self.f[i])
    }

    /// Column `c`'s cells.
    #[inline(always)]
    pub(crate) fn column(&self, c: usize) -> (&'r [u32], &'r [f32]) {
        let r = c * self.l..(c + 1) * self.l;
        (&self.k[r.clone()], &self.f[r])
    }
}

/// `proj(PE(x))` on a uniform grid `x_t = x0 + t·h`, `t < n`, read by linear interpolation.
#[derive(Debug, Clone, Copy)]
pub struct Table<'w> {
    grid: Grid,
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
        self.grid.cell(x)
    }

    /// [`Table::cell`] of sixteen values.
    #[inline(always)]
    pub(crate) fn cells(&self, x: &[f32; LANES], k: &mut [u32; LANES], f: &mut [f32; LANES]) {
        self.grid.cells(x, k, f)
    }

    /// Grid point `t`, as the table was built on.
    pub(crate) fn grid(&self, t: usize) -> f32 {
        self.grid.x0 + t as f32 * self.grid.h
    }

    /// Entries of the grid.
    pub(crate) fn entries(&self) -> usize {
        self.grid.n
    }

    /// The tabulated rows, `entries × d`.
    pub(crate) fn data(&self) -> &'w [f32] {
        self.data
    }

    #[inline(always)]
    fn add(&self, x: f32, out: &mut [f32]) {
        let (a, b, f) = self.at(x);
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            *o += a + f * (b - a);
        }
    }
}

/// A [`Table`] stored as cells: row `k` holds `T[k]` and the slope `S[k] = T[k+1] − T[k]`
/// (rounded once, as the interpolation `T[k] + f·(T[k+1] − T[k])` rounds it), so a lookup
/// is one multiply-add per channel and its two rows stay one contiguous read. The values
/// are bit-identical to the plain table's.
#[derive(Debug, Clone, Copy)]
pub struct SlopeTable<'w> {
    grid: Grid,
    d: usize,
    /// `(n − 1) × 2d`: `[T[k], S[k]]` per cell.
    data: &'w [f32],
}

impl<'w> SlopeTable<'w> {
    /// Floats of the storage [`SlopeTable::build`] needs for `n` entries of `d` channels.
    pub(crate) const fn elems(n: usize, d: usize) -> usize {
        2 * n * d
    }

    /// Builds the table of [`build_table`] in cell form into `store` ([`SlopeTable::elems`]
    /// floats): the plain rows go to the upper half, then [`to_cells`] rewrites them.
    pub(crate) fn build(
        spec: &TableSpec<'_>,
        chunk: &mut [f32],
        pack: &mut [f32],
        store: &'w mut [f32],
    ) -> Result<SlopeTable<'w>> {
        let (n, d) = (spec.n, 2 * spec.div_term.len());
        if n < 2 {
            return Err(Error::Internal);
        }
        let store = store.get_mut(..Self::elems(n, d)).ok_or(Error::Internal)?;
        let (_, upper) = store.split_at_mut(n * d);
        let grid = build_table(spec, chunk, pack, upper)?.grid;
        Ok(SlopeTable {
            grid,
            d,
            data: to_cells(store, n, d),
        })
    }

    /// Cell of `x` (clamped to the grid): `T[k]`, `S[k]` and the fraction.
    #[inline(always)]
    fn at(&self, x: f32) -> (&'w [f32], &'w [f32], f32) {
        let (k, f) = self.grid.cell(x);
        self.rows(k, f)
    }

    /// `T[k]`, `S[k]` and `f`.
    #[inline(always)]
    fn rows(&self, k: usize, f: f32) -> (&'w [f32], &'w [f32], f32) {
        let d = self.d;
        let (a, s) = self.data[2 * k * d..(2 * k + 2) * d].split_at(d);
        (a, s, f)
    }

    /// [`Grid::cell`] of sixteen values.
    #[inline(always)]
    pub(crate) fn cells(&self, x: &[f32; LANES], k: &mut [u32; LANES], f: &mut [f32; LANES]) {
        self.grid.cells(x, k, f)
    }

    #[inline(always)]
    fn set(&self, x: f32, out: &mut [f32]) {
        let (a, s, f) = self.at(x);
        for ((o, &a), &s) in out.iter_mut().zip(a).zip(s) {
            *o = a + f * s;
        }
    }

    #[inline(always)]
    fn add(&self, x: f32, out: &mut [f32]) {
        let (a, s, f) = self.at(x);
        for ((o, &a), &s) in out.iter_mut().zip(a).zip(s) {
            *o += a + f * s;
        }
    }

    #[inline(always)]
    fn max(&self, x: f32, out: &mut [f32]) {
        let (a, s, f) = self.at(x);
        for ((o, &a), &s) in out.iter_mut().zip(a).zip(s) {
            let v = a + f * s;
            if v > *o {
                *o = v;
            }
        }
    }
}

/// Rewrites the `n × d` rows in the upper half of `store` (`2·n·d` floats) as the cells
/// `[T[k], T[k+1] − T[k]]` from the start of `store`, and returns them. Cell `k` ends at
/// `(2k + 2)·d ≤ (n + k)·d`, where `T[k]` starts, so no row is overwritten before it is read.
fn to_cells(store: &mut [f32], n: usize, d: usize) -> &[f32] {
    for k in 0..n - 1 {
        let (cells, rows) = store.split_at_mut((n + k) * d);
        let (tk, tk1) = (&rows[..d], &rows[d..2 * d]);
        let (lo, hi) = cells[2 * k * d..(2 * k + 2) * d].split_at_mut(d);
        for ((l, s), (&a, &b)) in lo.iter_mut().zip(hi.iter_mut()).zip(tk.iter().zip(tk1)) {
            *l = a;
            *s = b - a;
        }
    }
    &store[..(n - 1) * 2 * d]
}

/// What a table tabulates: `proj(PE(x))` over `[x0, x1]` on `n` entries.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TableSpec<'a> {
    pub(crate) x0: f32,
    pub(crate) x1: f32,
    pub(crate) n: usize,
    pub(crate) div_term: &'a [f32],
    pub(crate) proj: &'a Linear<'a>,
}

/// Builds `proj(PE(x))` of `spec` into `data` (`n × d`).
pub(crate) fn build_table<'w>(
    spec: &TableSpec<'_>,
    chunk: &mut [f32],
    pack: &mut [f32],
    data: &'w mut [f32],
) -> Result<Table<'w>> {
    let TableSpec {
        x0,
        x1,
        n,
        div_term,
        proj,
    } = *spec;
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
            pack,
        )?;
        t0 = t1;
    }
    Ok(Table {
        grid: Grid {
            x0,
            h,
            inv_h: 1.0 / h,
            n,
        },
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
    pub(crate) angle: SlopeTable<'w>,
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
    cells: Option<&Cells<'_>>,
    d: usize,
    g: &mut [f32],
    mut rs: Option<&mut RowScores<'_>>,
) {
    if let Some(rs) = rs.as_deref_mut()
        && fused_fits(sc, d, rs.heads)
    {
        fused_rows::<M>(t, sc, scalars, cells, d, rs, g);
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

/// [`lerp_lanes`] of a [`SlopeTable`] cell `(T[k], S[k], f)`: `T[k] + f·S[k]`, the same value.
#[inline(always)]
fn lerp_slope(cell: &Cell<'_>, c: usize, out: &mut [f32; LANES]) {
    let (a, s, f) = (&cell.0[c..c + LANES], &cell.1[c..c + LANES], cell.2);
    for l in 0..LANES {
        out[l] = a[l] + f * s[l];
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
    cells: Option<&Cells<'_>>,
    d: usize,
    rs: &mut RowScores<'_>,
    spare: &mut [f32],
) {
    match (rs.heads, sc.mean_a) {
        (1, false) => fused_gse::<1, false, M>(t, sc, scalars, cells, d, rs, spare),
        (2, false) => fused_gse::<2, false, M>(t, sc, scalars, cells, d, rs, spare),
        (4, false) => fused_gse::<4, false, M>(t, sc, scalars, cells, d, rs, spare),
        (8, false) => fused_gse::<8, false, M>(t, sc, scalars, cells, d, rs, spare),
        (1, true) => fused_gse::<1, true, M>(t, sc, scalars, cells, d, rs, spare),
        (2, true) => fused_gse::<2, true, M>(t, sc, scalars, cells, d, rs, spare),
        (4, true) => fused_gse::<4, true, M>(t, sc, scalars, cells, d, rs, spare),
        (8, true) => fused_gse::<8, true, M>(t, sc, scalars, cells, d, rs, spare),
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

/// `e ← reduce_m lerp(cells[m])` over lanes at `c` (max, or mean when `MEAN`), for cells of
/// the [`SlopeTable`].
#[inline(always)]
fn reduce_cells<const MEAN: bool>(cells: &[Cell<'_>], c: usize, inv: f32, e: &mut [f32; LANES]) {
    let mut v = [0.0f32; LANES];
    lerp_slope(&cells[0], c, e);
    for cell in &cells[1..] {
        lerp_slope(cell, c, &mut v);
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

/// Halving reductions ([`reduce_lanes`]' order) of every register of `v` at once (a power
/// of two ≤ 16 of them): register `i`'s sum lands in lane `i` of the result. Each level
/// halves every group of lanes; while two or more registers remain it packs the halved groups
/// of two registers into one, so four levels of whole-register additions serve them all.
#[inline(always)]
fn reduce_registers(v: &mut [[f32; LANES]]) -> [f32; LANES] {
    let mut count = v.len();
    halve_groups::<8>(v, &mut count);
    halve_groups::<4>(v, &mut count);
    halve_groups::<2>(v, &mut count);
    halve_groups::<1>(v, &mut count);
    v[0]
}

/// Lanes `g·2·HALF + l` (`l < HALF`) and `g·2·HALF + HALF + l` of `a`, for every group `g`,
/// at lanes `(at + g)·HALF + l` of `lo` and `hi`.
#[inline(always)]
fn split_groups<const HALF: usize>(
    a: &[f32; LANES],
    at: usize,
    lo: &mut [f32; LANES],
    hi: &mut [f32; LANES],
) {
    let w = 2 * HALF;
    for g in 0..LANES / w {
        for l in 0..HALF {
            lo[(at + g) * HALF + l] = a[g * w + l];
            hi[(at + g) * HALF + l] = a[g * w + HALF + l];
        }
    }
}

/// One level of [`reduce_registers`]: groups of `2·HALF` lanes become groups of `HALF`,
/// `g[l] + g[l + HALF]`; two registers' halved groups are packed into one (the first's,
/// then the second's) while `count ≥ 2`.
#[inline(always)]
fn halve_groups<const HALF: usize>(v: &mut [[f32; LANES]], count: &mut usize) {
    let groups = LANES / (2 * HALF);
    let pairs = *count / 2;
    for p in 0..pairs.max(1) {
        let mut lo = [0.0f32; LANES];
        let mut hi = [0.0f32; LANES];
        if pairs > 0 {
            split_groups::<HALF>(&v[2 * p], 0, &mut lo, &mut hi);
            split_groups::<HALF>(&v[2 * p + 1], groups, &mut lo, &mut hi);
        } else {
            split_groups::<HALF>(&v[0], 0, &mut lo, &mut hi);
        }
        for l in 0..LANES {
            v[p][l] = lo[l] + hi[l];
        }
    }
    *count = pairs.max(1);
}

/// One angle cell of [`fused_gse3`]: `T[k]`, `S[k]` by registers, and the fraction.
type Lanes<'a> = (&'a [[f32; LANES]], &'a [[f32; LANES]], f32);

/// [`fused_gse`] with three angular neighbours (every preset) and the distance term from the
/// scalar tables `f` (`H × entries`), two keys at a time: each register of the heads' folded
/// queries (interleaved per register, `upi`, [`interleave`]) serves both keys, and the
/// `2·H` per-head sums are reduced together ([`reduce_registers`]). Per key and register
/// the operations are those of the one-key path, in the same order.
#[inline(always)]
fn fused_gse3<const H: usize, const MEAN: bool, M: MulAdd>(
    t: &Tables<'_>,
    cells: &Cells<'_>,
    d: usize,
    upi: &[f32],
    f: &[f32],
    scores: &mut [f32],
) {
    let mut outs = scores[..cells.l * H].chunks_exact_mut(2 * H);
    for (p, out) in (&mut outs).enumerate() {
        gse3_keys::<H, 2, MEAN, M>(t, cells, 2 * p, d, upi, f, out);
    }
    let out = outs.into_remainder();
    if out.len() == H {
        gse3_keys::<H, 1, MEAN, M>(t, cells, cells.l - 1, d, upi, f, out);
    }
}

/// `J` keys (1 or 2) of [`fused_gse3`]: `out[q·H + h] += up_h·reduce_m lerp(θ_qm) +
/// lerp(f_h, ρ_q)`.
#[inline(always)]
fn gse3_keys<const H: usize, const J: usize, const MEAN: bool, M: MulAdd>(
    t: &Tables<'_>,
    cells: &Cells<'_>,
    j: usize,
    d: usize,
    upi: &[f32],
    f: &[f32],
    out: &mut [f32],
) {
    let nc = d / LANES;
    let upi = &upi.as_chunks::<LANES>().0[..nc * H];
    let angle = &t.angle;
    let empty: Lanes<'_> = (&[], &[], 0.0);
    let mut rows = [[empty; 3]; 2];
    for (q, r) in rows.iter_mut().enumerate().take(J) {
        for (m, r) in r.iter_mut().enumerate() {
            let (k, fr) = cells.at(1 + m, j + q);
            let (a, s, fr) = angle.rows(k, fr);
            *r = (
                &a.as_chunks::<LANES>().0[..nc],
                &s.as_chunks::<LANES>().0[..nc],
                fr,
            );
        }
    }
    let inv_k = 1.0 / 3.0;
    let mut acc = [[[0.0f32; LANES]; H]; J];
    for c in 0..nc {
        let u = &upi[c * H..(c + 1) * H];
        for (q, [(a0, s0, f0), (a1, s1, f1), (a2, s2, f2)]) in rows.iter().enumerate().take(J) {
            let (a0, s0, a1, s1, a2, s2) = (&a0[c], &s0[c], &a1[c], &s1[c], &a2[c], &s2[c]);
            let mut e = [0.0f32; LANES];
            for l in 0..LANES {
                let v0 = M::mul_add(*f0, s0[l], a0[l]);
                let v1 = M::mul_add(*f1, s1[l], a1[l]);
                let v2 = M::mul_add(*f2, s2[l], a2[l]);
                e[l] = if MEAN {
                    (v0 + v1 + v2) * inv_k
                } else {
                    let m = if v1 > v0 { v1 } else { v0 };
                    if v2 > m { v2 } else { m }
                };
            }
            for (a, u) in acc[q].iter_mut().zip(u) {
                for l in 0..LANES {
                    a[l] = M::mul_add(u[l], e[l], a[l]);
                }
            }
        }
    }
    let sums = reduce_registers(acc.as_flattened_mut());
    let n = t.dist.grid.n;
    for q in 0..J {
        let (k, fr) = cells.at(0, j + q);
        for h in 0..H {
            let (lo, hi) = (f[h * n + k], f[h * n + k + 1]);
            out[q * H + h] += sums[q * H + h] + (lo + fr * (hi - lo));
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
    row_cells: Option<&Cells<'_>>,
    d: usize,
    rs: &mut RowScores<'_>,
    spare: &mut [f32],
) {
    if let Some(ds) = rs.dist.as_mut() {
        // Only the entries this row's distances read: up to the cell of the largest one
        // (`cell` is monotone; a NaN reads cell 0).
        let used = match row_cells {
            Some(c) => c.column(0).0.iter().fold(0, |a, &k| a.max(k)) as usize + 2,
            None => {
                let st = sc.stride();
                let far = scalars.chunks_exact(st).fold(0.0f32, |a, x| a.max(x[0]));
                t.dist.cell(far).0 + 2
            }
        };
        scalar_tables::<H, M>(ds, t.dist.grid.n, used);
    }
    let dist_f = rs.dist.as_ref().map(|ds| &ds.f[..H * t.dist.grid.n]);
    let st = sc.stride();
    let inv_k = 1.0 / sc.k as f32;
    let empty: Cell<'_> = (&[], &[], 0.0);
    let mut cells = [empty; FUSED_MAX];
    let up = &rs.up[..H * d];
    if let (Some(f), Some(rc)) = (dist_f, row_cells)
        && sc.k == 3
        && spare.len() >= H * d
        && rs.scores.len() >= rc.l * H
    {
        interleave::<H>(up, d, &mut spare[..H * d]);
        fused_gse3::<H, MEAN, M>(t, rc, d, &spare[..H * d], f, rs.scores);
        return;
    }
    if let Some(f) = dist_f {
        // The distance term from the scalar tables, the angular rows as below.
        let n = t.dist.grid.n;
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
                fused_gse::<1, true, M>(t, sc, x, None, d, &mut sub, &mut []);
            } else {
                fused_gse::<1, false, M>(t, sc, x, None, d, &mut sub, &mut []);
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
    cells: Option<&Cells<'_>>,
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
                wide::fill_rows_avx512(t, sc, scalars, cells, d, g, rs)
            };
            return;
        }
        if fma && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 and FMA are present (checked just above); no other precondition.
            #[allow(unsafe_code)]
            unsafe {
                wide::fill_rows_avx2(t, sc, scalars, cells, d, g, rs)
            };
            return;
        }
    }
    fill_rows_generic::<Unfused>(t, sc, scalars, cells, d, g, rs)
}

/// Wide-vector builds of the row kernel for std x86-64 hosts (selected at run time).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod wide {
    use super::{Cells, Fused, RowScores, Scales, Tables, fill_rows_generic};

    #[target_feature(enable = "avx512f,fma")]
    pub(super) fn fill_rows_avx512(
        t: &Tables<'_>,
        sc: &Scales,
        scalars: &[f32],
        cells: Option<&Cells<'_>>,
        d: usize,
        g: &mut [f32],
        rs: Option<&mut RowScores<'_>>,
    ) {
        fill_rows_generic::<Fused>(t, sc, scalars, cells, d, g, rs)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn fill_rows_avx2(
        t: &Tables<'_>,
        sc: &Scales,
        scalars: &[f32],
        cells: Option<&Cells<'_>>,
        d: usize,
        g: &mut [f32],
        rs: Option<&mut RowScores<'_>>,
    ) {
        fill_rows_generic::<Fused>(t, sc, scalars, cells, d, g, rs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator of values in [-1, 1).
    struct Lcg(u64);

    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
    }

    fn grid(x0: f32, x1: f32, n: usize) -> Grid {
        let h = (x1 - x0) / (n - 1) as f32;
        Grid {
            x0,
            h,
            inv_h: 1.0 / h,
            n,
        }
    }

    #[test]
    fn lane_cells_equal_scalar_cells() {
        let g = grid(0.0, 12.000011, 512);
        let mut rng = Lcg(3);
        let mut x = [0.0f32; LANES];
        let specials = [
            f32::NAN,
            -1.0,
            0.0,
            -0.0,
            12.000011,
            13.0,
            1e30,
            f32::INFINITY,
            f32::NEG_INFINITY,
            g.h * 7.0,
            g.h * 510.0,
            g.h * 511.0,
        ];
        for round in 0..64 {
            for (l, v) in x.iter_mut().enumerate() {
                *v = if round == 0 && l < specials.len() {
                    specials[l]
                } else {
                    6.0 + 7.0 * rng.next()
                };
            }
            let (mut k, mut f) = ([0u32; LANES], [0.0f32; LANES]);
            g.cells(&x, &mut k, &mut f);
            for l in 0..LANES {
                let (kk, ff) = g.cell(x[l]);
                assert_eq!(k[l] as usize, kk, "x = {}", x[l]);
                assert_eq!(f[l].to_bits(), ff.to_bits(), "x = {}", x[l]);
            }
        }
    }

    #[test]
    fn register_reductions_keep_the_halving_order() {
        let mut rng = Lcg(5);
        for n in [1usize, 2, 4, 8, 16] {
            let mut v = [[0.0f32; LANES]; LANES];
            for r in v.iter_mut().take(n) {
                for x in r.iter_mut() {
                    // Mixed magnitudes, so a different summation order shows in the bits.
                    *x = rng.next() * [1.0, 1e4, 1e-4][(rng.next().abs() * 3.0) as usize % 3];
                }
            }
            let want: [f32; LANES] = core::array::from_fn(|i| {
                let mut r = v[i];
                reduce_lanes(&mut r)
            });
            let got = reduce_registers(&mut v[..n]);
            for i in 0..n {
                assert_eq!(got[i].to_bits(), want[i].to_bits(), "n = {n}, register {i}");
            }
        }
    }

    #[test]
    fn slope_cells_interpolate_as_the_plain_table() {
        let (n, d) = (9usize, 32usize);
        let mut rng = Lcg(7);
        let plain: [f32; 9 * 32] = core::array::from_fn(|_| rng.next());
        let mut store = [0.0f32; 2 * 9 * 32];
        store[n * d..].copy_from_slice(&plain);
        to_cells(&mut store, n, d);
        let g = grid(0.0, 2.0, n);
        let t = Table {
            grid: g,
            d,
            data: &plain,
        };
        let s = SlopeTable {
            grid: g,
            d,
            data: &store[..(n - 1) * 2 * d],
        };
        for x in [0.0f32, 0.1, 0.25, 0.9999, 1.0, 1.37, 1.75, 2.0, 3.0, -1.0] {
            let (mut a, mut b) = ([0.0f32; 32], [0.0f32; 32]);
            let (lo, hi, f) = t.at(x);
            for c in 0..d {
                a[c] = lo[c] + f * (hi[c] - lo[c]);
            }
            s.set(x, &mut b);
            assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "x = {x}");
        }
    }

    /// The fused two-key kernel (and its one-key remainder) against the scores computed
    /// directly in f64 from the same tables: `up_h · reduce_m lerp(T_a, θ_jm) + lerp(f_h, ρ_j)`.
    #[test]
    fn fused_scores_match_a_direct_evaluation() {
        const D: usize = 32;
        const H: usize = 4;
        const NA: usize = 17;
        const ND: usize = 23;
        const M: usize = 5;
        let mut rng = Lcg(11);
        for mean in [false, true] {
            for l in [1usize, 2, 7, 16, 33] {
                let angle_rows: [f32; NA * D] = core::array::from_fn(|_| rng.next());
                let dist_rows = [0.0f32; ND * D];
                let mut store = [0.0f32; 2 * NA * D];
                store[NA * D..].copy_from_slice(&angle_rows);
                to_cells(&mut store, NA, D);
                let (ga, gd) = (grid(0.0, 12.0, NA), grid(0.0, 5.0, ND));
                let tables = Tables {
                    dist: Table {
                        grid: gd,
                        d: D,
                        data: &dist_rows,
                    },
                    angle: SlopeTable {
                        grid: ga,
                        d: D,
                        data: &store[..(NA - 1) * 2 * D],
                    },
                    skel: None,
                };
                let sc = Scales {
                    sigma_d: 1.0,
                    factor_a: 1.0,
                    sigma_sd: 1.0,
                    factor_sa: 1.0,
                    k: 3,
                    ks: 0,
                    mean_a: mean,
                };
                let st = sc.stride();
                let mut scalars = [0.0f32; 33 * 4];
                for x in scalars.chunks_exact_mut(st).take(l) {
                    x[0] = 2.5 + 2.6 * rng.next();
                    for v in &mut x[1..4] {
                        *v = 6.0 + 6.5 * rng.next();
                    }
                }
                let scalars = &scalars[..l * st];
                let (mut ck, mut cf) = ([0u32; 4 * 33], [0.0f32; 4 * 33]);
                for c in 0..4 {
                    let g = if c == 0 { gd } else { ga };
                    for j in 0..l {
                        let (k, f) = g.cell(scalars[j * st + c]);
                        ck[c * l + j] = k as u32;
                        cf[c * l + j] = f;
                    }
                }
                let cells = Cells::new(&ck[..4 * l], &cf[..4 * l], l);
                let up: [f32; H * D] = core::array::from_fn(|_| rng.next());
                let v: [f32; H * M] = core::array::from_fn(|_| rng.next());
                let phi_t: [f32; M * ND] = core::array::from_fn(|_| rng.next());
                let mut f = [0.0f32; H * ND];
                let init: [f32; 33 * H] = core::array::from_fn(|_| rng.next());
                let mut scores = init;
                let mut spare = [0.0f32; H * D];
                let mut rs = RowScores {
                    up: &up,
                    dist: Some(DistanceScores {
                        m: M,
                        v: &v,
                        phi_t: &phi_t,
                        f: &mut f,
                    }),
                    us: None,
                    heads: H,
                    scores: &mut scores[..l * H],
                };
                fill_rows(
                    &tables,
                    &sc,
                    scalars,
                    Some(&cells),
                    D,
                    &mut spare,
                    Some(&mut rs),
                );
                for j in 0..l {
                    let x = &scalars[j * st..(j + 1) * st];
                    let mut e = [0.0f64; D];
                    for m in 0..3 {
                        let (k, fr) = ga.cell(x[1 + m]);
                        for c in 0..D {
                            let (a, b) = (
                                angle_rows[k * D + c] as f64,
                                angle_rows[(k + 1) * D + c] as f64,
                            );
                            let val = a + fr as f64 * (b - a);
                            e[c] = if m == 0 {
                                val
                            } else if mean {
                                e[c] + val
                            } else {
                                e[c].max(val)
                            };
                        }
                    }
                    if mean {
                        e.iter_mut().for_each(|v| *v /= 3.0);
                    }
                    let (k, fr) = gd.cell(x[0]);
                    for h in 0..H {
                        let table = |t: usize| -> f64 {
                            (0..M)
                                .map(|q| phi_t[q * ND + t] as f64 * v[h * M + q] as f64)
                                .sum()
                        };
                        let (lo, hi) = (table(k), table(k + 1));
                        let want = init[j * H + h] as f64
                            + (0..D).map(|c| up[h * D + c] as f64 * e[c]).sum::<f64>()
                            + lo
                            + fr as f64 * (hi - lo);
                        let got = scores[j * H + h] as f64;
                        assert!(
                            (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                            "mean {mean}, l {l}, key {j}, head {h}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
