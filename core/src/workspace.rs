//! Static memory model: the whole workspace, composed above every stage from the stages' own
//! plans (`pyramid/plan.rs`, [`crate::backbone::layout`], `skeleton/`, `transformer/`,
//! `matching/`, `registration/plan.rs`); the mechanics they share (capacities, regions, the
//! saturating size arithmetic, the carver) are [`crate::arena`]'s, below them all, re-exported
//! here.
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

use crate::config::ModelConfig;
use crate::error::{Error, Resource, Result};
/// The pyramid's own plan ([`crate::pyramid::plan::region`]), the first regions of the workspace.
pub use crate::pyramid::plan::region as pyramid_region;

use crate::arena::plan_bytes;
use crate::arena::size::sum;
pub use crate::arena::{
    ARENA_ALIGN, Arena, Capacity, Carver, MICRO_CAPACITY, Phase, REGION_ALIGN, Region,
    STACK_BUDGET, listed, size,
};

impl Capacity {
    /// Checks the capacity against itself and the model ([`Capacity::check`]), and that its
    /// workspace fits in the address space ([`Error::WorkspaceTooLarge`] otherwise, see
    /// [`checked_workspace_bytes`]).
    pub fn validate(&self, config: &ModelConfig) -> Result<()> {
        self.check(config)?;
        if checked_workspace_bytes(config, self).is_none() {
            return Err(Error::WorkspaceTooLarge);
        }
        Ok(())
    }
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

    /// The byte counts of every preset at two planning capacities (the same on 32- and 64-bit
    /// targets; the GEMM's packing panels included).
    #[test]
    fn realistic_workspace_bytes_are_unchanged() {
        let flat = Capacity::for_points(20_000);
        let lidar = Capacity::geometric_ratio(20_000, 5, 2);
        let pinned: [(Preset, usize, usize); 10] = [
            (Preset::GeoTransformerKitti, 1_031_756_032, 60_945_664),
            (Preset::GeoTransformer3DMatch, 554_875_136, 55_874_816),
            (Preset::SpealKitti, 1_031_756_032, 60_945_664),
            (Preset::GeoTransformerKittiSmall, 263_534_848, 16_699_648),
            (Preset::GeoTransformer3DMatchSmall, 134_251_968, 15_503_808),
            (Preset::SpealKittiSmall, 263_534_848, 16_699_648),
            (Preset::SpealLidar, 274_254_848, 12_225_600),
            (Preset::GeoTransformerLidar, 274_254_848, 12_150_528),
            (Preset::SpealTiny, 139_124_928, 10_609_792),
            (Preset::SpealMicro, 119_393_472, 12_028_992),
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
        assert_eq!((KITTI, SMALL), (60_945_664, 16_699_648));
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
            assert_eq!(checked_workspace_bytes(&kitti, &big), Some(5_177_676_032));
            assert_eq!(checked_workspace_bytes(&dm, &big), Some(2_749_435_136));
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
                    needed: 5_177_676_032,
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
            assert_eq!(workspace_bytes(&dm, &big), 2_749_435_136);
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
