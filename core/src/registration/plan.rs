//! Workspace regions of the registration stage (exact sizes for a configuration and capacity).
//!
//! Everything per patch pair is sized for one pair at a time (the stage streams the pairs):
//! no region grows with the number of pairs. Only the dense correspondences grow, bounded by
//! [`Capacity::correspondences`].

use crate::arena::size::prod;
use crate::arena::{Capacity, Region};
use crate::config::ModelConfig;
use crate::input::Point;
use crate::linalg::pack_floats;
use crate::registration::optimal_transport::VECTORS;

const F32: usize = 4;
const U32: usize = 4;
const F64: usize = 8;
const POINT: usize = core::mem::size_of::<Point>();

const fn min(a: usize, b: usize) -> usize {
    if a < b { a } else { b }
}

/// Slots per patch K.
pub const fn patch_slots(c: &ModelConfig) -> usize {
    c.matching.num_points_in_patch as usize
}

/// Dense correspondences the workspace holds.
pub const fn correspondences(c: &ModelConfig, cap: &Capacity) -> usize {
    cap.correspondences(c) as usize
}

/// Size of the verification set: `correspondence_limit` (0 = no limit, no set), at most the
/// dense correspondences held (facts §5.5).
pub const fn verification(c: &ModelConfig, cap: &Capacity) -> usize {
    min(
        c.registration.correspondence_limit as usize,
        correspondences(c, cap),
    )
}

/// Number of registration regions ([`region`] is `Some` below it).
pub const REGIONS: usize = 23;

/// The `i`-th registration region, or `None` past the last. Order is the order
/// [`crate::registration::register`] takes them in.
pub const fn region(c: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let k = patch_slots(c);
    let n = k + 1;
    let width = c.backbone.output_dim as usize;
    let corr = correspondences(c, cap);
    let top = min(c.registration.topk as usize, k);
    let verify = verification(c, cap);
    let list: [(&'static str, usize); REGIONS] = [
        ("registration.ref_feats", prod(&[k, width, F32])),
        ("registration.src_feats", prod(&[k, width, F32])),
        ("registration.scores", prod(&[k, k, F32])),
        ("registration.transport", prod(&[n, n, F32])),
        ("registration.kernel", prod(&[n, n, F32])),
        ("registration.kernel_t", prod(&[n, n, F32])),
        ("registration.vectors", prod(&[VECTORS, n, F64])),
        ("registration.masks", prod(&[2, k])),
        ("registration.assignment", prod(&[k, k, F32])),
        ("registration.selection", prod(&[k, k])),
        ("registration.topk_scores", prod(&[k, top, F32])),
        ("registration.topk_slots", prod(&[k, top, U32])),
        ("registration.ref_corr_points", prod(&[corr, POINT])),
        ("registration.src_corr_points", prod(&[corr, POINT])),
        ("registration.corr_scores", prod(&[corr, F32])),
        ("registration.weights", prod(&[corr, F32])),
        // `corr` is a u32 count, never saturated: the division cannot shrink an overflow.
        ("registration.chunk_starts", prod(&[corr.div_ceil(32), U32])),
        ("registration.verify_scores", prod(&[verify, F32])),
        ("registration.verify_index", prod(&[verify, U32])),
        ("registration.verify_aux", prod(&[verify, U32])),
        ("registration.verify_ref_points", prod(&[verify, POINT])),
        ("registration.verify_src_points", prod(&[verify, POINT])),
        (
            "registration.gemm_pack",
            prod(&[pack_floats(k, width, k), F32]),
        ),
    ];
    crate::arena::listed(&list, i)
}

/// Bytes of all registration regions, each padded to [`crate::arena::REGION_ALIGN`].
pub const fn bytes(c: &ModelConfig, cap: &Capacity) -> usize {
    crate::arena::plan_bytes!(region, c, cap)
}
