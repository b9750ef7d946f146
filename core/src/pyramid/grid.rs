//! Grid subsampling of one cloud (facts §1.5), in caller memory, without allocation.
//!
//! Semantics, as the official C++ extension computes them (facts §1.5 steps 1–5, §8 item 18):
//!
//! 1. `mn`, `mx`: per-axis minimum and maximum of the cloud;
//! 2. `inv = f32(1 / f64(v))`, `origin = floor(mn · inv) · v`, all in f32;
//! 3. the voxel index of a point is `i_a = floor((p_a − origin_a) / v)` (f32 subtraction and
//!    division, then floor); `origin` can round above `mn`, so an index can be −1;
//! 4. every voxel outputs the f32 sum of its points, taken in input order, times
//!    `f32(1 / f64(count))` (a multiplication by the rounded reciprocal, not a division).
//!
//! Two deliberate differences from the C++ extension:
//!
//! * **Exact membership.** Points are grouped by their index *triple*. The C++ code folds the
//!   triple into `iX + NX·iY + NX·NY·iZ` in wrapping u64 arithmetic, so an index of −1 on x
//!   aliases voxel `(NX−1, iY−1, iZ)` and −1 on y aliases `(iX, NY−1, iZ−1)`, and such voxels
//!   are averaged together (facts §1.5 step 4). Here a −1 index is a voxel of its own.
//! * **Deterministic order.** Voxels are emitted in ascending lexicographic `(iz, iy, ix)`
//!   order instead of the iteration order of a libstdc++ `unordered_map` (facts §1.5 step 6).
//!   The network is invariant to point order up to tie-breaking and summation order.
//!
//! Memory: one `u64` per point. Normally each entry packs a dense voxel key (high 32 bits) and
//! the point index (low 32 bits), sorted with `sort_unstable` (O(N log N)); when the index
//! ranges are too wide for a 32-bit key (absurd extents) the entries hold the point indices
//! alone, sorted by comparing the index triples directly. Both paths give the same grouping and
//! the same order.

use core::cmp::Ordering;

use crate::error::{Error, Resource, Result};
use crate::input::Point;

/// Low half of a packed entry: the point index.
pub(crate) const LOW: u64 = 0xFFFF_FFFF;

/// `floor(x)` in f32, exactly as C's `floorf` (NaN and infinities pass through).
pub(crate) fn floor_f32(x: f32) -> f32 {
    // Every f32 of magnitude at least 2^23 is an integer.
    const INTEGRAL: f32 = 8_388_608.0;
    if x.is_nan() || x.abs() >= INTEGRAL {
        return x;
    }
    // |x| < 2^23: the conversions are exact.
    let t = x as i32 as f32;
    if t > x { t - 1.0 } else { t }
}

/// `floor(x)` as an integer, saturating at the `i64` range (NaN gives 0).
pub(crate) fn floor_i64(x: f32) -> i64 {
    floor_f32(x) as i64
}

/// Per-axis minimum and maximum of a cloud (`+∞`/`−∞` for an empty cloud).
pub(crate) fn bounds(points: &[Point]) -> (Point, Point) {
    let mut mn = [f32::INFINITY; 3];
    let mut mx = [f32::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            mn[a] = mn[a].min(p[a]);
            mx[a] = mx[a].max(p[a]);
        }
    }
    (mn, mx)
}

/// The voxel grid of one cloud: origin and voxel size (facts §1.5 steps 1–2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelFrame {
    /// `floor(mn · f32(1/v)) · v` per axis.
    pub origin: Point,
    /// Voxel size v.
    pub voxel: f32,
}

impl VoxelFrame {
    /// The frame of a cloud whose per-axis minimum is `mn`.
    pub fn new(mn: Point, voxel: f32) -> VoxelFrame {
        let inv = (1.0f64 / voxel as f64) as f32;
        VoxelFrame {
            origin: mn.map(|m| floor_f32(m * inv) * voxel),
            voxel,
        }
    }

    /// The voxel index triple of `p` (integer-valued f32, facts §1.5 step 4).
    pub fn index(&self, p: &Point) -> [f32; 3] {
        [0, 1, 2].map(|a| floor_f32((p[a] - self.origin[a]) / self.voxel))
    }

    /// Lexicographic `(iz, iy, ix)` order of two index triples.
    fn cmp_index(a: &[f32; 3], b: &[f32; 3]) -> Ordering {
        a[2].total_cmp(&b[2])
            .then(a[1].total_cmp(&b[1]))
            .then(a[0].total_cmp(&b[0]))
    }
}

/// A dense 32-bit key over the index box `lo..=hi` (lexicographic in `(iz, iy, ix)`).
#[derive(Debug, Clone, Copy)]
struct Packing {
    lo: [i64; 3],
    n: [u64; 3],
}

impl Packing {
    /// The packing of the index box `lo..=hi`, if its cell count fits in 32 bits.
    fn new(lo: [f32; 3], hi: [f32; 3]) -> Option<Packing> {
        // Integer-valued f32 below 2^62 in magnitude convert to i64 exactly.
        const SAFE: f32 = 4.611_686e18;
        let mut lo_i = [0i64; 3];
        let mut n = [0u64; 3];
        for a in 0..3 {
            if !(lo[a].abs() < SAFE && hi[a].abs() < SAFE) {
                return None;
            }
            lo_i[a] = lo[a] as i64;
            let span = (hi[a] as i64).checked_sub(lo_i[a])?;
            n[a] = u64::try_from(span).ok()?.checked_add(1)?;
        }
        let cells = n[0].checked_mul(n[1])?.checked_mul(n[2])?;
        (cells <= LOW).then_some(Packing { lo: lo_i, n })
    }

    /// The key of an index triple inside the box.
    fn key(&self, i: [f32; 3]) -> u64 {
        let c = [0, 1, 2].map(|a| (i[a] as i64).wrapping_sub(self.lo[a]) as u64);
        // c < n on every axis and n0·n1·n2 ≤ 2^32 − 1: no wrap-around happens.
        c[2].wrapping_mul(self.n[1])
            .wrapping_add(c[1])
            .wrapping_mul(self.n[0])
            .wrapping_add(c[0])
    }
}

/// The voxels of one cloud: its points grouped by voxel, in output order. Made by
/// [`voxelize`]; [`Voxels::write_centroids`] emits one point per voxel.
#[derive(Debug)]
pub struct Voxels<'a> {
    points: &'a [Point],
    /// Sorted entries; the low 32 bits of each are a point index.
    entries: &'a [u64],
    frame: VoxelFrame,
    /// Whether the high 32 bits hold a voxel key (else voxels are compared by index triple).
    packed: bool,
    count: usize,
}

/// Groups `points` by voxel of size `voxel` (facts §1.5), using `scratch` (one `u64` per
/// point). Fails with [`Error::CapacityExceeded`] (resource [`Resource::InputPoints`]) when
/// `scratch` is shorter than the cloud, and with [`Error::InvalidConfig`] when `voxel` is not
/// a positive finite size.
pub fn voxelize<'a>(points: &'a [Point], voxel: f32, scratch: &'a mut [u64]) -> Result<Voxels<'a>> {
    if !(voxel > 0.0 && voxel.is_finite()) {
        return Err(Error::InvalidConfig {
            field: "backbone.init_voxel_size",
        });
    }
    let n = points.len();
    let too_many = Error::CapacityExceeded {
        what: Resource::InputPoints,
        needed: n as u64,
        capacity: (scratch.len() as u64).min(LOW + 1),
    };
    if n as u64 > LOW + 1 {
        return Err(too_many);
    }
    let entries = scratch.get_mut(..n).ok_or(too_many)?;
    let (mn, mx) = bounds(points);
    let frame = VoxelFrame::new(mn, voxel);
    // Indices are monotone in the coordinates, so every point's index lies in this box.
    let packing = Packing::new(frame.index(&mn), frame.index(&mx));
    match packing {
        Some(pack) => {
            for (i, (e, p)) in entries.iter_mut().zip(points).enumerate() {
                *e = (pack.key(frame.index(p)) << 32) | i as u64;
            }
            entries.sort_unstable();
        }
        None => {
            for (i, e) in entries.iter_mut().enumerate() {
                *e = i as u64;
            }
            entries.sort_unstable_by(|&a, &b| {
                let ia = frame.index(&points[a as usize]);
                let ib = frame.index(&points[b as usize]);
                VoxelFrame::cmp_index(&ia, &ib).then(a.cmp(&b))
            });
        }
    }
    let mut v = Voxels {
        points,
        entries,
        frame,
        packed: packing.is_some(),
        count: 0,
    };
    v.count = v.groups().count();
    Ok(v)
}

impl<'a> Voxels<'a> {
    /// Number of non-empty voxels (output points).
    pub fn len(&self) -> usize {
        self.count
    }

    /// Whether the cloud was empty.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// The frame (origin and voxel size) the grouping used.
    pub fn frame(&self) -> VoxelFrame {
        self.frame
    }

    /// Point `e` of an entry (entries only hold indices of `points`).
    fn point(&self, e: u64) -> Point {
        self.points
            .get((e & LOW) as usize)
            .copied()
            .unwrap_or([0.0; 3])
    }

    /// Whether two entries lie in the same voxel.
    fn same_voxel(&self, a: u64, b: u64) -> bool {
        if self.packed {
            a >> 32 == b >> 32
        } else {
            self.frame.index(&self.point(a)) == self.frame.index(&self.point(b))
        }
    }

    /// The entries of each voxel, in output order; within a voxel in input order.
    pub fn groups(&self) -> impl Iterator<Item = &'a [u64]> + '_ {
        let mut rest: &'a [u64] = self.entries;
        core::iter::from_fn(move || {
            let first = *rest.first()?;
            let len = rest
                .iter()
                .position(|&e| !self.same_voxel(first, e))
                .unwrap_or(rest.len());
            let (group, tail) = rest.split_at(len);
            rest = tail;
            Some(group)
        })
    }

    /// The centroid of one voxel: f32 sum in input order times `f32(1/count)` (facts §1.5
    /// step 5).
    fn centroid(&self, group: &[u64]) -> Point {
        let mut sum = [0.0f32; 3];
        for &e in group {
            let p = self.point(e);
            for a in 0..3 {
                sum[a] += p[a];
            }
        }
        let scale = (1.0f64 / group.len() as f64) as f32;
        sum.map(|s| s * scale)
    }

    /// Writes the voxel centroids, in output order, to the front of `out`; returns how many
    /// were written (`min(len, out.len())`).
    pub fn write_centroids(&self, out: &mut [Point]) -> usize {
        let mut written = 0;
        for (slot, group) in out.iter_mut().zip(self.groups()) {
            *slot = self.centroid(group);
            written += 1;
        }
        written
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_matches_the_definition() {
        for &(x, f) in &[
            (0.0f32, 0.0f32),
            (-0.0, 0.0),
            (0.5, 0.0),
            (-0.5, -1.0),
            (-1.0, -1.0),
            (1.0, 1.0),
            (2.999_999_8, 2.0),
            (-2.999_999_8, -3.0),
            (8_388_607.5, 8_388_607.0),
            (-8_388_607.5, -8_388_608.0),
            (1e20, 1e20),
            (-1e20, -1e20),
        ] {
            assert_eq!(floor_f32(x), f, "{x}");
        }
        assert!(floor_f32(f32::NAN).is_nan());
        assert_eq!(floor_f32(f32::INFINITY), f32::INFINITY);
        assert_eq!(floor_i64(-0.25), -1);
        assert_eq!(floor_i64(f32::NAN), 0);
        assert_eq!(floor_i64(-1e30), i64::MIN);
    }

    #[test]
    fn origin_can_round_above_the_minimum() {
        // facts §1.5 step 2: mn_z = 0.65, v = 0.05 gives an origin of 0.65000004.
        let f = VoxelFrame::new([0.0, 0.0, 0.65], 0.05);
        assert!(f.origin[2] > 0.65);
        assert_eq!(f.index(&[0.0, 0.0, 0.65])[2], -1.0);
    }

    #[test]
    fn two_voxels_in_lexicographic_order() {
        let pts = [
            [1.1f32, 0.1, 0.1],
            [0.1, 0.1, 0.1],
            [1.3, 0.3, 0.3],
            [0.3, 0.2, 0.1],
        ];
        let mut scratch = [0u64; 4];
        let v = voxelize(&pts, 1.0, &mut scratch).unwrap();
        assert_eq!(v.len(), 2);
        let mut out = [[0.0f32; 3]; 2];
        assert_eq!(v.write_centroids(&mut out), 2);
        let half = (1.0f64 / 2.0) as f32;
        assert_eq!(
            out[0],
            [
                (0.1f32 + 0.3) * half,
                (0.1f32 + 0.2) * half,
                (0.1f32 + 0.1) * half
            ]
        );
        assert_eq!(
            out[1],
            [
                (1.1f32 + 1.3) * half,
                (0.1f32 + 0.3) * half,
                (0.1f32 + 0.3) * half
            ]
        );
    }

    #[test]
    fn huge_extents_use_the_comparison_path_with_the_same_result() {
        // Index ranges far beyond 32 bits: the comparison path must still group exactly.
        let pts = [
            [-1e15f32, 0.0, 0.0],
            [1e15, 5.0, 0.0],
            [-1e15, 0.2, 0.1],
            [1e15, 5.1, 0.3],
        ];
        let mut scratch = [0u64; 4];
        let v = voxelize(&pts, 1.0, &mut scratch).unwrap();
        assert!(!v.packed);
        assert_eq!(v.len(), 2);
        let mut out = [[0.0f32; 3]; 2];
        v.write_centroids(&mut out);
        assert_eq!(out[0][0], -1e15);
        assert_eq!(out[1][0], 1e15);
    }

    #[test]
    fn short_scratch_is_a_typed_error() {
        let pts = [[0.0f32; 3]; 3];
        let mut scratch = [0u64; 2];
        assert_eq!(
            voxelize(&pts, 1.0, &mut scratch).err(),
            Some(Error::CapacityExceeded {
                what: Resource::InputPoints,
                needed: 3,
                capacity: 2
            })
        );
    }
}
