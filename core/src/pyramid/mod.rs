//! Multi-scale pyramid: cascaded grid subsampling and radius-neighbour tables (facts §1.4–1.6).
//!
//! Both clouds are stacked, ref first: at every level rows `0..n_ref` are the reference cloud
//! and `n_ref..` the source. Tables index the *stacked* support points of their level and pad
//! with the stacked support count (facts §8 item 14).

use heapless::Vec;

use crate::config::MAX_STAGES;
use crate::input::Point;

pub mod build;
pub mod grid;
pub mod plan;
pub mod radius;

pub use build::build;

/// Whether a table over `supports` stacked support points stores u16 indices: when every
/// index and the padding value (`supports` itself) fit, i.e. `supports ≤ 65 535`; u32 above.
pub const fn narrow(supports: usize) -> bool {
    supports <= u16::MAX as usize
}

/// Bytes of one index of a table whose supports number at most `supports` ([`narrow`]): what
/// the memory plans size the tables by.
pub const fn index_bytes(supports: usize) -> usize {
    if narrow(supports) { 2 } else { 4 }
}

/// An index type a table stores: u16 ([`narrow`] tables) or u32.
pub trait TableIndex: bytemuck::Pod + Eq + core::fmt::Debug {
    /// The largest value the type holds.
    const MAX: u32;
    /// `i` as this type; `i ≤ MAX` (checked by the writer, [`radius::radius_table`]).
    fn of(i: u32) -> Self;
    /// The borrowed table storage of this type.
    fn indices(s: &[Self]) -> Indices<'_>;
}

impl TableIndex for u16 {
    const MAX: u32 = u16::MAX as u32;
    #[inline(always)]
    fn of(i: u32) -> Self {
        i as u16
    }
    fn indices(s: &[Self]) -> Indices<'_> {
        Indices::U16(s)
    }
}

impl TableIndex for u32 {
    const MAX: u32 = u32::MAX;
    #[inline(always)]
    fn of(i: u32) -> Self {
        i
    }
    fn indices(s: &[Self]) -> Indices<'_> {
        Indices::U32(s)
    }
}

/// Stored indices of a table, or of one of its rows: u16 or u32 ([`narrow`]), read as u32.
#[derive(Debug, Clone, Copy)]
pub enum Indices<'p> {
    /// Narrow storage.
    U16(&'p [u16]),
    /// Wide storage.
    U32(&'p [u32]),
}

impl<'p> Indices<'p> {
    /// Number of entries.
    pub fn len(&self) -> usize {
        match self {
            Indices::U16(s) => s.len(),
            Indices::U32(s) => s.len(),
        }
    }

    /// Whether there are no entries.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Entry `k`.
    pub fn get(&self, k: usize) -> Option<u32> {
        match self {
            Indices::U16(s) => s.get(k).map(|&i| u32::from(i)),
            Indices::U32(s) => s.get(k).copied(),
        }
    }

    /// The first entry.
    pub fn first(&self) -> Option<u32> {
        self.get(0)
    }

    /// Entries `a..b`, or `None` past the end.
    pub fn slice(&self, a: usize, b: usize) -> Option<Indices<'p>> {
        match *self {
            Indices::U16(s) => s.get(a..b).map(Indices::U16),
            Indices::U32(s) => s.get(a..b).map(Indices::U32),
        }
    }

    /// The entries, as u32.
    pub fn iter(&self) -> IndexIter<'p> {
        match *self {
            Indices::U16(s) => IndexIter::U16(s.iter()),
            Indices::U32(s) => IndexIter::U32(s.iter()),
        }
    }
}

impl<'p> IntoIterator for Indices<'p> {
    type Item = u32;
    type IntoIter = IndexIter<'p>;
    fn into_iter(self) -> IndexIter<'p> {
        self.iter()
    }
}

impl<const N: usize> PartialEq<[u32; N]> for Indices<'_> {
    fn eq(&self, other: &[u32; N]) -> bool {
        self.len() == N && self.iter().zip(other).all(|(a, &b)| a == b)
    }
}

/// Iterator over [`Indices`], as u32.
#[derive(Debug, Clone)]
pub enum IndexIter<'p> {
    /// Over narrow storage.
    U16(core::slice::Iter<'p, u16>),
    /// Over wide storage.
    U32(core::slice::Iter<'p, u32>),
}

impl Iterator for IndexIter<'_> {
    type Item = u32;
    #[inline]
    fn next(&mut self) -> Option<u32> {
        match self {
            IndexIter::U16(it) => it.next().map(|&i| u32::from(i)),
            IndexIter::U32(it) => it.next().copied(),
        }
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        match self {
            IndexIter::U16(it) => it.size_hint(),
            IndexIter::U32(it) => it.size_hint(),
        }
    }
}

impl ExactSizeIterator for IndexIter<'_> {}

/// A neighbour table: `rows × width` stacked support indices, nearest first, padded with
/// `pad` (= the number of stacked support points); stored as u16 where they fit ([`narrow`]).
#[derive(Debug, Clone, Copy)]
pub struct Table<'p> {
    /// Row-major indices.
    pub indices: Indices<'p>,
    /// Entries per row (≤ the level's neighbour limit; facts §8 item 15).
    pub width: usize,
    /// Padding value: the stacked support count.
    pub pad: u32,
}

impl<'p> Table<'p> {
    /// Number of rows (query points).
    pub fn rows(&self) -> usize {
        self.indices.len().checked_div(self.width).unwrap_or(0)
    }

    /// Row `i` (empty past the last row).
    pub fn row(&self, i: usize) -> Indices<'p> {
        let w = self.width;
        self.indices
            .slice(i * w, (i + 1) * w)
            .unwrap_or(Indices::U32(&[]))
    }

    /// The first `rows × width` indices of a table built into `bytes` over `pad` stacked
    /// supports: u16 or u32 by [`narrow`]`(pad)`, as [`radius::radius_table_in`] wrote them.
    pub fn in_bytes(bytes: &'p [u8], rows: usize, width: usize, pad: usize) -> Option<Self> {
        let n = rows.checked_mul(width)?;
        let indices = if narrow(pad) {
            Indices::U16(bytemuck::try_cast_slice(bytes).ok()?.get(..n)?)
        } else {
            Indices::U32(bytemuck::try_cast_slice(bytes).ok()?.get(..n)?)
        };
        Some(Table {
            indices,
            width,
            pad: u32::try_from(pad).ok()?,
        })
    }
}

/// One pyramid level: stacked points and the reference count.
#[derive(Debug, Clone, Copy)]
pub struct Level<'p> {
    /// Stacked points, ref then src.
    pub points: &'p [Point],
    /// Number of reference points (the first rows).
    pub n_ref: usize,
}

impl<'p> Level<'p> {
    /// Number of source points.
    pub fn n_src(&self) -> usize {
        self.points.len() - self.n_ref
    }
}

/// A complete pyramid, borrowed (from the workspace, or from a golden file in tests).
#[derive(Debug, Clone, Default)]
pub struct PyramidView<'p> {
    /// Levels 0..L.
    pub levels: Vec<Level<'p>, MAX_STAGES>,
    /// `neighbors[s]`: queries level s, supports level s, radius r_s, limit L_s.
    pub neighbors: Vec<Table<'p>, MAX_STAGES>,
    /// `subsampling[s]` (s < L−1): queries level s+1, supports level s, radius r_s, limit L_s.
    pub subsampling: Vec<Table<'p>, MAX_STAGES>,
    /// `upsampling[s]` (s < L−1): queries level s, supports level s+1, radius r_{s+1},
    /// limit L_{s+1}. Entry 0 is never used by the backbone and may be empty.
    pub upsampling: Vec<Table<'p>, MAX_STAGES>,
}
