//! The pyramid's regions (facts §1.4), in the order [`super::build`] takes them.

use crate::arena::size::prod;
use crate::arena::{Capacity, Region};
use crate::config::ModelConfig;

const fn r(name: &'static str, level: usize, bytes: usize) -> Region {
    Region::new(name, Some(level as u8), bytes)
}

/// Stacked rows (ref + src) at level `s`.
const fn rows(cap: &Capacity, s: usize) -> usize {
    prod(&[2, cap.level(s) as usize])
}

const F32: usize = 4;

/// Bytes of an index into the stacked supports of level `s` (u16 where they fit).
const fn idx(cap: &Capacity, s: usize) -> usize {
    crate::pyramid::index_bytes(rows(cap, s))
}

/// The `i`-th region of the pyramid alone (what [`crate::pyramid::build`] takes, in its
/// order), or `None` past the last.
///
/// Order: stacked input; per level ≥ 1 the stacked points; per level the neighbour tables
/// (facts §1.4: `neighbors[s]`, `subsampling[s]`, `upsampling[s]` for s ≥ 1; `upsampling[0]`
/// is never used by the backbone and is not built); the pyramid scratch (sort entries, sorted
/// points and the candidate buffer of one cloud, see [`crate::pyramid::radius`]).
pub const fn region(config: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let l = config.num_stages();
    let mut i = i;
    if i == 0 {
        return Some(r("input.points", 0, prod(&[rows(cap, 0), 3, F32])));
    }
    i -= 1;
    if i < l - 1 {
        let s = i + 1;
        return Some(r("pyramid.points", s, prod(&[rows(cap, s), 3, F32])));
    }
    i -= l - 1;
    if i < l {
        let s = i;
        return Some(r(
            "pyramid.neighbors",
            s,
            prod(&[rows(cap, s), config.neighbor_limit(s), idx(cap, s)]),
        ));
    }
    i -= l;
    if i < l - 1 {
        let s = i;
        return Some(r(
            "pyramid.subsampling",
            s,
            prod(&[rows(cap, s + 1), config.neighbor_limit(s), idx(cap, s)]),
        ));
    }
    i -= l - 1;
    if i < l - 2 {
        let s = i + 1;
        return Some(r(
            "pyramid.upsampling",
            s,
            prod(&[rows(cap, s), config.neighbor_limit(s + 1), idx(cap, s + 1)]),
        ));
    }
    i -= l - 2;
    // Scratch of one cloud at a time: sorted voxel / cell entries of the points (a u64 key
    // each), the query entries, the support points in cell order, and the candidate buffer of
    // one radius query (2 × the largest neighbour limit).
    let n = cap.points as usize;
    let scratch = match i {
        0 => ("pyramid.scratch.keys", prod(&[n, 8])),
        1 => ("pyramid.scratch.queries", prod(&[n, 8])),
        2 => ("pyramid.scratch.points", prod(&[n, 3, F32])),
        3 => (
            "pyramid.scratch.candidates",
            prod(&[2, max_limit(config), 8]),
        ),
        _ => return None,
    };
    Some(Region::new(scratch.0, None, scratch.1))
}

/// The largest neighbour limit over the stages.
const fn max_limit(config: &ModelConfig) -> usize {
    let mut m = 0;
    let mut s = 0;
    while s < config.num_stages() {
        if config.neighbor_limit(s) > m {
            m = config.neighbor_limit(s);
        }
        s += 1;
    }
    m
}
