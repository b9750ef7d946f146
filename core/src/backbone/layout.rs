//! Static memory plan of the pyramid tables, the backbone and the head: every buffer has a
//! size and a lifetime (a span of steps), and a greedy planner gives each an offset such that
//! buffers live at the same step never overlap. The plan depends on the configuration and the
//! capacity only, so its size is known before any input arrives.
//!
//! Why lifetimes and not phases: the skip features of levels 1..L−2 must survive until the
//! decoder, the fine and coarse features until the end, while level 0's features die after
//! level 1's strided block; only a plan that knows when each buffer dies can lay the level-0
//! working set over the bytes the later features take (facts §3.3).
//!
//! Steps: the pyramid levels and level 0's neighbour table (0), the input KPConv (1), then per
//! block the four operations of a ResidualBlock (facts §3.2): shortcut into the destination,
//! `unary1`, KPConv, `unary2` added to the destination; each level s ≥ 1 starts with a step
//! that builds its tables. The decoder (facts §3.3) takes two steps per level: the coarse
//! product, then the fine product written over the skip features. The head (SEM, transformer,
//! matching, registration) is one buffer of the last step, carved by its stages in order.

use crate::arena::Capacity;
use crate::arena::size::{pad, prod};
use crate::backbone::ops::KPCONV_CHUNK;
use crate::backbone::plan::{decoder_out, feature_width};
use crate::config::{MAX_STAGES, ModelConfig};
use crate::error::{Error, Resource, Result};
use crate::linalg::PACK_LEN;

const F32: usize = 4;
const POINT: usize = 12;

/// Rows of the decoder's fine-product tile.
pub const TILE_ROWS: usize = 64;

/// Most buffers a plan holds.
pub const MAX_BUFFERS: usize = 16 + 9 * MAX_STAGES + 12 * 3 * MAX_STAGES;

/// What a buffer holds (names as `speal info` prints them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// `row_sums`, `channel_stats`, `widen`, `tile` of the backbone; the pyramid's `keys`,
    /// `queries`, `points`, `candidates` (index 0..8).
    Shared(u8),
    /// Features of level s (encoder output, then the decoder output over it).
    Features(u8),
    /// `neighbors[s]`.
    Neighbors(u8),
    /// `subsampling[s]` (queries at level s + 1).
    Subsampling(u8),
    /// Nearest level-(s+1) point of each level-s point (column 0 of `upsampling[s]`).
    Upsampling(u8),
    /// Input features (level 0, all ones).
    Input,
    /// Output of the input KPConv block (level 0).
    Stem,
    /// Output of level s's strided block.
    Strided(u8),
    /// `unary1` output of block b of level s.
    Unary1(u8, u8),
    /// KPConv output of block b of level s.
    Conv(u8, u8),
    /// `unary2` output of block b of level s.
    Unary2(u8, u8),
    /// KPConv's gathered rows for block b of level s (b = 3: the input KPConv).
    Gathered(u8, u8),
    /// Decoder product at the coarser level s + 1 for decoder level s.
    Coarse(u8),
    /// The head stages' regions.
    Head,
}

/// Per-support sums of KPConv.
pub const ROW_SUMS: Kind = Kind::Shared(0);
/// GroupNorm statistics (f64).
pub const STATS: Kind = Kind::Shared(1);
/// The GEMM's packing panels ([`crate::linalg::PACK_LEN`] floats; f16 weights are widened as
/// they are packed).
pub const PACK: Kind = Kind::Shared(2);
/// The decoder's fine-product tile.
pub const TILE: Kind = Kind::Shared(3);
/// Voxel keys of the grid subsampling, then the radius search's support entries.
pub const KEYS: Kind = Kind::Shared(4);
/// The radius search's query entries.
pub const QUERIES: Kind = Kind::Shared(5);
/// The radius search's supports in cell order.
pub const POINTS: Kind = Kind::Shared(6);
/// The radius search's candidates of one query.
pub const CANDIDATES: Kind = Kind::Shared(7);

const SHARED: [&str; 8] = [
    "backbone.row_sums",
    "backbone.channel_stats",
    "backbone.widen",
    "backbone.tile",
    "pyramid.scratch.keys",
    "pyramid.scratch.queries",
    "pyramid.scratch.points",
    "pyramid.scratch.candidates",
];

impl Kind {
    /// The name of the region.
    pub const fn name(self) -> &'static str {
        match self {
            Kind::Shared(i) => SHARED[i as usize],
            Kind::Features(_) => "backbone.features",
            Kind::Neighbors(_) => "pyramid.neighbors",
            Kind::Subsampling(_) => "pyramid.subsampling",
            Kind::Upsampling(_) => "pyramid.upsampling",
            Kind::Input => "backbone.input_feats",
            Kind::Stem => "backbone.stem",
            Kind::Strided(_) => "backbone.strided",
            Kind::Unary1(..) => "backbone.unary1",
            Kind::Conv(..) => "backbone.kpconv",
            Kind::Unary2(..) => "backbone.unary2",
            Kind::Gathered(..) => "backbone.kpconv_gathered",
            Kind::Coarse(_) => "backbone.decoder_coarse",
            Kind::Head => "head",
        }
    }

    /// The pyramid level the buffer belongs to.
    pub const fn level(self) -> Option<u8> {
        match self {
            Kind::Shared(_) | Kind::Head => None,
            Kind::Input | Kind::Stem => Some(0),
            Kind::Features(s)
            | Kind::Neighbors(s)
            | Kind::Subsampling(s)
            | Kind::Upsampling(s)
            | Kind::Strided(s)
            | Kind::Unary1(s, _)
            | Kind::Conv(s, _)
            | Kind::Unary2(s, _)
            | Kind::Gathered(s, _)
            | Kind::Coarse(s) => Some(s),
        }
    }
}

/// One planned buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Buffer {
    /// What it holds.
    pub kind: Kind,
    /// Bytes (before padding).
    pub bytes: usize,
    /// First step it is live.
    pub first: u16,
    /// Last step it is live.
    pub last: u16,
    /// Byte offset in the planned arena ([`crate::arena::REGION_ALIGN`]-aligned).
    pub offset: usize,
}

impl Buffer {
    const EMPTY: Buffer = Buffer {
        kind: Kind::Head,
        bytes: 0,
        first: 0,
        last: 0,
        offset: 0,
    };

    /// Size padded to [`crate::arena::REGION_ALIGN`] (saturating, [`pad`]).
    pub const fn padded(&self) -> usize {
        pad(self.bytes)
    }

    /// Whether both are live at some step.
    pub const fn meets(&self, other: &Buffer) -> bool {
        self.first <= other.last && other.first <= self.last
    }
}

/// Step of the table build at the start of level s.
pub const fn level_step(s: usize) -> u16 {
    if s == 0 { 0 } else { (6 + 13 * (s - 1)) as u16 }
}

/// Step of the input KPConv block.
pub const STEM_STEP: u16 = 1;

/// Step of operation `op` (0 shortcut, 1 `unary1`, 2 KPConv, 3 `unary2`) of block `b` of
/// level s (level 0: its one ResidualBlock).
pub const fn block_step(s: usize, b: usize, op: usize) -> u16 {
    if s == 0 {
        (2 + op) as u16
    } else {
        level_step(s) + 1 + (4 * b + op) as u16
    }
}

/// Step `k` (0 coarse product, 1 fine product) of the decoder at level s (1 ≤ s ≤ L−2).
pub const fn decoder_step(c: &ModelConfig, s: usize, k: usize) -> u16 {
    let l = c.num_stages();
    (6 + 13 * (l - 1) + 2 * (l - 2 - s) + k) as u16
}

/// The head's step, the last.
pub const fn head_step(c: &ModelConfig) -> u16 {
    let l = c.num_stages();
    (6 + 13 * (l - 1) + 2 * (l - 2)) as u16
}

/// Last step of the backbone.
const fn backbone_end(c: &ModelConfig) -> u16 {
    head_step(c) - 1
}

const fn n(cap: &Capacity, s: usize) -> usize {
    prod(&[2, cap.level(s) as usize])
}

/// Bytes of an index into the stacked supports of level `s` (u16 where they fit).
const fn idx(cap: &Capacity, s: usize) -> usize {
    crate::pyramid::index_bytes(n(cap, s))
}

const fn max(a: usize, b: usize) -> usize {
    if a > b { a } else { b }
}

/// `(c_in, c_out)` of block b of level s.
pub const fn block_widths(c: &ModelConfig, s: usize, b: usize) -> (usize, usize) {
    if s == 0 {
        (c.backbone.init_dim as usize, c.stage_channels(0))
    } else if b == 0 {
        (c.stage_channels(s - 1), c.stage_channels(s - 1))
    } else if b == 1 {
        (c.stage_channels(s - 1), c.stage_channels(s))
    } else {
        (c.stage_channels(s), c.stage_channels(s))
    }
}

/// Blocks of level s that this plan schedules (level 0: its ResidualBlock).
pub const fn blocks(s: usize) -> usize {
    if s == 0 { 1 } else { 3 }
}

/// The buffers in a fixed order, with sizes and lifetimes (offsets unset).
const fn buffers(c: &ModelConfig, cap: &Capacity, head: usize, tables: bool) -> Plan {
    let l = c.num_stages();
    let k = c.backbone.kernel_size as usize;
    let end = backbone_end(c);
    let mut p = Plan::empty();
    let mut widest_out = 0;
    let mut s = 1;
    while s + 1 < l {
        widest_out = max(widest_out, decoder_out(c, s));
        s += 1;
    }
    let mut max_limit = 0;
    let mut s = 0;
    while s < l {
        max_limit = max(max_limit, c.neighbor_limit(s));
        s += 1;
    }
    let np = cap.points as usize;
    let t = if tables { 1 } else { 0 };
    let shared = [
        prod(&[n(cap, 0), F32]),
        prod(&[2, c.stage_channels(l - 1), 8]),
        prod(&[PACK_LEN, F32]),
        prod(&[TILE_ROWS, widest_out, F32]),
        prod(&[t, np, 8]),
        prod(&[t, np, 8]),
        prod(&[t, np, POINT]),
        prod(&[t, 2, max_limit, 8]),
    ];
    let mut i = 0;
    while i < shared.len() {
        p.push(Kind::Shared(i as u8), shared[i], 0, end);
        i += 1;
    }
    // Features.
    let mut s = 0;
    while s < l {
        let bytes = prod(&[n(cap, s), feature_width(c, s), F32]);
        let (first, last) = if s == 0 {
            (block_step(0, 0, 0), block_step(1, 0, 1))
        } else if s == 1 || s == l - 1 {
            (block_step(s, 1, 0), head_step(c))
        } else {
            (block_step(s, 1, 0), decoder_step(c, s - 1, 0))
        };
        p.push(Kind::Features(s as u8), bytes, first, last);
        s += 1;
    }
    // Tables, built at the start of the level that reads them.
    let mut s = 0;
    while s < l {
        let last = block_step(s, blocks(s) - 1, 2);
        let bytes = prod(&[t, n(cap, s), c.neighbor_limit(s), idx(cap, s)]);
        p.push(Kind::Neighbors(s as u8), bytes, level_step(s), last);
        if s + 1 < l {
            let bytes = prod(&[t, n(cap, s + 1), c.neighbor_limit(s), idx(cap, s)]);
            let (first, last) = (level_step(s + 1), block_step(s + 1, 0, 2));
            p.push(Kind::Subsampling(s as u8), bytes, first, last);
        }
        if s >= 1 && s + 1 < l {
            let (first, last) = (decoder_step(c, s, 0), decoder_step(c, s, 1));
            let bytes = prod(&[t, n(cap, s), idx(cap, s + 1)]);
            p.push(Kind::Upsampling(s as u8), bytes, first, last);
            let bytes = prod(&[n(cap, s + 1), decoder_out(c, s), F32]);
            p.push(Kind::Coarse(s as u8), bytes, first, last);
        }
        s += 1;
    }
    let n0 = n(cap, 0);
    let input = prod(&[n0, c.backbone.input_dim as usize, F32]);
    p.push(Kind::Input, input, STEM_STEP, STEM_STEP);
    let stem = prod(&[n0, c.backbone.init_dim as usize, F32]);
    p.push(Kind::Stem, stem, STEM_STEP, block_step(0, 0, 1));
    let gathered = prod(&[KPCONV_CHUNK, k, c.backbone.input_dim as usize, F32]);
    p.push(Kind::Gathered(0, 3), gathered, STEM_STEP, STEM_STEP);
    // Blocks.
    let mut s = 0;
    while s < l {
        if s >= 1 {
            let bytes = prod(&[n(cap, s), c.stage_channels(s - 1), F32]);
            let (first, last) = (block_step(s, 0, 0), block_step(s, 1, 1));
            p.push(Kind::Strided(s as u8), bytes, first, last);
        }
        let mut b = 0;
        while b < blocks(s) {
            let (_, c_out) = block_widths(c, s, b);
            let mid = c_out / 4;
            let supports = if s >= 1 && b == 0 {
                n(cap, s - 1)
            } else {
                n(cap, s)
            };
            let (sb, bb) = (s as u8, b as u8);
            let (s1, s2, s3) = (
                block_step(s, b, 1),
                block_step(s, b, 2),
                block_step(s, b, 3),
            );
            p.push(Kind::Unary1(sb, bb), prod(&[supports, mid, F32]), s1, s2);
            p.push(Kind::Conv(sb, bb), prod(&[n(cap, s), mid, F32]), s2, s3);
            p.push(Kind::Unary2(sb, bb), prod(&[n(cap, s), c_out, F32]), s3, s3);
            let gathered = prod(&[KPCONV_CHUNK, k, mid, F32]);
            p.push(Kind::Gathered(sb, bb), gathered, s2, s2);
            b += 1;
        }
        s += 1;
    }
    let hs = head_step(c);
    p.push(Kind::Head, head, hs, hs);
    p
}

/// A plan: the buffers with their offsets, and the arena bytes they need.
#[derive(Debug, Clone, Copy)]
pub struct Plan {
    buffers: [Buffer; MAX_BUFFERS],
    count: usize,
    /// Bytes of the planned arena (the end of the highest buffer; `usize::MAX` when it does
    /// not fit in the address space, see [`crate::arena::size`]).
    pub bytes: usize,
}

impl Plan {
    const fn empty() -> Plan {
        Plan {
            buffers: [Buffer::EMPTY; MAX_BUFFERS],
            count: 0,
            bytes: 0,
        }
    }

    const fn push(&mut self, kind: Kind, bytes: usize, first: u16, last: u16) {
        if self.count < MAX_BUFFERS {
            self.buffers[self.count] = Buffer {
                kind,
                bytes,
                first,
                last,
                offset: 0,
            };
            self.count += 1;
        }
    }

    /// The plan of (`c`, `cap`) with a head of `head` bytes; `tables = false` sizes the
    /// tables and their scratch at 0 (tables given by the caller).
    pub const fn new(c: &ModelConfig, cap: &Capacity, head: usize, tables: bool) -> Plan {
        let mut p = buffers(c, cap, head, tables);
        p.place();
        p
    }

    /// Greedy placement in three orders, keeping the smallest arena: largest first, largest
    /// size × lifetime first, and the buffers live at the head's step (the kept features)
    /// first, then the head, then largest first (ties in list order). Each buffer goes to the
    /// lowest aligned offset free of every placed buffer it meets.
    const fn place(&mut self) {
        let mut best = *self;
        let mut rule = 0;
        while rule < 3 {
            let mut p = *self;
            p.place_by(rule);
            if rule == 0 || p.bytes < best.bytes {
                best = p;
            }
            rule += 1;
        }
        *self = best;
    }

    /// Sort key of buffer `i` under `rule` (`head_at`: the head's step), in u64: size ×
    /// lifetime exceeds 32 bits for buffers that do not, and the order (hence the plan) must be
    /// the same on every target.
    const fn key(&self, i: usize, rule: usize, head_at: u16) -> u64 {
        let b = &self.buffers[i];
        let size = b.padded() as u64;
        match rule {
            0 => size,
            1 => size.saturating_mul((b.last - b.first) as u64 + 1),
            // The buffers the head lives beside (largest first), then the head, then the rest:
            // so the head fills the room the backbone's peak leaves above the kept features.
            _ => {
                let kept = b.first <= head_at && head_at <= b.last;
                match b.kind {
                    Kind::Head => u64::MAX >> 1,
                    _ if kept => (u64::MAX >> 1) + size,
                    _ => size,
                }
            }
        }
    }

    const fn place_by(&mut self, rule: usize) {
        let count = self.count;
        // Padded sizes and sort keys, computed once.
        let mut padded = [0usize; MAX_BUFFERS];
        let mut keys = [0u64; MAX_BUFFERS];
        let mut order = [0usize; MAX_BUFFERS];
        let mut head_at = u16::MAX;
        let mut i = 0;
        while i < count {
            if let Kind::Head = self.buffers[i].kind {
                head_at = self.buffers[i].first;
            }
            i += 1;
        }
        let mut i = 0;
        while i < count {
            padded[i] = self.buffers[i].padded();
            keys[i] = self.key(i, rule, head_at);
            order[i] = i;
            i += 1;
        }
        // Insertion sort by key, descending; stable.
        let mut i = 1;
        while i < count {
            let mut j = i;
            while j > 0 && keys[order[j - 1]] < keys[order[j]] {
                let t = order[j - 1];
                order[j - 1] = order[j];
                order[j] = t;
                j -= 1;
            }
            i += 1;
        }
        let mut top: usize = 0;
        let mut placed = 0;
        while placed < count {
            let b = order[placed];
            let size = padded[b];
            let mut offset: usize = 0;
            // Raise the offset past every conflict until none is left (an empty buffer has
            // none).
            let mut moved = size > 0;
            while moved {
                moved = false;
                let mut q = 0;
                while q < placed {
                    let o = &self.buffers[order[q]];
                    let end = o.offset.saturating_add(padded[order[q]]);
                    if padded[order[q]] > 0
                        && o.meets(&self.buffers[b])
                        && o.offset < offset.saturating_add(size)
                        && offset < end
                    {
                        offset = end;
                        moved = true;
                    }
                    q += 1;
                }
            }
            self.buffers[b].offset = offset;
            top = max(top, offset.saturating_add(size));
            placed += 1;
        }
        self.bytes = top;
    }

    /// Number of buffers.
    pub const fn len(&self) -> usize {
        self.count
    }

    /// Whether the plan has no buffers.
    pub const fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Buffer `i` in list order.
    pub const fn get(&self, i: usize) -> Option<Buffer> {
        if i < self.count {
            Some(self.buffers[i])
        } else {
            None
        }
    }

    /// The buffer of `kind`.
    pub fn find(&self, kind: Kind) -> Result<Buffer> {
        self.buffers[..self.count]
            .iter()
            .find(|b| b.kind == kind)
            .copied()
            .ok_or(Error::Internal)
    }
}

/// The planned arena at one step: hands out the buffers live then, disjoint, typed.
#[derive(Debug)]
pub struct Steps<'a> {
    bytes: &'a mut [u8],
    plan: Plan,
    step: u16,
    fresh: [bool; MAX_BUFFERS],
}

impl<'a> Steps<'a> {
    /// Checks `bytes` against `plan` (length; alignment is checked per buffer).
    pub fn new(bytes: &'a mut [u8], plan: Plan) -> Result<Self> {
        if bytes.len() < plan.bytes {
            return Err(Error::CapacityExceeded {
                what: Resource::Bytes,
                needed: plan.bytes as u64,
                capacity: bytes.len() as u64,
            });
        }
        Ok(Steps {
            bytes,
            plan,
            step: 0,
            fresh: [true; MAX_BUFFERS],
        })
    }

    /// The plan.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// Moves to `step` (steps only go forward).
    pub fn at(&mut self, step: u16) -> Result<()> {
        if step < self.step {
            return Err(Error::Internal);
        }
        self.step = step;
        Ok(())
    }

    /// The bytes of the buffers of `kinds`, which must all be live at the current step. A
    /// buffer is zeroed the first time it is handed out.
    pub fn get<const N: usize>(&mut self, kinds: [Kind; N]) -> Result<[&mut [u8]; N]> {
        let mut ranges: [core::ops::Range<usize>; N] = core::array::from_fn(|_| 0..0);
        let mut ids = [0usize; N];
        for (j, kind) in kinds.iter().enumerate() {
            let i = self.plan.buffers[..self.plan.count]
                .iter()
                .position(|b| b.kind == *kind)
                .ok_or(Error::Internal)?;
            let b = &self.plan.buffers[i];
            if self.step < b.first || self.step > b.last {
                return Err(Error::Internal);
            }
            ranges[j] = range(b, self.bytes.len());
            ids[j] = i;
        }
        let mut out = self
            .bytes
            .get_disjoint_mut(ranges)
            .map_err(|_| Error::Internal)?;
        for (slot, &i) in out.iter_mut().zip(&ids) {
            if self.fresh[i] {
                slot.fill(0);
                self.fresh[i] = false;
            }
        }
        Ok(out)
    }

    /// The arena, for the last step's buffers with the arena's lifetime.
    pub fn into_parts<const N: usize>(self, kinds: [Kind; N]) -> Result<[&'a mut [u8]; N]> {
        let mut ranges: [core::ops::Range<usize>; N] = core::array::from_fn(|_| 0..0);
        for (j, kind) in kinds.iter().enumerate() {
            let b = self.plan.find(*kind)?;
            if self.step < b.first || self.step > b.last {
                return Err(Error::Internal);
            }
            ranges[j] = range(&b, self.bytes.len());
        }
        self.bytes
            .get_disjoint_mut(ranges)
            .map_err(|_| Error::Internal)
    }
}

/// The byte range of `b`; an empty buffer gets an empty range at the end of the arena, which
/// overlaps nothing (an empty range inside another counts as overlapping it).
fn range(b: &Buffer, len: usize) -> core::ops::Range<usize> {
    if b.bytes == 0 {
        len..len
    } else {
        b.offset..b.offset.saturating_add(b.bytes)
    }
}

pub use crate::arena::typed;
