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
    Region { name, level, bytes }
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

/// Elements of the block input/output buffers (`block_a`, `block_b`).
pub const fn block_elems(c: &ModelConfig, cap: &Capacity) -> usize {
    let mut m = n(cap, 0) * c.backbone.init_dim as usize;
    let mut s = 0;
    while s < c.num_stages() {
        m = max(m, n(cap, s) * c.stage_channels(s));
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

/// Largest decoder output over its stages, in elements, at level `s` (`latent`) or `s+1`
/// (`up_proj`).
const fn decoder_elems(c: &ModelConfig, cap: &Capacity, coarse: bool) -> usize {
    let mut m = 0;
    let mut s = 1;
    while s + 1 < c.num_stages() {
        let rows = if coarse { n(cap, s + 1) } else { n(cap, s) };
        m = max(m, rows * decoder_out(c, s));
        s += 1;
    }
    m
}

/// The `i`-th backbone region, or `None` past the last. Order is the order
/// [`crate::backbone::forward`] takes them in.
pub const fn region(c: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let l = c.num_stages();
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
    if i < l {
        return Some(r(
            "backbone.features",
            Some(i as u8),
            n(cap, i) * c.stage_channels(i) * F32,
        ));
    }
    i -= l;
    let widest_k = max(k * max_kpconv_in(c), max_linear_in(c));
    let rest: [(&'static str, usize); 10] = [
        ("backbone.block_a", block_elems(c, cap) * F32),
        ("backbone.block_b", block_elems(c, cap) * F32),
        ("backbone.mid_a", mid_elems(c, cap) * F32),
        ("backbone.mid_b", mid_elems(c, cap) * F32),
        (
            "backbone.kpconv_gathered",
            KPCONV_CHUNK * k * max_kpconv_in(c) * F32,
        ),
        ("backbone.row_sums", n(cap, 0) * F32),
        ("backbone.channel_stats", 2 * c.stage_channels(l - 1) * 8),
        ("backbone.widen", WIDEN_COLS * widest_k * F32),
        ("backbone.up_proj", decoder_elems(c, cap, true) * F32),
        ("backbone.latent", 2 * decoder_elems(c, cap, false) * F32),
    ];
    if i < rest.len() {
        return Some(r(rest[i].0, None, rest[i].1));
    }
    None
}

/// Bytes of all backbone regions, each padded to [`crate::workspace::REGION_ALIGN`].
pub const fn bytes(c: &ModelConfig, cap: &Capacity) -> usize {
    crate::workspace::plan_bytes!(region, c, cap)
}
