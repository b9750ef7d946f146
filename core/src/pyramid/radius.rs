//! Radius-neighbour tables (facts §1.6, §8 items 14–16), in caller memory, without allocation.
//!
//! For every query point, the supports **of the same cloud** with
//! `d² = (qx−sx)² + (qy−sy)² + (qz−sz)²` (f32, accumulated in x, y, z order) strictly below
//! `r² = f32(r)·f32(r)`, nearest first, as **global** indices into the stacked supports. The
//! table width is `min(max count over all queries of the stack, limit)`; short rows are padded
//! with the stacked support count `M`.
//!
//! Ties: the official code sorts by distance only (`std::sort`, unstable), so exactly tied
//! distances come in an unspecified order, which matters only where a tie straddles the
//! truncation boundary. Here entries are ordered by `(d², support index)`, which is
//! deterministic: among equally distant supports the lower stacked index comes first (and is
//! the one kept at the boundary).
//!
//! Spatial index (per cloud, rebuilt for every table; no heap): the supports are sorted
//! (`sort_unstable` on packed `cell key << 32 | index` entries) by a dense cell key — cells of
//! about `r`, lexicographic `(z, y, x)` — and copied in that order, so each row of x-adjacent
//! cells is one contiguous slice, found by binary search. A query scans the cells its box
//! `q ± r'` touches (`r'` slightly above `r`, so rounding in the cell arithmetic can never hide
//! a neighbour: the cell function is monotone in the coordinate), normally 3 × 3 rows of 3
//! cells. Queries are visited in cell order (for `neighbors[s]` the support order itself), and
//! consecutive queries with the same box reuse its runs. A bounded candidate buffer of
//! `2·limit` entries keeps the nearest `limit` by partial selection (`select_nth_unstable`)
//! whenever it fills, so a query may have any number of neighbours; each row is sorted at the
//! end. Work is O((N + Q) log N + Σ candidates), memory O(N + Q + limit).

use crate::error::{Error, Resource, Result};
use crate::input::Point;
use crate::pyramid::grid::{LOW, bounds, floor_i64};
use crate::pyramid::{Level, Table, TableIndex, narrow};

/// Working memory of [`radius_table`], for one cloud at a time.
#[derive(Debug)]
pub struct RadiusScratch<'a> {
    /// One entry per support point of a cloud: cell key (high 32 bits), index (low 32 bits).
    pub supports: &'a mut [u64],
    /// The support points of a cloud in cell order.
    pub points: &'a mut [Point],
    /// One entry per query point of a cloud: cell key and index.
    pub queries: &'a mut [u64],
    /// The candidate buffer: at least `2·limit` entries.
    pub candidates: &'a mut [u64],
}

/// Most cells per axis: keeps cell coordinates far below 2^24, where f32 steps stay fine.
const MAX_AXIS_CELLS: u64 = 1 << 20;

/// The half-width of the box scanned around a query coordinate `x`: `r` plus a margin that
/// covers every rounding of the distance test and of the box arithmetic (facts §1.6: a support
/// with computed `d² < r²` has `|q_a − s_a| < r·(1 + 2^-21)` per axis).
fn reach(r: f32, x: f32) -> f32 {
    r * 1.001 + x.abs() * 1e-6 + 1e-18
}

/// A uniform grid of cells over the supports of one cloud, with a dense 32-bit cell key.
#[derive(Debug, Clone, Copy)]
struct CellGrid {
    origin: Point,
    inv: f32,
    n: [u64; 3],
}

impl CellGrid {
    /// The grid with cell size `cell` (doubled until the key fits) over the box `mn..=mx`.
    fn new(mn: Point, mx: Point, cell: f32) -> CellGrid {
        let mut cell = cell;
        for _ in 0..300 {
            let g = CellGrid::with_inv(mn, mx, 1.0 / cell);
            if g.fits() {
                return g;
            }
            cell *= 2.0;
        }
        // A single cell holds everything (only for absurd extents).
        CellGrid::with_inv(mn, mx, 0.0)
    }

    fn with_inv(mn: Point, mx: Point, inv: f32) -> CellGrid {
        let mut g = CellGrid {
            origin: mn,
            inv,
            n: [1; 3],
        };
        g.n = [0, 1, 2].map(|a| (g.cell(a, mx[a]).max(0) as u64).saturating_add(1));
        g
    }

    fn fits(&self) -> bool {
        self.n.iter().all(|&n| n <= MAX_AXIS_CELLS)
            && self.n[0]
                .checked_mul(self.n[1])
                .and_then(|c| c.checked_mul(self.n[2]))
                .is_some_and(|c| c <= LOW)
    }

    /// Cell coordinate of `x` on axis `a`, unclamped (monotone in `x`).
    fn cell(&self, a: usize, x: f32) -> i64 {
        floor_i64((x - self.origin[a]) * self.inv)
    }

    /// `c` clamped to the grid on axis `a`.
    fn clamp(&self, a: usize, c: i64) -> u64 {
        c.clamp(0, self.n[a] as i64 - 1) as u64
    }

    /// Dense key of the cell `c` (in the grid); below 2^32 − 1.
    fn key(&self, c: [u64; 3]) -> u64 {
        (c[2] * self.n[1] + c[1]) * self.n[0] + c[0]
    }

    /// Key of the (clamped) cell of `p`.
    fn key_of(&self, p: &Point) -> u64 {
        self.key([0, 1, 2].map(|a| self.clamp(a, self.cell(a, p[a]))))
    }

    /// The cells a query at `q` must scan, or `None` when its box misses the grid.
    fn window(&self, q: &Point, r: f32) -> Option<Window> {
        let mut w = Window {
            lo: [0; 3],
            hi: [0; 3],
        };
        for (a, &x) in q.iter().enumerate() {
            let d = reach(r, x);
            let lo = self.cell(a, x - d);
            let hi = self.cell(a, x + d);
            if hi < 0 || lo > self.n[a] as i64 - 1 {
                return None;
            }
            w.lo[a] = self.clamp(a, lo);
            w.hi[a] = self.clamp(a, hi);
            if w.lo[a] > w.hi[a] {
                return None;
            }
        }
        Some(w)
    }
}

/// A box of cells, inclusive on both ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Window {
    lo: [u64; 3],
    hi: [u64; 3],
}

impl Window {
    /// Rows (y, z pairs) of the box.
    fn rows(&self) -> u64 {
        (self.hi[1] - self.lo[1] + 1) * (self.hi[2] - self.lo[2] + 1)
    }
}

/// Calls `f(start, end)` for the non-empty runs of sorted support entries of the box `w`, one
/// per row of x-adjacent cells, in ascending order.
fn for_each_run(grid: &CellGrid, keys: &[u64], w: &Window, mut f: impl FnMut(usize, usize)) {
    let mut pos = 0;
    for cz in w.lo[2]..=w.hi[2] {
        for cy in w.lo[1]..=w.hi[1] {
            let base = grid.key([0, cy, cz]);
            let first = (base + w.lo[0]) << 32;
            let past = (base + w.hi[0] + 1) << 32;
            let rest = keys.get(pos..).unwrap_or(&[]);
            let start = pos + rest.partition_point(|&e| e < first);
            let rest = keys.get(start..).unwrap_or(&[]);
            let end = start + rest.partition_point(|&e| e < past);
            if end > start {
                f(start, end);
            }
            pos = end;
        }
    }
}

/// The runs of the last window, reused while consecutive queries share it.
#[derive(Debug)]
struct RunCache {
    window: Option<Window>,
    len: usize,
    runs: [(usize, usize); RunCache::MAX],
}

impl RunCache {
    const MAX: usize = 16;

    fn new() -> RunCache {
        RunCache {
            window: None,
            len: 0,
            runs: [(0, 0); RunCache::MAX],
        }
    }

    /// Makes the cache hold the runs of `w`; false when `w` has too many rows to cache.
    fn load(&mut self, grid: &CellGrid, keys: &[u64], w: &Window) -> bool {
        if self.window == Some(*w) {
            return true;
        }
        self.window = None;
        if w.rows() > RunCache::MAX as u64 {
            return false;
        }
        let mut len = 0;
        let runs = &mut self.runs;
        for_each_run(grid, keys, w, |s, e| {
            if let Some(slot) = runs.get_mut(len) {
                *slot = (s, e);
                len += 1;
            }
        });
        self.len = len;
        self.window = Some(*w);
        true
    }

    fn runs(&self) -> &[(usize, usize)] {
        self.runs.get(..self.len).unwrap_or(&[])
    }
}

/// The nearest `limit` candidates of one query, kept in a bounded buffer.
///
/// Entries are `(d² bits) << 32 | global index`: d² ≥ 0, so the bits order like the values and
/// the packed order is `(d², index)`.
#[derive(Debug)]
struct Selection<'c> {
    buf: &'c mut [u64],
    len: usize,
    limit: usize,
    /// The `limit`-th smallest entry after the last reduction; larger entries are never kept.
    threshold: u64,
    /// Every neighbour seen, kept or not.
    count: usize,
}

impl<'c> Selection<'c> {
    /// `buf` must hold more than `limit` entries.
    fn new(buf: &'c mut [u64], limit: usize) -> Selection<'c> {
        Selection {
            buf,
            len: 0,
            limit,
            threshold: u64::MAX,
            count: 0,
        }
    }

    fn clear(&mut self) {
        self.len = 0;
        self.threshold = u64::MAX;
        self.count = 0;
    }

    /// Keeps only the nearest `limit` entries (in no particular order).
    fn reduce(&mut self) {
        if let Some(kept) = self.buf.get_mut(..self.len)
            && self.len > self.limit
            && self.limit > 0
        {
            let (_, kth, _) = kept.select_nth_unstable(self.limit - 1);
            self.threshold = *kth;
            self.len = self.limit;
        }
    }

    /// Scans one run of sorted supports for neighbours of `q` (facts §1.6: d² in x, y, z
    /// order, strictly below r²). Branch-free per candidate: every entry is stored at the end
    /// of the buffer and kept only by advancing the length.
    #[inline]
    fn scan(&mut self, q: &Point, r2: f32, points: &[Point], keys: &[u64], offset: u32) {
        for (p, &e) in points.iter().zip(keys) {
            let dx = q[0] - p[0];
            let dy = q[1] - p[1];
            let dz = q[2] - p[2];
            let d2 = dx * dx + dy * dy + dz * dz;
            let hit = d2 < r2;
            let index = offset.wrapping_add((e & LOW) as u32);
            let entry = ((d2.to_bits() as u64) << 32) | index as u64;
            self.count += hit as usize;
            if self.len >= self.buf.len() {
                self.reduce();
            }
            if let Some(slot) = self.buf.get_mut(self.len) {
                *slot = entry;
                self.len += (hit & (entry <= self.threshold)) as usize;
            }
        }
    }

    /// Writes the kept entries, nearest first (by `(d², index)`), then `pad` to the end of
    /// `row`.
    fn write<I: TableIndex>(&mut self, row: &mut [I], pad: u32) {
        self.reduce();
        row.fill(I::of(pad));
        let kept = self.buf.get_mut(..self.len).unwrap_or(&mut []);
        kept.sort_unstable();
        for (slot, &e) in row.iter_mut().zip(kept.iter()) {
            *slot = I::of((e & LOW) as u32);
        }
    }
}

/// One cloud of a table: its queries and supports with their global offsets.
#[derive(Debug, Clone, Copy)]
struct Cloud<'a> {
    queries: &'a [Point],
    query_offset: usize,
    supports: &'a [Point],
    support_offset: u32,
}

/// Fills the rows (stride `limit`) of one cloud's queries; returns the largest count.
fn search_cloud<I: TableIndex>(
    cloud: Cloud<'_>,
    radius: f32,
    limit: usize,
    pad: u32,
    out: &mut [I],
    scratch: &mut RadiusScratch<'_>,
) -> Result<usize> {
    let (n_s, n_q) = (cloud.supports.len(), cloud.queries.len());
    let short = |needed: usize, capacity: usize| Error::CapacityExceeded {
        what: Resource::InputPoints,
        needed: needed as u64,
        capacity: capacity as u64,
    };
    let caps = (
        scratch.supports.len(),
        scratch.points.len(),
        scratch.queries.len(),
    );
    let s_keys = scratch.supports.get_mut(..n_s).ok_or(short(n_s, caps.0))?;
    let s_points = scratch.points.get_mut(..n_s).ok_or(short(n_s, caps.1))?;
    let q_keys = scratch.queries.get_mut(..n_q).ok_or(short(n_q, caps.2))?;

    // The grid over the supports; cells of at least the scan reach.
    let (mn, mx) = bounds(cloud.supports);
    let (qmn, qmx) = bounds(cloud.queries);
    let max_abs = [mn, mx, qmn, qmx]
        .iter()
        .flatten()
        .filter(|x| x.is_finite())
        .fold(0.0f32, |m, x| m.max(x.abs()));
    let grid = CellGrid::new(mn, mx, reach(radius, max_abs));

    for (i, (e, p)) in s_keys.iter_mut().zip(cloud.supports).enumerate() {
        *e = (grid.key_of(p) << 32) | i as u64;
    }
    s_keys.sort_unstable();
    for (dst, &e) in s_points.iter_mut().zip(s_keys.iter()) {
        *dst = cloud
            .supports
            .get((e & LOW) as usize)
            .copied()
            .unwrap_or([0.0; 3]);
    }
    let same = core::ptr::eq(cloud.queries, cloud.supports);
    if same {
        // Queries are the supports (`neighbors[s]`): same cells, same order.
        q_keys.copy_from_slice(s_keys);
    } else {
        for (i, (e, p)) in q_keys.iter_mut().zip(cloud.queries).enumerate() {
            *e = (grid.key_of(p) << 32) | i as u64;
        }
        q_keys.sort_unstable();
    }

    let s_keys: &[u64] = s_keys;
    let s_points: &[Point] = s_points;
    let r2 = radius * radius;
    let offset = cloud.support_offset;
    let candidates = scratch.candidates.get_mut(..limit.saturating_mul(2));
    let mut sel = Selection::new(candidates.unwrap_or(&mut []), limit);
    let mut cache = RunCache::new();
    let mut max_count = 0;
    for &e in q_keys.iter() {
        let qi = (e & LOW) as usize;
        let Some(q) = cloud.queries.get(qi) else {
            continue;
        };
        sel.clear();
        if let Some(w) = grid.window(q, radius) {
            let mut run = |s: usize, t: usize| {
                if let (Some(p), Some(k)) = (s_points.get(s..t), s_keys.get(s..t)) {
                    sel.scan(q, r2, p, k, offset);
                }
            };
            if cache.load(&grid, s_keys, &w) {
                for &(s, t) in cache.runs() {
                    run(s, t);
                }
            } else {
                for_each_run(&grid, s_keys, &w, run);
            }
        }
        max_count = max_count.max(sel.count);
        let row = (cloud.query_offset + qi) * limit;
        if let Some(row) = out.get_mut(row..row + limit) {
            sel.write(row, pad);
        }
    }
    Ok(max_count)
}

/// Moves rows of stride `from` to stride `to ≤ from`, in place, at the front of `out`.
fn compact<I: TableIndex>(out: &mut [I], rows: usize, from: usize, to: usize) {
    if to >= from {
        return;
    }
    for i in 1..rows {
        let src = i * from;
        if src + to <= out.len() {
            out.copy_within(src..src + to, i * to);
        }
    }
}

/// Builds one radius-neighbour table (facts §1.6): for every stacked query of `queries`, the
/// stacked supports of the same cloud within `radius`, nearest first, at most `limit`, as
/// indices of type `I` (u16 or u32; more supports than `I` holds, the padding value included,
/// is [`Error::CapacityExceeded`]).
///
/// `out` needs `queries.points.len() · limit` entries; the returned table uses the front of it
/// (`rows · width`, width = `min(max count, limit)`, facts §8 item 15). `scratch` needs, per
/// cloud, one support entry and point per support, one query entry per query, and `2·limit`
/// candidates; a shorter buffer is [`Error::CapacityExceeded`]. `limit = 0` or a radius that
/// is not positive is [`Error::InvalidConfig`]. A level's `n_ref` above its point count is read
/// as "all reference".
pub fn radius_table<'o, I: TableIndex>(
    queries: Level<'_>,
    supports: Level<'_>,
    radius: f32,
    limit: usize,
    out: &'o mut [I],
    scratch: &mut RadiusScratch<'_>,
) -> Result<Table<'o>> {
    if limit == 0 {
        return Err(Error::InvalidConfig {
            field: "backbone.neighbor_limits",
        });
    }
    if radius.is_nan() || radius <= 0.0 {
        return Err(Error::InvalidConfig {
            field: "backbone.init_radius",
        });
    }
    let rows = queries.points.len();
    let m = supports.points.len();
    let pad = u32::try_from(m)
        .ok()
        .filter(|&p| p <= I::MAX)
        .ok_or(Error::CapacityExceeded {
            what: Resource::InputPoints,
            needed: m as u64,
            capacity: I::MAX as u64,
        })?;
    let bytes = |n: usize| (n as u64).saturating_mul(core::mem::size_of::<I>() as u64);
    let needed = rows.saturating_mul(limit);
    if out.len() < needed {
        return Err(Error::CapacityExceeded {
            what: Resource::Bytes,
            needed: bytes(needed),
            capacity: bytes(out.len()),
        });
    }
    let want = limit.saturating_mul(2);
    if scratch.candidates.len() < want {
        return Err(Error::CapacityExceeded {
            what: Resource::Bytes,
            needed: (want as u64).saturating_mul(8),
            capacity: (scratch.candidates.len() as u64).saturating_mul(8),
        });
    }
    let (q_ref, q_src) = split(queries);
    let (s_ref, s_src) = split(supports);
    let clouds = [
        Cloud {
            queries: q_ref,
            query_offset: 0,
            supports: s_ref,
            support_offset: 0,
        },
        Cloud {
            queries: q_src,
            query_offset: q_ref.len(),
            supports: s_src,
            support_offset: s_ref.len() as u32,
        },
    ];
    let mut max_count = 0;
    for cloud in clouds {
        max_count = max_count.max(search_cloud(cloud, radius, limit, pad, out, scratch)?);
    }
    let width = max_count.min(limit);
    compact(out, rows, limit, width);
    let out: &'o [I] = out;
    Ok(Table {
        indices: I::indices(out.get(..rows * width).unwrap_or(&[])),
        width,
        pad,
    })
}

/// [`radius_table`] into the bytes of a table buffer, with u16 indices where the supports fit
/// ([`narrow`]) and u32 otherwise; [`Table::in_bytes`] reads it back. A buffer not aligned for
/// the index type is [`Error::MemoryMisaligned`].
pub fn radius_table_in<'o>(
    queries: Level<'_>,
    supports: Level<'_>,
    radius: f32,
    limit: usize,
    out: &'o mut [u8],
    scratch: &mut RadiusScratch<'_>,
) -> Result<Table<'o>> {
    fn cast<I: TableIndex>(out: &mut [u8]) -> Result<&mut [I]> {
        let whole = out.len() / core::mem::size_of::<I>() * core::mem::size_of::<I>();
        crate::arena::typed(&mut out[..whole])
    }
    if narrow(supports.points.len()) {
        radius_table::<u16>(queries, supports, radius, limit, cast(out)?, scratch)
    } else {
        radius_table::<u32>(queries, supports, radius, limit, cast(out)?, scratch)
    }
}

/// The reference and source points of a level.
fn split<'p>(level: Level<'p>) -> (&'p [Point], &'p [Point]) {
    level
        .points
        .split_at_checked(level.n_ref)
        .unwrap_or((level.points, &[]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(q: &Point, sup: &[Point], r: f32) -> usize {
        let r2 = r * r;
        sup.iter()
            .filter(|p| {
                let dx = q[0] - p[0];
                let dy = q[1] - p[1];
                let dz = q[2] - p[2];
                dx * dx + dy * dy + dz * dz < r2
            })
            .count()
    }

    #[test]
    fn small_line_of_points() {
        // Ref: 0, 1, 2, 3 on x; src: 10, 10.5 on x. Radius 1.5 (strict).
        let pts = [
            [0.0f32, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [3.0, 0.0, 0.0],
            [10.0, 0.0, 0.0],
            [10.5, 0.0, 0.0],
        ];
        let level = Level {
            points: &pts,
            n_ref: 4,
        };
        let mut out = [0u32; 6 * 8];
        let (mut a, mut b, mut c, mut d) = ([0u64; 8], [[0.0f32; 3]; 8], [0u64; 8], [0u64; 16]);
        let mut scratch = RadiusScratch {
            supports: &mut a,
            points: &mut b,
            queries: &mut c,
            candidates: &mut d,
        };
        let t = radius_table(level, level, 1.5, 8, &mut out, &mut scratch).unwrap();
        assert_eq!(t.width, 3);
        assert_eq!(t.pad, 6);
        assert_eq!(t.rows(), 6);
        assert_eq!(t.row(0), [0, 1, 6]);
        // Ties at distance 1 are ordered by index.
        assert_eq!(t.row(1), [1, 0, 2]);
        assert_eq!(t.row(2), [2, 1, 3]);
        assert_eq!(t.row(3), [3, 2, 6]);
        assert_eq!(t.row(4), [4, 5, 6]);
        assert_eq!(t.row(5), [5, 4, 6]);
        for (i, q) in pts.iter().enumerate() {
            let sup = if i < 4 { &pts[..4] } else { &pts[4..] };
            let n = t.row(i).iter().filter(|&j| j != 6).count();
            assert_eq!(n, brute(q, sup, 1.5));
        }
    }

    #[test]
    fn truncation_keeps_the_nearest() {
        // 40 points on a line, limit 3: the candidate buffer (6) overflows many times.
        let mut pts = [[0.0f32; 3]; 40];
        for (i, p) in pts.iter_mut().enumerate() {
            p[0] = (i as f32) * 0.1;
        }
        let level = Level {
            points: &pts,
            n_ref: 40,
        };
        let mut out = [0u32; 40 * 3];
        let (mut a, mut b, mut c, mut d) = ([0u64; 40], [[0.0f32; 3]; 40], [0u64; 40], [0u64; 6]);
        let mut scratch = RadiusScratch {
            supports: &mut a,
            points: &mut b,
            queries: &mut c,
            candidates: &mut d,
        };
        let t = radius_table(level, level, 100.0, 3, &mut out, &mut scratch).unwrap();
        assert_eq!(t.width, 3);
        assert_eq!(t.row(0), [0, 1, 2]);
        assert_eq!(t.row(39), [39, 38, 37]);
        assert_eq!(t.row(20).first(), Some(20));
    }

    /// u16 and u32 storage hold the same table; [`radius_table_in`] picks u16 where the
    /// supports fit and [`Table::in_bytes`] reads it back.
    #[test]
    fn narrow_and_wide_tables_agree() {
        let mut pts = [[0.0f32; 3]; 30];
        for (i, p) in pts.iter_mut().enumerate() {
            *p = [
                (i % 5) as f32 * 0.7,
                (i / 5) as f32 * 0.45,
                (i % 3) as f32 * 0.2,
            ];
        }
        let level = Level {
            points: &pts,
            n_ref: 17,
        };
        let (mut a, mut b, mut c, mut d) = ([0u64; 30], [[0.0f32; 3]; 30], [0u64; 30], [0u64; 16]);
        let mut scratch = RadiusScratch {
            supports: &mut a,
            points: &mut b,
            queries: &mut c,
            candidates: &mut d,
        };
        let mut wide = [0u32; 30 * 8];
        let mut narrow16 = [0u16; 30 * 8];
        let w = radius_table(level, level, 1.0, 8, &mut wide, &mut scratch).unwrap();
        let n = radius_table(level, level, 1.0, 8, &mut narrow16, &mut scratch).unwrap();
        assert!(matches!(w.indices, crate::pyramid::Indices::U32(_)));
        assert!(matches!(n.indices, crate::pyramid::Indices::U16(_)));
        assert_eq!((w.width, w.pad, w.rows()), (n.width, n.pad, n.rows()));
        assert!(w.width > 1 && w.indices.iter().eq(n.indices.iter()));
        let (width, rows) = (w.width, w.rows());
        let mut bytes = [0u64; 30 * 8 * 4 / 8];
        let raw: &mut [u8] = bytemuck::cast_slice_mut(&mut bytes);
        let t = radius_table_in(level, level, 1.0, 8, raw, &mut scratch).unwrap();
        assert!(matches!(t.indices, crate::pyramid::Indices::U16(_)));
        let back = Table::in_bytes(raw, rows, width, 30).unwrap();
        assert!(back.indices.iter().eq(wide[..rows * width].iter().copied()));
    }

    /// More supports than u16 indices reach (the padding value included) is a typed error.
    #[test]
    fn too_many_supports_for_u16_is_refused() {
        extern crate std;
        let pts = std::vec![[0.0f32; 3]; 65_536];
        let level = Level {
            points: &pts,
            n_ref: 65_536,
        };
        let one = Level {
            points: &pts[..1],
            n_ref: 1,
        };
        let (mut a, mut b, mut c, mut d) = (
            std::vec![0u64; 65_536],
            std::vec![[0.0f32; 3]; 65_536],
            std::vec![0u64; 65_536],
            [0u64; 4],
        );
        let mut scratch = RadiusScratch {
            supports: &mut a,
            points: &mut b,
            queries: &mut c,
            candidates: &mut d,
        };
        let mut out = [0u16; 2];
        assert_eq!(
            radius_table(one, level, 1.0, 2, &mut out, &mut scratch).err(),
            Some(Error::CapacityExceeded {
                what: Resource::InputPoints,
                needed: 65_536,
                capacity: 65_535,
            })
        );
        let mut wide = [0u32; 2];
        let t = radius_table(one, level, 1.0, 2, &mut wide, &mut scratch).unwrap();
        assert_eq!(t.pad, 65_536);
        // A buffer of bytes gets u32 indices there.
        let mut bytes = [0u32; 2];
        let raw: &mut [u8] = bytemuck::cast_slice_mut(&mut bytes);
        let t = radius_table_in(one, level, 1.0, 2, raw, &mut scratch).unwrap();
        assert!(matches!(t.indices, crate::pyramid::Indices::U32(_)));
        assert_eq!(t.row(0), [0, 1]);
    }

    #[test]
    fn undersized_buffers_are_typed_errors() {
        let pts = [[0.0f32; 3]; 4];
        let level = Level {
            points: &pts,
            n_ref: 2,
        };
        let mut out = [0u32; 7];
        let (mut a, mut b, mut c, mut d) = ([0u64; 4], [[0.0f32; 3]; 4], [0u64; 4], [0u64; 4]);
        let mut scratch = RadiusScratch {
            supports: &mut a,
            points: &mut b,
            queries: &mut c,
            candidates: &mut d,
        };
        assert!(matches!(
            radius_table(level, level, 1.0, 2, &mut out, &mut scratch),
            Err(Error::CapacityExceeded {
                what: Resource::Bytes,
                ..
            })
        ));
        assert!(matches!(
            radius_table(level, level, 1.0, 0, &mut out, &mut scratch),
            Err(Error::InvalidConfig { .. })
        ));
    }
}
