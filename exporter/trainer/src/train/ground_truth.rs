//! Ground truth of a training pair (facts §6.1–§6.2, spec §5), in plain Rust on f32 points:
//! the overlap of every patch pair under the ground-truth transform, for the superpoint
//! patches (point-to-node partition, facts §5.2) and the skeleton patches (the `K` nearest
//! fine points, spec §4), and the ground-truth-sampled pairs fed to point matching.
//!
//! Nothing here is differentiable; the patches come from [`crate::reference::matching`], run on
//! the plain device.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng as StdRng;
use speal_core::input::Point;
use speal_core::transformer::geometry::{expanded_sq_distance, sq_norms};
use speal_exporter::geometry::{Matrix4, apply_f32};

use crate::reference::matching::{nearest_fine_points, partition};
use crate::reference::{ReferenceError, plain_device};

/// Most skeleton pairs fed to point matching (spec §5).
pub const SKELETON_TARGETS: usize = 32;

/// Errors of the ground truth.
#[derive(Debug, thiserror::Error)]
pub enum GroundTruthError {
    /// The inputs are inconsistent or not finite.
    #[error("ground truth: {0}")]
    Input(String),
    /// The patches could not be built.
    #[error("ground-truth patches: {0}")]
    Patches(#[from] ReferenceError),
}

/// Result of this module.
pub type Result<T> = std::result::Result<T, GroundTruthError>;

fn input(msg: String) -> GroundTruthError {
    GroundTruthError::Input(msg)
}

/// The patches of one cloud: `centres.len() × k` indices into `fine`, row-major, where an
/// index `≥ fine.len()` marks an invalid (padded) slot (facts §5.2).
#[derive(Debug, Clone, Copy)]
pub struct Patches<'a> {
    /// Patch centres (nodes or skeleton points).
    pub centres: &'a [Point],
    /// The cloud's fine points.
    pub fine: &'a [Point],
    /// Patch slots, `centres × k`.
    pub knn: &'a [u32],
    /// Patch size `K`.
    pub k: usize,
}

impl Patches<'_> {
    /// The valid points of patch `m`.
    fn points(&self, m: usize) -> impl Iterator<Item = Point> + '_ {
        self.knn[m * self.k..(m + 1) * self.k]
            .iter()
            .filter_map(|&j| self.fine.get(j as usize).copied())
    }

    fn check(&self, what: &str) -> Result<()> {
        if self.knn.len() != self.centres.len() * self.k {
            return Err(input(format!(
                "{what}: {} patch slots for {} centres of {} points",
                self.knn.len(),
                self.centres.len(),
                self.k
            )));
        }
        for (name, pts) in [("centre", self.centres), ("fine point", self.fine)] {
            if let Some(i) = pts.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
                return Err(input(format!("{what}: {name} {i} is not finite")));
            }
        }
        Ok(())
    }
}

/// Ground-truth patch pairs (facts §6.2): `(ref, src)` centre indices with their overlap.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Correspondences {
    /// Ref centre of each pair.
    pub ref_index: Vec<u32>,
    /// Src centre of each pair.
    pub src_index: Vec<u32>,
    /// Overlap of each pair, in `(0, 1]`.
    pub overlap: Vec<f32>,
}

impl Correspondences {
    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.overlap.len()
    }

    /// Whether there is no pair.
    pub fn is_empty(&self) -> bool {
        self.overlap.is_empty()
    }

    /// The pairs at `positions`, in that order.
    fn subset(&self, positions: &[usize]) -> Self {
        Self {
            ref_index: positions.iter().map(|&p| self.ref_index[p]).collect(),
            src_index: positions.iter().map(|&p| self.src_index[p]).collect(),
            overlap: positions.iter().map(|&p| self.overlap[p]).collect(),
        }
    }
}

/// Patch radius ρ_m = max over the valid points of patch `m` of their distance to the centre
/// (0 for an empty patch).
fn patch_radius(patches: &Patches<'_>, m: usize) -> f32 {
    let c = patches.centres[m];
    patches
        .points(m)
        .map(|p| {
            let d: [f32; 3] = std::array::from_fn(|i| p[i] - c[i]);
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        })
        .fold(0.0, f32::max)
}

/// `get_node_correspondences` (facts §6.2) of `reference` against `source` under `transform`
/// (src into ref): src centres and patch points moved by the transform; candidate pairs of
/// non-empty patches with `ρ_a + ρ_b + r − ‖n_a − T n_b‖ > 0`; point pairs matched when the
/// expanded squared distance is `< r²`; overlap = the mean of the matched fraction of the
/// valid ref points and that of the valid src points; the pairs with overlap `> 0` in
/// row-major `(ref, src)` order.
pub fn patch_overlaps(
    reference: Patches<'_>,
    source: Patches<'_>,
    transform: &Matrix4,
    radius: f32,
) -> Result<Correspondences> {
    reference.check("ref patches")?;
    source.check("src patches")?;
    if !transform.iter().flatten().all(|v| v.is_finite()) {
        return Err(input("the ground-truth transform is not finite".into()));
    }
    if !(radius.is_finite() && radius > 0.0) {
        return Err(input(format!("matching radius {radius} is not positive")));
    }
    // Each patch's valid points (src ones transformed), their squared norms and radius.
    struct Side {
        centres: Vec<Point>,
        centre_norms: Vec<f32>,
        points: Vec<Vec<Point>>,
        norms: Vec<Vec<f32>>,
        radii: Vec<f32>,
    }
    let side = |p: &Patches<'_>, moved: bool| -> Side {
        let mv = |q: Point| if moved { apply_f32(transform, q) } else { q };
        let centres: Vec<Point> = p.centres.iter().map(|&c| mv(c)).collect();
        let mut centre_norms = vec![0.0; centres.len()];
        sq_norms(&centres, &mut centre_norms);
        let points: Vec<Vec<Point>> = (0..p.centres.len())
            .map(|m| p.points(m).map(mv).collect())
            .collect();
        let norms = points
            .iter()
            .map(|pts: &Vec<Point>| {
                let mut n = vec![0.0; pts.len()];
                sq_norms(pts, &mut n);
                n
            })
            .collect();
        let radii = (0..p.centres.len()).map(|m| patch_radius(p, m)).collect();
        Side {
            centres,
            centre_norms,
            points,
            norms,
            radii,
        }
    };
    let (a, b) = (side(&reference, false), side(&source, true));
    let r2 = radius * radius;
    let mut out = Correspondences::default();
    let mut src_hit: Vec<bool> = Vec::new();
    for i in 0..a.centres.len() {
        if a.points[i].is_empty() {
            continue;
        }
        for j in 0..b.centres.len() {
            if b.points[j].is_empty() {
                continue;
            }
            let gap = expanded_sq_distance(
                &a.centres[i],
                &b.centres[j],
                a.centre_norms[i],
                b.centre_norms[j],
            )
            .sqrt();
            if a.radii[i] + b.radii[j] + radius - gap <= 0.0 {
                continue;
            }
            src_hit.clear();
            src_hit.resize(b.points[j].len(), false);
            let mut ref_matched = 0usize;
            for (x, &xx) in a.points[i].iter().zip(&a.norms[i]) {
                let mut hit = false;
                for ((y, &yy), h) in b.points[j].iter().zip(&b.norms[j]).zip(&mut src_hit) {
                    if expanded_sq_distance(x, y, xx, yy) < r2 {
                        hit = true;
                        *h = true;
                    }
                }
                ref_matched += usize::from(hit);
            }
            let src_matched = src_hit.iter().filter(|&&h| h).count();
            let overlap = 0.5
                * (ref_matched as f32 / a.points[i].len() as f32
                    + src_matched as f32 / b.points[j].len() as f32);
            if overlap > 0.0 {
                out.ref_index.push(i as u32);
                out.src_index.push(j as u32);
                out.overlap.push(overlap);
            }
        }
    }
    Ok(out)
}

/// One cloud of a training pair: fine points, superpoints (coarse nodes) and, for SPEAL, the
/// skeleton points.
#[derive(Debug, Clone, Copy)]
pub struct GroundTruthCloud<'a> {
    /// Fine points (the level patches are drawn from).
    pub fine: &'a [Point],
    /// Coarse nodes (superpoints).
    pub nodes: &'a [Point],
    /// Skeleton points (empty without a skeleton branch).
    pub skeleton: &'a [Point],
}

/// The patches of one cloud: the point-to-node partition (facts §5.2) and the skeleton
/// patches (spec §4), `centres × K` each.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CloudPatches {
    /// Superpoint patches.
    pub nodes: Vec<u32>,
    /// Skeleton patches.
    pub skeleton: Vec<u32>,
}

/// Builds both kinds of patches of `cloud` with patch size `k` (on the plain device).
pub fn cloud_patches(cloud: &GroundTruthCloud<'_>, k: usize) -> Result<CloudPatches> {
    let device = plain_device();
    let nodes = partition(cloud.fine, cloud.nodes, k, &device)?.knn;
    if cloud
        .skeleton
        .iter()
        .any(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(input("a skeleton point is not finite".into()));
    }
    let skeleton = nearest_fine_points(cloud.fine, cloud.skeleton, k, &device)?;
    Ok(CloudPatches { nodes, skeleton })
}

/// The ground truth of a pair: the patches of both clouds and the GT pairs of both kinds.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Patches of `[ref, src]`.
    pub patches: [CloudPatches; 2],
    /// GT superpoint pairs (facts §6.2).
    pub nodes: Correspondences,
    /// GT skeleton pairs (spec §5).
    pub skeleton: Correspondences,
}

/// Computes [`GroundTruth`] of `[ref, src]` with patch size `k`, the transform mapping src into
/// ref and the matching radius `r` (`ground_truth_matching_radius`).
pub fn ground_truth(
    clouds: [GroundTruthCloud<'_>; 2],
    k: usize,
    transform: &Matrix4,
    radius: f32,
) -> Result<GroundTruth> {
    let [r, s] = clouds;
    let patches = [cloud_patches(&r, k)?, cloud_patches(&s, k)?];
    fn side<'a>(
        c: &GroundTruthCloud<'a>,
        centres: &'a [Point],
        knn: &'a [u32],
        k: usize,
    ) -> Patches<'a> {
        Patches {
            centres,
            fine: c.fine,
            knn,
            k,
        }
    }
    let nodes = patch_overlaps(
        side(&r, r.nodes, &patches[0].nodes, k),
        side(&s, s.nodes, &patches[1].nodes, k),
        transform,
        radius,
    )?;
    let skeleton = patch_overlaps(
        side(&r, r.skeleton, &patches[0].skeleton, k),
        side(&s, s.skeleton, &patches[1].skeleton, k),
        transform,
        radius,
    )?;
    Ok(GroundTruth {
        patches,
        nodes,
        skeleton,
    })
}

/// SuperPointTargetGenerator (facts §6.1): the pairs with overlap `> threshold`; when more
/// than `cap` remain, `cap` of them drawn uniformly without replacement by an RNG seeded with
/// `seed` (deterministic per seed). The kept pairs stay in their row-major order.
pub fn sample_targets(
    gt: &Correspondences,
    threshold: f32,
    cap: usize,
    seed: u64,
) -> Correspondences {
    let mut kept: Vec<usize> = (0..gt.len())
        .filter(|&p| gt.overlap[p] > threshold)
        .collect();
    if kept.len() > cap {
        let mut rng = StdRng::seed_from_u64(seed);
        let (chosen, _) = kept.partial_shuffle(&mut rng, cap);
        let mut chosen = chosen.to_vec();
        chosen.sort_unstable();
        kept = chosen;
    }
    gt.subset(&kept)
}

/// The GT-sampled patch pairs of a training step (facts §6.1, spec §5): up to
/// `config.training.num_targets` superpoint pairs and up to [`SKELETON_TARGETS`] skeleton pairs
/// with overlap `> config.training.overlap_threshold` (the two draws seeded `seed` and
/// `seed + 1`).
pub fn sample_pairs(
    config: &speal_core::ModelConfig,
    gt: &GroundTruth,
    seed: u64,
) -> (Correspondences, Correspondences) {
    let t = config.training.overlap_threshold;
    (
        sample_targets(&gt.nodes, t, usize::from(config.training.num_targets), seed),
        sample_targets(&gt.skeleton, t, SKELETON_TARGETS, seed.wrapping_add(1)),
    )
}

/// The patch slots of a point-matching batch (`P × K` per side, `[ref, src]`): the sampled
/// superpoint pairs `nodes` first, then the sampled skeleton pairs `skeleton`, gathered from
/// the patches of `gt` (patch size `k`). Errors on a pair outside the patches.
pub fn batch_patches(
    gt: &GroundTruth,
    nodes: &Correspondences,
    skeleton: &Correspondences,
    k: usize,
) -> Result<[Vec<u32>; 2]> {
    let mut out = [Vec::new(), Vec::new()];
    for (pairs, kind) in [(nodes, 0), (skeleton, 1)] {
        for (&i, &j) in pairs.ref_index.iter().zip(&pairs.src_index) {
            for (side, c) in [(0, i), (1, j)] {
                let table = if kind == 0 {
                    &gt.patches[side].nodes
                } else {
                    &gt.patches[side].skeleton
                };
                let row = table
                    .get(c as usize * k..(c as usize + 1) * k)
                    .ok_or_else(|| input(format!("pair centre {c} outside the patches")))?;
                out[side].extend_from_slice(row);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use speal_exporter::geometry::{apply, axis_angle, inverse};

    fn cloud(rng: &mut StdRng, n: usize, half: f32) -> Vec<Point> {
        (0..n)
            .map(|_| std::array::from_fn(|_| rng.random_range(-half..half)))
            .collect()
    }

    fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    }

    fn f64p(p: Point) -> [f64; 3] {
        p.map(f64::from)
    }

    /// Brute-force patches: each centre's `k` nearest among `owned(centre)` points.
    fn brute_patches(
        fine: &[Point],
        centres: &[Point],
        k: usize,
        owned: impl Fn(usize, usize) -> bool,
    ) -> Vec<Vec<[f64; 3]>> {
        (0..centres.len())
            .map(|m| {
                let mut own: Vec<(f64, usize)> = (0..fine.len())
                    .filter(|&j| owned(m, j))
                    .map(|j| (dist(f64p(fine[j]), f64p(centres[m])), j))
                    .collect();
                own.sort_by(|a, b| a.partial_cmp(b).unwrap());
                own.iter().take(k).map(|&(_, j)| f64p(fine[j])).collect()
            })
            .collect()
    }

    /// Brute-force overlaps of every centre pair over every point pair, no pruning.
    fn brute_overlaps(
        a: &[Vec<[f64; 3]>],
        b: &[Vec<[f64; 3]>],
        t: &Matrix4,
        r: f64,
    ) -> Vec<(u32, u32, f64)> {
        let mut out = Vec::new();
        for (i, pa) in a.iter().enumerate() {
            for (j, pb) in b.iter().enumerate() {
                if pa.is_empty() || pb.is_empty() {
                    continue;
                }
                let moved: Vec<[f64; 3]> = pb.iter().map(|&y| apply(t, y)).collect();
                let ra = pa
                    .iter()
                    .filter(|&&x| moved.iter().any(|&y| dist(x, y) < r))
                    .count();
                let rb = moved
                    .iter()
                    .filter(|&&y| pa.iter().any(|&x| dist(x, y) < r))
                    .count();
                let o = 0.5 * (ra as f64 / pa.len() as f64 + rb as f64 / pb.len() as f64);
                if o > 0.0 {
                    out.push((i as u32, j as u32, o));
                }
            }
        }
        out
    }

    fn assert_same(found: &Correspondences, expected: &[(u32, u32, f64)]) {
        assert_eq!(found.len(), expected.len(), "{found:?} vs {expected:?}");
        for (p, &(i, j, o)) in expected.iter().enumerate() {
            assert_eq!((found.ref_index[p], found.src_index[p]), (i, j));
            assert!((f64::from(found.overlap[p]) - o).abs() < 1e-6, "{p}: {o}");
        }
    }

    struct Pair {
        fine: [Vec<Point>; 2],
        nodes: [Vec<Point>; 2],
        skeleton: [Vec<Point>; 2],
        t: Matrix4,
    }

    /// A random pair: src = T⁻¹(ref's points + noise) plus points of its own.
    fn pair(seed: u64) -> Pair {
        let mut rng = StdRng::seed_from_u64(seed);
        let t = axis_angle([0.3, -0.5, 0.8], 0.7, [0.4, -0.2, 0.1]);
        let inv = inverse(&t);
        let ref_fine = cloud(&mut rng, 70, 1.0);
        let mut src_fine: Vec<Point> = ref_fine[..40]
            .iter()
            .map(|p| {
                let q: Point = std::array::from_fn(|i| p[i] + rng.random_range(-0.05..0.05));
                apply_f32(&inv, q)
            })
            .collect();
        src_fine.extend(cloud(&mut rng, 30, 1.0));
        let nodes = [cloud(&mut rng, 6, 1.0), cloud(&mut rng, 7, 1.0)];
        let skeleton = [cloud(&mut rng, 5, 0.8), cloud(&mut rng, 4, 0.8)];
        Pair {
            fine: [ref_fine, src_fine],
            nodes,
            skeleton,
            t,
        }
    }

    fn clouds(p: &Pair) -> [GroundTruthCloud<'_>; 2] {
        std::array::from_fn(|c| GroundTruthCloud {
            fine: &p.fine[c],
            nodes: &p.nodes[c],
            skeleton: &p.skeleton[c],
        })
    }

    #[test]
    fn overlaps_match_brute_force() {
        let (k, r) = (8, 0.3f32);
        for seed in [1, 2, 3] {
            let p = pair(seed);
            let gt = ground_truth(clouds(&p), k, &p.t, r).unwrap();
            let owner = |c: usize, j: usize| -> usize {
                let d = |m: usize| dist(f64p(p.fine[c][j]), f64p(p.nodes[c][m]));
                (0..p.nodes[c].len())
                    .min_by(|&a, &b| d(a).partial_cmp(&d(b)).unwrap())
                    .unwrap()
            };
            let node_patches: Vec<_> = (0..2)
                .map(|c| brute_patches(&p.fine[c], &p.nodes[c], k, |m, j| owner(c, j) == m))
                .collect();
            // Some node owns more than K points, so the patches are truncated.
            assert!(
                (0..p.nodes[0].len()).any(|m| (0..70).filter(|&j| owner(0, j) == m).count() > k)
            );
            let expected = brute_overlaps(&node_patches[0], &node_patches[1], &p.t, r.into());
            assert!(expected.len() >= 3, "seed {seed}: {expected:?}");
            assert!(expected.iter().any(|e| e.2 > 0.1) && expected.iter().any(|e| e.2 < 1.0));
            assert_same(&gt.nodes, &expected);

            let skel_patches: Vec<_> = (0..2)
                .map(|c| brute_patches(&p.fine[c], &p.skeleton[c], k, |_, _| true))
                .collect();
            let expected = brute_overlaps(&skel_patches[0], &skel_patches[1], &p.t, r.into());
            assert!(!expected.is_empty(), "seed {seed}");
            assert_same(&gt.skeleton, &expected);
        }
    }

    #[test]
    fn batch_patches_lists_nodes_then_skeleton() {
        let p = pair(5);
        let gt = ground_truth(clouds(&p), 8, &p.t, 0.3).unwrap();
        let nodes = gt.nodes.subset(&[0, gt.nodes.len() - 1]);
        let skel = gt.skeleton.subset(&[0]);
        let [r, s] = batch_patches(&gt, &nodes, &skel, 8).unwrap();
        assert_eq!((r.len(), s.len()), (24, 24));
        let (i, j) = (nodes.ref_index[1] as usize, nodes.src_index[1] as usize);
        assert_eq!(r[8..16], gt.patches[0].nodes[i * 8..(i + 1) * 8]);
        assert_eq!(s[8..16], gt.patches[1].nodes[j * 8..(j + 1) * 8]);
        let (i, j) = (skel.ref_index[0] as usize, skel.src_index[0] as usize);
        assert_eq!(r[16..], gt.patches[0].skeleton[i * 8..(i + 1) * 8]);
        assert_eq!(s[16..], gt.patches[1].skeleton[j * 8..(j + 1) * 8]);
        let far = Correspondences {
            ref_index: vec![99],
            src_index: vec![0],
            overlap: vec![0.5],
        };
        assert!(batch_patches(&gt, &far, &skel, 8).is_err());
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut p = pair(4);
        p.fine[1][3][0] = f32::NAN;
        assert!(ground_truth(clouds(&p), 8, &p.t, 0.3).is_err());
        let mut p = pair(4);
        p.skeleton[0][1][2] = f32::INFINITY;
        assert!(ground_truth(clouds(&p), 8, &p.t, 0.3).is_err());
        let p = pair(4);
        let mut t = p.t;
        t[0][3] = f64::NAN;
        assert!(ground_truth(clouds(&p), 8, &t, 0.3).is_err());
        assert!(ground_truth(clouds(&p), 8, &p.t, 0.0).is_err());
        let patches = Patches {
            centres: &p.nodes[0],
            fine: &p.fine[0],
            knn: &[0; 5],
            k: 8,
        };
        assert!(patch_overlaps(patches, patches, &p.t, 0.3).is_err());
    }

    fn synthetic(count: usize) -> Correspondences {
        Correspondences {
            ref_index: (0..count as u32).map(|i| i / 7).collect(),
            src_index: (0..count as u32).map(|i| i % 7).collect(),
            overlap: (0..count).map(|i| (i % 10) as f32 / 10.0 + 0.05).collect(),
        }
    }

    #[test]
    fn sampling_keeps_threshold_and_cap_deterministically() {
        let gt = synthetic(300);
        let above: Vec<usize> = (0..300).filter(|&p| gt.overlap[p] > 0.1).collect();
        assert_eq!(above.len(), 270);
        let a = sample_targets(&gt, 0.1, 128, 7);
        assert_eq!(a.len(), 128);
        assert!(a.overlap.iter().all(|&o| o > 0.1));
        // Every sampled pair is a distinct GT pair, listed in row-major order.
        let keys: Vec<(u32, u32)> = a
            .ref_index
            .iter()
            .copied()
            .zip(a.src_index.iter().copied())
            .collect();
        assert!(keys.windows(2).all(|w| w[0] < w[1]));
        for (p, &(i, j)) in keys.iter().enumerate() {
            let q = (i * 7 + j) as usize;
            assert!(above.contains(&q));
            assert_eq!(a.overlap[p], gt.overlap[q]);
        }
        assert_eq!(sample_targets(&gt, 0.1, 128, 7), a);
        assert_ne!(sample_targets(&gt, 0.1, 128, 8), a);
        // Under the cap: every pair above the threshold, in order.
        let b = sample_targets(&gt, 0.1, 270, 7);
        assert_eq!(b, gt.subset(&above));
        let c = sample_targets(&gt, 0.5, 1000, 3);
        assert!(c.overlap.iter().all(|&o| o > 0.5));
        assert_eq!(c.len(), (0..300).filter(|&p| gt.overlap[p] > 0.5).count());
    }

    #[test]
    fn sample_pairs_uses_the_config_caps() {
        let mut config = speal_core::Preset::SpealKitti.config();
        config.training.num_targets = 20;
        let gt = GroundTruth {
            patches: [
                CloudPatches {
                    nodes: vec![],
                    skeleton: vec![],
                },
                CloudPatches {
                    nodes: vec![],
                    skeleton: vec![],
                },
            ],
            nodes: synthetic(100),
            skeleton: synthetic(90),
        };
        let (n, s) = sample_pairs(&config, &gt, 11);
        assert_eq!(n.len(), 20);
        assert_eq!(s.len(), SKELETON_TARGETS);
        let t = config.training.overlap_threshold;
        assert!(n.overlap.iter().chain(&s.overlap).all(|&o| o > t));
        assert_eq!(sample_pairs(&config, &gt, 11), (n, s));
    }
}
