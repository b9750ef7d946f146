//! Core matching stage (facts §5.2–5.3, spec §4) on random clouds and features: the partition
//! against its brute-force definition, superpoint matching against a dense f64 score matrix,
//! spectral denoising invariants, the hybrid set's composition and the skeleton patches
//! against brute force, and typed errors for degenerate input.
//!
//! Discrete choices are compared with like: the brute-force partition and skeleton patches use
//! the same expanded-distance helper, so exact ties (duplicated points are drawn on purpose)
//! must be broken the same way. The dense matching oracle is f64, so its inputs are kept away
//! from ties at the top-k boundary.

use std::cmp::Ordering;
use std::collections::BTreeSet;

use proptest::prelude::*;
use speal_core::Error;
use speal_core::config::{ModelConfig, Preset};
use speal_core::error::{CloudId, Resource, Shortage};
use speal_core::input::Point;
use speal_core::matching::cds::{self, SpectralScratch, compatibility};
use speal_core::matching::partition::{PartitionBuffers, PartitionScratch};
use speal_core::matching::superpoint::{Selection, Side, sums_len};
use speal_core::matching::{self, CorrKind, MatchInput, Matching, plan};
use speal_core::transformer::geometry::{distance, expanded_distance, sq_norms};
use speal_core::workspace::{Capacity, Carver};
use speal_exporter::blob::SplitMix64;

/// `n` points in `[0, extent)³`, every `dup`-th (if `dup > 0`) a copy of an earlier one.
fn cloud(rng: &mut SplitMix64, n: usize, extent: f32, dup: usize) -> Vec<Point> {
    let mut pts: Vec<Point> = Vec::with_capacity(n);
    for i in 0..n {
        if dup > 0 && i > 0 && i % dup == 0 {
            let j = (rng.next_u64() % i as u64) as usize;
            pts.push(pts[j]);
        } else {
            pts.push([0, 1, 2].map(|_| extent * (0.5 + 0.5 * rng.next_f32())));
        }
    }
    pts
}

/// `n` random unit rows of width `c`.
fn unit_rows(rng: &mut SplitMix64, n: usize, c: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * c);
    for _ in 0..n {
        let row: Vec<f32> = (0..c).map(|_| rng.next_f32()).collect();
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-6);
        out.extend(row.iter().map(|v| v / norm));
    }
    out
}

/// A small valid configuration: patch size `k`, `nc` superpoint correspondences, feature width
/// `c`, and optionally a skeleton branch `(N_s, N_cs, N_k, τ)`.
fn config(k: u16, nc: u16, c: u16, skeleton: Option<(u16, u16, u16, f32)>) -> ModelConfig {
    let mut cfg = Preset::GeoTransformerKittiSmall.config();
    cfg.matching.num_points_in_patch = k;
    cfg.matching.num_correspondences = nc;
    cfg.transformer.output_dim = c;
    cfg.registration.topk = 1;
    if let Some((ns, ncs, nk, tau)) = skeleton {
        let s = &mut cfg.skeleton;
        s.num_skeleton = ns;
        s.k_s = 1;
        s.mlp_hidden = [4, 4];
        s.num_correspondences = ncs;
        s.num_kept = nk;
        s.spectral_tau = tau;
    }
    cfg.validate().unwrap();
    cfg
}

/// Expanded-distance key of `a` (node or skeleton point) against fine point `p`.
fn key(a: &Point, p: &Point) -> f32 {
    let (mut aa, mut pp) = ([0f32], [0f32]);
    sq_norms(std::slice::from_ref(a), &mut aa);
    sq_norms(std::slice::from_ref(p), &mut pp);
    expanded_distance(a, p, aa[0], pp[0])
}

/// The `k` fine points nearest to `a` among `candidates`, by `(key, index)`, padded with
/// `fine.len()`.
fn brute_patch(fine: &[Point], a: &Point, candidates: &[usize], k: usize) -> Vec<u32> {
    let mut c: Vec<(f32, usize)> = candidates.iter().map(|&j| (key(a, &fine[j]), j)).collect();
    c.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    let mut row: Vec<u32> = c.iter().take(k).map(|&(_, j)| j as u32).collect();
    row.resize(k, fine.len() as u32);
    row
}

struct Partitioned {
    p2n: Vec<u32>,
    sizes: Vec<u32>,
    knn: Vec<u32>,
}

fn partition(fine: &[Point], nodes: &[Point], k: usize) -> Result<Partitioned, Error> {
    let (nf, m) = (fine.len(), nodes.len());
    let (mut p2n, mut sizes, mut knn) = (vec![0u32; nf], vec![0u32; m], vec![0u32; m * k]);
    let (mut keys, mut order, mut offsets, mut node_sq) =
        (vec![0f32; nf], vec![0u32; nf], vec![0u32; m], vec![0f32; m]);
    matching::point_to_node_partition(
        CloudId::Ref,
        fine,
        nodes,
        k,
        PartitionBuffers {
            point_to_node: &mut p2n,
            node_sizes: &mut sizes,
            knn: &mut knn,
        },
        PartitionScratch {
            keys: &mut keys,
            order: &mut order,
            offsets: &mut offsets,
            node_sq: &mut node_sq,
        },
    )?;
    Ok(Partitioned { p2n, sizes, knn })
}

/// Dense f64 superpoint matching: every kept `(i, j, S̃_ij)`, best first.
fn dense_matching(
    a: &[f32],
    b: &[f32],
    c: usize,
    valid: [&[bool]; 2],
    dual: bool,
) -> Vec<(u32, u32, f64)> {
    let (n, m) = (a.len() / c, b.len() / c);
    let sim = |i: usize, j: usize| {
        let d: f64 = (0..c)
            .map(|t| a[i * c + t] as f64 * b[j * c + t] as f64)
            .sum();
        (-(2.0 - 2.0 * d).max(0.0)).exp()
    };
    let rows: Vec<usize> = (0..n).filter(|&i| valid[0][i]).collect();
    let cols: Vec<usize> = (0..m).filter(|&j| valid[1][j]).collect();
    let row_sum: Vec<f64> = (0..n)
        .map(|i| cols.iter().map(|&j| sim(i, j)).sum())
        .collect();
    let col_sum: Vec<f64> = (0..m)
        .map(|j| rows.iter().map(|&i| sim(i, j)).sum())
        .collect();
    let mut all = Vec::new();
    for &i in &rows {
        for &j in &cols {
            let s = sim(i, j);
            let v = if dual {
                (s / row_sum[i]) * (s / col_sum[j])
            } else {
                s
            };
            all.push((i as u32, j as u32, v));
        }
    }
    all.sort_by(|x, y| y.2.partial_cmp(&x.2).unwrap_or(Ordering::Equal));
    all
}

/// The full stage on one pair of clouds, with a right-sized arena.
fn run_stage<'a>(
    cfg: &ModelConfig,
    cap: &Capacity,
    inputs: [MatchInput<'_>; 2],
    arena: &'a mut Vec<u64>,
) -> Result<Matching<'a>, Error> {
    let bytes = plan::bytes(cfg, cap);
    arena.clear();
    arena.resize(bytes / 8 + 1, 0);
    let mut carver = Carver::new(bytemuck::cast_slice_mut(arena.as_mut_slice()))?;
    let out = matching::match_coarse(cfg, cap, inputs, &mut carver)?;
    assert_eq!(carver.offset(), bytes, "the stage takes exactly its plan");
    Ok(out)
}

/// Random inputs of the full stage, both clouds.
struct Pair {
    fine: [Vec<Point>; 2],
    nodes: [Vec<Point>; 2],
    feats: [Vec<f32>; 2],
    skeleton: [Vec<Point>; 2],
    skeleton_feats: [Vec<f32>; 2],
}

impl Pair {
    #[allow(clippy::too_many_arguments)]
    fn random(seed: u64, nf: [usize; 2], m: [usize; 2], ns: usize, c: usize) -> Pair {
        let mut rng = SplitMix64(seed);
        let fine = nf.map(|n| cloud(&mut rng, n, 10.0, 9));
        let nodes = m.map(|n| cloud(&mut rng, n, 10.0, 0));
        let feats = m.map(|n| unit_rows(&mut rng, n, c));
        let skeleton = [0, 1].map(|_| cloud(&mut rng, ns, 10.0, 0));
        let skeleton_feats = [0, 1].map(|_| unit_rows(&mut rng, ns, c));
        Pair {
            fine,
            nodes,
            feats,
            skeleton,
            skeleton_feats,
        }
    }

    fn inputs(&self, skeleton: bool) -> [MatchInput<'_>; 2] {
        [0, 1].map(|c| MatchInput {
            fine: &self.fine[c],
            nodes: &self.nodes[c],
            feats: &self.feats[c],
            skeleton: if skeleton { &self.skeleton[c] } else { &[] },
            skeleton_feats: if skeleton {
                &self.skeleton_feats[c]
            } else {
                &[]
            },
        })
    }

    fn capacity(&self) -> Capacity {
        let nf = self.fine[0].len().max(self.fine[1].len()) as u32;
        let m = self.nodes[0].len().max(self.nodes[1].len()) as u32;
        let mut cap = Capacity::for_points(nf);
        cap.level_points[4] = m;
        cap
    }
}

/// Invariants of an accepted skeletal set: distinct, no shared skeleton index, pairwise
/// compatible, at most `nk`; and greedy maximality below `nk`: every other pair conflicts with
/// an accepted one or is compatible with no pair at all.
fn check_accepted(
    skel: [&[Point]; 2],
    pairs: &[(u32, u32)],
    accepted: &[u32],
    tau: f32,
    nk: usize,
) -> Result<(), TestCaseError> {
    prop_assert!(accepted.len() <= nk);
    let set: BTreeSet<u32> = accepted.iter().copied().collect();
    prop_assert_eq!(set.len(), accepted.len(), "distinct positions");
    let m = |a: usize, b: usize| compatibility(skel[0], skel[1], pairs[a], pairs[b], tau);
    for (x, &a) in accepted.iter().enumerate() {
        for &b in &accepted[..x] {
            let (a, b) = (a as usize, b as usize);
            prop_assert!(pairs[a].0 != pairs[b].0 && pairs[a].1 != pairs[b].1);
            prop_assert!(m(a, b) > 0.0, "accepted pairs {a}, {b} incompatible");
        }
    }
    if accepted.len() < nk {
        for b in 0..pairs.len() {
            if set.contains(&(b as u32)) {
                continue;
            }
            let conflicts = accepted.iter().any(|&a| {
                let a = a as usize;
                pairs[a].0 == pairs[b].0 || pairs[a].1 == pairs[b].1 || m(a, b) == 0.0
            });
            let isolated = (0..pairs.len()).all(|c| c == b || m(b, c) == 0.0);
            prop_assert!(conflicts || isolated, "pair {b} should have been accepted");
        }
    }
    Ok(())
}

fn denoise(
    skel: [&[Point]; 2],
    pairs: &[(u32, u32)],
    tau: f32,
    nk: usize,
) -> Result<Vec<u32>, Error> {
    let n = pairs.len();
    let ri: Vec<u32> = pairs.iter().map(|p| p.0).collect();
    let si: Vec<u32> = pairs.iter().map(|p| p.1).collect();
    let (mut x, mut y, mut alive) = (vec![0f32; n], vec![0f32; n], vec![0u8; n]);
    let mut acc = vec![0u32; nk];
    let count = cds::spectral_denoising(
        skel[0],
        skel[1],
        &ri,
        &si,
        tau,
        SpectralScratch {
            x: &mut x,
            y: &mut y,
            alive: &mut alive,
        },
        &mut acc,
    )?;
    acc.truncate(count);
    Ok(acc)
}

/// A rotation about a unit axis (Rodrigues).
fn rotation(axis: [f32; 3], angle: f32) -> [[f32; 3]; 3] {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
        .sqrt()
        .max(1e-6);
    let [x, y, z] = axis.map(|v| v / n);
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// The partition equals its brute-force definition (facts §5.2): first nearest node by
    /// the expanded distance, the K nearest assigned points ascending with ties by index,
    /// padding `N_f`; the assignment is nearest by direct distances too, up to the expanded
    /// formula's rounding.
    #[test]
    fn partition_is_the_brute_force_definition(
        seed in any::<u64>(),
        k in 1usize..=12,
        extra in 0usize..=100,
        m in 1usize..=12,
        dup in prop::sample::select(vec![0usize, 3, 7]),
    ) {
        let mut rng = SplitMix64(seed);
        let fine = cloud(&mut rng, k + extra, 10.0, dup);
        let nodes = cloud(&mut rng, m, 10.0, if m > 3 { 4 } else { 0 });
        let nf = fine.len();
        let out = partition(&fine, &nodes, k).unwrap();
        for (j, p) in fine.iter().enumerate() {
            let mut best = 0;
            for i in 1..m {
                if key(&nodes[i], p) < key(&nodes[best], p) {
                    best = i;
                }
            }
            prop_assert_eq!(out.p2n[j] as usize, best, "point {}", j);
            // Squared distances: the expanded formula's error is absolute, ~1e-4 at 10 m.
            let direct = distance(&nodes[best], p).powi(2);
            let nearest = nodes.iter().map(|n| distance(n, p).powi(2)).fold(f32::INFINITY, f32::min);
            prop_assert!(direct <= nearest + 1e-3, "point {j}: {direct} vs {nearest}");
        }
        for (i, node) in nodes.iter().enumerate() {
            let own: Vec<usize> = (0..nf).filter(|&j| out.p2n[j] as usize == i).collect();
            prop_assert_eq!(out.sizes[i] as usize, own.len());
            let row = &out.knn[i * k..(i + 1) * k];
            let want = brute_patch(&fine, node, &own, k);
            prop_assert_eq!(row, want.as_slice(), "node {}", i);
            // Ascending keys, only own points, padding exactly past the node's size.
            for t in 0..k {
                let valid = t < own.len();
                prop_assert_eq!(row[t] != nf as u32, valid);
                if valid {
                    prop_assert_eq!(out.p2n[row[t] as usize] as usize, i);
                }
                if valid && t > 0 {
                    let (a, b) = (key(node, &fine[row[t - 1] as usize]), key(node, &fine[row[t] as usize]));
                    prop_assert!(a < b || (a == b && row[t - 1] < row[t]));
                }
            }
        }
        prop_assert_eq!(out.sizes.iter().sum::<u32>() as usize, nf);
    }

    /// Superpoint matching against a dense f64 score matrix (facts §5.3): the same pairs and,
    /// rank by rank, the same scores within 1e-5 relative, with and without dual
    /// normalisation, masked rows dropped and indices in the original numbering.
    #[test]
    fn superpoint_matching_is_the_dense_top_k(
        seed in any::<u64>(),
        n in 1usize..=12,
        m in 1usize..=12,
        c in 2usize..=8,
        k_max in 1usize..=48,
        dual in any::<bool>(),
        mask_seed in any::<u64>(),
    ) {
        let mut rng = SplitMix64(seed);
        let a = unit_rows(&mut rng, n, c);
        let b = unit_rows(&mut rng, m, c);
        let mut mr = SplitMix64(mask_seed);
        let mut mask = |len: usize| {
            let mut v: Vec<bool> = (0..len).map(|_| !mr.next_u64().is_multiple_of(4)).collect();
            let keep = (mr.next_u64() % len as u64) as usize;
            v[keep] = true;
            v
        };
        let (va, vb) = (mask(n), mask(m));
        let dense = dense_matching(&a, &b, c, [&va, &vb], dual);
        let k = k_max.min(dense.len());
        if k < dense.len() {
            let (kth, next) = (dense[k - 1].2, dense[k].2);
            prop_assume!(kth - next > 1e-4 * kth);
        }
        let (mut ri, mut si, mut sc) = (vec![0u32; k_max], vec![0u32; k_max], vec![0f32; k_max]);
        let mut sums = vec![0f32; sums_len(n, m)];
        let got = matching::superpoint_matching(
            &Side { feats: &a, rows: n, valid: |i: usize| va[i] },
            &Side { feats: &b, rows: m, valid: |j: usize| vb[j] },
            c,
            dual,
            &mut sums,
            Selection { ref_index: &mut ri, src_index: &mut si, score: &mut sc },
        )
        .unwrap();
        prop_assert_eq!(got, k);
        let want: BTreeSet<(u32, u32)> = dense[..k].iter().map(|e| (e.0, e.1)).collect();
        let have: BTreeSet<(u32, u32)> = ri[..k].iter().copied().zip(si[..k].iter().copied()).collect();
        prop_assert_eq!(&have, &want);
        for p in 0..k {
            let w = dense[p].2;
            prop_assert!((sc[p] as f64 - w).abs() <= 1e-5 * w, "rank {p}: {} vs {w}", sc[p]);
            let own = dense.iter().find(|e| (e.0, e.1) == (ri[p], si[p])).unwrap().2;
            prop_assert!((sc[p] as f64 - own).abs() <= 1e-5 * own);
            if p > 0 {
                prop_assert!(sc[p - 1] > sc[p] || (sc[p - 1] == sc[p] && (ri[p - 1], si[p - 1]) < (ri[p], si[p])));
            }
        }
    }

    /// Spectral denoising (spec §4) on arbitrary pairs keeps its invariants; on a rigidly
    /// moved skeleton the true pairs are the ones accepted first.
    #[test]
    fn spectral_denoising_invariants(
        seed in any::<u64>(),
        ns in 2usize..=10,
        count in 1usize..=40,
        nk in 1usize..=12,
        tau in 0.5f32..6.0,
    ) {
        let mut rng = SplitMix64(seed);
        let skel = [cloud(&mut rng, ns, 10.0, 0), cloud(&mut rng, ns, 10.0, 0)];
        let mut pairs = Vec::new();
        let mut seen = BTreeSet::new();
        for _ in 0..count {
            let p = ((rng.next_u64() % ns as u64) as u32, (rng.next_u64() % ns as u64) as u32);
            if seen.insert(p) {
                pairs.push(p);
            }
        }
        let acc = denoise([&skel[0], &skel[1]], &pairs, tau, nk).unwrap();
        check_accepted([&skel[0], &skel[1]], &pairs, &acc, tau, nk)?;
    }

    #[test]
    fn spectral_denoising_finds_the_rigid_pairs(
        seed in any::<u64>(),
        inliers in 6usize..=10,
        outliers in 0usize..=4,
        angle in 0.0f32..3.0,
        axis in prop::array::uniform3(-1.0f32..1.0),
        shift in prop::array::uniform3(-20.0f32..20.0),
    ) {
        let mut rng = SplitMix64(seed);
        let ns = inliers + 2 * outliers;
        let ref_s = cloud(&mut rng, ns, 20.0, 0);
        let r = rotation(axis, angle);
        let src_s: Vec<Point> = ref_s
            .iter()
            .map(|p| [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + shift[i]))
            .collect();
        // True pairs on the first points; outliers on the rest, never matching themselves.
        let mut pairs: Vec<(u32, u32)> = (0..inliers as u32).map(|i| (i, i)).collect();
        for o in 0..outliers {
            let a = (inliers + o) as u32;
            pairs.insert(o % pairs.len(), (a, a + outliers as u32));
        }
        let tau = 0.5;
        let acc = denoise([&ref_s, &src_s], &pairs, tau, 16).unwrap();
        check_accepted([&ref_s, &src_s], &pairs, &acc, tau, 16)?;
        prop_assert!(acc.len() >= inliers);
        let first: BTreeSet<(u32, u32)> = acc[..inliers].iter().map(|&a| pairs[a as usize]).collect();
        let truth: BTreeSet<(u32, u32)> = (0..inliers as u32).map(|i| (i, i)).collect();
        prop_assert_eq!(first, truth);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// The hybrid set (spec §4): GeoTransformer's superpoint entries, best first, with the
    /// last `min(N_k, |C′_s|, |C|)` replaced by the accepted skeletal pairs in acceptance
    /// order; superpoint patches are node patches, skeleton patches the brute-force nearest
    /// fine points. With the branch off the stage is the superpoint matching alone.
    #[test]
    fn hybrid_set_composition_and_patches(
        seed in any::<u64>(),
        k in 2u16..=8,
        nf in prop::array::uniform2(8usize..=60),
        m in prop::array::uniform2(2usize..=7),
        nc in 1u16..=24,
        ns in 3u16..=6,
        ncs in 1u16..=20,
        nk_frac in 0.0f64..1.0,
        tau in 1.0f32..8.0,
        c in 3u16..=6,
    ) {
        let nk = 1 + ((nc as f64 - 1.0) * nk_frac) as u16;
        let nf = nf.map(|n| n.max(k as usize));
        let pair = Pair::random(seed, nf, m, ns as usize, c as usize);
        let with = config(k, nc, c, Some((ns, ncs, nk, tau)));
        let without = config(k, nc, c, None);
        let cap = pair.capacity();
        let (mut arena_a, mut arena_b) = (Vec::new(), Vec::new());
        let base = run_stage(&without, &cap, pair.inputs(false), &mut arena_a).unwrap();
        let out = run_stage(&with, &cap, pair.inputs(true), &mut arena_b).unwrap();
        prop_assert!(base.skeletal.is_none());
        let (b, h) = (&base.hybrid, &out.hybrid);
        let k = k as usize;

        // Without the branch: superpoint entries only, node patches.
        let kept = [0, 1].map(|c| (0..m[c]).filter(|&i| base.partitions[c].node_mask(i)).count());
        prop_assert_eq!(b.len(), (nc as usize).min(kept[0] * kept[1]));
        prop_assert_eq!(b.num_superpoint, b.len());
        for p in 0..b.len() {
            prop_assert_eq!(b.ref_patch(p), base.partitions[0].knn_row(b.ref_index[p] as usize));
            prop_assert_eq!(b.src_patch(p), base.partitions[1].knn_row(b.src_index[p] as usize));
        }

        // With it: the skeletal set and its accepted pairs.
        let skel = out.skeletal.unwrap();
        prop_assert_eq!(skel.ref_index.len(), (ncs as usize).min((ns * ns) as usize));
        let pairs: Vec<(u32, u32)> = skel.ref_index.iter().copied().zip(skel.src_index.iter().copied()).collect();
        check_accepted([&pair.skeleton[0], &pair.skeleton[1]], &pairs, skel.accepted, tau, nk as usize)?;
        let replaced = skel.accepted.len().min(b.len());
        prop_assert_eq!(h.len(), b.len());
        prop_assert_eq!(h.num_superpoint, b.len() - replaced);
        for p in 0..h.len() {
            let e = h.get(p).unwrap();
            if p < h.num_superpoint {
                prop_assert_eq!(e.kind, CorrKind::Superpoint);
                prop_assert_eq!((e.ref_index, e.src_index, e.score.to_bits()), (b.ref_index[p], b.src_index[p], b.score[p].to_bits()));
                prop_assert_eq!(h.ref_patch(p), b.ref_patch(p));
                prop_assert_eq!(h.src_patch(p), b.src_patch(p));
            } else {
                prop_assert_eq!(e.kind, CorrKind::Skeleton);
                let a = skel.accepted[p - h.num_superpoint] as usize;
                prop_assert_eq!((e.ref_index, e.src_index, e.score.to_bits()), (skel.ref_index[a], skel.src_index[a], skel.score[a].to_bits()));
                for (cl, patch, idx) in [(0, h.ref_patch(p), e.ref_index), (1, h.src_patch(p), e.src_index)] {
                    let fine = &pair.fine[cl];
                    let all: Vec<usize> = (0..fine.len()).collect();
                    let want = brute_patch(fine, &pair.skeleton[cl][idx as usize], &all, k);
                    prop_assert_eq!(patch, want.as_slice());
                    let masked = (0..k).all(|t| if cl == 0 { h.ref_mask(p, t) } else { h.src_mask(p, t) });
                    prop_assert!(masked, "skeleton patches are full");
                }
            }
        }
        prop_assert_eq!(h.pad, [nf[0] as u32, nf[1] as u32]);
    }

    /// A non-finite coordinate anywhere is refused with the cloud and the index within its
    /// array (nodes, fine points, skeleton points).
    #[test]
    fn non_finite_coordinates_are_named(
        seed in any::<u64>(),
        which in 0usize..3,
        cloud_ix in 0usize..2,
        at in any::<prop::sample::Index>(),
        value in prop::sample::select(vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY]),
    ) {
        let mut pair = Pair::random(seed, [20, 24], [4, 5], 4, 4);
        let arr = match which {
            0 => &mut pair.nodes[cloud_ix],
            1 => &mut pair.fine[cloud_ix],
            _ => &mut pair.skeleton[cloud_ix],
        };
        let index = at.index(arr.len());
        arr[index][index % 3] = value;
        let cfg = config(4, 16, 4, Some((4, 8, 4, 2.0)));
        let cap = pair.capacity();
        let mut arena = Vec::new();
        let err = run_stage(&cfg, &cap, pair.inputs(true), &mut arena).unwrap_err();
        let cloud = [CloudId::Ref, CloudId::Src][cloud_ix];
        prop_assert_eq!(err, Error::NonFiniteCoordinate { cloud, index: index as u32 });
    }
}

#[test]
fn degenerate_inputs_get_typed_errors() {
    let cfg = config(8, 16, 4, Some((4, 8, 4, 2.0)));
    let pair = Pair::random(7, [20, 24], [4, 5], 4, 4);
    let cap = pair.capacity();
    let mut arena = Vec::new();

    // Fewer fine points than K.
    let mut inputs = pair.inputs(true);
    inputs[1].fine = &pair.fine[1][..7];
    assert_eq!(
        run_stage(&cfg, &cap, inputs, &mut arena).unwrap_err(),
        Error::TooFewPoints {
            cloud: CloudId::Src,
            what: Shortage::FinePoints,
            needed: 8,
            found: 7
        }
    );

    // No nodes at all.
    let mut inputs = pair.inputs(true);
    inputs[0].nodes = &[];
    inputs[0].feats = &[];
    assert_eq!(
        run_stage(&cfg, &cap, inputs, &mut arena).unwrap_err(),
        Error::TooFewPoints {
            cloud: CloudId::Ref,
            what: Shortage::Superpoints,
            needed: 1,
            found: 0
        }
    );

    // No non-empty node on one side of superpoint matching.
    let feats = &pair.feats[0];
    let mut sums = vec![0f32; sums_len(4, 4)];
    let (mut r, mut s, mut c) = ([0u32; 4], [0u32; 4], [0f32; 4]);
    assert_eq!(
        matching::superpoint_matching(
            &Side {
                feats,
                rows: 4,
                valid: |_: usize| true
            },
            &Side {
                feats,
                rows: 4,
                valid: |_: usize| false
            },
            4,
            true,
            &mut sums,
            Selection {
                ref_index: &mut r,
                src_index: &mut s,
                score: &mut c
            },
        ),
        Err(Error::TooFewPoints {
            cloud: CloudId::Src,
            what: Shortage::Superpoints,
            needed: 1,
            found: 0
        })
    );

    // More fine points or nodes than the capacity.
    let small = Capacity {
        level_points: [0, 20, 0, 0, 5, 0, 0, 0],
        ..Capacity::for_points(30)
    };
    assert_eq!(
        run_stage(&cfg, &small, pair.inputs(true), &mut arena).unwrap_err(),
        Error::CapacityExceeded {
            what: Resource::LevelPoints(1),
            needed: 24,
            capacity: 20
        }
    );
    let small = Capacity {
        level_points: [0, 30, 0, 0, 4, 0, 0, 0],
        ..Capacity::for_points(30)
    };
    assert_eq!(
        run_stage(&cfg, &small, pair.inputs(true), &mut arena).unwrap_err(),
        Error::CapacityExceeded {
            what: Resource::Superpoints,
            needed: 5,
            capacity: 4
        }
    );

    // Inconsistent lengths are internal errors, a short arena a capacity error.
    let mut inputs = pair.inputs(true);
    inputs[0].feats = &pair.feats[0][1..];
    assert_eq!(
        run_stage(&cfg, &cap, inputs, &mut arena).unwrap_err(),
        Error::Internal
    );
    let bytes = plan::bytes(&cfg, &cap);
    let mut short = vec![0u64; bytes / 16];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut short)).unwrap();
    assert!(matches!(
        matching::match_coarse(&cfg, &cap, pair.inputs(true), &mut carver),
        Err(Error::CapacityExceeded {
            what: Resource::Bytes,
            ..
        })
    ));
}
