//! Core registration stage against the official GeoTransformer outputs (facts §5.4–5.6), fed
//! the golden fine points (`inputs.npz` `points_1`), fine features (`backbone.npz` `feats_f`),
//! patch tables (`partition.npz`) and node correspondences (`coarse.npz`): the patch scores,
//! the log-assignment (masked cells included, ≈ −1e12), the correspondence masks, every local
//! and refinement transform, the dense correspondences and the estimate, each within
//! 1e-4·max(1, |x|), in both Sinkhorn modes (local transforms: see `determined`). The node correspondences are fed in the golden
//! order, so every per-pair array and the correspondence list keep the golden order.

use speal_core::ModelConfig;
use speal_core::input::Point;
use speal_core::registration::{
    self, FineCloud, Observed, OtPath, PatchPairs, SinkhornMode, Transform, plan,
};
use speal_core::workspace::{Capacity, Carver};
use speal_core::{Error, Model};
use speal_exporter::blob::AlignedBytes;
use speal_host_tests::golden::{Golden, Npz, flat};
use speal_host_tests::{golden_blob, golden_config};
use speal_testkit::{Tol, assert_close};

const TOL: f32 = 1e-4;

/// The worst error of `got` against `want` at `TOL` ([`Tol::scaled`]); fails past it.
fn worst(name: &str, got: &[f32], want: &[f32]) -> f32 {
    assert_close(name, got, want, Tol::scaled(TOL.into())) as f32
}

/// Weighted RMS residual sqrt(Σ w̄ ‖x − T y‖² / Σ w̄) in f64, w̄ = w / (Σw + 1e-5).
fn rms(t: &Transform, x: &[Point], y: &[Point], w: &[f32]) -> f64 {
    let sum: f64 = w.iter().map(|&v| v as f64).sum();
    let (mut num, mut den) = (0.0, 0.0);
    for ((xc, yc), &wc) in x.iter().zip(y).zip(w) {
        let wn = wc as f64 / (sum + 1e-5);
        let mut d2 = 0.0;
        for r in 0..3 {
            let row = &t[r];
            let m = (0..3).map(|c| row[c] as f64 * yc[c] as f64).sum::<f64>() + row[3] as f64;
            d2 += (xc[r] as f64 - m).powi(2);
        }
        num += wn * d2;
        den += wn;
    }
    (num / den).sqrt()
}

/// Whether a chunk determines its rotation to well within the tolerance. The Procrustes
/// rotation moves by about ‖δH‖ / (σ₂ + d σ₃) for a perturbation δH of H = U Σ Vᵀ
/// (d = sign det H); the official H is built from f32 coordinates centred in f32, which at
/// these coordinates perturbs it by about 1e-5 σ₁. Chunks whose correspondences are nearly
/// collinear or coincide (mutual top-k pairs often share a point) leave the rotation about
/// that line free, and there two correct solvers legitimately disagree; the matrix is compared
/// where (σ₂ + d σ₃) ≥ 0.1 σ₁.
fn determined(x: &[Point], y: &[Point], w: &[f32]) -> bool {
    let sum: f64 = w.iter().map(|&v| v as f64).sum();
    let wn: Vec<f64> = w.iter().map(|&v| v as f64 / (sum + 1e-5)).collect();
    let centroid = |p: &[Point]| -> [f64; 3] {
        core::array::from_fn(|c| p.iter().zip(&wn).map(|(q, &v)| v * q[c] as f64).sum())
    };
    let (xc, yc) = (centroid(x), centroid(y));
    let mut h = [[0.0f64; 3]; 3];
    for ((xp, yp), &v) in x.iter().zip(y).zip(&wn) {
        for r in 0..3 {
            for c in 0..3 {
                h[r][c] += (yp[r] as f64 - yc[r]) * v * (xp[c] as f64 - xc[c]);
            }
        }
    }
    let det = h[0][0] * (h[1][1] * h[2][2] - h[1][2] * h[2][1])
        - h[0][1] * (h[1][0] * h[2][2] - h[1][2] * h[2][0])
        + h[0][2] * (h[1][0] * h[2][1] - h[1][1] * h[2][0]);
    let s = singular_values(&h);
    s[0] > 0.0 && (s[1] + det.signum() * s[2]) >= 0.1 * s[0]
}

/// Singular values (descending) of a 3×3 matrix: square roots of the eigenvalues of HᵀH by the
/// closed-form trigonometric solution for symmetric 3×3 matrices.
fn singular_values(h: &[[f64; 3]; 3]) -> [f64; 3] {
    let a: [[f64; 3]; 3] =
        core::array::from_fn(|r| core::array::from_fn(|c| (0..3).map(|k| h[k][r] * h[k][c]).sum()));
    let p1 = a[0][1].powi(2) + a[0][2].powi(2) + a[1][2].powi(2);
    let q = (a[0][0] + a[1][1] + a[2][2]) / 3.0;
    let p2 = (a[0][0] - q).powi(2) + (a[1][1] - q).powi(2) + (a[2][2] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let eig = if p == 0.0 {
        [q; 3]
    } else {
        let b: [[f64; 3]; 3] = core::array::from_fn(|r| {
            core::array::from_fn(|c| (a[r][c] - if r == c { q } else { 0.0 }) / p)
        });
        let det = b[0][0] * (b[1][1] * b[2][2] - b[1][2] * b[2][1])
            - b[0][1] * (b[1][0] * b[2][2] - b[1][2] * b[2][0])
            + b[0][2] * (b[1][0] * b[2][1] - b[1][1] * b[2][0]);
        let phi = (det / 2.0).clamp(-1.0, 1.0).acos() / 3.0;
        let e0 = q + 2.0 * p * phi.cos();
        let e2 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
        [e0, 3.0 * q - e0 - e2, e2]
    };
    eig.map(|e| e.max(0.0).sqrt())
}

struct Case {
    config: ModelConfig,
    blob: AlignedBytes,
    points: [Vec<Point>; 2],
    feats: [Vec<f32>; 2],
    ref_patches: Vec<u32>,
    src_patches: Vec<u32>,
    fine: Npz,
}

fn load(case: &str) -> Case {
    let g = Golden::case(case);
    let config = golden_config(case);
    let blob = golden_blob(case);
    let inputs = g.npz("inputs");
    let pts = inputs.get("points_1").f32();
    let n_ref = inputs.get("lengths_1").i64()[0] as usize;
    let all: Vec<Point> = pts.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let c = config.backbone.output_dim as usize;
    let feats = g.npz("backbone").get("feats_f").f32().to_vec();
    assert_eq!(feats.len(), all.len() * c);
    let partition = g.npz("partition");
    let coarse = g.npz("coarse");
    let k = config.matching.num_points_in_patch as usize;
    let patches = |side: &str| -> Vec<u32> {
        let knn = partition.get(&format!("{side}_node_knn_indices"));
        assert_eq!(knn.shape[1], k);
        let knn = knn.i64();
        coarse
            .get(&format!("{side}_node_corr_indices"))
            .i64()
            .iter()
            .flat_map(|&node| knn[node as usize * k..][..k].iter().map(|&i| i as u32))
            .collect()
    };
    Case {
        config,
        blob,
        points: [all[..n_ref].to_vec(), all[n_ref..].to_vec()],
        feats: [feats[..n_ref * c].to_vec(), feats[n_ref * c..].to_vec()],
        ref_patches: patches("ref"),
        src_patches: patches("src"),
        fine: g.npz("fine"),
    }
}

fn run(case_name: &str, mode: SinkhornMode) {
    let case = load(case_name);
    let model = Model::open(case.blob.as_slice()).unwrap();
    let config = case.config;
    let alpha = registration::alpha(model.weights()).unwrap();
    let cap = Capacity::for_points(case.points[0].len().max(case.points[1].len()) as u32);
    let bytes = plan::bytes(&config, &cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let k = config.matching.num_points_in_patch as usize;
    let n = k + 1;
    let f = &case.fine;
    let ot_input = f.get("ot_input_scores").f32();
    let matching = f.get("matching_scores").f32();
    let corr_mat = f.get("lgr_corr_mat").i64();
    let local = f.get("lgr_local_transforms");
    let refine = f.get("lgr_refine_transforms");
    let pairs = case.ref_patches.len() / k;
    assert_eq!(f.get("ot_input_scores").shape, [pairs, k, k]);

    // Golden correspondences and the kept chunks (pairs with ≥ threshold of them), in order.
    let points = |name: &str| -> Vec<Point> {
        f.get(name)
            .f32()
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect()
    };
    let (ref_corr, src_corr) = (points("ref_corr_points"), points("src_corr_points"));
    let corr_scores = f.get("corr_scores").f32();
    let mut chunks = Vec::new();
    let mut start = 0;
    for pair in corr_mat.chunks_exact(k * k) {
        let count = pair.iter().filter(|&&m| m != 0).count();
        if count >= config.registration.correspondence_threshold as usize {
            chunks.push((start, start + count));
        }
        start += count;
    }
    assert_eq!(start, corr_scores.len());
    assert_eq!(chunks.len(), local.shape[0]);

    let mut w = [0.0f32; 6];
    let mut compared = 0;
    let (mut seen_pairs, mut seen_local, mut seen_refine, mut exp_paths) = (0, 0, 0, 0);
    let out = registration::register(
        &config,
        &cap,
        alpha,
        mode,
        [0, 1].map(|c| FineCloud {
            points: &case.points[c],
            feats: &case.feats[c],
        }),
        PatchPairs {
            ref_patches: &case.ref_patches,
            src_patches: &case.src_patches,
        },
        &mut carver,
        |o| match o {
            Observed::Scores { pair, scores } => {
                let want = &ot_input[pair * k * k..][..k * k];
                w[0] = w[0].max(worst(&format!("ot_input_scores[{pair}]"), scores, want));
            }
            Observed::Transport {
                pair,
                log_assignment,
                path,
            } => {
                let want = &matching[pair * n * n..][..n * n];
                let name = format!("matching_scores[{pair}]");
                w[1] = w[1].max(worst(&name, log_assignment, want));
                match (mode, path) {
                    (SinkhornMode::Fast, OtPath::Exp { .. }) => exp_paths += 1,
                    (SinkhornMode::Log, OtPath::Log { fallback: false }) => {}
                    other => panic!("pair {pair}: unexpected path {other:?}"),
                }
            }
            Observed::Correspondences { pair, mask } => {
                let want = &corr_mat[pair * k * k..][..k * k];
                for (cell, (&m, &x)) in mask.iter().zip(want).enumerate() {
                    assert_eq!(m as i64, x, "lgr_corr_mat[{pair}] cell {cell}");
                }
                seen_pairs += 1;
            }
            Observed::LocalTransform {
                index, transform, ..
            } => {
                assert!(
                    index < local.shape[0],
                    "more local transforms than the golden"
                );
                let want: Transform = core::array::from_fn(|r| {
                    core::array::from_fn(|c| local.f32()[index * 16 + r * 4 + c])
                });
                let (start, end) = chunks[index];
                let (x, y) = (&ref_corr[start..end], &src_corr[start..end]);
                let wts = &corr_scores[start..end];
                let name = format!("lgr_local_transforms[{index}]");
                // Optimality on the official chunk: the same weighted RMS residual.
                let (got_rms, want_rms) = (rms(transform, x, y, wts), rms(&want, x, y, wts));
                let e = (got_rms - want_rms).abs() / want_rms.max(1.0);
                assert!(
                    e <= TOL as f64,
                    "{name}: RMS residual {got_rms} vs {want_rms}"
                );
                w[5] = w[5].max(e as f32);
                // The matrix itself where the chunk determines it (see `determined`).
                if determined(x, y, wts) {
                    w[2] = w[2].max(worst(&name, &flat(transform), &flat(&want)));
                    compared += 1;
                }
                seen_local += 1;
            }
            Observed::Refinement { step, transform } => {
                let want = &refine.f32()[step * 16..][..16];
                let name = format!("lgr_refine_transforms[{step}]");
                w[3] = w[3].max(worst(&name, &flat(transform), want));
                seen_refine += 1;
            }
        },
    )
    .unwrap();
    assert_eq!(
        carver.offset(),
        bytes,
        "registration takes exactly its plan"
    );
    assert_eq!(seen_pairs, pairs);
    assert_eq!(seen_local, local.shape[0], "local transform count");
    assert_eq!(seen_refine, refine.shape[0], "refinement count");
    assert_eq!(out.hypotheses as usize, local.shape[0]);
    assert!(compared > 0, "no determined local transform to compare");
    if mode == SinkhornMode::Fast {
        assert_eq!(exp_paths, pairs, "every golden pair runs in the exp domain");
    }

    assert_eq!(out.ref_points.len(), ref_corr.len(), "correspondence count");
    let e_ref = worst(
        "ref_corr_points",
        out.ref_points.as_flattened(),
        ref_corr.as_flattened(),
    );
    let e_src = worst(
        "src_corr_points",
        out.src_points.as_flattened(),
        src_corr.as_flattened(),
    );
    let e_scores = worst("corr_scores", out.scores, corr_scores);
    w[4] = worst(
        "estimated_transform",
        &flat(&out.transform),
        f.get("estimated_transform").f32(),
    );
    println!(
        "{case_name} {mode:?}: ot_input_scores {:.2e}, matching_scores {:.2e}, \
         lgr_local_transforms {:.2e} ({compared} of {seen_local} determined; RMS residual of all \
         {:.2e}), lgr_refine_transforms {:.2e}, ref_corr_points {e_ref:.2e}, src_corr_points \
         {e_src:.2e}, corr_scores {e_scores:.2e} ({} correspondences), estimated_transform \
         {:.2e}; lgr_corr_mat exact; winning hypothesis {} inliers",
        w[0],
        w[1],
        w[2],
        w[5],
        w[3],
        out.scores.len(),
        w[4],
        out.inliers,
    );
}

#[test]
fn kitti_small_fast_matches_official() {
    run("geotransformer_kitti_small", SinkhornMode::Fast);
}

#[test]
fn threedmatch_small_fast_matches_official() {
    run("geotransformer_3dmatch_small", SinkhornMode::Fast);
}

#[test]
fn kitti_small_log_domain_matches_official() {
    run("geotransformer_kitti_small", SinkhornMode::Log);
}

#[test]
fn threedmatch_small_log_domain_matches_official() {
    run("geotransformer_3dmatch_small", SinkhornMode::Log);
}

/// A capacity below the golden correspondence count is refused with the exact count needed.
#[test]
fn golden_correspondences_over_capacity_are_refused() {
    let case = load("geotransformer_kitti_small");
    let model = Model::open(case.blob.as_slice()).unwrap();
    let config = case.config;
    let needed = case.fine.get("corr_scores").shape[0] as u64;
    let mut cap = Capacity::for_points(case.points[0].len() as u32);
    cap.correspondences = needed as u32 - 1;
    let bytes = plan::bytes(&config, &cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let err = registration::register(
        &config,
        &cap,
        registration::alpha(model.weights()).unwrap(),
        SinkhornMode::Fast,
        [0, 1].map(|c| FineCloud {
            points: &case.points[c],
            feats: &case.feats[c],
        }),
        PatchPairs {
            ref_patches: &case.ref_patches,
            src_patches: &case.src_patches,
        },
        &mut carver,
        |_| {},
    )
    .unwrap_err();
    assert_eq!(
        err,
        Error::CapacityExceeded {
            what: speal_core::error::Resource::Correspondences,
            needed,
            capacity: needed - 1,
        }
    );
}
