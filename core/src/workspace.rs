//! Static memory model: capacities, the workspace plan, and the caller's arena.
//!
//! The engine allocates nothing. All intermediate data lives in one caller-provided byte arena
//! whose exact size, [`workspace_bytes`], is a `const fn` of the model configuration and a
//! [`Capacity`]. The arena holds 64-byte aligned regions ([`region`], [`region_offset`]): the
//! pyramid's points, then the static plan of [`crate::backbone::layout`], where every buffer has
//! a span of steps and buffers never live together share bytes. The same functions size the
//! arena and place the engine's buffers, so the two cannot drift apart.
//!
//! Every size and offset is computed with [`size`]'s saturating arithmetic: a workspace that
//! does not fit in the address space (a large capacity on a 32-bit target) comes out as
//! `usize::MAX`, which no arena has, rather than wrapping to a size an arena passes;
//! [`checked_workspace_bytes`] and [`Capacity::validate`] refuse it.
//!
//! Why a caller arena rather than const-generic buffers: the layout (stage count, widths,
//! neighbour limits) is read from the blob at run time, so buffer sizes are not known to the
//! type system of the firmware that links the engine. A const generic [`Arena<N>`] bridges the
//! two when the model is known at build time:
//!
//! ```
//! use speal_core::{config::ModelConfig, workspace::{Arena, Capacity, Workspace, workspace_bytes}};
//! const CONFIG: ModelConfig = ModelConfig::geotransformer_3dmatch();
//! const CAP: Capacity = Capacity::for_points(2_000);
//! const BYTES: usize = workspace_bytes(&CONFIG, &CAP);
//! // Firmware would use a `static mut` or a `StaticCell`; `Mutex::new` is `const` too.
//! static ARENA: std::sync::Mutex<Arena<BYTES>> = std::sync::Mutex::new(Arena::new());
//! let mut arena = ARENA.lock().unwrap();
//! let ws = Workspace::new(arena.as_mut_slice(), &CONFIG, &CAP).unwrap();
//! assert_eq!(ws.capacity().points, 2_000);
//! ```

use crate::config::{MAX_STAGES, ModelConfig};
use crate::error::{Error, Resource, Result};

/// Alignment of every region inside the arena.
pub const REGION_ALIGN: usize = 64;
/// Alignment the arena's first byte must have.
pub const ARENA_ALIGN: usize = 8;
/// Index type of neighbour tables.
pub type Index = u32;

/// Size arithmetic of the workspace plan, saturating at `usize::MAX`.
///
/// Sizes are only multiplied, added, maximised and rounded up (the few divisions and minima
/// apply to configuration values and counts, never to a computed size), so once a computation
/// saturates its result stays `usize::MAX`: no arena is that long (a slice holds at most
/// `isize::MAX` bytes), so an oversized workspace fails every arena check instead of wrapping
/// around to a small size.
pub mod size {
    use super::REGION_ALIGN;

    /// The product of `factors`, saturating.
    pub const fn prod(factors: &[usize]) -> usize {
        let mut p = 1usize;
        let mut i = 0;
        while i < factors.len() {
            p = p.saturating_mul(factors[i]);
            i += 1;
        }
        p
    }

    /// The sum of `terms`, saturating.
    pub const fn sum(terms: &[usize]) -> usize {
        let mut s = 0usize;
        let mut i = 0;
        while i < terms.len() {
            s = s.saturating_add(terms[i]);
            i += 1;
        }
        s
    }

    /// `bytes` rounded up to [`REGION_ALIGN`], saturating.
    pub const fn pad(bytes: usize) -> usize {
        bytes.div_ceil(REGION_ALIGN).saturating_mul(REGION_ALIGN)
    }

    /// `bytes` if a slice can be that long (at most `isize::MAX`), else `None`.
    pub const fn fits(bytes: usize) -> Option<usize> {
        if bytes <= isize::MAX as usize {
            Some(bytes)
        } else {
            None
        }
    }
}

use size::{pad, prod, sum};

/// Stack bytes a firmware should give [`crate::register`] beside the arena: the Cortex-M
/// firmwares (`host-tests/firmware/`) measure the high-water mark of `speal-micro` on
/// thumbv7em-none-eabihf (about 94 KiB) and fail above this budget.
pub const STACK_BUDGET: usize = 128 * 1024;

/// The capacity of the `speal-micro` preset (microcontrollers): 2 048 points per cloud at
/// level 0, halving per level (an indoor fragment voxelised at 8 cm subsamples 3–4× per level),
/// its 16 skeleton points, worst-case correspondences.
pub const MICRO_CAPACITY: Capacity = {
    let mut c = Capacity::geometric(2048, 2);
    c.skeleton = 16;
    c
};

/// The largest inputs a workspace is planned for. Exceeding any of them at run time returns
/// [`Error::CapacityExceeded`] naming the resource; nothing is truncated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capacity {
    /// Input points per cloud (pyramid level 0).
    pub points: u32,
    /// Points per cloud at each level `s ≥ 1`; 0 means "as level s − 1" (grid subsampling never
    /// adds points, so the default is always safe). Entry 0 is ignored (it is `points`).
    pub level_points: [u32; MAX_STAGES],
    /// Skeleton points per cloud; must be at least the model's N_s.
    pub skeleton: u32,
    /// Dense output correspondences; 0 means the model's exact worst case: `N_c · K · topk`
    /// with the mutual test, `N_c · min(K², 2·K·topk)` without.
    pub correspondences: u32,
}

impl Capacity {
    /// `points` per cloud at every level, 64 skeleton points, worst-case correspondences.
    pub const fn for_points(points: u32) -> Capacity {
        Capacity {
            points,
            level_points: [0; MAX_STAGES],
            skeleton: 64,
            correspondences: 0,
        }
    }

    /// `points` per cloud at level 0 and `⌈points / divisor^s⌉` at level s — a planning rule for
    /// real scans (grid subsampling with a doubling voxel removes more than half the points per
    /// level on LiDAR and RGB-D data: 2.5–3.7× on the shared benchmark and 3DMatch pairs). An input
    /// that subsamples less is refused with `CapacityExceeded { LevelPoints(s) }`, never truncated.
    pub const fn geometric(points: u32, divisor: u32) -> Capacity {
        let mut c = Capacity::for_points(points);
        let d = if divisor == 0 { 1 } else { divisor as u64 };
        let mut den = 1u64;
        let mut s = 1;
        while s < MAX_STAGES {
            den = den.saturating_mul(d);
            let n = (points as u64).div_ceil(den);
            c.level_points[s] = if n == 0 { 1 } else { n as u32 };
            s += 1;
        }
        c
    }

    /// `points` per cloud at level 0 and `⌈n_{s−1} · den/num⌉` at level s: the planning rule
    /// [`geometric`](Self::geometric) with a rational divisor `num/den` (≥ 1; anything else is
    /// read as 1). At 5/2 it holds the
    /// subsampling measured on the shared KITTI benchmark pair (2.27–2.64× per level, 37.9×
    /// from level 0 to 4, against 39.1× planned).
    pub const fn geometric_ratio(points: u32, num: u32, den: u32) -> Capacity {
        let mut c = Capacity::for_points(points);
        let (num, den) = if num == 0 || den == 0 || num < den {
            (1u64, 1u64)
        } else {
            (num as u64, den as u64)
        };
        // n_s = ⌈n_{s−1} · den / num⌉: rounding up at every level only adds room.
        let mut n = points as u64;
        let mut s = 1;
        while s < MAX_STAGES {
            n = n.saturating_mul(den).div_ceil(num);
            c.level_points[s] = if n == 0 { 1 } else { n as u32 };
            s += 1;
        }
        c
    }

    /// The same capacity with level `s` capped at `n` points per cloud.
    pub const fn with_level(mut self, s: usize, n: u32) -> Capacity {
        if s < MAX_STAGES {
            self.level_points[s] = n;
        }
        self
    }

    /// Points per cloud at level `s`, with the "as the previous level" rule applied.
    pub const fn level(&self, s: usize) -> u32 {
        let mut n = self.points;
        let mut i = 1;
        while i <= s && i < MAX_STAGES {
            if self.level_points[i] != 0 {
                n = self.level_points[i];
            }
            i += 1;
        }
        n
    }

    /// Superpoints per cloud (the coarsest level).
    pub const fn superpoints(&self, config: &ModelConfig) -> u32 {
        self.level(config.num_stages() - 1)
    }

    /// Dense correspondences, with the worst-case rule applied.
    pub const fn correspondences(&self, config: &ModelConfig) -> u32 {
        if self.correspondences != 0 {
            return self.correspondences;
        }
        let n = config.matching.num_correspondences as u32;
        let k = config.matching.num_points_in_patch as u32;
        let topk = config.registration.topk as u32;
        let top = if topk < k { topk } else { k };
        // Facts §5.4: the mutual test keeps at most `top` per row; without it a pair is kept
        // when it is in its row's or its column's top-k: at most `2·K·top`, and `K·K`.
        let per_pair = if config.registration.mutual {
            k.saturating_mul(top)
        } else {
            let union = k.saturating_mul(top).saturating_mul(2);
            let all = k.saturating_mul(k);
            if union < all { union } else { all }
        };
        n.saturating_mul(per_pair)
    }

    /// Checks the capacity against itself and the model, and that its workspace fits in the
    /// address space ([`Error::WorkspaceTooLarge`] otherwise, see [`checked_workspace_bytes`]).
    pub fn validate(&self, config: &ModelConfig) -> Result<()> {
        if self.points == 0 {
            return Err(Error::InvalidCapacity { field: "points" });
        }
        for s in 1..config.num_stages() {
            if self.level(s) > self.level(s - 1) {
                return Err(Error::InvalidCapacity {
                    field: "level_points",
                });
            }
        }
        if config.has_skeleton() && self.skeleton < config.skeleton.num_skeleton as u32 {
            return Err(Error::CapacityExceeded {
                what: Resource::SkeletonPoints,
                needed: config.skeleton.num_skeleton as u64,
                capacity: self.skeleton as u64,
            });
        }
        if checked_workspace_bytes(config, self).is_none() {
            return Err(Error::WorkspaceTooLarge);
        }
        Ok(())
    }
}

/// What a region is for, as `speal info` groups them. When it is live is
/// [`Region::first`]..=[`Region::last`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Phase {
    /// Live for the whole call: the pyramid's points and the backbone's two outputs.
    #[default]
    Kept,
    /// The pyramid's neighbour tables and scratch and the backbone's working buffers, each
    /// live for the steps that use it.
    Backbone,
    /// The SEM, transformer, matching and registration regions (the last step).
    Head,
}

/// One region of the arena.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    /// What the region holds, e.g. `pyramid.neighbors`.
    pub name: &'static str,
    /// Pyramid level the region belongs to, if any.
    pub level: Option<u8>,
    /// Size in bytes (before alignment padding).
    pub bytes: usize,
    /// What the region is for (set by [`region`]; stage plans leave the default).
    pub phase: Phase,
    /// First step of [`crate::backbone::layout`] it is live at (set by [`region`]).
    pub first: u16,
    /// Last step it is live at.
    pub last: u16,
}

impl Region {
    /// A region of the default phase.
    pub const fn new(name: &'static str, level: Option<u8>, bytes: usize) -> Region {
        Region {
            name,
            level,
            bytes,
            phase: Phase::Kept,
            first: 0,
            last: u16::MAX,
        }
    }

    /// The same region in `phase`, live at steps `first..=last`.
    pub const fn live(mut self, phase: Phase, first: u16, last: u16) -> Region {
        self.phase = phase;
        self.first = first;
        self.last = last;
        self
    }

    /// Whether both are live at some step.
    pub const fn meets(&self, other: &Region) -> bool {
        self.first <= other.last && other.first <= self.last
    }

    /// Size padded to [`REGION_ALIGN`] (saturating, [`size::pad`]).
    pub const fn padded(&self) -> usize {
        pad(self.bytes)
    }
}

/// The `i`-th entry of a stage plan's `(name, bytes)` list as a level-less [`Region`], or
/// `None` past the end: the shape every stage's `plan::region` returns.
pub const fn listed(list: &[(&'static str, usize)], i: usize) -> Option<Region> {
    if i < list.len() {
        Some(Region::new(list[i].0, None, list[i].1))
    } else {
        None
    }
}

const fn r(name: &'static str, level: usize, bytes: usize) -> Region {
    Region::new(name, Some(level as u8), bytes)
}

/// Stacked rows (ref + src) at level `s`.
const fn rows(cap: &Capacity, s: usize) -> usize {
    prod(&[2, cap.level(s) as usize])
}

const F32: usize = 4;
const IDX: usize = core::mem::size_of::<Index>();

/// Bytes of all regions a stage plan lists, each padded to [`REGION_ALIGN`], saturating
/// (`const`: function pointers cannot be called there, so each plan expands this).
macro_rules! plan_bytes {
    ($plan:path, $config:expr, $cap:expr) => {{
        let mut total: usize = 0;
        let mut i = 0;
        while let Some(reg) = $plan($config, $cap, i) {
            total = total.saturating_add(reg.padded());
            i += 1;
        }
        total
    }};
}
pub(crate) use plan_bytes;

/// The `i`-th region of the pyramid alone (what [`crate::pyramid::build`] takes, in its
/// order), or `None` past the last.
///
/// Order: stacked input; per level ≥ 1 the stacked points; per level the neighbour tables
/// (facts §1.4: `neighbors[s]`, `subsampling[s]`, `upsampling[s]` for s ≥ 1; `upsampling[0]`
/// is never used by the backbone and is not built); the pyramid scratch (sort entries, sorted
/// points and the candidate buffer of one cloud, see [`crate::pyramid::radius`]).
pub const fn pyramid_region(config: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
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
            prod(&[rows(cap, s), config.neighbor_limit(s), IDX]),
        ));
    }
    i -= l;
    if i < l - 1 {
        let s = i;
        return Some(r(
            "pyramid.subsampling",
            s,
            prod(&[rows(cap, s + 1), config.neighbor_limit(s), IDX]),
        ));
    }
    i -= l - 1;
    if i < l - 2 {
        let s = i + 1;
        return Some(r(
            "pyramid.upsampling",
            s,
            prod(&[rows(cap, s), config.neighbor_limit(s + 1), IDX]),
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

/// Bytes of the pyramid's points (the input and levels 1..L), each padded: the start of the
/// arena, live for the whole call.
const fn points_bytes(config: &ModelConfig, cap: &Capacity) -> usize {
    let mut total = 0;
    let mut i = 0;
    while i < config.num_stages() {
        if let Some(reg) = pyramid_region(config, cap, i) {
            total = sum(&[total, reg.padded()]);
        }
        i += 1;
    }
    total
}

/// Bytes of the head's regions, each padded ([`head_region`]).
const fn head_bytes(config: &ModelConfig, cap: &Capacity) -> usize {
    plan_bytes!(head_region, config, cap)
}

/// The static plan of everything after the pyramid's points ([`crate::backbone::layout`]):
/// the per-level tables, the backbone's buffers and the head, each live for its steps.
pub const fn plan(config: &ModelConfig, cap: &Capacity) -> crate::backbone::layout::Plan {
    crate::backbone::layout::Plan::new(config, cap, head_bytes(config, cap), true)
}

/// The `i`-th region of the workspace of [`crate::register`] for (`config`, `cap`), or `None`
/// past the last.
///
/// Order: the pyramid's points ([`pyramid_region`] 0..L, live for the whole call); the buffers
/// of [`plan`] in its list order, the head buffer expanded into the regions of the SEM,
/// transformer, matching and registration ([`crate::skeleton::plan::region`],
/// [`crate::transformer::plan::region`], [`crate::matching::plan::region`],
/// [`crate::registration::plan::region`]), which those stages take in that order.
pub const fn region(config: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    let l = config.num_stages();
    let end = crate::backbone::layout::head_step(config);
    if i < l {
        return match pyramid_region(config, cap, i) {
            Some(reg) => Some(reg.live(Phase::Kept, 0, end)),
            None => None,
        };
    }
    let i = i - l;
    let p = plan(config, cap);
    // Plan buffers before the head keep their list index; the head is the last.
    let buffers = p.len() - 1;
    if i < buffers {
        return match p.get(i) {
            Some(b) => Some(plan_region(&b, l)),
            None => None,
        };
    }
    match head_region(config, cap, i - buffers) {
        Some(reg) => Some(reg.live(Phase::Head, end, end)),
        None => None,
    }
}

/// The region of plan buffer `b`.
const fn plan_region(b: &crate::backbone::layout::Buffer, l: usize) -> Region {
    use crate::backbone::layout::Kind;
    let phase = match b.kind {
        Kind::Features(s) if s == 1 || s as usize == l - 1 => Phase::Kept,
        Kind::Head => Phase::Head,
        _ => Phase::Backbone,
    };
    Region::new(b.kind.name(), b.kind.level(), b.bytes).live(phase, b.first, b.last)
}

/// Region `i` of the stages after the backbone, in pipeline order: skeleton, transformer,
/// matching, registration (each lists a fixed number of regions, its `REGIONS`).
const fn head_region(config: &ModelConfig, cap: &Capacity, i: usize) -> Option<Region> {
    use crate::{matching, registration, skeleton, transformer};
    let mut i = i;
    if i < skeleton::plan::REGIONS {
        return skeleton::plan::region(config, cap, i);
    }
    i -= skeleton::plan::REGIONS;
    if i < transformer::plan::REGIONS {
        return transformer::plan::region(config, cap, i);
    }
    i -= transformer::plan::REGIONS;
    if i < matching::plan::REGIONS {
        return matching::plan::region(config, cap, i);
    }
    i -= matching::plan::REGIONS;
    registration::plan::region(config, cap, i)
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

/// Exact arena bytes for (`config`, `cap`): the pyramid's points, then the static plan.
///
/// `usize::MAX` when the workspace does not fit in the address space (see [`size`]), so every
/// arena check fails; [`checked_workspace_bytes`] says so as `None`.
pub const fn workspace_bytes(config: &ModelConfig, cap: &Capacity) -> usize {
    sum(&[points_bytes(config, cap), plan(config, cap).bytes])
}

/// [`workspace_bytes`], or `None` when the workspace does not fit in the address space
/// (above `isize::MAX` bytes, the most a slice can hold): what [`Capacity::validate`]
/// refuses with [`Error::WorkspaceTooLarge`].
pub const fn checked_workspace_bytes(config: &ModelConfig, cap: &Capacity) -> Option<usize> {
    size::fits(workspace_bytes(config, cap))
}

/// Byte offset of region `i` in the arena (its start is [`REGION_ALIGN`]-aligned).
pub const fn region_offset(config: &ModelConfig, cap: &Capacity, i: usize) -> usize {
    let l = config.num_stages();
    if i < l {
        let mut off = 0;
        let mut j = 0;
        while j < i {
            if let Some(reg) = pyramid_region(config, cap, j) {
                off = sum(&[off, reg.padded()]);
            }
            j += 1;
        }
        return off;
    }
    let base = points_bytes(config, cap);
    let p = plan(config, cap);
    let buffers = p.len() - 1;
    let i = i - l;
    if i < buffers {
        return match p.get(i) {
            Some(b) => sum(&[base, b.offset]),
            None => workspace_bytes(config, cap),
        };
    }
    let head = match p.get(buffers) {
        Some(b) => b.offset,
        None => return workspace_bytes(config, cap),
    };
    let k = i - buffers;
    let mut off = sum(&[base, head]);
    let mut j = 0;
    while j < k {
        match head_region(config, cap, j) {
            Some(reg) => off = sum(&[off, reg.padded()]),
            None => return workspace_bytes(config, cap),
        }
        j += 1;
    }
    off
}

/// Iterates over the regions of (`config`, `cap`).
pub fn regions(config: &ModelConfig, cap: &Capacity) -> impl Iterator<Item = Region> {
    let config = *config;
    let cap = *cap;
    (0..).map_while(move |i| region(&config, &cap, i))
}

/// A byte arena with the alignment the engine prefers, sized at compile time; `const`
/// constructible so it can live in a `static`.
#[repr(C, align(64))]
#[derive(Debug)]
pub struct Arena<const N: usize> {
    bytes: [u8; N],
}

impl<const N: usize> Arena<N> {
    /// A zeroed arena.
    pub const fn new() -> Self {
        Arena { bytes: [0; N] }
    }

    /// The arena bytes.
    pub fn as_slice(&self) -> &[u8] {
        &self.bytes
    }

    /// The arena bytes, mutably (what the engine takes).
    pub fn as_mut_slice(&mut self) -> &mut [u8] {
        &mut self.bytes
    }
}

impl<const N: usize> Default for Arena<N> {
    fn default() -> Self {
        Self::new()
    }
}

/// A caller arena checked against a plan: large enough and aligned.
#[derive(Debug)]
pub struct Workspace<'w> {
    arena: &'w mut [u8],
    config: ModelConfig,
    cap: Capacity,
}

impl<'w> Workspace<'w> {
    /// Checks `arena` against the plan for (`config`, `cap`).
    pub fn new(arena: &'w mut [u8], config: &ModelConfig, cap: &Capacity) -> Result<Self> {
        config.validate()?;
        cap.validate(config)?;
        if !(arena.as_ptr() as usize).is_multiple_of(ARENA_ALIGN) {
            return Err(Error::MemoryMisaligned {
                required: ARENA_ALIGN as u32,
            });
        }
        let needed = workspace_bytes(config, cap);
        if arena.len() < needed {
            return Err(Error::CapacityExceeded {
                what: Resource::Bytes,
                needed: needed as u64,
                capacity: arena.len() as u64,
            });
        }
        Ok(Workspace {
            arena,
            config: *config,
            cap: *cap,
        })
    }

    /// The capacity this workspace was planned for.
    pub fn capacity(&self) -> &Capacity {
        &self.cap
    }

    /// Bytes of region `i` (without padding), mutably; `None` past the last region.
    pub fn region_mut(&mut self, i: usize) -> Option<&mut [u8]> {
        let reg = region(&self.config, &self.cap, i)?;
        let off = region_offset(&self.config, &self.cap, i);
        self.arena.get_mut(off..off.saturating_add(reg.bytes))
    }
}

/// Hands out consecutive regions of an arena, each [`REGION_ALIGN`]-aligned, as typed slices
/// that live as long as the arena borrow. Stages take their regions in the order of
/// [`region`], so what they take matches the size query exactly.
#[derive(Debug)]
pub struct Carver<'w> {
    rest: &'w mut [u8],
    offset: usize,
}

impl<'w> Carver<'w> {
    /// Starts at the beginning of `arena` (which must be [`ARENA_ALIGN`]-aligned).
    pub fn new(arena: &'w mut [u8]) -> Result<Self> {
        if !(arena.as_ptr() as usize).is_multiple_of(ARENA_ALIGN) {
            return Err(Error::MemoryMisaligned {
                required: ARENA_ALIGN as u32,
            });
        }
        Ok(Carver {
            rest: arena,
            offset: 0,
        })
    }

    /// A carver over the rest of this one's arena, for regions that die before this carver
    /// hands out more: what it hands out borrows `self`, so once it is dropped the same bytes
    /// are handed out again.
    pub fn scope(&mut self) -> Carver<'_> {
        Carver {
            rest: &mut *self.rest,
            offset: self.offset,
        }
    }

    /// Bytes handed out so far, padding included.
    pub fn offset(&self) -> usize {
        self.offset
    }

    /// The next `count` bytes as they are (not zeroed): for a planned arena whose buffers are
    /// zeroed on first use ([`crate::backbone::layout::Steps`]).
    pub fn take_bytes(&mut self, count: usize) -> Result<&'w mut [u8]> {
        let padded = pad(count);
        if self.rest.len() < count {
            return Err(Error::CapacityExceeded {
                what: Resource::Bytes,
                needed: self.offset.saturating_add(padded) as u64,
                capacity: (self.offset + self.rest.len()) as u64,
            });
        }
        let rest = core::mem::take(&mut self.rest);
        let (head, tail) = rest.split_at_mut(count);
        self.rest = match tail.len().checked_sub(padded - count) {
            Some(_) => &mut tail[padded - count..],
            None => &mut [],
        };
        self.offset = self.offset.saturating_add(padded);
        Ok(head)
    }

    /// The next region, `count` elements of `T`, zeroed. Fails with
    /// [`Error::CapacityExceeded`] (resource [`Resource::Bytes`]) when the arena is too short.
    pub fn take<T: bytemuck::Pod>(&mut self, count: usize) -> Result<&'w mut [T]> {
        let bytes =
            count
                .checked_mul(core::mem::size_of::<T>())
                .ok_or(Error::CapacityExceeded {
                    what: Resource::Bytes,
                    needed: u64::MAX,
                    capacity: self.rest.len() as u64,
                })?;
        let padded = pad(bytes);
        let short = Error::CapacityExceeded {
            what: Resource::Bytes,
            needed: self.offset.saturating_add(padded) as u64,
            capacity: (self.offset + self.rest.len()) as u64,
        };
        if self.rest.len() < bytes {
            return Err(short);
        }
        let rest = core::mem::take(&mut self.rest);
        let (head, tail) = rest.split_at_mut(bytes);
        self.rest = match tail.len().checked_sub(padded - bytes) {
            Some(_) => &mut tail[padded - bytes..],
            None => &mut [],
        };
        self.offset = self.offset.saturating_add(padded);
        head.fill(0);
        bytemuck::try_cast_slice_mut(head).map_err(|_| Error::MemoryMisaligned {
            required: core::mem::align_of::<T>() as u32,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;

    #[test]
    fn size_arithmetic_saturates() {
        assert_eq!(size::prod(&[2, 3, 4]), 24);
        assert_eq!(size::prod(&[]), 1);
        assert_eq!(size::prod(&[usize::MAX, 2]), usize::MAX);
        assert_eq!(size::prod(&[usize::MAX, 0]), 0);
        assert_eq!(size::sum(&[usize::MAX - 1, 2]), usize::MAX);
        assert_eq!(size::pad(65), 128);
        assert_eq!(size::pad(0), 0);
        // `div_ceil(64) * 64` of these wraps to 0 without saturation.
        assert_eq!(size::pad(usize::MAX), usize::MAX);
        assert_eq!(size::pad(usize::MAX - 62), usize::MAX);
        assert_eq!(size::fits(isize::MAX as usize), Some(isize::MAX as usize));
        assert_eq!(size::fits(isize::MAX as usize + 1), None);
    }

    /// The byte counts of every preset at two planning capacities, as before the sizes
    /// saturated (and the same on 32- and 64-bit targets).
    #[test]
    fn realistic_workspace_bytes_are_unchanged() {
        let flat = Capacity::for_points(20_000);
        let lidar = Capacity::geometric_ratio(20_000, 5, 2);
        let pinned: [(Preset, usize, usize); 10] = [
            (Preset::GeoTransformerKitti, 1_037_701_888, 62_838_016),
            (Preset::GeoTransformer3DMatch, 554_662_144, 57_523_200),
            (Preset::SpealKitti, 1_037_701_888, 64_230_656),
            (Preset::GeoTransformerKittiSmall, 278_153_536, 19_837_952),
            (Preset::GeoTransformer3DMatchSmall, 133_928_384, 16_822_784),
            (Preset::SpealKittiSmall, 274_422_400, 19_837_952),
            (Preset::SpealLidar, 279_693_568, 15_362_880),
            (Preset::GeoTransformerLidar, 284_510_528, 15_362_880),
            (Preset::SpealTiny, 147_025_088, 15_075_328),
            (Preset::SpealMicro, 118_908_096, 12_405_568),
        ];
        for (p, at_flat, at_lidar) in pinned {
            let c = p.config();
            let got = (
                checked_workspace_bytes(&c, &flat),
                checked_workspace_bytes(&c, &lidar),
            );
            assert_eq!(got, (Some(at_flat), Some(at_lidar)), "{}", p.name());
            assert_eq!(flat.validate(&c), Ok(()), "{}", p.name());
        }
        // Still a `const fn` within the compiler's evaluation budget (firmware sizes a static
        // arena with it), for the largest plans too.
        const LIDAR: Capacity = Capacity::geometric_ratio(20_000, 5, 2);
        const KITTI: usize = workspace_bytes(&Preset::SpealKitti.config(), &LIDAR);
        const SMALL: usize = workspace_bytes(&Preset::SpealKittiSmall.config(), &LIDAR);
        assert_eq!((KITTI, SMALL), (64_230_656, 19_837_952));
    }

    /// A capacity whose workspace exceeds the address space is refused with a typed error (on
    /// 32-bit targets the sizes used to wrap around): each target checks its own side.
    #[test]
    fn capacity_beyond_the_address_space_is_refused() {
        let kitti = Preset::GeoTransformerKitti.config();
        let dm = Preset::GeoTransformer3DMatch.config();
        let big = Capacity::for_points(100_000);
        let huge = Capacity {
            skeleton: u32::MAX,
            correspondences: u32::MAX,
            ..Capacity::for_points(u32::MAX)
        };
        let dense = Capacity {
            correspondences: u32::MAX,
            ..Capacity::for_points(2_000)
        };
        let mut empty = Arena::<0>::new();
        #[cfg(target_pointer_width = "64")]
        {
            assert_eq!(checked_workspace_bytes(&kitti, &big), Some(5_179_461_888));
            assert_eq!(checked_workspace_bytes(&dm, &big), Some(2_749_222_144));
            for p in Preset::ALL {
                let c = p.config();
                for cap in [huge, dense] {
                    let bytes = checked_workspace_bytes(&c, &cap);
                    assert!(bytes.is_some_and(|b| b > u32::MAX as usize), "{}", p.name());
                    assert_eq!(cap.validate(&c), Ok(()), "{}", p.name());
                }
            }
            assert_eq!(big.validate(&kitti), Ok(()));
            // No arena of that size: the length check refuses it.
            assert_eq!(
                Workspace::new(empty.as_mut_slice(), &kitti, &big).err(),
                Some(Error::CapacityExceeded {
                    what: Resource::Bytes,
                    needed: 5_179_461_888,
                    capacity: 0
                })
            );
        }
        #[cfg(target_pointer_width = "32")]
        {
            let refused = Err(Error::WorkspaceTooLarge);
            // Above 4 GiB: saturated.
            assert_eq!(workspace_bytes(&kitti, &big), usize::MAX);
            assert_eq!(checked_workspace_bytes(&kitti, &big), None);
            // Below 4 GiB but above `isize::MAX`: exact, and still no slice can hold it.
            assert_eq!(workspace_bytes(&dm, &big), 2_749_222_144);
            assert_eq!(checked_workspace_bytes(&dm, &big), None);
            for p in Preset::ALL {
                let c = p.config();
                for cap in [huge, dense] {
                    assert_eq!(workspace_bytes(&c, &cap), usize::MAX, "{}", p.name());
                    assert_eq!(checked_workspace_bytes(&c, &cap), None, "{}", p.name());
                    assert_eq!(cap.validate(&c), refused, "{}", p.name());
                }
            }
            assert_eq!(big.validate(&kitti), refused);
            assert_eq!(big.validate(&dm), refused);
            assert_eq!(
                Workspace::new(empty.as_mut_slice(), &kitti, &big).err(),
                Some(Error::WorkspaceTooLarge)
            );
        }
    }

    /// A saturated size fails every arena check and every carve, without a panic.
    #[test]
    fn saturated_sizes_never_pass_an_arena_check() {
        let c = Preset::SpealMicro.config();
        let cap = MICRO_CAPACITY;
        let p = crate::backbone::layout::Plan::new(&c, &cap, usize::MAX, true);
        assert_eq!(p.bytes, usize::MAX);
        let mut arena = Arena::<512>::new();
        let bytes = arena.as_mut_slice();
        assert!(crate::backbone::layout::Steps::new(&mut *bytes, p).is_err());
        let mut carver = Carver::new(bytes).unwrap();
        assert!(carver.take_bytes(usize::MAX).is_err());
        assert!(carver.take::<u64>(usize::MAX / 8).is_err());
        assert!(carver.take::<u64>(usize::MAX).is_err());
        assert_eq!(carver.offset(), 0);
    }

    #[test]
    fn workspace_too_large_says_what_to_do() {
        extern crate std;
        use std::string::ToString;
        let e = Error::WorkspaceTooLarge;
        assert_eq!(e.code(), 27);
        let text = e.to_string();
        assert!(text.contains("lower the capacity"), "{text}");
        assert!(
            text.contains(&std::format!("{}-bit", usize::BITS)),
            "{text}"
        );
    }
}
