//! Workspace regions of the Skeleton Extraction Module (exact sizes; empty without a skeleton).

use crate::arena::size::prod;
use crate::arena::{Capacity, Region};
use crate::config::ModelConfig;
use crate::linalg::PACK_LEN;

const F32: usize = 4;

/// Number of SEM regions ([`region`] is `Some` below it).
pub const REGIONS: usize = 8;

/// The `i`-th SEM region, or `None` past the last. Order is the order
/// [`crate::skeleton::extract`] takes them in.
pub const fn region(c: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let ns = c.skeleton.num_skeleton as usize;
    let on = ns > 0;
    let n = if on { cap.superpoints(c) as usize } else { 0 };
    let ch = if on { c.coarse_channels() } else { 0 };
    let h1 = c.skeleton.mlp_hidden[0] as usize;
    let h2 = c.skeleton.mlp_hidden[1] as usize;
    let list: [(&'static str, usize); REGIONS] = [
        ("skeleton.points", prod(&[2, ns, 3, F32])),
        ("skeleton.radii", prod(&[2, ns, F32])),
        ("skeleton.feats", prod(&[2, ns, ch, F32])),
        ("skeleton.hidden1", prod(&[n, h1, F32])),
        ("skeleton.hidden2", prod(&[n, h2, F32])),
        ("skeleton.weights", prod(&[2, n, ns, F32])),
        ("skeleton.distances", prod(&[n, F32])),
        ("skeleton.pack", if on { prod(&[PACK_LEN, F32]) } else { 0 }),
    ];
    crate::arena::listed(&list, i)
}

/// Bytes of all SEM regions, each padded to [`crate::arena::REGION_ALIGN`].
pub const fn bytes(c: &ModelConfig, cap: &Capacity) -> usize {
    crate::arena::plan_bytes!(region, c, cap)
}
