//! Workspace regions of the matching stage (exact sizes for a configuration and capacity).
//!
//! Outputs first (the partitions of both clouds, the hybrid set with its patches, the skeletal
//! sets), then scratch. Nothing grows with the product of two point counts: superpoint
//! matching streams its score matrix (facts §5.3) and spectral denoising recomputes `M`.

use crate::arena::size::prod;
use crate::arena::{Capacity, Region};
use crate::config::ModelConfig;

const F32: usize = 4;
const U32: usize = 4;

const fn max(a: usize, b: usize) -> usize {
    if a > b { a } else { b }
}

/// Region order, as [`crate::matching::match_coarse`] takes them.
pub(crate) mod index {
    pub const POINT_TO_NODE: usize = 0;
    pub const NODE_SIZES: usize = 1;
    pub const KNN: usize = 2;
    pub const REF_INDEX: usize = 3;
    pub const SRC_INDEX: usize = 4;
    pub const SCORES: usize = 5;
    pub const REF_PATCHES: usize = 6;
    pub const SRC_PATCHES: usize = 7;
    pub const SKELETAL_REF: usize = 8;
    pub const SKELETAL_SRC: usize = 9;
    pub const SKELETAL_SCORES: usize = 10;
    pub const ACCEPTED: usize = 11;
    pub const KEYS: usize = 12;
    pub const ORDER: usize = 13;
    pub const OFFSETS: usize = 14;
    pub const NODE_SQ: usize = 15;
    pub const SUMS: usize = 16;
    pub const EIGEN: usize = 17;
    pub const ALIVE: usize = 18;
    pub const SELECT: usize = 19;
    pub const COUNT: usize = 20;
}

/// Number of matching regions ([`region`] is `Some` below it).
pub const REGIONS: usize = index::COUNT;

/// The `i`-th matching region, or `None` past the last. Sizes: `N_f` = `cap.level(1)`,
/// `M` = `cap.superpoints(c)`, `K`, `N_c`; with a skeleton branch also `N_s`, `N_cs` and `N_k`
/// (their regions are empty without one).
pub const fn region(c: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let nf = cap.level(1) as usize;
    let m = cap.superpoints(c) as usize;
    let k = c.matching.num_points_in_patch as usize;
    let nc = c.matching.num_correspondences as usize;
    let skel = c.has_skeleton();
    let ns = if skel {
        c.skeleton.num_skeleton as usize
    } else {
        0
    };
    let ncs = if skel {
        c.skeleton.num_correspondences as usize
    } else {
        0
    };
    let nk = if skel {
        c.skeleton.num_kept as usize
    } else {
        0
    };
    let rows = max(m, ns);
    let list: [(&'static str, usize); index::COUNT] = [
        ("matching.point_to_node", prod(&[2, nf, U32])),
        ("matching.node_sizes", prod(&[2, m, U32])),
        ("matching.knn", prod(&[2, m, k, U32])),
        ("matching.ref_index", prod(&[nc, U32])),
        ("matching.src_index", prod(&[nc, U32])),
        ("matching.scores", prod(&[nc, F32])),
        ("matching.ref_patches", prod(&[nc, k, U32])),
        ("matching.src_patches", prod(&[nc, k, U32])),
        ("matching.skeletal.ref_index", prod(&[ncs, U32])),
        ("matching.skeletal.src_index", prod(&[ncs, U32])),
        ("matching.skeletal.scores", prod(&[ncs, F32])),
        ("matching.skeletal.accepted", prod(&[nk, U32])),
        ("matching.scratch.keys", prod(&[nf, F32])),
        ("matching.scratch.order", prod(&[nf, U32])),
        ("matching.scratch.offsets", prod(&[m, U32])),
        ("matching.scratch.node_sq", prod(&[m, F32])),
        (
            "matching.scratch.sums",
            prod(&[crate::matching::superpoint::sums_len(rows, rows), F32]),
        ),
        ("matching.scratch.eigen", prod(&[2, ncs, F32])),
        ("matching.scratch.alive", ncs),
        (
            "matching.scratch.select",
            if skel { prod(&[k, F32]) } else { 0 },
        ),
    ];
    crate::arena::listed(&list, i)
}

/// Bytes of all matching regions, each padded to [`crate::arena::REGION_ALIGN`].
pub const fn bytes(c: &ModelConfig, cap: &Capacity) -> usize {
    crate::arena::plan_bytes!(region, c, cap)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;

    #[test]
    fn sizes_follow_the_capacity() {
        let c = Preset::SpealKittiSmall.config();
        let cap = Capacity::for_points(1000);
        let get = |i| region(&c, &cap, i).unwrap().bytes;
        assert_eq!(get(index::POINT_TO_NODE), 2 * 1000 * 4);
        assert_eq!(get(index::KNN), 2 * 1000 * 128 * 4);
        assert_eq!(get(index::REF_PATCHES), 256 * 128 * 4);
        assert_eq!(get(index::SKELETAL_REF), 16 * 4);
        assert_eq!(get(index::ACCEPTED), 8 * 4);
        assert_eq!(get(index::ALIVE), 16);
        assert!(region(&c, &cap, index::COUNT).is_none());
        let g = Preset::GeoTransformerKittiSmall.config();
        let get = |i| region(&g, &cap, i).unwrap().bytes;
        assert_eq!(get(index::SKELETAL_SCORES), 0);
        assert_eq!(get(index::EIGEN), 0);
        assert_eq!(get(index::SELECT), 0);
        assert!(bytes(&g, &cap) < bytes(&c, &cap));
    }
}
