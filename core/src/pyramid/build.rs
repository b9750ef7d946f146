//! Building the whole pyramid of a cloud pair in workspace memory (facts §1.4, §8 items 14–17).
//!
//! * Level 0 is the stacked input, ref then src, copied into the `input.points` region.
//! * Level s ≥ 1 is the grid subsampling ([`super::grid`]) of level s − 1 of each cloud
//!   separately, with voxel `v·2^s` — cascaded, not from the input (facts §1.4).
//! * Per level: `neighbors[s]` (level s → level s, r_s, L_s); for s < L − 1
//!   `subsampling[s]` (level s+1 → level s, r_s, L_s); for 1 ≤ s < L − 1 `upsampling[s]`
//!   (level s → level s+1, r_{s+1}, L_{s+1}). `upsampling[0]` is never used by the backbone
//!   (facts §1.4) and is left empty (width 0), as the workspace plan does not size it.
//!
//! Regions are taken from the carver in exactly the order of
//! [`super::plan::region`]; [`region_count`] of them. [`crate::register`] takes
//! the points ([`carve_points`]) for the whole call and the tables and scratch from a carver
//! scope the backbone reuses ([`build_into`]).

use heapless::Vec;

use crate::arena::{Capacity, Carver};
use crate::config::{MAX_STAGES, ModelConfig};
use crate::error::{CloudId, Error, Resource, Result, Shortage};
use crate::input::{Point, validate_pair};
use crate::pyramid::grid::voxelize;
use crate::pyramid::plan::region as pyramid_region;
use crate::pyramid::radius::{RadiusScratch, radius_table_in};
use crate::pyramid::{Indices, Level, PyramidView, Table};

/// Number of workspace regions the pyramid takes: the input, L − 1 point levels,
/// L + (L − 1) + (L − 2) tables and 4 scratch regions.
pub const fn region_count(config: &ModelConfig) -> usize {
    let l = config.num_stages();
    1 + l.saturating_sub(1) + l + l.saturating_sub(1) + l.saturating_sub(2) + 4
}

/// Bytes of the pyramid's regions alone, each padded (the arena [`build`] needs).
pub const fn bytes(config: &ModelConfig, cap: &Capacity) -> usize {
    crate::arena::plan_bytes!(pyramid_region, config, cap)
}

/// Hands out the pyramid's regions in plan order, checking each against [`pyramid_region`].
struct Plan<'a, 'w> {
    config: &'a ModelConfig,
    cap: &'a Capacity,
    carver: &'a mut Carver<'w>,
    next: usize,
}

impl<'w> Plan<'_, 'w> {
    /// The next region, which the plan must call `name`, as a slice of `T`.
    fn take<T: bytemuck::Pod>(&mut self, name: &str) -> Result<&'w mut [T]> {
        let reg = pyramid_region(self.config, self.cap, self.next)
            .filter(|r| r.name == name)
            .ok_or(Error::InvalidCapacity {
                field: "workspace plan",
            })?;
        self.next += 1;
        self.carver.take::<T>(reg.bytes / core::mem::size_of::<T>())
    }
}

/// The carved point regions (input and levels 1..L), still writable.
#[derive(Debug)]
pub struct PointRegions<'w> {
    input: &'w mut [Point],
    points: Vec<&'w mut [Point], MAX_STAGES>,
}

/// The carved table and scratch regions, still writable.
struct Regions<'w> {
    neighbors: Vec<&'w mut [u8], MAX_STAGES>,
    subsampling: Vec<&'w mut [u8], MAX_STAGES>,
    upsampling: Vec<&'w mut [u8], MAX_STAGES>,
    voxel_keys: &'w mut [u64],
    scratch: RadiusScratch<'w>,
}

const STAGES: Error = Error::InvalidConfig {
    field: "backbone.num_stages",
};

/// Takes the input and point regions (the first L of [`pyramid_region`]).
pub fn carve_points<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    carver: &mut Carver<'w>,
) -> Result<PointRegions<'w>> {
    config.validate()?;
    let mut plan = Plan {
        config,
        cap,
        carver,
        next: 0,
    };
    let input = plan.take("input.points")?;
    let mut points = Vec::new();
    for _ in 1..config.num_stages() {
        points
            .push(plan.take("pyramid.points")?)
            .map_err(|_| STAGES)?;
    }
    Ok(PointRegions { input, points })
}

impl<'w> Regions<'w> {
    /// Takes the table and scratch regions, in the order of [`pyramid_region`].
    fn carve(config: &ModelConfig, cap: &Capacity, carver: &mut Carver<'w>) -> Result<Self> {
        let l = config.num_stages();
        let mut plan = Plan {
            config,
            cap,
            carver,
            next: l,
        };
        let mut neighbors = Vec::new();
        for _ in 0..l {
            neighbors
                .push(plan.take("pyramid.neighbors")?)
                .map_err(|_| STAGES)?;
        }
        let mut subsampling = Vec::new();
        for _ in 0..l - 1 {
            let t = plan.take("pyramid.subsampling")?;
            subsampling.push(t).map_err(|_| STAGES)?;
        }
        let mut upsampling = Vec::new();
        for _ in 1..l - 1 {
            let t = plan.take("pyramid.upsampling")?;
            upsampling.push(t).map_err(|_| STAGES)?;
        }
        let voxel_keys = plan.take("pyramid.scratch.keys")?;
        let queries = plan.take("pyramid.scratch.queries")?;
        let sorted = plan.take("pyramid.scratch.points")?;
        let candidates = plan.take("pyramid.scratch.candidates")?;
        Ok(Regions {
            neighbors,
            subsampling,
            upsampling,
            voxel_keys,
            scratch: RadiusScratch {
                supports: &mut [],
                points: sorted,
                queries,
                candidates,
            },
        })
    }
}

/// Copies the stacked input (ref then src) into `out`; level 0.
fn stack_input<'w>(out: &'w mut [Point], ref_points: &[Point], src_points: &[Point]) -> Level<'w> {
    let n_ref = ref_points.len().min(out.len());
    let n = (n_ref + src_points.len()).min(out.len());
    for (dst, src) in out.iter_mut().zip(ref_points.iter().chain(src_points)) {
        *dst = *src;
    }
    let out: &'w [Point] = out;
    Level {
        points: out.get(..n).unwrap_or(&[]),
        n_ref,
    }
}

/// Grid-subsamples one cloud into the front of `out`, failing before any write when the voxel
/// count exceeds `capacity` (facts §1.5).
fn subsample_cloud(
    cloud: &[Point],
    voxel: f32,
    keys: &mut [u64],
    out: &mut [Point],
    capacity: u32,
    level: usize,
) -> Result<usize> {
    let voxels = voxelize(cloud, voxel, keys)?;
    let n = voxels.len();
    if n as u64 > capacity as u64 || n > out.len() {
        return Err(Error::CapacityExceeded {
            what: Resource::LevelPoints(level as u8),
            needed: n as u64,
            capacity: capacity as u64,
        });
    }
    Ok(voxels.write_centroids(out))
}

/// Level `s` from level `s − 1`, each cloud separately, ref then src (facts §1.4).
fn subsample_level<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    s: usize,
    prev: Level<'_>,
    keys: &mut [u64],
    out: &'w mut [Point],
) -> Result<Level<'w>> {
    let (ref_prev, src_prev) = prev
        .points
        .split_at_checked(prev.n_ref)
        .unwrap_or((prev.points, &[]));
    let voxel = config.voxel_size(s);
    let capacity = cap.level(s);
    let n_ref = subsample_cloud(ref_prev, voxel, keys, out, capacity, s)?;
    let rest = out.get_mut(n_ref..).unwrap_or(&mut []);
    let n_src = subsample_cloud(src_prev, voxel, keys, rest, capacity, s)?;
    let out: &'w [Point] = out;
    Ok(Level {
        points: out.get(..n_ref + n_src).unwrap_or(&[]),
        n_ref,
    })
}

/// Checks both clouds of `level` for at least `needed` points.
fn require(level: &Level<'_>, what: Shortage, needed: u32) -> Result<()> {
    let counts = [
        (CloudId::Ref, level.n_ref),
        (CloudId::Src, level.points.len().saturating_sub(level.n_ref)),
    ];
    for (cloud, n) in counts {
        if (n as u64) < needed as u64 {
            return Err(Error::TooFewPoints {
                cloud,
                what,
                needed,
                found: n as u32,
            });
        }
    }
    Ok(())
}

/// Superpoints a cloud needs: `angle_k + 1` for the structure embedding's k-NN (facts §8
/// item 44), and `N_s` for a skeleton model (spec §2).
fn superpoints_needed(config: &ModelConfig) -> u32 {
    let k = config.transformer.angle_k as u32 + 1;
    if config.has_skeleton() {
        k.max(config.skeleton.num_skeleton as u32)
    } else {
        k
    }
}

/// Builds the pyramid of (`ref_points`, `src_points`) in the carver's arena (facts §1.4–1.6):
/// [`carve_points`] then [`build_into`] with the same carver.
///
/// Errors: the input checks of [`validate_pair`]; [`Error::CapacityExceeded`] with
/// [`Resource::LevelPoints`] when a level of a cloud has more points than `cap.level(s)`
/// (detected before anything is written past the region); [`Error::TooFewPoints`] with
/// [`Shortage::FinePoints`] when a cloud has fewer than K level-1 points and with
/// [`Shortage::Superpoints`] when it has fewer than [`superpoints_needed`] coarsest-level
/// points (facts §8 item 44); [`Error::CapacityExceeded`] ([`Resource::Bytes`]) when the
/// arena is shorter than the plan.
pub fn build<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    carver: &mut Carver<'w>,
    ref_points: &[Point],
    src_points: &[Point],
) -> Result<PyramidView<'w>> {
    let points = carve_points(config, cap, carver)?;
    Ok(build_into(config, cap, points, carver, ref_points, src_points)?.view)
}

/// The levels alone into `points` (from [`carve_points`]), with `voxel_keys` (the
/// `pyramid.scratch.keys` region) as scratch; the errors of [`build`]. The tables are built
/// where they are read ([`crate::backbone::run`]).
pub fn levels_into<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    points: PointRegions<'w>,
    voxel_keys: &mut [u64],
    ref_points: &[Point],
    src_points: &[Point],
) -> Result<Vec<Level<'w>, MAX_STAGES>> {
    config.validate()?;
    cap.check(config)?;
    validate_pair(config, cap, ref_points, src_points)?;
    let l = config.num_stages();
    let PointRegions { input, points } = points;
    let mut levels: Vec<Level<'w>, MAX_STAGES> = Vec::new();
    let level0 = stack_input(input, ref_points, src_points);
    levels.push(level0).map_err(|_| STAGES)?;
    for (s, out) in (1..l).zip(points) {
        let prev = *levels.last().ok_or(STAGES)?;
        let level = subsample_level(config, cap, s, prev, voxel_keys, out)?;
        if s == 1 {
            let k = config.matching.num_points_in_patch as u32;
            require(&level, Shortage::FinePoints, k)?;
        }
        if s == l - 1 {
            require(&level, Shortage::Superpoints, superpoints_needed(config))?;
        }
        levels.push(level).map_err(|_| STAGES)?;
    }
    Ok(levels)
}

/// A built pyramid: the levels, which live as long as their point regions, and the view with
/// the tables, which lives as long as the table regions.
#[derive(Debug, Clone)]
pub struct Built<'w, 's> {
    /// Levels 0..L.
    pub levels: Vec<Level<'w>, MAX_STAGES>,
    /// The whole pyramid.
    pub view: PyramidView<'s>,
}

/// Builds the pyramid into `points` (from [`carve_points`]) with the tables and scratch taken
/// from `scratch`; the errors of [`build`].
pub fn build_into<'w: 's, 's>(
    config: &ModelConfig,
    cap: &Capacity,
    points: PointRegions<'w>,
    scratch: &mut Carver<'s>,
    ref_points: &[Point],
    src_points: &[Point],
) -> Result<Built<'w, 's>> {
    config.validate()?;
    cap.check(config)?;
    validate_pair(config, cap, ref_points, src_points)?;
    let Regions {
        neighbors,
        subsampling,
        upsampling,
        voxel_keys,
        scratch: mut radius,
    } = Regions::carve(config, cap, scratch)?;
    let levels = levels_into(config, cap, points, voxel_keys, ref_points, src_points)?;

    // The voxel keys and the radius search's support entries share one region.
    radius.supports = voxel_keys;
    let mut view = PyramidView::default();
    for lv in &levels {
        view.levels.push(*lv).map_err(|_| STAGES)?;
    }
    let level = |s: usize| levels.get(s).copied().ok_or(STAGES);
    for (s, out) in neighbors.into_iter().enumerate() {
        let lv = level(s)?;
        let r = config.radius(s);
        let t = radius_table_in(lv, lv, r, config.neighbor_limit(s), out, &mut radius)?;
        view.neighbors.push(t).map_err(|_| STAGES)?;
    }
    for (s, out) in subsampling.into_iter().enumerate() {
        let (q, sup) = (level(s + 1)?, level(s)?);
        let r = config.radius(s);
        let t = radius_table_in(q, sup, r, config.neighbor_limit(s), out, &mut radius)?;
        view.subsampling.push(t).map_err(|_| STAGES)?;
    }
    let unused = Table {
        indices: Indices::U32(&[]),
        width: 0,
        pad: level(1)?.points.len() as u32,
    };
    view.upsampling.push(unused).map_err(|_| STAGES)?;
    for (s, out) in (1..).zip(upsampling) {
        let (q, sup) = (level(s)?, level(s + 1)?);
        let r = config.radius(s + 1);
        let limit = config.neighbor_limit(s + 1);
        let t = radius_table_in(q, sup, r, limit, out, &mut radius)?;
        view.upsampling.push(t).map_err(|_| STAGES)?;
    }
    Ok(Built { levels, view })
}
