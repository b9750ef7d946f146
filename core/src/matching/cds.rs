//! The Correspondence Dual-Sampler (spec §4): spectral denoising of the skeletal
//! correspondences, the hybrid coarse set and its patches.
//!
//! Decisions where spec §4 leaves room (the engine and any port must agree on them):
//!
//! * **Skeletal set.** [`superpoint_matching`](crate::matching::superpoint::superpoint_matching)
//!   on `H_s^ref × H_s^src`, every skeleton point valid, with the model's dual-normalisation
//!   switch; top `min(N_cs, N_s²)`, ordered and tie-broken as superpoint matching (descending
//!   score, then ascending flat index).
//! * **Compatibility.** Distances between skeleton points are direct-difference Euclidean ones;
//!   `M_ab = max(0, 1 − ((d^ref_ab − d^src_ab) / τ)²)` (the spec's form with the division taken
//!   first, which cannot overflow or produce 0/0), `M_aa = 0`, indices being positions in the
//!   skeletal set. `M` is never stored: each product `M·x` recomputes it.
//! * **Power iteration.** `x⁰ = (1, …, 1)/√n`; each step `y = M x`, `x ← y/‖y‖₂`; stop after the
//!   step whose `‖Δx‖∞ < 1e-6`, or after 100 steps. If `M x = 0` (no pair is compatible with
//!   any other) the result is `x = 0`, so nothing is accepted.
//! * **Greedy acceptance.** Largest `x_a` among the remaining, ties to the smallest position
//!   (the better skeletal score); stop when `x_a ≤ 0`, nothing remains or `N_k` are accepted.
//!   Accepted pairs are therefore pairwise compatible (`M > 0`) and share no skeleton index.
//! * **Hybrid set.** `m = min(N_k, |C′_s|, |C|)` (the hybrid set is never larger than `C`). `C`
//!   is sorted best first with ties by flat index, so its `m` lowest-scoring entries are its
//!   last `m` — the tie rule decides which of equal scores go. The first `m` accepted skeleton
//!   pairs take those positions in acceptance order: superpoint entries first (best first),
//!   then skeleton entries. A skeleton entry's score is its skeletal `S̃`, which is not
//!   comparable with superpoint scores (GeoTransformer does not use the scores downstream).
//! * **Skeleton patches.** The `K` fine points of the cloud nearest to the skeleton point by
//!   the same expanded distance as the node patches (facts §5.2, the skeleton point in the
//!   node's place), ascending, exact ties by point index; padded with `N_f` only when the cloud
//!   has fewer than `K` fine points. Unlike a node patch, a skeleton patch may hold points of
//!   any node.

use crate::error::{Error, Result};
use crate::input::Point;
use crate::transformer::geometry::{distance, expanded_sq_distance, select_smallest, sq_norms};

/// Spectral-denoising tolerance on `‖Δx‖∞` (spec §4).
pub const POWER_TOLERANCE: f32 = 1e-6;
/// Most power-iteration steps (spec §4).
pub const POWER_ITERATIONS: usize = 100;

/// Kind of a hybrid coarse correspondence (spec §4, §1 item 8).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum CorrKind {
    /// A superpoint pair: the indices are node indices, the patches the nodes' own points.
    Superpoint = 0,
    /// A skeletal pair: the indices are skeleton indices, the patches the fine points nearest
    /// to the skeleton points.
    Skeleton = 1,
}

/// One entry of the hybrid coarse set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoarseCorrespondence {
    /// Ref node (or skeleton) index.
    pub ref_index: u32,
    /// Src node (or skeleton) index.
    pub src_index: u32,
    /// Dual-normalised score of its own matching problem.
    pub score: f32,
    /// Which problem it comes from.
    pub kind: CorrKind,
}

/// The hybrid coarse correspondences `C′` and their patches, borrowed from the workspace.
///
/// Entries `0..num_superpoint` are superpoint pairs, the rest skeleton pairs. Patches are
/// `P × K`, indices into that cloud's fine points; the cloud's fine point count (`pad`) marks
/// a padding slot.
#[derive(Debug, Clone, Copy)]
pub struct HybridSet<'w> {
    /// Ref index of each entry.
    pub ref_index: &'w [u32],
    /// Src index of each entry.
    pub src_index: &'w [u32],
    /// Score of each entry.
    pub score: &'w [f32],
    /// Leading entries of kind [`CorrKind::Superpoint`].
    pub num_superpoint: usize,
    /// Ref patches (`P × K`).
    pub ref_patches: &'w [u32],
    /// Src patches (`P × K`).
    pub src_patches: &'w [u32],
    /// Patch size `K`.
    pub k: usize,
    /// Padding index of each cloud's patches (its fine point count), `[ref, src]`.
    pub pad: [u32; 2],
}

impl HybridSet<'_> {
    /// Entry count `P`.
    pub fn len(&self) -> usize {
        self.ref_index.len()
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.ref_index.is_empty()
    }

    /// Kind of entry `p`.
    pub fn kind(&self, p: usize) -> CorrKind {
        if p < self.num_superpoint {
            CorrKind::Superpoint
        } else {
            CorrKind::Skeleton
        }
    }

    /// Entry `p`, or `None` past the last.
    pub fn get(&self, p: usize) -> Option<CoarseCorrespondence> {
        Some(CoarseCorrespondence {
            ref_index: *self.ref_index.get(p)?,
            src_index: *self.src_index.get(p)?,
            score: *self.score.get(p)?,
            kind: self.kind(p),
        })
    }

    /// Every entry in order.
    pub fn iter(&self) -> impl Iterator<Item = CoarseCorrespondence> + '_ {
        (0..self.len()).filter_map(|p| self.get(p))
    }

    /// Ref patch of entry `p` (`K` indices; empty past the last entry).
    pub fn ref_patch(&self, p: usize) -> &[u32] {
        self.ref_patches
            .get(p * self.k..(p + 1) * self.k)
            .unwrap_or(&[])
    }

    /// Src patch of entry `p`.
    pub fn src_patch(&self, p: usize) -> &[u32] {
        self.src_patches
            .get(p * self.k..(p + 1) * self.k)
            .unwrap_or(&[])
    }

    /// Whether slot `t` of entry `p`'s ref patch holds a point.
    pub fn ref_mask(&self, p: usize, t: usize) -> bool {
        self.ref_patch(p).get(t).is_some_and(|&j| j != self.pad[0])
    }

    /// Whether slot `t` of entry `p`'s src patch holds a point.
    pub fn src_mask(&self, p: usize, t: usize) -> bool {
        self.src_patch(p).get(t).is_some_and(|&j| j != self.pad[1])
    }
}

/// The skeletal correspondences `C_s` and the spectrally accepted ones `C′_s`, borrowed from
/// the workspace.
#[derive(Debug, Clone, Copy)]
pub struct SkeletalSet<'w> {
    /// Ref skeleton index of each pair of `C_s`, best first.
    pub ref_index: &'w [u32],
    /// Src skeleton index of each pair of `C_s`.
    pub src_index: &'w [u32],
    /// Skeletal `S̃` of each pair of `C_s`.
    pub score: &'w [f32],
    /// `C′_s`: positions in `C_s`, in acceptance order.
    pub accepted: &'w [u32],
}

/// Compatibility `M_ab` of skeletal pairs `a = (ref, src)` and `b` (spec §4, for `a ≠ b`).
#[inline]
pub fn compatibility(
    ref_skeleton: &[Point],
    src_skeleton: &[Point],
    a: (u32, u32),
    b: (u32, u32),
    tau: f32,
) -> f32 {
    let (Some(ra), Some(rb), Some(sa), Some(sb)) = (
        ref_skeleton.get(a.0 as usize),
        ref_skeleton.get(b.0 as usize),
        src_skeleton.get(a.1 as usize),
        src_skeleton.get(b.1 as usize),
    ) else {
        return 0.0;
    };
    let e = (distance(ra, rb) - distance(sa, sb)) / tau;
    let v = 1.0 - e * e;
    if v > 0.0 { v } else { 0.0 }
}

/// Scratch of [`spectral_denoising`] (at least `n`, `n` and `n` elements for `n` pairs).
#[derive(Debug)]
pub struct SpectralScratch<'s> {
    /// The eigenvector estimate `x`.
    pub x: &'s mut [f32],
    /// `M x`.
    pub y: &'s mut [f32],
    /// Whether a pair is still a candidate.
    pub alive: &'s mut [u8],
}

/// Spectral denoising of the skeletal pairs `(ref_index[a], src_index[a])` (spec §4, decisions
/// in the module documentation). Writes the accepted positions to `accepted` in acceptance
/// order — at most `accepted.len()` (`N_k`) — and returns their count. Short scratch, or index
/// slices of different lengths, → [`Error::Internal`].
pub fn spectral_denoising(
    ref_skeleton: &[Point],
    src_skeleton: &[Point],
    ref_index: &[u32],
    src_index: &[u32],
    tau: f32,
    scratch: SpectralScratch<'_>,
    accepted: &mut [u32],
) -> Result<usize> {
    let n = ref_index.len();
    if src_index.len() != n || u32::try_from(n).is_err() {
        return Err(Error::Internal);
    }
    let (Some(x), Some(y), Some(alive)) = (
        scratch.x.get_mut(..n),
        scratch.y.get_mut(..n),
        scratch.alive.get_mut(..n),
    ) else {
        return Err(Error::Internal);
    };
    if n == 0 {
        return Ok(0);
    }
    let pair = |a: usize| (ref_index[a], src_index[a]);
    let m = |a: usize, b: usize| compatibility(ref_skeleton, src_skeleton, pair(a), pair(b), tau);

    x.fill(1.0 / libm::sqrtf(n as f32));
    for _ in 0..POWER_ITERATIONS {
        for (a, ya) in y.iter_mut().enumerate() {
            let mut acc = 0.0f32;
            for (b, &xb) in x.iter().enumerate() {
                if b != a {
                    acc += m(a, b) * xb;
                }
            }
            *ya = acc;
        }
        let norm = libm::sqrtf(y.iter().map(|v| v * v).sum::<f32>());
        if norm.is_nan() || norm <= 0.0 {
            x.fill(0.0);
            break;
        }
        let mut delta = 0.0f32;
        for (xa, &ya) in x.iter_mut().zip(y.iter()) {
            let v = ya / norm;
            delta = delta.max((v - *xa).abs());
            *xa = v;
        }
        if delta < POWER_TOLERANCE {
            break;
        }
    }

    alive.fill(1);
    let mut count = 0;
    while count < accepted.len() {
        let mut best: Option<usize> = None;
        for (a, &live) in alive.iter().enumerate() {
            if live != 0 && best.is_none_or(|b| x[a] > x[b]) {
                best = Some(a);
            }
        }
        let Some(a) = best else { break };
        if x[a].is_nan() || x[a] <= 0.0 {
            break;
        }
        accepted[count] = a as u32;
        count += 1;
        alive[a] = 0;
        let (ra, sa) = pair(a);
        for (b, live) in alive.iter_mut().enumerate() {
            if *live != 0 {
                let (rb, sb) = pair(b);
                if rb == ra || sb == sa || m(a, b) == 0.0 {
                    *live = 0;
                }
            }
        }
    }
    Ok(count)
}

/// Replaces the last `m = min(accepted.len(), len)` of the first `len` superpoint entries by
/// the accepted skeletal pairs, in acceptance order (spec §4, decisions in the module
/// documentation). Returns the number of superpoint entries left, `len − m`. An accepted
/// position outside the skeletal set, or short outputs, → [`Error::Internal`].
pub fn hybrid_set(
    out: &mut crate::matching::superpoint::Selection<'_>,
    len: usize,
    skeletal: &SkeletalSet<'_>,
) -> Result<usize> {
    let m = skeletal.accepted.len().min(len);
    let first = len - m;
    let (Some(ri), Some(si), Some(sc)) = (
        out.ref_index.get_mut(first..len),
        out.src_index.get_mut(first..len),
        out.score.get_mut(first..len),
    ) else {
        return Err(Error::Internal);
    };
    for (((&a, r), s), c) in skeletal.accepted.iter().zip(ri).zip(si).zip(sc) {
        let a = a as usize;
        let (Some(&rv), Some(&sv), Some(&cv)) = (
            skeletal.ref_index.get(a),
            skeletal.src_index.get(a),
            skeletal.score.get(a),
        ) else {
            return Err(Error::Internal);
        };
        (*r, *s, *c) = (rv, sv, cv);
    }
    Ok(first)
}

/// The `row.len()` (`K`) fine points nearest to `y` by the expanded distance (skeleton point
/// as the left operand), ascending, exact ties by index; slots past the cloud's point count
/// get the padding index `fine.len()`. `fine_sq` are the fine points' `‖p‖²`
/// ([`sq_norms`]), `keys` scratch of `K` elements.
/// Returns how many slots hold points.
pub fn nearest_fine_points(
    fine: &[Point],
    fine_sq: &[f32],
    y: &Point,
    row: &mut [u32],
    keys: &mut [f32],
) -> Result<usize> {
    let k = row.len();
    let (Some(keys), Some(fine_sq)) = (keys.get_mut(..k), fine_sq.get(..fine.len())) else {
        return Err(Error::Internal);
    };
    let mut yy = [0.0f32];
    sq_norms(core::slice::from_ref(y), &mut yy);
    let yy = yy[0];
    let found = select_smallest(
        fine.len(),
        None,
        |j| expanded_sq_distance(y, &fine[j], yy, fine_sq[j]),
        row,
        keys,
    );
    row[found..].fill(fine.len() as u32);
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::superpoint::Selection;

    /// Ref skeleton on a line; the src skeleton is the same, shifted.
    const REF: [Point; 5] = [
        [0.0, 0.0, 0.0],
        [3.0, 0.0, 0.0],
        [7.0, 0.0, 0.0],
        [12.0, 0.0, 0.0],
        [20.0, 0.0, 0.0],
    ];

    fn shifted() -> [Point; 5] {
        REF.map(|p| [p[0] + 1.0, p[1] - 2.0, p[2]])
    }

    fn denoise(ri: &[u32], si: &[u32], tau: f32, keep: usize) -> ([u32; 8], usize) {
        let (mut x, mut y, mut alive) = ([0f32; 8], [0f32; 8], [0u8; 8]);
        let mut acc = [u32::MAX; 8];
        let n = spectral_denoising(
            &REF,
            &shifted(),
            ri,
            si,
            tau,
            SpectralScratch {
                x: &mut x,
                y: &mut y,
                alive: &mut alive,
            },
            &mut acc[..keep],
        )
        .unwrap();
        (acc, n)
    }

    #[test]
    fn rigid_pairs_are_kept_and_conflicts_dropped() {
        // Positions 0, 2, 3 are true pairs; 1 is an outlier sharing ref point 0 with the
        // best pair; 4 is an outlier on unused points.
        let ri = [0, 0, 2, 3, 1];
        let si = [0, 4, 2, 3, 3];
        let (acc, n) = denoise(&ri, &si, 1.0, 8);
        assert_eq!(n, 3);
        let mut got = [acc[0], acc[1], acc[2]];
        got.sort_unstable();
        assert_eq!(got, [0, 2, 3]);
        // N_k caps the count.
        assert_eq!(denoise(&ri, &si, 1.0, 2).1, 2);
    }

    #[test]
    fn no_compatible_pair_accepts_nothing() {
        // Every pair distance differs by far more than τ.
        let (_, n) = denoise(&[0, 1, 4], &[4, 0, 2], 0.1, 8);
        assert_eq!(n, 0);
        assert_eq!(denoise(&[], &[], 1.0, 8).1, 0);
    }

    #[test]
    fn compatibility_is_one_for_rigid_pairs_and_zero_beyond_tau() {
        let s = shifted();
        let m = compatibility(&REF, &s, (0, 0), (3, 3), 0.5);
        assert!((m - 1.0).abs() < 1e-6);
        // Distance 12 on ref against 3 on src, far beyond τ = 2.
        assert_eq!(compatibility(&REF, &s, (0, 0), (3, 1), 2.0), 0.0);
        let half = compatibility(&REF, &s, (0, 0), (1, 2), 8.0);
        // d_ref = 3, d_src = 7: 1 − (4/8)².
        assert!((half - 0.75).abs() < 1e-6);
    }

    #[test]
    fn hybrid_replaces_the_last_entries_in_acceptance_order() {
        let mut r = [10, 11, 12, 13];
        let mut s = [20, 21, 22, 23];
        let mut c = [0.4, 0.3, 0.2, 0.1];
        let set = SkeletalSet {
            ref_index: &[5, 6, 7],
            src_index: &[8, 9, 1],
            score: &[0.9, 0.8, 0.7],
            accepted: &[2, 0],
        };
        let mut out = Selection {
            ref_index: &mut r,
            src_index: &mut s,
            score: &mut c,
        };
        assert_eq!(hybrid_set(&mut out, 4, &set), Ok(2));
        assert_eq!(r, [10, 11, 7, 5]);
        assert_eq!(s, [20, 21, 1, 8]);
        assert_eq!(c, [0.4, 0.3, 0.7, 0.9]);
        // Never more replacements than entries.
        let mut out = Selection {
            ref_index: &mut r,
            src_index: &mut s,
            score: &mut c,
        };
        assert_eq!(hybrid_set(&mut out, 1, &set), Ok(0));
        assert_eq!(r[0], 7);
    }

    #[test]
    fn nearest_points_pad_only_short_clouds() {
        let fine = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let mut sq = [0f32; 3];
        sq_norms(&fine, &mut sq);
        let (mut row, mut keys) = ([0u32; 4], [0f32; 4]);
        let y = [0.9, 0.0, 0.0];
        assert_eq!(
            nearest_fine_points(&fine, &sq, &y, &mut row[..2], &mut keys),
            Ok(2)
        );
        assert_eq!(&row[..2], &[2, 0]);
        assert_eq!(
            nearest_fine_points(&fine, &sq, &y, &mut row, &mut keys),
            Ok(3)
        );
        assert_eq!(row, [2, 0, 1, 3]);
    }
}
