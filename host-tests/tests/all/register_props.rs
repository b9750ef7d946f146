//! `speal_core::register` against the burn reference end to end, skeleton branch on (spec §1):
//! random small SPEAL layouts (the `speal-kitti-small` widths with random N_s, k_s, N_cs, N_k,
//! τ, K, N_c, LGR top-k and mutual flag), random weights, random clouds (a slab of points and
//! either a copy shifted by whole coarsest voxels or a rotated, shifted, jittered, thinned
//! copy).
//!
//! Like is compared with like, stage by stage, on the engine's own intermediate results
//! (its matching and registration stages rerun with observers reproduce `register` exactly):
//!
//! * both sides run on the same pyramid (the engine's deterministic builder: data
//!   preparation); the reference's backbone outputs go on to its later stages, or, in the rare
//!   case that random weights amplify the rounding past `TOL`, the engine's do (the backbone is
//!   held to `TOL` by `backbone_props` and `backbone_golden`);
//! * continuous outputs within `TOL` = 1e-4·max(1, |x|), the bound every reference test of
//!   the suite uses (float summation order; the exp-domain Sinkhorn is within 1e-5 of the log
//!   domain); measured errors are ~1e-6 to 1e-5. Coarse scores (~1e-3) are held to 1e-4 of
//!   their own size. Transforms are compared by what they do: rotation entries, and the images
//!   of the points they were fitted on (a rotation error moves the translation by the lever
//!   arm from the origin);
//! * the SEM is compared on equal inputs (the engine's coarse features); end to end the
//!   reference runs its own SEM and transformer, and where the engine's and the reference's
//!   skeletons or features part beyond `TOL` (the backbone's rounding amplified by a peaked
//!   SEM softmax, by the self-distance of a token, which is cancellation noise, facts §8 item
//!   22, and by six attention layers) the transformer runs again on the engine's inputs, bit
//!   for bit, and must agree; each fallback (backbone or transformer inputs) is counted, and
//!   the test fails when either is taken in more than about a quarter of the cases;
//! * discrete steps are compared by outcome: partitions exactly, node and skeletal
//!   correspondences as sets, every entry's patches and score against the reference's
//!   functions of it, the accepted skeletal pairs in order (spectral denoising also fed the
//!   engine's `C_s`), correspondence masks, inlier counts, the winning hypothesis. Where an
//!   outcome differs, the test computes the margin of that decision on the reference's values
//!   (top-k boundary gap, spectral gap, compatibility `|1 − e²|`, patch distance gaps against
//!   the skeleton points' offset, `|S − 0.05|` and top-k gaps of the LGR lines, `|residual −
//!   radius|`, a Kabsch rotation not pinned down by its correspondences) and requires it to be
//!   below the tolerance of the values it is taken on: a divergence in matching is then
//!   followed on the engine's outcome, one in registration rejects the case
//!   (`prop_assume!`, counted and printed with `--nocapture`); otherwise the case fails;
//! * registration is fed the engine's hybrid patches (the same discrete structure), so an
//!   order flip between near-equal coarse scores does not hide the stages after it; where the
//!   reference's own hybrid set has the same entries, its own registration must be that run
//!   (permuted where the order differs at near-ties) with the engine's estimate.
//!
//! About 0.7 s per case in release on one core; the default 24 cases take well under a
//! minute. `PROPTEST_CASES=200 cargo test --release -p speal-host-tests --test all register_props`
//! runs longer.

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicUsize, Ordering};

use proptest::prelude::*;
use speal_core::input::Point;
use speal_core::matching::{self as core_matching, MatchInput};
use speal_core::registration::{self as core_registration, Observed, PatchPairs, Transform};
use speal_core::tensor::DType;
use speal_core::transformer::geometry::{expanded_sq_distance, sq_norms};
use speal_core::workspace::{Capacity, Carver, workspace_bytes};
use speal_core::{Error, Model, ModelConfig, Options, Preset, register};
use speal_exporter::blob::{AlignedBytes, SplitMix64, blob_from_fn};
use speal_exporter::import::StateDict;
use speal_host_tests::kabsch::{determined, rotation_sensitivity};
use speal_host_tests::random_state;
use speal_testkit::Tol;
use speal_trainer::reference::burn::tensor::{Tensor, TensorData};
use speal_trainer::reference::matching as ref_matching;
use speal_trainer::reference::registration::{self as ref_registration, FineCloud};
use speal_trainer::reference::{
    BackboneCloud, CloudCoarse, CoarseOutput, Reference, RegisterOutput, plain_device,
};

/// Element-wise tolerance |a − b| ≤ TOL·max(1, |b|).
const TOL: f32 = 1e-4;
/// A discrete decision whose margin is below this (relative for coarse scores, absolute for
/// S ∈ [0, 1] and eigenvector entries, metres × max(1, |coordinate|) for residuals) is a
/// near-tie at the tolerance of the values it is taken on.
const MARGIN: f32 = TOL;

/// Cases rejected so far (printed with each summary).
static REJECTED: AtomicUsize = AtomicUsize::new(0);
/// Cases compared past the engine's run so far.
static COMPARED: AtomicUsize = AtomicUsize::new(0);
/// Cases whose later stages ran on the engine's backbone outputs, and cases whose
/// transformer ran on the engine's inputs (each counted and bounded: a fallback taken in more
/// than a quarter of the cases hides a defect, not rounding).
static FALLBACKS: [AtomicUsize; 2] = [AtomicUsize::new(0), AtomicUsize::new(0)];

/// Counts a fallback of kind `k` (0 backbone, 1 transformer) and fails the case once such
/// fallbacks exceed `2 + compared / 4`.
fn fallback(k: usize, what: &str) -> Result<(), TestCaseError> {
    let taken = FALLBACKS[k].fetch_add(1, Ordering::Relaxed) + 1;
    let compared = COMPARED.load(Ordering::Relaxed);
    prop_assert!(
        taken <= 2 + compared / 4,
        "{} of {} cases fell back to {}: beyond rounding",
        taken,
        compared,
        what
    );
    Ok(())
}

/// Rejects the case at a near-tie of a discrete step, counting and printing the reason.
macro_rules! reject {
    ($($arg:tt)*) => {{
        REJECTED.fetch_add(1, Ordering::Relaxed);
        println!("rejected: {}", format!($($arg)*));
        prop_assume!(false, $($arg)*);
    }};
}

// ---------------------------------------------------------------------------------------------
// Inputs

fn arb_config() -> impl Strategy<Value = ModelConfig> {
    (
        prop::sample::select(vec![4u16, 8, 12, 16]),
        1u8..=3,
        0u32..=2,
        1u16..=8,
        prop::sample::select(vec![16u16, 32]),
        prop::sample::select(vec![32u16, 48, 64]),
        1u8..=3,
        any::<bool>(),
        prop::sample::select(vec![0.5f32, 1.5, 4.8]),
    )
        .prop_map(|(ns, ks, ncs, nk, k, nc, topk, mutual, tau)| {
            let mut c = Preset::SpealKittiSmall.config();
            let s = &mut c.skeleton;
            s.num_skeleton = ns;
            s.k_s = ks;
            s.mlp_hidden = [32, 16];
            s.num_correspondences = (ns << ncs).min(ns * ns);
            s.num_kept = nk;
            s.spectral_tau = tau;
            c.matching.num_points_in_patch = k;
            c.matching.num_correspondences = nc;
            c.registration.topk = topk;
            c.registration.mutual = mutual;
            c
        })
        .prop_filter("valid", |c| c.validate().is_ok())
}

/// Random weights ([`random_state`], SEM logits spread by `sem_spread`) with GroupNorm shifts
/// in the backbone drawn in [0.1, 0.5]: positive, because the KPConv normaliser counts
/// neighbours with a positive feature sum, a discrete step that must not sit at a tie (see
/// `backbone_props`), and small, because large shifts make the coarse features nearly equal
/// across superpoints, every skeleton point the centroid and spectral denoising vacuous.
fn weights(config: &ModelConfig, seed: u64, sem_spread: f32) -> StateDict {
    let mut state = random_state(config, seed, sem_spread);
    let mut rng = SplitMix64(seed ^ 0x5eed);
    for (name, t) in state.tensors.iter_mut() {
        if name.starts_with("backbone.") && name.contains("norm") {
            if name.ends_with("weight") {
                t.values
                    .iter_mut()
                    .for_each(|v| *v = 0.75 + 0.25 * rng.next_f32());
            } else if name.ends_with("bias") {
                t.values
                    .iter_mut()
                    .for_each(|v| *v = 0.3 + 0.2 * rng.next_f32());
            }
        }
    }
    state
}

fn blob_of(config: &ModelConfig, state: &StateDict) -> AlignedBytes {
    let bytes = blob_from_fn(config, DType::F32, |name, _| {
        state.get(name).unwrap().values.clone()
    })
    .unwrap();
    AlignedBytes::copy_from(&bytes)
}

/// A slab of `n` points (`extent` × `extent` × `extent`/8 metres around the origin) and a
/// second cloud: with `shift`, the same points shifted by whole coarsest voxels (the same
/// voxel grids, so even random weights find the true correspondences); otherwise a copy
/// rotated by up to 0.3 rad about z, shifted by up to 2 m, jittered by 2 cm, every 7th point
/// dropped.
fn clouds(n: usize, extent: f32, shift: bool, voxel: f32, seed: u64) -> (Vec<Point>, Vec<Point>) {
    let mut rng = SplitMix64(seed);
    let h = extent / 2.0;
    let r: Vec<Point> = (0..n)
        .map(|_| {
            [
                h * rng.next_f32(),
                h * rng.next_f32(),
                h / 8.0 * rng.next_f32(),
            ]
        })
        .collect();
    if shift {
        let t = [2.0 * voxel, -voxel, voxel];
        return (
            r.clone(),
            r.iter().map(|p| [0, 1, 2].map(|a| p[a] - t[a])).collect(),
        );
    }
    let theta = 0.3 * rng.next_f32();
    let t = [
        2.0 * rng.next_f32(),
        2.0 * rng.next_f32(),
        0.5 * rng.next_f32(),
    ];
    let (c, s) = (theta.cos(), theta.sin());
    let src = r
        .iter()
        .enumerate()
        .filter(|(i, _)| i % 7 != 3)
        .map(|(_, p)| {
            let q = [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]];
            [0, 1, 2].map(|a| q[a] + t[a] + 0.02 * rng.next_f32())
        })
        .collect();
    (r, src)
}

// ---------------------------------------------------------------------------------------------
// The engine's side

#[derive(Debug, Clone)]
struct CoreCloud {
    nodes: Vec<Point>,
    fine: Vec<Point>,
    feats_c: Vec<f32>,
    feats_f: Vec<f32>,
    skeleton: Vec<Point>,
    radii: Vec<f32>,
    /// SEM weights W and skeletal features F̂_s (before the transformer).
    sem_weights: Vec<f32>,
    sem_feats: Vec<f32>,
    skeleton_feats: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq)]
struct Hybrid {
    ref_index: Vec<u32>,
    src_index: Vec<u32>,
    score: Vec<f32>,
    num_superpoint: usize,
    ref_patches: Vec<u32>,
    src_patches: Vec<u32>,
}

#[derive(Debug, Clone)]
struct CoreRun {
    transform: Transform,
    inliers: u32,
    ref_points: Vec<Point>,
    src_points: Vec<Point>,
    scores: Vec<f32>,
    hybrid: Hybrid,
    clouds: [CoreCloud; 2],
}

/// The engine's matching and registration stages rerun on its own end-to-end intermediate
/// results (deterministic: the same values as inside `register`), with their details.
#[derive(Debug, Clone)]
struct CoreDetail {
    partitions: [(Vec<u32>, Vec<u32>, Vec<u32>); 2],
    /// `C_s` pairs and scores, and the accepted positions.
    skeletal: (Vec<(u32, u32)>, Vec<f32>, Vec<u32>),
    hybrid: Hybrid,
    log_assignment: Vec<Vec<f32>>,
    masks: Vec<Vec<u8>>,
    locals: Vec<(Transform, u32)>,
    refinements: Vec<Transform>,
    transform: Transform,
    inliers: u32,
}

fn run_core(
    config: &ModelConfig,
    model: &Model<'_>,
    cap: &Capacity,
    src: &[Point],
    r: &[Point],
) -> Result<CoreRun, Error> {
    let mut arena = vec![0u64; workspace_bytes(config, cap) / 8 + 1];
    let out = register(
        model,
        cap,
        bytemuck::cast_slice_mut(&mut arena),
        src,
        r,
        Options::default(),
    )?;
    let h = &out.coarse;
    let clouds = out.clouds.map(|c| {
        let sk = c.skeleton.expect("a skeleton model");
        CoreCloud {
            nodes: c.nodes.to_vec(),
            fine: c.fine.to_vec(),
            feats_c: c.feats_c.to_vec(),
            feats_f: c.feats_f.to_vec(),
            skeleton: sk.points.to_vec(),
            radii: sk.radii.to_vec(),
            sem_weights: sk.weights.to_vec(),
            sem_feats: sk.feats.to_vec(),
            skeleton_feats: c.skeleton_feats.to_vec(),
        }
    });
    Ok(CoreRun {
        transform: out.transform,
        inliers: out.inliers,
        ref_points: out.correspondences.ref_points.to_vec(),
        src_points: out.correspondences.src_points.to_vec(),
        scores: out.correspondences.scores.to_vec(),
        hybrid: Hybrid {
            ref_index: h.ref_index.to_vec(),
            src_index: h.src_index.to_vec(),
            score: h.score.to_vec(),
            num_superpoint: h.num_superpoint,
            ref_patches: h.ref_patches.to_vec(),
            src_patches: h.src_patches.to_vec(),
        },
        clouds,
    })
}

fn core_detail(
    config: &ModelConfig,
    model: &Model<'_>,
    cap: &Capacity,
    run: &CoreRun,
) -> CoreDetail {
    let bytes = core_matching::plan::bytes(config, cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let inputs = run.clouds.each_ref().map(|c| MatchInput {
        fine: &c.fine,
        nodes: &c.nodes,
        feats: &c.feats_c,
        skeleton: &c.skeleton,
        skeleton_feats: &c.skeleton_feats,
    });
    let m = core_matching::match_coarse(config, cap, inputs, &mut carver).unwrap();
    let partitions = m.partitions.map(|p| {
        (
            p.point_to_node.to_vec(),
            p.node_sizes.to_vec(),
            p.knn.to_vec(),
        )
    });
    let s = m.skeletal.expect("a skeleton model");
    let skeletal = (
        s.ref_index
            .iter()
            .zip(s.src_index)
            .map(|(&a, &b)| (a, b))
            .collect(),
        s.score.to_vec(),
        s.accepted.to_vec(),
    );
    let h = &m.hybrid;
    let hybrid = Hybrid {
        ref_index: h.ref_index.to_vec(),
        src_index: h.src_index.to_vec(),
        score: h.score.to_vec(),
        num_superpoint: h.num_superpoint,
        ref_patches: h.ref_patches.to_vec(),
        src_patches: h.src_patches.to_vec(),
    };

    let bytes = core_registration::plan::bytes(config, cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let (mut log_assignment, mut masks, mut locals, mut refinements) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let fine = run.clouds.each_ref().map(|c| core_registration::FineCloud {
        points: &c.fine,
        feats: &c.feats_f,
    });
    let reg = core_registration::register(
        config,
        cap,
        core_registration::alpha(model.weights()).unwrap(),
        Options::default().sinkhorn,
        fine,
        PatchPairs {
            ref_patches: &run.hybrid.ref_patches,
            src_patches: &run.hybrid.src_patches,
        },
        &mut carver,
        |o| match o {
            Observed::Transport {
                log_assignment: q, ..
            } => log_assignment.push(q.to_vec()),
            Observed::Correspondences { mask, .. } => masks.push(mask.to_vec()),
            Observed::LocalTransform {
                transform, inliers, ..
            } => locals.push((*transform, inliers)),
            Observed::Refinement { transform, .. } => refinements.push(*transform),
            Observed::Scores { .. } => {}
        },
    )
    .unwrap();
    CoreDetail {
        partitions,
        skeletal,
        hybrid,
        log_assignment,
        masks,
        locals,
        refinements,
        transform: reg.transform,
        inliers: reg.inliers,
    }
}

// ---------------------------------------------------------------------------------------------
// Comparisons and margins

fn values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.clone().try_into_vec_as::<f32>().unwrap()
}

/// Worst scaled error ([`Tol::scaled`]); fails past `TOL`.
fn close(name: &str, got: &[f32], want: &[f32]) -> Result<f32, TestCaseError> {
    Ok(speal_testkit::check(name, got, want, Tol::scaled(TOL.into()))? as f32)
}

/// Worst relative error |a − b| / max(|a|, |b|) ([`Tol::relative`]: scores far below 1);
/// fails past `TOL`.
fn close_relative(name: &str, got: &[f32], want: &[f32]) -> Result<f32, TestCaseError> {
    Ok(speal_testkit::check(name, got, want, Tol::relative(TOL.into()))? as f32)
}

fn flat(t: &Transform) -> Vec<f32> {
    t.iter().flatten().copied().collect()
}

/// Compares two rigid transforms by what they do: the rotation entries within `TOL`, and the
/// images `R y + t` of the src points `y` within `TOL`·max(1, |image|) (f64). A rotation
/// error ε moves the translation by ε times the lever arm from the origin to the data, so
/// the translation alone is not compared element-wise.
fn close_transform(
    name: &str,
    got: &Transform,
    want: &Transform,
    y: &[Point],
) -> Result<f32, TestCaseError> {
    let rotation =
        |t: &Transform| -> Vec<f32> { t[..3].iter().flat_map(|r| r[..3].to_vec()).collect() };
    let tol = Tol::scaled(TOL.into());
    let mut worst =
        speal_testkit::check(&format!("{name}: R"), &rotation(got), &rotation(want), tol)?;
    let images = |t: &Transform| -> Vec<f64> {
        y.iter()
            .flat_map(|q| {
                (0..3).map(move |a| {
                    (0..3).map(|c| t[a][c] as f64 * q[c] as f64).sum::<f64>() + t[a][3] as f64
                })
            })
            .collect()
    };
    let e = speal_testkit::check(
        &format!("{name}: images R y + t"),
        &images(got),
        &images(want),
        tol,
    )?;
    worst = worst.max(e);
    Ok(worst as f32)
}

/// Relative gap between ranks `at − 1` and `at` (0-based) of `matrix` sorted descending: the
/// margin of a top-`at` boundary; ∞ when there is no boundary.
fn boundary_gap(matrix: &[f32], at: usize) -> f32 {
    let mut v = matrix.to_vec();
    v.sort_by(|a, b| b.total_cmp(a));
    if at == 0 || at >= v.len() {
        return f32::INFINITY;
    }
    (v[at - 1] - v[at]) / v[at - 1].abs().max(f32::MIN_POSITIVE)
}

/// The margin of the selection of cell `(i, j)` of one pair (facts §5.5 steps 2–3) on `s`
/// (K × K): over row `i` and column `j`, `|S − threshold|` of the line's top-k entries, and
/// the gap between ranks k and k+1 where the k-th passes the threshold.
fn lgr_margin(s: &[f32], k: usize, topk: usize, threshold: f32, (i, j): (usize, usize)) -> f32 {
    let line = |mut v: Vec<f32>| {
        let mut margin = f32::INFINITY;
        v.sort_by(|a, b| b.total_cmp(a));
        let kk = topk.min(v.len());
        for &x in &v[..kk] {
            margin = margin.min((x - threshold).abs());
        }
        if kk > 0 && kk < v.len() && v[kk - 1] > threshold {
            margin = margin.min(v[kk - 1] - v[kk]);
        }
        margin
    };
    let row = line(s[i * k..(i + 1) * k].to_vec());
    row.min(line((0..k).map(|r| s[r * k + j]).collect()))
}

/// The margin of a skeleton patch (spec §4) of the reference's centre `mine` against the
/// engine's `theirs`: among the K + 1 fine points nearest to `mine`, the smallest distance gap
/// between consecutive ones, in units of what the two centres can move it by — twice their
/// distance, plus the rounding of the expanded formula (a few ulp of `‖c‖² + ‖p‖²`, over
/// `2d`). Below 1 the two patches may legitimately differ in members or order.
fn patch_margin(fine: &[Point], mine: &Point, theirs: &Point, k: usize) -> f32 {
    let mut sq = vec![0f32; fine.len()];
    sq_norms(fine, &mut sq);
    let mut cc = [0f32];
    sq_norms(std::slice::from_ref(mine), &mut cc);
    let mut d: Vec<(f32, f32)> = fine
        .iter()
        .zip(&sq)
        .map(|(p, &pp)| (expanded_sq_distance(mine, p, cc[0], pp), pp))
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0));
    let moved = 2.0 * speal_core::transformer::geometry::distance(mine, theirs);
    (1..=k.min(d.len().saturating_sub(1)))
        .map(|t| {
            let (lo, hi) = (d[t - 1].0.sqrt(), d[t].0.sqrt());
            let rounding = 4.0 * f32::EPSILON * (cc[0] + d[t].1) / (2.0 * hi.max(1e-6));
            (hi - lo) / (moved + rounding)
        })
        .fold(f32::INFINITY, f32::min)
}

/// Whether a weighted Kabsch problem pins its rotation down: well determined
/// ([`determined`]: identical weights still leave a rank-deficient `H`'s rotation to
/// rounding) and, given the relative discrepancy between the two sides' weights, within
/// `TOL`/10 by the first-order bound [`rotation_sensitivity`] (room for second-order terms).
fn pinned_down(x: &[Point], y: &[Point], w: &[f32], other: &[f32]) -> bool {
    let eps = w
        .iter()
        .zip(other)
        .filter(|(a, _)| **a > 0.0)
        .map(|(&a, &b)| ((a - b).abs() / a) as f64)
        .fold(f64::EPSILON, f64::max);
    determined(x, y, w) && rotation_sensitivity(x, y, w, eps) <= TOL as f64 / 10.0
}

/// `min |‖x − (R y + t)‖ − radius|` over the correspondences, in f64.
fn residual_margin(t: &Transform, x: &[Point], y: &[Point], radius: f32) -> f32 {
    x.iter()
        .zip(y)
        .map(|(p, q)| {
            let d2: f64 = (0..3)
                .map(|a| {
                    let m: f64 =
                        (0..3).map(|c| t[a][c] as f64 * q[c] as f64).sum::<f64>() + t[a][3] as f64;
                    (p[a] as f64 - m).powi(2)
                })
                .sum();
            (d2.sqrt() - radius as f64).abs() as f32
        })
        .fold(f32::INFINITY, f32::min)
}

/// The margin of the first decision at which two greedy spectral acceptances (spec §4) part,
/// on the reference's eigenvector `x` over the pairs `pairs` (positions of the reference's
/// `C_s`): replaying the common prefix, the gap `|x_a − x_b|` between the two choices, the
/// distance to 0 of the pick where one side stops, or `|1 − e²|` (f64 distances) of the
/// compatibility decision that removed the other side's pick.
fn spectral_margin(
    skeleton: [&[Point]; 2],
    pairs: &[(u32, u32)],
    x: &[f32],
    tau: f32,
    mine: &[(u32, u32)],
    theirs: &[(u32, u32)],
) -> f32 {
    let n = pairs.len();
    let d = |s: &[Point], a: u32, b: u32| {
        let (p, q) = (s[a as usize], s[b as usize]);
        (0..3)
            .map(|i| (p[i] as f64 - q[i] as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let e2 = |a: usize, b: usize| {
        let e = (d(skeleton[0], pairs[a].0, pairs[b].0) - d(skeleton[1], pairs[a].1, pairs[b].1))
            / tau as f64;
        e * e
    };
    let position = |p: &(u32, u32)| pairs.iter().position(|q| q == p);
    let mut alive = vec![true; n];
    // Which accepted pair removed each candidate.
    let mut removed_by: Vec<Option<usize>> = vec![None; n];
    let mut step = 0;
    while step < mine.len() && step < theirs.len() && mine[step] == theirs[step] {
        let Some(a) = position(&mine[step]) else {
            return 0.0;
        };
        alive[a] = false;
        for b in 0..n {
            if alive[b] && (pairs[b].0 == pairs[a].0 || pairs[b].1 == pairs[a].1 || e2(a, b) >= 1.0)
            {
                alive[b] = false;
                removed_by[b] = Some(a);
            }
        }
        step += 1;
    }
    let removal = |b: usize| match removed_by[b] {
        Some(a) if pairs[b].0 != pairs[a].0 && pairs[b].1 != pairs[a].1 => {
            (1.0 - e2(a, b)).abs() as f32
        }
        _ => f32::INFINITY,
    };
    let pick = |side: &[(u32, u32)]| side.get(step).and_then(position);
    match (pick(mine), pick(theirs)) {
        (Some(a), Some(b)) if alive[b] => (x[a] - x[b]).abs(),
        (Some(_), Some(b)) => removal(b),
        (Some(a), None) => x[a].abs(),
        (None, Some(b)) if alive[b] => x[b].abs(),
        (None, Some(b)) => removal(b),
        (None, None) => f32::INFINITY,
    }
}

// ---------------------------------------------------------------------------------------------
// The property

/// Summary of one case, printed with `--nocapture`.
#[derive(Debug, Default)]
struct Worst {
    backbone: [f32; 2],
    feats: f32,
    skeleton: f32,
    coarse_scores: f32,
    log_assignment: f32,
    corr_scores: f32,
    transforms: [f32; 3],
}

fn check(
    config: &ModelConfig,
    state: &StateDict,
    r: &[Point],
    src: &[Point],
) -> Result<String, TestCaseError> {
    let blob = blob_of(config, state);
    let model = Model::open(blob.as_slice()).unwrap();
    // The default worst case of dense correspondences, mutual or not.
    let cap = Capacity::for_points(r.len().max(src.len()) as u32);
    let core = match run_core(config, &model, &cap, src, r) {
        Ok(c) => c,
        Err(e @ Error::TooFewPoints { .. }) => {
            reject!("too coarse for the layout: {}", e);
            unreachable!()
        }
        Err(e) => return Err(TestCaseError::fail(format!("core: {e}"))),
    };
    COMPARED.fetch_add(1, Ordering::Relaxed);
    let detail = core_detail(config, &model, &cap, &core);
    prop_assert_eq!(
        &detail.hybrid,
        &core.hybrid,
        "the matching stage reruns identically"
    );

    let device = plain_device();
    let reference = Reference::load(config, state, &device).unwrap();
    let bytes = speal_core::pyramid::build::bytes(config, &cap)
        + speal_core::backbone::plan::bytes(config, &cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let pyramid = speal_core::pyramid::build(config, &cap, &mut carver, r, src).unwrap();
    let model_weights = model.weights();
    let core_bb = speal_core::backbone::forward(
        config,
        &cap,
        &model_weights.backbone,
        &pyramid,
        &mut carver,
        |_, _, _| {},
    )
    .unwrap();
    let cc = config.coarse_channels();
    let n_ref = core.clouds[0].nodes.len();
    let core_coarse = [
        core_bb.feats_c[..n_ref * cc].to_vec(),
        core_bb.feats_c[n_ref * cc..].to_vec(),
    ];
    let mut w = Worst::default();

    // Backbone (facts §3) on the shared pyramid. Random weights occasionally amplify the two
    // sides' rounding past `TOL` (about once in several hundred cases, at up to ~1.2e-4; the
    // backbone itself is held to `TOL` by `backbone_props` and `backbone_golden`); the later
    // stages are then run from the engine's backbone outputs, the same inputs.
    let own_bb: [BackboneCloud; 2] = reference.backbone_features(&pyramid).unwrap();
    let mut backbone_note = String::new();
    for (c, side) in ["ref", "src"].iter().enumerate() {
        prop_assert_eq!(&own_bb[c].nodes, &core.clouds[c].nodes);
        prop_assert_eq!(&own_bb[c].fine, &core.clouds[c].fine);
        let err = |got: &[f32], want: &[f32]| {
            got.iter()
                .zip(want)
                .map(|(g, w)| (g - w).abs() / w.abs().max(1.0))
                .fold(
                    0f32,
                    |m, e| if e.is_nan() { f32::INFINITY } else { m.max(e) },
                )
        };
        let e1 = err(&core.clouds[c].feats_f, &values(&own_bb[c].feats_f));
        let e2 = err(&core_coarse[c], &values(&own_bb[c].feats_c));
        w.backbone = [w.backbone[0].max(e1), w.backbone[1].max(e2)];
        // Amplified rounding stays within an order of magnitude of `TOL`; more is a defect
        // of one side, which no fallback may hide.
        prop_assert!(
            e1.max(e2) <= 10.0 * TOL,
            "{side} backbone differs by {:.1e}",
            e1.max(e2)
        );
        if e1.max(e2) > TOL {
            backbone_note = format!(
                "; {side} backbone rounding {:.1e}, later stages on the engine's backbone outputs",
                e1.max(e2)
            );
        }
    }
    let bb: [BackboneCloud; 2] = if backbone_note.is_empty() {
        own_bb
    } else {
        fallback(0, "the engine's backbone outputs")?;
        let fc = config.backbone.output_dim as usize;
        std::array::from_fn(|c| {
            let cloud = &core.clouds[c];
            BackboneCloud {
                nodes: cloud.nodes.clone(),
                fine: cloud.fine.clone(),
                feats_f: Tensor::from_data(
                    TensorData::new(cloud.feats_f.clone(), [cloud.fine.len(), fc]),
                    &device,
                ),
                feats_c: Tensor::from_data(
                    TensorData::new(core_coarse[c].clone(), [cloud.nodes.len(), cc]),
                    &device,
                ),
            }
        })
    };

    // SEM (spec §2) fed the engine's coarse features: the same inputs, the same outputs.
    let sem = reference.head.sem.as_ref().unwrap();
    for (c, side) in ["ref", "src"].iter().enumerate() {
        let nodes = &core.clouds[c].nodes;
        let feats = Tensor::<2>::from_data(
            TensorData::new(core_coarse[c].clone(), [nodes.len(), cc]),
            &device,
        );
        let out = sem.forward(nodes, feats).unwrap();
        let flat_core: Vec<f32> = core.clouds[c].skeleton.iter().flatten().copied().collect();
        for (name, got, want) in [
            ("skeleton points", &flat_core, values(&out.points)),
            ("radii", &core.clouds[c].radii, values(&out.radii)),
            (
                "SEM weights",
                &core.clouds[c].sem_weights,
                values(&out.weights),
            ),
            (
                "skeletal features",
                &core.clouds[c].sem_feats,
                values(&out.feats),
            ),
        ] {
            w.skeleton = w
                .skeleton
                .max(close(&format!("{side} {name}"), got, &want)?);
        }
    }

    // The reference end to end: its own SEM on its own coarse features, then the transformer
    // on its own tokens. The backbone's rounding (above, ~1e-5) reaches the transformer's
    // output amplified: a peaked SEM softmax moves skeleton points, the expanded distance of a
    // skeleton token to itself is cancellation noise (facts §8 item 22) that an ulp of a
    // coordinate moves, and six attention layers follow. Where that shows beyond the
    // tolerance, the transformer runs again on the engine's inputs (coarse features, skeleton
    // points, skeletal features, bit for bit, as `transformer_props`) and must then agree;
    // matching and registration go on from there.
    let own = reference.coarse(&bb).unwrap();
    let own_out: RegisterOutput = reference.finish(&bb, &own).unwrap();
    let agree = |out: &RegisterOutput| -> Result<f32, TestCaseError> {
        let mut worst = 0f32;
        for (c, side) in ["ref", "src"].iter().enumerate() {
            let mine = &out.clouds[c];
            let flat_mine: Vec<f32> = mine.skeleton_points.iter().flatten().copied().collect();
            let flat_core: Vec<f32> = core.clouds[c].skeleton.iter().flatten().copied().collect();
            for (name, got, want) in [
                ("skeleton points", &flat_core, &flat_mine),
                ("radii", &core.clouds[c].radii, &mine.skeleton_radii),
                ("H", &core.clouds[c].feats_c, &mine.feats_c),
                ("H_s", &core.clouds[c].skeleton_feats, &mine.skeleton_feats),
            ] {
                worst = worst.max(close(&format!("{side} {name}"), got, want)?);
            }
        }
        Ok(worst)
    };
    let (reg_out, chain) = match agree(&own_out) {
        Ok(e) => {
            w.feats = w.feats.max(e);
            (own_out, "own SEM")
        }
        Err(_) => {
            fallback(1, "the engine's transformer inputs")?;
            let own_sides = [&own.ref_, &own.src];
            let inputs: Vec<(Vec<Point>, Tensor<2>, usize)> = (0..2)
                .map(|c| {
                    let mut tokens = bb[c].nodes.clone();
                    tokens.extend(&core.clouds[c].skeleton);
                    let ns = core.clouds[c].skeleton.len();
                    let sem_feats = Tensor::<2>::from_data(
                        TensorData::new(core.clouds[c].sem_feats.clone(), [ns, cc]),
                        &device,
                    );
                    let coarse = Tensor::<2>::from_data(
                        TensorData::new(core_coarse[c].clone(), [bb[c].nodes.len(), cc]),
                        &device,
                    );
                    let feats = Tensor::cat(vec![coarse, sem_feats], 0);
                    (tokens, feats, bb[c].nodes.len())
                })
                .collect();
            let [tr, ts] = reference
                .head
                .transformer
                .forward([
                    (&inputs[0].0, inputs[0].1.clone(), inputs[0].2),
                    (&inputs[1].0, inputs[1].1.clone(), inputs[1].2),
                ])
                .unwrap();
            let coarse_of = |c: usize, t: speal_trainer::reference::CloudTokens| CloudCoarse {
                skeleton: own_sides[c].skeleton.clone(),
                tokens: inputs[c].0.clone(),
                in_proj: t.in_proj,
                layers: t.layers,
                feats_raw: t.feats_raw,
                feats: t.feats,
            };
            let coarse = CoarseOutput {
                ref_: coarse_of(0, tr),
                src: coarse_of(1, ts),
            };
            let out = reference.finish(&bb, &coarse).unwrap();
            for (c, side) in ["ref", "src"].iter().enumerate() {
                let mine = &out.clouds[c];
                let e1 = close(&format!("{side} H"), &core.clouds[c].feats_c, &mine.feats_c)?;
                let e2 = close(
                    &format!("{side} H_s"),
                    &core.clouds[c].skeleton_feats,
                    &mine.skeleton_feats,
                )?;
                w.feats = w.feats.max(e1).max(e2);
            }
            (out, "the engine's transformer inputs")
        }
    };

    // Matching (facts §5.2–5.3, spec §4). Where a discrete outcome differs at a near-tie, the
    // stages after it are compared on the engine's outcome.
    let mut divergences: Vec<String> = Vec::new();
    let m = &reg_out.matching;
    for c in 0..2 {
        let p = &m.partitions[c];
        let (p2n, sizes, knn) = &detail.partitions[c];
        prop_assert_eq!(&p.point_to_node, p2n, "partition {}", c);
        prop_assert_eq!(&p.node_sizes, sizes);
        prop_assert_eq!(&p.knn, knn);
    }
    let ns = config.skeleton.num_skeleton as usize;
    let sk = m.skeletal.as_ref().unwrap();
    let ref_cs: Vec<(u32, u32)> = sk
        .selection
        .ref_index
        .iter()
        .zip(&sk.selection.src_index)
        .map(|(&a, &b)| (a, b))
        .collect();
    let (core_cs, core_cs_scores, core_accepted) = &detail.skeletal;
    // Skeletal scores of the engine's pairs against the reference's score matrix.
    let want: Vec<f32> = core_cs
        .iter()
        .map(|&(a, b)| sk.selection.matrix[a as usize * ns + b as usize])
        .collect();
    w.coarse_scores =
        w.coarse_scores
            .max(close_relative("skeletal scores", core_cs_scores, &want)?);
    let (set_r, set_c): (BTreeSet<_>, BTreeSet<_>) = (
        ref_cs.iter().copied().collect(),
        core_cs.iter().copied().collect(),
    );
    // Spectral denoising (spec §4) fed the engine's C_s, pair for pair.
    let core_skeletons = [&core.clouds[0].skeleton[..], &core.clouds[1].skeleton[..]];
    let (cs_ref, cs_src): (Vec<u32>, Vec<u32>) = core_cs.iter().copied().unzip();
    let tau = config.skeleton.spectral_tau;
    let keep = config.skeleton.num_kept as usize;
    let fed = ref_matching::spectral_denoising(
        core_skeletons[0],
        core_skeletons[1],
        &cs_ref,
        &cs_src,
        tau,
        keep,
        &device,
    )
    .unwrap();
    let as_pairs = |cs: &[(u32, u32)], acc: &[u32]| -> Vec<(u32, u32)> {
        acc.iter().map(|&a| cs[a as usize]).collect()
    };
    let accepted_c = as_pairs(core_cs, core_accepted);
    let accepted_fed = as_pairs(core_cs, &fed.accepted);
    let mut skeleton_same = accepted_fed == accepted_c;
    if !skeleton_same {
        let margin = spectral_margin(
            core_skeletons,
            core_cs,
            &fed.eigenvector,
            tau,
            &accepted_fed,
            &accepted_c,
        );
        prop_assert!(
            margin < MARGIN,
            "accepted skeletal pairs {:?} vs reference {:?} on the same C_s, margin {:.2e}",
            accepted_c,
            accepted_fed,
            margin
        );
        divergences.push(format!("spectral {margin:.0e}"));
    }
    if set_r != set_c {
        let gap = boundary_gap(&sk.selection.matrix, ref_cs.len());
        prop_assert!(
            gap < MARGIN,
            "skeletal sets differ with a boundary gap of {:.2e}",
            gap
        );
        divergences.push(format!("C_s boundary {gap:.0e}"));
        skeleton_same = false;
    } else if skeleton_same {
        // The same set, in an order that differs only at near-ties. On the engine's skeleton
        // positions (δ = 0) the acceptance must be the engine's up to a near-tie; on the
        // reference's own positions (within `TOL` of the engine's) the compatibilities and the
        // eigenvector move with them, and the stage itself is compared on equal inputs above.
        let delta = (0..2)
            .flat_map(|c| {
                let mine = &reg_out.clouds[c].skeleton_points;
                mine.iter()
                    .zip(core_skeletons[c])
                    .map(|(a, b)| speal_core::transformer::geometry::distance(a, b))
                    .collect::<Vec<_>>()
            })
            .fold(0f32, f32::max);
        let accepted_r = as_pairs(&ref_cs, &sk.spectral.accepted);
        if accepted_r != accepted_c {
            if delta == 0.0 {
                let margin = spectral_margin(
                    core_skeletons,
                    &ref_cs,
                    &sk.spectral.eigenvector,
                    tau,
                    &accepted_r,
                    &accepted_c,
                );
                prop_assert!(
                    margin < MARGIN,
                    "accepted skeletal pairs differ, margin {:.2e}",
                    margin
                );
                divergences.push(format!("spectral {margin:.0e}"));
            } else {
                divergences.push(format!(
                    "spectral on own skeleton positions (δ {delta:.0e})"
                ));
            }
            skeleton_same = false;
        }
    }

    // Every engine entry's patches and score against the reference's functions of them.
    let h = &m.hybrid;
    let ch = &core.hybrid;
    let k = h.k;
    let kept = |sel: &ref_matching::Selection, r: u32, s: u32| {
        let i = sel.kept_ref.binary_search(&r).ok()?;
        let j = sel.kept_src.binary_search(&s).ok()?;
        Some(sel.matrix[i * sel.kept_src.len() + j])
    };
    let mut want = Vec::new();
    for p in 0..ch.ref_index.len() {
        let (r, s) = (ch.ref_index[p], ch.src_index[p]);
        let (rp, sp) = (
            &ch.ref_patches[p * k..(p + 1) * k],
            &ch.src_patches[p * k..(p + 1) * k],
        );
        if p < ch.num_superpoint {
            let v = kept(&m.superpoint, r, s);
            prop_assert!(v.is_some(), "entry {} pairs an empty node", p);
            want.push(v.unwrap_or(0.0));
            prop_assert_eq!(rp, &m.partitions[0].knn[r as usize * k..][..k]);
            prop_assert_eq!(sp, &m.partitions[1].knn[s as usize * k..][..k]);
        } else {
            want.push(sk.selection.matrix[r as usize * ns + s as usize]);
            for (c, (patch, i)) in [(rp, r), (sp, s)].into_iter().enumerate() {
                let cloud = &core.clouds[c];
                let centre = [cloud.skeleton[i as usize]];
                let mine =
                    ref_matching::nearest_fine_points(&cloud.fine, &centre, k, &device).unwrap();
                prop_assert_eq!(patch, &mine[..], "skeleton patch of entry {}", p);
            }
        }
    }
    w.coarse_scores = w
        .coarse_scores
        .max(close_relative("hybrid scores", &ch.score, &want)?);
    let ids = |x: &[u32], y: &[u32], n_sp: usize| -> BTreeSet<(bool, u32, u32)> {
        (0..x.len()).map(|p| (p >= n_sp, x[p], y[p])).collect()
    };
    let same_entries = ids(&h.ref_index, &h.src_index, h.num_superpoint)
        == ids(&ch.ref_index, &ch.src_index, ch.num_superpoint);
    if skeleton_same {
        prop_assert_eq!(h.num_superpoint, ch.num_superpoint);
        if !same_entries {
            let gap = boundary_gap(&m.superpoint.matrix, ch.ref_index.len())
                .min(boundary_gap(&m.superpoint.matrix, ch.num_superpoint));
            prop_assert!(
                gap < MARGIN,
                "node correspondences differ, boundary gap {:.2e}",
                gap
            );
            divergences.push(format!("C boundary {gap:.0e}"));
        }
    }

    // Registration (facts §5.4–5.6) on the engine's hybrid patches.
    let fine = bb.each_ref().map(|b| FineCloud {
        points: &b.fine,
        feats: b.feats_f.clone(),
    });
    let reg = ref_registration::register(
        config,
        reference.alpha,
        fine,
        &ch.ref_patches,
        &ch.src_patches,
    )
    .unwrap();
    let n = k + 1;
    let pairs = ch.ref_index.len();
    prop_assert_eq!(detail.log_assignment.len(), pairs);
    for p in 0..pairs {
        let valid =
            |patch: &[u32], pad: usize, t: usize| t == k || (patch[p * k + t] as usize) < pad;
        let (pr, ps) = (core.clouds[0].fine.len(), core.clouds[1].fine.len());
        let (mut got, mut want) = (Vec::new(), Vec::new());
        for i in 0..n {
            for j in 0..n {
                if valid(&ch.ref_patches, pr, i) && valid(&ch.src_patches, ps, j) {
                    got.push(detail.log_assignment[p][i * n + j]);
                    want.push(reg.log_assignment[p * n * n + i * n + j]);
                }
            }
        }
        w.log_assignment = w
            .log_assignment
            .max(close(&format!("Q[{p}]"), &got, &want)?);
        let mask: Vec<bool> = detail.masks[p].iter().map(|&x| x != 0).collect();
        let mine = &reg.correspondences[p * k * k..(p + 1) * k * k];
        if mask[..] != mine[..] {
            let r = &config.registration;
            let margin = (0..k * k)
                .filter(|&c| mask[c] != mine[c])
                .map(|c| {
                    lgr_margin(
                        &reg.assignment[p * k * k..(p + 1) * k * k],
                        k,
                        r.topk as usize,
                        r.confidence_threshold,
                        (c / k, c % k),
                    )
                })
                .fold(f32::INFINITY, f32::min);
            prop_assert!(
                margin < MARGIN,
                "correspondence mask of pair {} differs, margin {:.2e}",
                p,
                margin
            );
            reject!("LGR selection near-tie ({:.2e})", margin);
        }
    }
    prop_assert_eq!(&core.ref_points, &reg.ref_points);
    prop_assert_eq!(&core.src_points, &reg.src_points);
    w.corr_scores = close("correspondence scores", &core.scores, &reg.corr_scores)?;

    // Hypotheses: compared where the chunk pins the rotation down to well within the tolerance
    // given the measured score discrepancy; inlier counts must agree unless a residual sits at
    // the radius or the rotation is not pinned down.
    let radius = config.registration.acceptance_radius;
    let scale = core
        .ref_points
        .iter()
        .chain(&core.src_points)
        .flatten()
        .fold(1f32, |m, v| m.max(v.abs()));
    prop_assert_eq!(detail.locals.len(), reg.hypotheses.len());
    let mut unexplained = false;
    let mut explained = false;
    for ((t, inliers), hyp) in detail.locals.iter().zip(&reg.hypotheses) {
        let (s, e) = hyp.chunk;
        let chunk = (
            &reg.ref_points[s..e],
            &reg.src_points[s..e],
            &reg.corr_scores[s..e],
        );
        let pinned = pinned_down(chunk.0, chunk.1, chunk.2, &core.scores[s..e]);
        if pinned {
            w.transforms[0] = w.transforms[0].max(close_transform(
                "local transform",
                t,
                &hyp.transform,
                chunk.1,
            )?);
        }
        if *inliers != hyp.inliers {
            let margin = residual_margin(&hyp.transform, &reg.ref_points, &reg.src_points, radius);
            if pinned && margin >= MARGIN * scale {
                unexplained = true;
            } else {
                explained = true;
            }
        }
    }
    prop_assert!(
        !unexplained,
        "inlier counts differ on a determined hypothesis away from the radius"
    );
    let winner = |counts: &mut dyn Iterator<Item = u32>| {
        let mut best: Option<(usize, u32)> = None;
        for (i, c) in counts.enumerate() {
            if best.is_none_or(|(_, b)| c > b) {
                best = Some((i, c));
            }
        }
        best
    };
    let wc = winner(&mut detail.locals.iter().map(|l| l.1));
    let wr = winner(&mut reg.hypotheses.iter().map(|h| h.inliers));
    if wc != wr {
        prop_assert!(
            explained,
            "winning hypothesis {:?} vs reference {:?}",
            wc,
            wr
        );
        reject!("hypothesis selection near-tie");
    }
    prop_assert_eq!(detail.inliers, reg.inliers);
    prop_assert_eq!(core.inliers, reg.inliers);

    // Refinement: each solve on the inlier-masked scores of the previous estimate.
    prop_assert_eq!(detail.refinements.len(), reg.refinements.len());
    let mut previous = match wr {
        Some((i, _)) => reg.hypotheses[i].transform,
        None => reg.refinements[0],
    };
    let mut used: Vec<Point> = Vec::new();
    for (step, (tc, tr)) in detail.refinements.iter().zip(&reg.refinements).enumerate() {
        // The solve's weights: the original scores of the previous estimate's inliers.
        let weights: Vec<f32> = reg
            .ref_points
            .iter()
            .zip(&reg.src_points)
            .zip(&reg.corr_scores)
            .map(|((x, y), &s)| {
                let d2: f32 = (0..3)
                    .map(|a| {
                        let m = previous[a][0] * y[0]
                            + previous[a][1] * y[1]
                            + previous[a][2] * y[2]
                            + previous[a][3];
                        (x[a] - m).powi(2)
                    })
                    .sum();
                if d2.sqrt() < radius { s } else { 0.0 }
            })
            .collect();
        used = reg
            .src_points
            .iter()
            .zip(&weights)
            .filter(|(_, w)| **w > 0.0)
            .map(|(y, _)| *y)
            .collect();
        if close_transform("", tc, tr, &used).is_err() {
            let margin = residual_margin(&previous, &reg.ref_points, &reg.src_points, radius);
            let core_weights: Vec<f32> = core
                .scores
                .iter()
                .zip(&weights)
                .map(|(&c, &w)| if w > 0.0 { c } else { 0.0 })
                .collect();
            let pinned = pinned_down(&reg.ref_points, &reg.src_points, &weights, &core_weights);
            prop_assert!(
                !pinned || margin < MARGIN * scale,
                "refinement {} differs: {:?} vs reference {:?} (margin {:.2e})",
                step,
                tc,
                tr,
                margin
            );
            reject!("refinement near-tie or undetermined");
        }
        w.transforms[1] = w.transforms[1].max(close_transform(
            &format!("refinement {step}"),
            tc,
            tr,
            &used,
        )?);
        previous = *tr;
    }
    w.transforms[2] = w.transforms[2].max(close_transform(
        "transform",
        &core.transform,
        &reg.transform,
        &used,
    )?);
    prop_assert_eq!(flat(&detail.transform), flat(&core.transform));

    // The reference's own end-to-end composition: where its hybrid set equals the engine's
    // entry for entry, its registration is the run above (permuted where the order differs at
    // near-ties). Its skeleton patches come from its own skeleton points (within `TOL` of the
    // engine's), so a patch may differ only at a near-tie of the K-th nearest fine point.
    let mut patches_same = true;
    if skeleton_same && same_entries {
        for p in 0..h.len() {
            let kind = p >= h.num_superpoint;
            let q = (0..ch.ref_index.len())
                .find(|&q| {
                    (q >= ch.num_superpoint) == kind
                        && ch.ref_index[q] == h.ref_index[p]
                        && ch.src_index[q] == h.src_index[p]
                })
                .unwrap();
            for (c, (mine, theirs)) in [
                (&h.ref_patches, &ch.ref_patches),
                (&h.src_patches, &ch.src_patches),
            ]
            .into_iter()
            .enumerate()
            {
                if mine[p * k..(p + 1) * k] == theirs[q * k..(q + 1) * k] {
                    continue;
                }
                prop_assert!(kind, "node patch of entry {} differs", p);
                let index = [h.ref_index[p], h.src_index[p]][c] as usize;
                let centre = reg_out.clouds[c].skeleton_points[index];
                let theirs_centre = core.clouds[c].skeleton[index];
                let margin = patch_margin(&core.clouds[c].fine, &centre, &theirs_centre, k);
                prop_assert!(
                    margin < 1.0,
                    "skeleton patch of entry {} differs, margin {:.2e}",
                    p,
                    margin
                );
                divergences.push(format!("skeleton patch {margin:.1}"));
                patches_same = false;
            }
        }
    }
    let same_order = patches_same
        && h.ref_index == ch.ref_index
        && h.src_index == ch.src_index
        && h.ref_patches == ch.ref_patches
        && h.src_patches == ch.src_patches;
    if skeleton_same && same_entries {
        // Skeleton entries in acceptance order; superpoint entries best first, so two entries
        // may appear in the other order only when their scores are a near-tie.
        prop_assert_eq!(
            &h.ref_index[h.num_superpoint..],
            &ch.ref_index[ch.num_superpoint..]
        );
        prop_assert_eq!(
            &h.src_index[h.num_superpoint..],
            &ch.src_index[ch.num_superpoint..]
        );
        let pos: std::collections::BTreeMap<(u32, u32), usize> = (0..h.num_superpoint)
            .map(|p| ((h.ref_index[p], h.src_index[p]), p))
            .collect();
        for a in 0..ch.num_superpoint {
            for b in a + 1..ch.num_superpoint {
                let (pa, pb) = (
                    pos[&(ch.ref_index[a], ch.src_index[a])],
                    pos[&(ch.ref_index[b], ch.src_index[b])],
                );
                let (sa, sb) = (h.score[pa], h.score[pb]);
                prop_assert!(
                    pa < pb || (sb - sa).abs() < MARGIN * sa.abs().max(sb.abs()),
                    "entries {} and {} in the other order with scores {} and {}",
                    a,
                    b,
                    sa,
                    sb
                );
            }
        }
    }
    let own = &reg_out.registration;
    let mut own_e2e = "not compared (hybrid entries differ at near-ties)";
    if same_order {
        prop_assert_eq!(own, &reg);
        own_e2e = "identical";
    } else if skeleton_same && same_entries && patches_same {
        // The same entries in another order: per-pair results are the run above permuted, and
        // the estimate is the engine's unless the two orders break an inlier-count tie
        // between hypotheses differently.
        let key = |x: &[u32], y: &[u32], n_sp: usize, p: usize| (p >= n_sp, x[p], y[p]);
        let core_pos: std::collections::BTreeMap<_, usize> = (0..ch.ref_index.len())
            .map(|p| (key(&ch.ref_index, &ch.src_index, ch.num_superpoint, p), p))
            .collect();
        let order: Vec<usize> = (0..h.len())
            .map(|p| core_pos[&key(&h.ref_index, &h.src_index, h.num_superpoint, p)])
            .collect();
        let (kk, nn) = (k * k, n * n);
        for (p, &q) in order.iter().enumerate() {
            prop_assert_eq!(
                &own.log_assignment[p * nn..][..nn],
                &reg.log_assignment[q * nn..][..nn]
            );
            prop_assert_eq!(
                &own.assignment[p * kk..][..kk],
                &reg.assignment[q * kk..][..kk]
            );
            prop_assert_eq!(
                &own.correspondences[p * kk..][..kk],
                &reg.correspondences[q * kk..][..kk]
            );
        }
        let winner_pair = |r: &ref_registration::Registration, pair_of: &dyn Fn(usize) -> usize| {
            let mut best: Option<(usize, u32)> = None;
            for hyp in &r.hypotheses {
                if best.is_none_or(|(_, b)| hyp.inliers > b) {
                    best = Some((pair_of(hyp.chunk.0), hyp.inliers));
                }
            }
            best
        };
        let starts = |r: &ref_registration::Registration| -> Vec<usize> {
            let mut out = Vec::with_capacity(pairs + 1);
            let mut at = 0;
            for p in 0..pairs {
                out.push(at);
                at += r.correspondences[p * kk..][..kk]
                    .iter()
                    .filter(|&&m| m)
                    .count();
            }
            out
        };
        let (own_starts, reg_starts) = (starts(own), starts(&reg));
        let own_winner = winner_pair(own, &|c| order[own_starts.partition_point(|&s| s <= c) - 1]);
        let reg_winner = winner_pair(&reg, &|c| reg_starts.partition_point(|&s| s <= c) - 1);
        prop_assert_eq!(
            own_winner.map(|w| w.1),
            reg_winner.map(|w| w.1),
            "winning inlier count"
        );
        if own_winner == reg_winner {
            prop_assert_eq!(own.inliers, core.inliers);
            close_transform(
                "own end-to-end transform",
                &core.transform,
                &own.transform,
                &used,
            )?;
            own_e2e = "same entries permuted, same estimate";
        } else {
            own_e2e = "same entries permuted, another hypothesis wins an inlier-count tie";
        }
    }
    let cmax = reg.scores.iter().fold(0f32, |m, v| m.max(v.abs()));
    let notes = if divergences.is_empty() {
        String::new()
    } else {
        format!("; matching near-ties: {}", divergences.join(", "))
    };
    Ok(format!(
        "{} rejected, fallbacks backbone {} transformer {} of {} so far; transformer on {chain}; max |C| {cmax:.1}, P {pairs}, {} skeleton entries, {} correspondences, {} hypotheses, {} inliers, hybrid \
         order {} (own end to end: {own_e2e}); worst: backbone fine {:.1e}, coarse {:.1e}, feats {:.1e}, skeleton {:.1e}, coarse scores {:.1e} (relative), Q \
         {:.1e}, corr scores {:.1e}, transforms: local {:.1e}, refinements {:.1e}, estimate {:.1e}",
        REJECTED.load(Ordering::Relaxed),
        FALLBACKS[0].load(Ordering::Relaxed),
        FALLBACKS[1].load(Ordering::Relaxed),
        COMPARED.load(Ordering::Relaxed),
        pairs - ch.num_superpoint,
        reg.corr_scores.len(),
        reg.hypotheses.len(),
        reg.inliers,
        if same_order {
            "equal"
        } else {
            "differs at near-ties"
        },
        w.backbone[0],
        w.backbone[1],
        w.feats,
        w.skeleton,
        w.coarse_scores,
        w.log_assignment,
        w.corr_scores,
        w.transforms[0],
        w.transforms[1],
        w.transforms[2],
    ) + &notes
        + &backbone_note)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn core_matches_reference_end_to_end(
        config in arb_config(),
        n in 700usize..1200,
        extent in prop::sample::select(vec![28.0f32, 36.0]),
        shift in any::<bool>(),
        sem_spread in prop::sample::select(vec![4.0f32, 24.0]),
        seed in 0u64..10_000,
    ) {
        let state = weights(&config, seed, sem_spread);
        let voxel = config.voxel_size(config.num_stages() - 1);
        let (r, s) = clouds(n, extent, shift, voxel, seed + 1);
        let summary = check(&config, &state, &r, &s)?;
        println!("{}N_s {}, k_s {}, N_cs {}, N_k {}, τ {}, K {}, N_c {}, topk {}, mutual {}: {summary}",
            if shift { "shifted copy: " } else { "rotated copy: " },
            config.skeleton.num_skeleton, config.skeleton.k_s, config.skeleton.num_correspondences,
            config.skeleton.num_kept, config.skeleton.spectral_tau, config.matching.num_points_in_patch,
            config.matching.num_correspondences, config.registration.topk, config.registration.mutual);
    }
}

/// Bad input is a typed error of the reference, never a panic: clouds too small for the layout
/// or with a non-finite coordinate (the pyramid builder's errors), a patch slot past its cloud,
/// fewer fine points than K, a missing α.
#[test]
fn reference_refuses_bad_input_with_typed_errors() {
    use speal_trainer::reference::ReferenceError;
    let mut config = Preset::SpealKittiSmall.config();
    config.matching.num_points_in_patch = 32;
    config.matching.num_correspondences = 32;
    let state = weights(&config, 1, 4.0);
    let device = plain_device();
    let reference = Reference::load(&config, &state, &device).unwrap();
    let tiny = vec![[0.0f32, 0.0, 0.0]; 5];
    assert!(matches!(
        reference.register(&tiny, &tiny),
        Err(ReferenceError::Build(Error::TooFewPoints { .. }))
    ));
    let (mut r, s) = clouds(800, 28.0, false, 4.8, 3);
    // A valid pair first: the pyramid built for the reference equals the engine's.
    let out = reference.register(&s, &r).unwrap();
    let cap = Capacity::for_points(800);
    let mut arena = vec![0u64; speal_core::pyramid::build::bytes(&config, &cap) / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let pyramid = speal_core::pyramid::build(&config, &cap, &mut carver, &r, &s).unwrap();
    assert_eq!(out, reference.register_pyramid(&pyramid).unwrap());
    r[3][1] = f32::NAN;
    assert!(matches!(
        reference.register(&s, &r),
        Err(ReferenceError::Build(Error::NonFiniteCoordinate { .. }))
    ));

    let k = config.matching.num_points_in_patch as usize;
    let c = config.backbone.output_dim as usize;
    let points = vec![[0.5f32, 1.0, 2.0]; 4];
    let feats = || Tensor::<2>::zeros([4, c], &device);
    let cloud = || FineCloud {
        points: &points,
        feats: feats(),
    };
    let mut patches = vec![4u32; k];
    patches[0] = 9;
    let err = ref_registration::register(&config, 1.0, [cloud(), cloud()], &patches, &vec![4; k]);
    assert!(matches!(err, Err(ReferenceError::Input(_))), "{err:?}");
    let err = ref_registration::register(&config, 1.0, [cloud(), cloud()], &patches[..k - 1], &[]);
    assert!(matches!(err, Err(ReferenceError::Input(_))), "{err:?}");
    let err = ref_matching::partition(&points, &points[..1], k, &device);
    assert!(matches!(err, Err(ReferenceError::Input(_))), "{err:?}");

    let mut no_alpha = state.clone();
    no_alpha.tensors.remove("optimal_transport.alpha");
    assert!(matches!(
        Reference::load(&config, &no_alpha, &device),
        Err(ReferenceError::Missing(_))
    ));
}
