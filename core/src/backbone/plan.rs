//! Workspace regions of the backbone (exact sizes for a configuration and capacity).

use crate::backbone::ops::KPCONV_CHUNK;
use crate::config::ModelConfig;
use crate::workspace::{Capacity, Region};

/// Columns of a weight block widened from f16 at a time.
pub const WIDEN_COLS: usize = 64;

const F32: usize = 4;

/// Stacked rows at level `s`.
const fn n(cap: &Capacity, s: usize) -> usize {
    2 * cap.level(s) as usize
}

const fn r(name: &'static str, level: Option<u8>, bytes: usize) -> Region {
    Region::new(name, level, bytes)
}

const fn max(a: usize, b: usize) -> usize {
    if a > b { a } else { b }
}

/// Output width of the decoder at stage `s` (1 ≤ s ≤ L−2).
pub const fn decoder_out(c: &ModelConfig, s: usize) -> usize {
    if s == 1 {
        c.backbone.output_dim as usize
    } else {
        c.stage_channels(s)
    }
}

/// Width of the stored features of level `s`: the encoder output `c_s`, and for the decoder
/// levels 1 ≤ s ≤ L−2 also the decoder output written over it.
pub const fn feature_width(c: &ModelConfig, s: usize) -> usize {
    if s >= 1 && s + 1 < c.num_stages() {
        max(c.stage_channels(s), decoder_out(c, s))
    } else {
        c.stage_channels(s)
    }
}

/// Elements of the block input/output buffers (`block_a`, `block_b`); `block_a` also holds a
/// decoder output before it is copied over the skip features.
pub const fn block_elems(c: &ModelConfig, cap: &Capacity) -> usize {
    let mut m = n(cap, 0) * c.backbone.init_dim as usize;
    let mut s = 0;
    while s < c.num_stages() {
        m = max(m, n(cap, s) * feature_width(c, s));
        if s > 0 {
            m = max(m, n(cap, s) * c.stage_channels(s - 1));
        }
        s += 1;
    }
    m
}

/// Elements of the bottleneck buffers (`mid_a`: unary1 on supports, `mid_b`: KPConv output).
pub const fn mid_elems(c: &ModelConfig, cap: &Capacity) -> usize {
    let mut m = 0;
    let mut s = 0;
    while s < c.num_stages() {
        m = max(m, n(cap, s) * (c.stage_channels(s) / 4));
        if s > 0 {
            m = max(m, n(cap, s - 1) * (c.stage_channels(s - 1) / 4));
        }
        s += 1;
    }
    m
}

/// Widest KPConv input.
pub const fn max_kpconv_in(c: &ModelConfig) -> usize {
    max(
        c.backbone.input_dim as usize,
        c.stage_channels(c.num_stages() - 1) / 4,
    )
}

/// Widest linear-layer input (decoder: 3·c_{L−2} ≤ 3·c_{L−1}/2; unary layers ≤ c_{L−1}).
pub const fn max_linear_in(c: &ModelConfig) -> usize {
    3 * c.stage_channels(c.num_stages() - 2)
}

/// Largest decoder product at the coarser level `s+1`, in elements.
const fn up_proj_elems(c: &ModelConfig, cap: &Capacity) -> usize {
    let mut m = 0;
    let mut s = 1;
    while s + 1 < c.num_stages() {
        m = max(m, n(cap, s + 1) * decoder_out(c, s));
        s += 1;
    }
    m
}

/// Bytes of the stored features of level `s`.
const fn features_bytes(c: &ModelConfig, cap: &Capacity, s: usize) -> usize {
    n(cap, s) * feature_width(c, s) * F32
}

/// The backbone's two outputs, which outlive it: the level-1 features (the encoder's skip,
/// then the last decoder output written over it: the fine features) and the level L−1
/// features (the coarse features).
pub const fn output_region(c: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let l = c.num_stages();
    match i {
        0 => Some(r("backbone.fine", Some(1), features_bytes(c, cap, 1))),
        1 => Some(r(
            "backbone.coarse",
            Some((l - 1) as u8),
            features_bytes(c, cap, l - 1),
        )),
        _ => None,
    }
}

/// The levels whose features are working memory: 0 and 3..L−1. Level 0's region also holds
/// level 2's: f_0 is last read by the strided block into level 1, before level 2 starts.
const fn scratch_level(c: &ModelConfig, j: usize) -> Option<usize> {
    let s = if j == 0 { 0 } else { j + 2 };
    if s + 1 < c.num_stages() {
        Some(s)
    } else {
        None
    }
}

/// Whether level 2 is a skip level stored in level 0's region (L ≥ 4).
pub const fn level2_shares_level0(c: &ModelConfig) -> bool {
    c.num_stages() >= 4
}

/// Bytes of the `backbone.features` region of scratch level `s`.
const fn scratch_features_bytes(c: &ModelConfig, cap: &Capacity, s: usize) -> usize {
    if s == 0 && level2_shares_level0(c) {
        max(features_bytes(c, cap, 0), features_bytes(c, cap, 2))
    } else {
        features_bytes(c, cap, s)
    }
}

/// Number of `backbone.features` working regions.
pub const fn scratch_levels(c: &ModelConfig) -> usize {
    let mut j = 0;
    while scratch_level(c, j).is_some() {
        j += 1;
    }
    j
}

/// The `i`-th working region of the backbone, or `None` past the last. Order is the order
/// [`crate::backbone::forward_into`] takes them in. Every decoder output is written over the
/// skip features of its level (facts §3.3), so no latent buffers exist.
pub const fn region(c: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let k = c.backbone.kernel_size as usize;
    let mut i = i;
    if i == 0 {
        return Some(r(
            "backbone.input_feats",
            Some(0),
            n(cap, 0) * c.backbone.input_dim as usize * F32,
        ));
    }
    i -= 1;
    if let Some(s) = scratch_level(c, i) {
        return Some(r(
            "backbone.features",
            Some(s as u8),
            scratch_features_bytes(c, cap, s),
        ));
    }
    i -= scratch_levels(c);
    let widest_k = max(k * max_kpconv_in(c), max_linear_in(c));
    // `block_b` also holds the decoder's coarse-level product (no shortcut is live then).
    let rest: [(&'static str, usize); 8] = [
        ("backbone.block_a", block_elems(c, cap) * F32),
        (
            "backbone.block_b",
            max(block_elems(c, cap), up_proj_elems(c, cap)) * F32,
        ),
        ("backbone.mid_a", mid_elems(c, cap) * F32),
        ("backbone.mid_b", mid_elems(c, cap) * F32),
        (
            "backbone.kpconv_gathered",
            KPCONV_CHUNK * k * max_kpconv_in(c) * F32,
        ),
        ("backbone.row_sums", n(cap, 0) * F32),
        (
            "backbone.channel_stats",
            2 * c.stage_channels(c.num_stages() - 1) * 8,
        ),
        ("backbone.widen", WIDEN_COLS * widest_k * F32),
    ];
    if i < rest.len() {
        return Some(r(rest[i].0, None, rest[i].1));
    }
    None
}

/// Bytes of the backbone's outputs and working regions, each padded to
/// [`crate::workspace::REGION_ALIGN`] (the arena [`crate::backbone::forward`] needs).
pub const fn bytes(c: &ModelConfig, cap: &Capacity) -> usize {
    crate::workspace::plan_bytes!(output_region, c, cap)
        + crate::workspace::plan_bytes!(region, c, cap)
}
