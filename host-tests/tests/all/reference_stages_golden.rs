//! The burn reference's matching and registration stages against the official GeoTransformer
//! outputs of the shared golden cases (N_s = 0):
//!
//! * partition (facts §5.2) of the golden fine points and nodes against `partition.npz`:
//!   `point_to_node`, node masks and patch masks equal; patch slots equal except where two
//!   points have bitwise equal expanded distances (torch orders those arbitrarily, the
//!   reference by index);
//! * superpoint matching (facts §5.3) of the golden L2-normalised node features against
//!   `coarse.npz`: ≥ 95 % of the node pairs as a set (random weights make the scores nearly
//!   uniform; the README gives a boundary gap of 0.1 %), their scores within 1e-4 relative;
//! * optimal transport and LGR (facts §5.4–5.6) fed the golden patches, fine points and
//!   features, against `fine.npz`: every array within 1e-4·max(1, |x|), the correspondence
//!   masks exactly, local transforms by their weighted RMS residual on the official chunk and,
//!   where the chunk determines the rotation, element-wise.

use std::collections::{BTreeMap, BTreeSet};

use speal_core::transformer::geometry::{expanded_sq_distance, sq_norms};
use speal_exporter::import::read_safetensors;
use speal_host_tests::golden::{Golden, flat, points, split_level};
use speal_host_tests::golden_config;
use speal_host_tests::kabsch::{determined, rms};
use speal_testkit::{Tol, assert_close};
use speal_trainer::reference::burn::tensor::{Tensor, TensorData};
use speal_trainer::reference::matching::{partition, superpoint_matching};
use speal_trainer::reference::registration::{self, FineCloud, Transform};
use speal_trainer::reference::{Reference, plain_device};

const TOL: f32 = 1e-4;

/// The worst error of `got` against `want` at `TOL` ([`Tol::scaled`]); fails past it.
fn worst(name: &str, got: &[f32], want: &[f32]) -> f32 {
    assert_close(name, got, want, Tol::scaled(TOL.into())) as f32
}
const CASES: [&str; 2] = ["geotransformer_kitti_small", "geotransformer_3dmatch_small"];

fn tensor2(
    v: &[f32],
    rows: usize,
    device: &speal_trainer::reference::burn::tensor::Device,
) -> Tensor<2> {
    let c = v.len() / rows.max(1);
    Tensor::from_data(TensorData::new(v.to_vec(), [rows, c]), device)
}

#[test]
fn reference_partition_matches_official() {
    let device = plain_device();
    for case in CASES {
        let g = Golden::case(case);
        let config = golden_config(case);
        let k = config.matching.num_points_in_patch as usize;
        let inputs = g.npz("inputs");
        let fine = split_level(&inputs, 1);
        let nodes = split_level(&inputs, config.num_stages() - 1);
        let part = g.npz("partition");
        for (c, side) in ["ref", "src"].iter().enumerate() {
            let p = partition(&fine[c], &nodes[c], k, &device).unwrap();
            let want_p2n = part.get(&format!("{side}_point_to_node")).i64();
            let got: Vec<i64> = p.point_to_node.iter().map(|&x| x as i64).collect();
            assert_eq!(got, want_p2n, "{case} {side}: point_to_node");
            let want_mask = part.get(&format!("{side}_node_masks")).i64();
            let got: Vec<i64> = (0..nodes[c].len()).map(|m| p.node_mask(m) as i64).collect();
            assert_eq!(got, want_mask, "{case} {side}: node masks");
            let want_knn = part.get(&format!("{side}_node_knn_indices")).i64();
            let want_knn_mask = part.get(&format!("{side}_node_knn_masks")).i64();
            let nf = fine[c].len();
            let (mut nn, mut pp) = (vec![0f32; nodes[c].len()], vec![0f32; nf]);
            sq_norms(&nodes[c], &mut nn);
            sq_norms(&fine[c], &mut pp);
            let key = |m: usize, j: usize| {
                expanded_sq_distance(&nodes[c][m], &fine[c][j], nn[m], pp[j]).to_bits()
            };
            let mut permuted = 0;
            for m in 0..nodes[c].len() {
                let (got, want) = (&p.knn[m * k..(m + 1) * k], &want_knn[m * k..(m + 1) * k]);
                for t in 0..k {
                    let valid = want_knn_mask[m * k + t] != 0;
                    assert_eq!(
                        got[t] as usize != nf,
                        valid,
                        "{case} {side}: knn mask [{m}, {t}]"
                    );
                    if got[t] as i64 != want[t] {
                        assert!(valid, "{case} {side}: padding [{m}, {t}]");
                        assert_eq!(
                            key(m, got[t] as usize),
                            key(m, want[t] as usize),
                            "{case} {side}: knn [{m}, {t}] is not an exact tie"
                        );
                        permuted += 1;
                    }
                }
                let a: BTreeSet<i64> = got.iter().map(|&x| x as i64).collect();
                let b: BTreeSet<i64> = want.iter().copied().collect();
                assert_eq!(a, b, "{case} {side}: patch {m} as a set");
            }
            println!(
                "{case} {side}: partition equal, {permuted} patch slots permuted by exact ties"
            );
        }
    }
}

#[test]
fn reference_superpoint_matching_matches_official() {
    let device = plain_device();
    for case in CASES {
        let g = Golden::case(case);
        let config = golden_config(case);
        let part = g.npz("partition");
        let tr = g.npz("transformer");
        let coarse = g.npz("coarse");
        let mask = |side: &str| -> Vec<bool> {
            part.get(&format!("{side}_node_masks"))
                .i64()
                .iter()
                .map(|&m| m != 0)
                .collect()
        };
        let (mr, ms) = (mask("ref"), mask("src"));
        let sel = superpoint_matching(
            tensor2(tr.get("ref_feats_c").f32(), mr.len(), &device),
            &mr,
            tensor2(tr.get("src_feats_c").f32(), ms.len(), &device),
            &ms,
            config.matching.num_correspondences as usize,
            config.matching.dual_normalization,
        )
        .unwrap();
        let want_ref = coarse.get("ref_node_corr_indices").i64();
        let want_src = coarse.get("src_node_corr_indices").i64();
        let want_score = coarse.get("node_corr_scores").f32();
        assert_eq!(sel.score.len(), want_ref.len());
        for w in sel.score.windows(2) {
            assert!(w[0] >= w[1], "{case}: sorted descending");
        }
        let got: BTreeMap<(i64, i64), f32> = sel
            .ref_index
            .iter()
            .zip(&sel.src_index)
            .zip(&sel.score)
            .map(|((&r, &s), &v)| ((r as i64, s as i64), v))
            .collect();
        let (mut agree, mut rel) = (0, 0f32);
        for q in 0..want_ref.len() {
            if let Some(&v) = got.get(&(want_ref[q], want_src[q])) {
                agree += 1;
                let e = (v - want_score[q]).abs() / want_score[q].abs();
                assert!(e <= TOL, "{case}: score {v} vs {}", want_score[q]);
                rel = rel.max(e);
            }
        }
        println!(
            "{case}: {agree}/{} node correspondences as a set, scores within {rel:.2e} relative",
            want_ref.len()
        );
        assert!(agree * 100 >= want_ref.len() * 95, "{case}: {agree} agree");
    }
}

fn registration_case(case: &str) {
    let g = Golden::case(case);
    let config = golden_config(case);
    let state = read_safetensors(&g.dir.join("model.safetensors")).unwrap();
    let device = plain_device();
    let alpha = Reference::load(&config, &state, &device).unwrap().alpha;
    let inputs = g.npz("inputs");
    let fine = split_level(&inputs, 1);
    let c = config.backbone.output_dim as usize;
    let feats = g.npz("backbone");
    let feats = feats.get("feats_f").f32();
    let n_ref = fine[0].len();
    let part = g.npz("partition");
    let coarse = g.npz("coarse");
    let k = config.matching.num_points_in_patch as usize;
    let patches = |side: &str| -> Vec<u32> {
        let knn = part.get(&format!("{side}_node_knn_indices")).i64();
        coarse
            .get(&format!("{side}_node_corr_indices"))
            .i64()
            .iter()
            .flat_map(|&m| knn[m as usize * k..][..k].iter().map(|&i| i as u32))
            .collect()
    };
    let clouds = [
        FineCloud {
            points: &fine[0],
            feats: tensor2(&feats[..n_ref * c], n_ref, &device),
        },
        FineCloud {
            points: &fine[1],
            feats: tensor2(&feats[n_ref * c..], fine[1].len(), &device),
        },
    ];
    let t0 = std::time::Instant::now();
    let out =
        registration::register(&config, alpha, clouds, &patches("ref"), &patches("src")).unwrap();
    let elapsed = t0.elapsed().as_secs_f64();

    let f = g.npz("fine");
    let mut w = Vec::new();
    w.push(worst(
        "ot_input_scores",
        &out.scores,
        f.get("ot_input_scores").f32(),
    ));
    w.push(worst(
        "matching_scores",
        &out.log_assignment,
        f.get("matching_scores").f32(),
    ));
    let mask = f.get("lgr_corr_mat").i64();
    assert_eq!(out.correspondences.len(), mask.len());
    for (i, (&a, &b)) in out.correspondences.iter().zip(mask).enumerate() {
        assert_eq!(a as i64, b, "{case}: lgr_corr_mat cell {i}");
    }
    let (rc, sc) = (
        points(f.get("ref_corr_points").f32()),
        points(f.get("src_corr_points").f32()),
    );
    let scores = f.get("corr_scores").f32();
    w.push(worst(
        "ref_corr_points",
        out.ref_points.as_flattened(),
        rc.as_flattened(),
    ));
    w.push(worst(
        "src_corr_points",
        out.src_points.as_flattened(),
        sc.as_flattened(),
    ));
    w.push(worst("corr_scores", &out.corr_scores, scores));
    let local = f.get("lgr_local_transforms");
    assert_eq!(out.hypotheses.len(), local.shape[0], "{case}: hypotheses");
    let (mut determined_count, mut rms_worst, mut local_worst) = (0, 0f64, 0f32);
    for (i, h) in out.hypotheses.iter().enumerate() {
        let want: Transform =
            std::array::from_fn(|r| std::array::from_fn(|c| local.f32()[i * 16 + r * 4 + c]));
        let (s, e) = h.chunk;
        let (x, y, wt) = (&rc[s..e], &sc[s..e], &scores[s..e]);
        let (a, b) = (rms(&h.transform, x, y, wt), rms(&want, x, y, wt));
        let err = (a - b).abs() / b.max(1.0);
        assert!(err <= TOL as f64, "{case}: local {i}: RMS {a} vs {b}");
        rms_worst = rms_worst.max(err);
        if determined(x, y, wt) {
            local_worst = local_worst.max(worst(
                &format!("local {i}"),
                &flat(&h.transform),
                &flat(&want),
            ));
            determined_count += 1;
        }
    }
    assert!(determined_count > 0);
    let refine = f.get("lgr_refine_transforms");
    assert_eq!(out.refinements.len(), refine.shape[0]);
    for (i, t) in out.refinements.iter().enumerate() {
        w.push(worst(
            &format!("refinement {i}"),
            &flat(t),
            &refine.f32()[i * 16..][..16],
        ));
    }
    w.push(worst(
        "estimated_transform",
        &flat(&out.transform),
        f.get("estimated_transform").f32(),
    ));
    println!(
        "{case}: reference OT + LGR in {elapsed:.2} s; worst errors (scores, Q, ref, src, corr \
         scores, refinements…, estimate) [{}]; {} correspondences, masks exact; local \
         transforms: RMS {rms_worst:.2e}, matrices {local_worst:.2e} ({determined_count} of {} \
         determined); {} inliers",
        w.iter()
            .map(|e| format!("{e:.2e}"))
            .collect::<Vec<_>>()
            .join(", "),
        out.corr_scores.len(),
        out.hypotheses.len(),
        out.inliers
    );
}

#[test]
fn reference_registration_matches_official_3dmatch() {
    registration_case("geotransformer_3dmatch_small");
}

#[test]
fn reference_registration_matches_official_kitti() {
    registration_case("geotransformer_kitti_small");
}
