//! Widths the backbone's memory plan ([`crate::backbone::layout`]) is sized by.

use crate::arena::Capacity;
use crate::config::ModelConfig;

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

/// Bytes of the arena the standalone [`crate::backbone::forward`] takes (tables given).
pub const fn bytes(c: &ModelConfig, cap: &Capacity) -> usize {
    crate::backbone::forward::standalone_plan(c, cap).bytes
}
