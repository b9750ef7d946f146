//! Workspace regions of the transformer (exact sizes for a configuration and capacity).
//!
//! Memory is O(L·d) per cloud plus O(L) per query row (spec §3.6): no region grows with L².

use crate::arena::size::{prod, sum};
use crate::arena::{Capacity, Region};
use crate::config::ModelConfig;
use crate::linalg::PACK_LEN;
use crate::transformer::attention::CROSS_BLOCK;
use crate::transformer::basis::BASIS_MAX;
use crate::transformer::embedding::{
    ANGLE_TABLE_ENTRIES, DISTANCE_TABLE_ENTRIES, scalar_stride, table_elems,
};
use crate::transformer::tables::TABLE_CHUNK;

const F32: usize = 4;

const fn on(b: bool, n: usize) -> usize {
    if b { n } else { 0 }
}

const fn max(a: usize, b: usize) -> usize {
    if a > b { a } else { b }
}

/// Tokens per cloud at capacity: superpoints plus the model's skeleton points.
pub const fn tokens(c: &ModelConfig, cap: &Capacity) -> usize {
    sum(&[
        cap.superpoints(c) as usize,
        c.skeleton.num_skeleton as usize,
    ])
}

/// Number of transformer regions ([`region`] is `Some` below it).
pub const REGIONS: usize = 41;

/// The `i`-th transformer region, or `None` past the last. Order is the order
/// `transformer::forward` takes them in.
pub const fn region(c: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let l = tokens(c, cap);
    let t = &c.transformer;
    let d = t.hidden_dim as usize;
    let h = t.num_heads as usize;
    let k = t.angle_k as usize;
    let skel = c.skeleton.num_skeleton > 0;
    let ks = if skel { c.skeleton.k_s as usize } else { 0 };
    let list: [(&'static str, usize); REGIONS] = [
        ("transformer.tokens", prod(&[2, l, 3, F32])),
        ("transformer.x", prod(&[2, l, d, F32])),
        ("transformer.pos_enc", on(skel, prod(&[2, l, d, F32]))),
        ("transformer.q", prod(&[l, d, F32])),
        ("transformer.k", prod(&[l, d, F32])),
        ("transformer.v", prod(&[l, d, F32])),
        ("transformer.attn", prod(&[l, d, F32])),
        ("transformer.z", prod(&[l, d, F32])),
        ("transformer.hidden", prod(&[l, 2, d, F32])),
        ("transformer.row_embedding", prod(&[l, d, F32])),
        ("transformer.row_skeleton", on(skel, prod(&[l, d, F32]))),
        (
            "transformer.scores",
            prod(&[
                max(prod(&[1 + CROSS_BLOCK, l, h]), prod(&[CROSS_BLOCK, l])),
                F32,
            ]),
        ),
        ("transformer.fold", prod(&[CROSS_BLOCK + 1, h, d, F32])),
        (
            "transformer.layer_weights",
            prod(&[sum(&[prod(&[4, d, d]), d]), F32]),
        ),
        (
            "transformer.skel_fold",
            on(skel, prod(&[CROSS_BLOCK, h, d, F32])),
        ),
        (
            "transformer.skel_z",
            on(skel, prod(&[CROSS_BLOCK, h, d, F32])),
        ),
        (
            "transformer.skel_tables",
            on(skel, prod(&[CROSS_BLOCK, ANGLE_TABLE_ENTRIES, h, F32])),
        ),
        (
            "transformer.skel_angle_basis",
            on(
                skel,
                prod(&[sum(&[ANGLE_TABLE_ENTRIES, d]), BASIS_MAX, F32]),
            ),
        ),
        (
            "transformer.skel_basis_block",
            on(skel, prod(&[CROSS_BLOCK, h, BASIS_MAX, F32])),
        ),
        (
            "transformer.dist_basis",
            prod(&[sum(&[DISTANCE_TABLE_ENTRIES, d]), BASIS_MAX, F32]),
        ),
        (
            "transformer.dist_fold",
            prod(&[CROSS_BLOCK, h, BASIS_MAX, F32]),
        ),
        (
            "transformer.dist_row",
            prod(&[h, DISTANCE_TABLE_ENTRIES, F32]),
        ),
        ("transformer.geometry.sq", prod(&[2, l, F32])),
        ("transformer.geometry.angle_knn", prod(&[2, l, k, 4])),
        ("transformer.geometry.skel_knn", prod(&[2, l, ks, 4])),
        ("transformer.geometry.rho", prod(&[2, l, F32])),
        (
            "transformer.geometry.rho_pe",
            on(skel, prod(&[2, l, d, F32])),
        ),
        (
            "transformer.geometry.rho_basis",
            on(skel, prod(&[2, l, BASIS_MAX, F32])),
        ),
        (
            "transformer.geometry.rho_nodes",
            on(skel, prod(&[2, BASIS_MAX, d, F32])),
        ),
        ("transformer.geometry.lanes", prod(&[2, 3 + 3 * ks, l, F32])),
        ("transformer.select.indices", prod(&[max(k + 1, ks), 4])),
        ("transformer.select.keys", prod(&[max(k + 1, ks), F32])),
        ("transformer.div_term", prod(&[d / 2, F32])),
        ("transformer.tables", prod(&[table_elems(c), F32])),
        ("transformer.row_scalars", prod(&[l, scalar_stride(c), F32])),
        ("transformer.row_cells", prod(&[2, 1 + k + ks, l, 4])),
        ("transformer.exact.pe", prod(&[max(l, TABLE_CHUNK), d, F32])),
        ("transformer.exact.proj", prod(&[l, d, F32])),
        ("transformer.exact.acc", prod(&[l, d, F32])),
        (
            "transformer.pack",
            // Two GEMM packing scratches (embedding, attention).
            prod(&[2, PACK_LEN, F32]),
        ),
        (
            "transformer.feats",
            prod(&[2, l, t.output_dim as usize, F32]),
        ),
    ];
    crate::arena::listed(&list, i)
}

/// Bytes of all transformer regions, each padded to [`crate::arena::REGION_ALIGN`].
pub const fn bytes(c: &ModelConfig, cap: &Capacity) -> usize {
    crate::arena::plan_bytes!(region, c, cap)
}
