//! The arena's mechanics, below every stage: capacities ([`Capacity`]), regions ([`Region`]),
//! the saturating size arithmetic ([`size`]) and the carver that hands regions out
//! ([`Carver`]). Each stage plans its own regions with these (`<stage>/plan.rs`);
//! [`crate::workspace`] composes the stages' plans into the whole workspace, above them all.

use crate::config::{MAX_STAGES, ModelConfig};
use crate::error::{Error, Resource, Result};

/// Alignment of every region inside the arena.
pub const REGION_ALIGN: usize = 64;
/// Alignment the arena's first byte must have.
pub const ARENA_ALIGN: usize = 8;

/// Typed view of an arena buffer's bytes; a misaligned buffer or a length that is not a
/// whole number of `T` is [`Error::MemoryMisaligned`].
pub fn typed<T: bytemuck::Pod>(bytes: &mut [u8]) -> Result<&mut [T]> {
    bytemuck::try_cast_slice_mut(bytes).map_err(|_| Error::MemoryMisaligned {
        required: core::mem::align_of::<T>() as u32,
    })
}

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

use size::pad;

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

    /// Checks the capacity against itself and the model: at least one point, no level above
    /// the previous one, room for the model's skeleton. [`Capacity::validate`] adds that the
    /// whole workspace fits in the address space.
    pub fn check(&self, config: &ModelConfig) -> Result<()> {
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
    /// What the region is for (set by [`crate::workspace::region`]; stage plans leave the default).
    pub phase: Phase,
    /// First step of [`crate::backbone::layout`] it is live at (set by [`crate::workspace::region`]).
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

/// Hands out consecutive regions of an arena, each [`REGION_ALIGN`]-aligned, as typed slices
/// that live as long as the arena borrow. Stages take their regions in the order of
/// [`crate::workspace::region`], so what they take matches the size query exactly.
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
