//! Workspace regions of the registration stage (exact sizes for a configuration and capacity).
//!
//! Everything per patch pair is sized for one pair at a time (the stage streams the pairs):
//! no region grows with the number of pairs. Only the dense correspondences grow, bounded by
//! [`Capacity::correspondences`].

use crate::config::ModelConfig;
use crate::input::Point;
use crate::registration::optimal_transport::VECTORS;
use crate::workspace::{Capacity, Region};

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

/// The `i`-th registration region, or `None` past the last. Order is the order
/// [`crate::registration::register`] takes them in.
pub const fn region(c: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let k = patch_slots(c);
    let n = k + 1;
    let width = c.backbone.output_dim as usize;
    let corr = correspondences(c, cap);
    let top = min(c.registration.topk as usize, k);
    let verify = verification(c, cap);
    let list: [(&'static str, usize); 22] = [
        ("registration.ref_feats", k * width * F32),
        ("registration.src_feats", k * width * F32),
        ("registration.scores", k * k * F32),
        ("registration.transport", n * n * F32),
        ("registration.kernel", n * n * F32),
        ("registration.kernel_t", n * n * F32),
        ("registration.vectors", VECTORS * n * F64),
        ("registration.masks", 2 * k),
        ("registration.assignment", k * k * F32),
        ("registration.selection", k * k),
        ("registration.topk_scores", k * top * F32),
        ("registration.topk_slots", k * top * U32),
        ("registration.ref_corr_points", corr * POINT),
        ("registration.src_corr_points", corr * POINT),
        ("registration.corr_scores", corr * F32),
        ("registration.weights", corr * F32),
        ("registration.chunk_starts", corr.div_ceil(32) * U32),
        ("registration.verify_scores", verify * F32),
        ("registration.verify_index", verify * U32),
        ("registration.verify_aux", verify * U32),
        ("registration.verify_ref_points", verify * POINT),
        ("registration.verify_src_points", verify * POINT),
    ];
    crate::workspace::listed(&list, i)
}

/// Bytes of all registration regions, each padded to [`crate::workspace::REGION_ALIGN`].
pub const fn bytes(c: &ModelConfig, cap: &Capacity) -> usize {
    crate::workspace::plan_bytes!(region, c, cap)
}
