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

/// A neighbour table: `rows × width` stacked support indices, nearest first, padded with
/// `pad` (= the number of stacked support points).
#[derive(Debug, Clone, Copy)]
pub struct Table<'p> {
    /// Row-major indices.
    pub indices: &'p [u32],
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

    /// Row `i`.
    pub fn row(&self, i: usize) -> &'p [u32] {
        &self.indices[i * self.width..(i + 1) * self.width]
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
