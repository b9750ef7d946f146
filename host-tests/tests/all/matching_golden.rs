//! Core matching stage against the official GeoTransformer outputs (N_s = 0): the point-to-node
//! partition of both clouds fed the golden fine points and nodes (facts §5.2), against
//! `partition.npz`; superpoint matching fed the golden L2-normalised node features (facts
//! §5.3), against `coarse.npz`; the selected pairs' patch masks and points against `fine.npz`.
//!
//! Patch order: torch's top-k orders exactly equal expanded distances arbitrarily (both cases
//! have such ties); the engine orders them by point index. A patch slot may therefore differ
//! from the official one only where the two points have bitwise equal expanded distances to
//! the node; everything else must be equal.

use std::collections::{BTreeMap, BTreeSet};

use speal_core::matching::{self, CorrKind, MatchInput, plan};
use speal_core::transformer::geometry::{expanded_distance, sq_norms};
use speal_core::workspace::{Capacity, Carver};
use speal_host_tests::golden::{Golden, split_level};
use speal_host_tests::golden_config;

const CASES: [&str; 2] = ["geotransformer_kitti_small", "geotransformer_3dmatch_small"];

fn check_case(case: &str) {
    let g = Golden::case(case);
    let config = golden_config(case);
    let k = config.matching.num_points_in_patch as usize;
    let last = config.num_stages() - 1;
    let inputs = g.npz("inputs");
    let fine = split_level(&inputs, 1);
    let nodes = split_level(&inputs, last);
    let tr = g.npz("transformer");
    let feats = [tr.get("ref_feats_c").f32(), tr.get("src_feats_c").f32()];
    let part = g.npz("partition");
    let coarse = g.npz("coarse");
    let fine_g = g.npz("fine");

    let mut cap = Capacity::for_points(fine[0].len().max(fine[1].len()) as u32);
    cap.level_points[last] = nodes[0].len().max(nodes[1].len()) as u32;
    cap.validate(&config).unwrap();
    let bytes = plan::bytes(&config, &cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let input = |c: usize| MatchInput {
        fine: &fine[c],
        nodes: &nodes[c],
        feats: feats[c],
        skeleton: &[],
        skeleton_feats: &[],
    };
    let out = matching::match_coarse(&config, &cap, [input(0), input(1)], &mut carver).unwrap();
    assert_eq!(carver.offset(), bytes, "matching takes exactly its plan");

    // Partition (facts §5.2).
    for (c, side) in ["ref", "src"].iter().enumerate() {
        let p = &out.partitions[c];
        let nf = fine[c].len();
        let m = nodes[c].len();
        let want_p2n = part.get(&format!("{side}_point_to_node")).i64();
        let got_p2n: Vec<i64> = p.point_to_node.iter().map(|&x| x as i64).collect();
        assert_eq!(got_p2n, want_p2n, "{case} {side}: point_to_node");
        let want_mask = part.get(&format!("{side}_node_masks")).i64();
        let got_mask: Vec<i64> = (0..m).map(|i| p.node_mask(i) as i64).collect();
        assert_eq!(got_mask, want_mask, "{case} {side}: node masks");
        let want_knn = part.get(&format!("{side}_node_knn_indices")).i64();
        let want_knn_mask = part.get(&format!("{side}_node_knn_masks")).i64();
        assert_eq!(want_knn.len(), m * k);
        let (mut nn, mut pp) = (vec![0f32; m], vec![0f32; nf]);
        sq_norms(&nodes[c], &mut nn);
        sq_norms(&fine[c], &mut pp);
        let key = |node: usize, j: usize| {
            expanded_distance(&nodes[c][node], &fine[c][j], nn[node], pp[j])
        };
        let (mut permuted_slots, mut permuted_rows) = (0, 0);
        for node in 0..m {
            let got = p.knn_row(node);
            let want = &want_knn[node * k..(node + 1) * k];
            let mut row_differs = false;
            for t in 0..k {
                let valid = want_knn_mask[node * k + t] != 0;
                assert_eq!(
                    p.knn_mask(node, t),
                    valid,
                    "{case} {side}: knn mask [{node}, {t}]"
                );
                assert_eq!(want[t] == nf as i64, !valid, "golden padding convention");
                if got[t] as i64 == want[t] {
                    continue;
                }
                assert!(valid, "{case} {side}: knn [{node}, {t}] padding differs");
                let (a, b) = (got[t] as usize, want[t] as usize);
                assert_eq!(
                    key(node, a).to_bits(),
                    key(node, b).to_bits(),
                    "{case} {side}: knn [{node}, {t}] = {a}, official {b}, not an exact tie"
                );
                permuted_slots += 1;
                row_differs = true;
            }
            let got_set: BTreeSet<u32> = got.iter().copied().collect();
            let want_set: BTreeSet<u32> = want.iter().map(|&x| x as u32).collect();
            assert_eq!(got_set, want_set, "{case} {side}: patch {node} as a set");
            permuted_rows += row_differs as usize;
        }
        println!(
            "{case} {side}: point_to_node, node masks and knn masks equal; knn indices equal \
             except {permuted_slots} slots in {permuted_rows} of {m} patches, all exact ties of \
             the expanded distance"
        );
    }

    // Superpoint matching (facts §5.3).
    let h = &out.hybrid;
    assert_eq!(
        h.num_superpoint,
        h.len(),
        "no skeleton entries without a skeleton"
    );
    assert!(h.iter().all(|e| e.kind == CorrKind::Superpoint));
    let want_ref = coarse.get("ref_node_corr_indices").i64();
    let want_src = coarse.get("src_node_corr_indices").i64();
    let want_score = coarse.get("node_corr_scores").f32();
    assert_eq!(h.len(), want_ref.len(), "{case}: correspondence count");
    for w in h.score.windows(2) {
        assert!(w[0] >= w[1], "{case}: scores sorted descending");
    }
    let got: BTreeMap<(u32, u32), usize> = h
        .ref_index
        .iter()
        .zip(h.src_index)
        .enumerate()
        .map(|(p, (&r, &s))| ((r, s), p))
        .collect();
    assert_eq!(got.len(), h.len(), "pairs are distinct");
    let same_order = (0..h.len())
        .filter(|&p| h.ref_index[p] as i64 == want_ref[p] && h.src_index[p] as i64 == want_src[p])
        .count();
    let (mut agree, mut worst_floor, mut worst_rel) = (0usize, 0f32, 0f32);
    let want_masks = [
        fine_g.get("ref_node_corr_knn_masks").i64(),
        fine_g.get("src_node_corr_knn_masks").i64(),
    ];
    let want_points = [
        fine_g.get("ref_node_corr_knn_points").f32(),
        fine_g.get("src_node_corr_knn_points").f32(),
    ];
    for q in 0..want_ref.len() {
        let pair = (want_ref[q] as u32, want_src[q] as u32);
        let Some(&p) = got.get(&pair) else { continue };
        agree += 1;
        let (g_s, w_s) = (h.score[p], want_score[q]);
        let err = (g_s - w_s).abs();
        let floor = err / w_s.abs().max(1.0);
        let rel = err / w_s.abs();
        assert!(floor <= 1e-4, "{case}: score of {pair:?}: {g_s} vs {w_s}");
        // The scores are ~1e-5, so the floored bound alone says little: hold them to the same
        // 1e-4 relative to their own size.
        assert!(
            rel <= 1e-4,
            "{case}: score of {pair:?}: {g_s} vs {w_s} (relative {rel:.2e})"
        );
        worst_floor = worst_floor.max(floor);
        worst_rel = worst_rel.max(rel);
        // The pair's patches: masks equal slot by slot, points equal as multisets (exact ties
        // may permute them).
        for c in 0..2 {
            let patch = if c == 0 {
                h.ref_patch(p)
            } else {
                h.src_patch(p)
            };
            let mut got_pts = Vec::new();
            let mut want_pts = Vec::new();
            for t in 0..k {
                let valid = want_masks[c][q * k + t] != 0;
                let mask = if c == 0 {
                    h.ref_mask(p, t)
                } else {
                    h.src_mask(p, t)
                };
                assert_eq!(mask, valid, "{case}: patch mask of {pair:?} slot {t}");
                let pt = if mask {
                    fine[c][patch[t] as usize]
                } else {
                    [0.0; 3]
                };
                got_pts.push(pt.map(f32::to_bits));
                let w = &want_points[c][(q * k + t) * 3..(q * k + t) * 3 + 3];
                want_pts.push([w[0], w[1], w[2]].map(f32::to_bits));
            }
            got_pts.sort_unstable();
            want_pts.sort_unstable();
            assert_eq!(
                got_pts, want_pts,
                "{case}: patch points of {pair:?} (cloud {c})"
            );
        }
    }
    let n = want_ref.len();
    let agreement = agree as f64 / n as f64;
    println!(
        "{case}: node correspondences {agree}/{n} as a set ({:.1} %), {same_order}/{n} at the \
         same rank; scores worst error {worst_floor:.2e} (floored at 1), {worst_rel:.2e} \
         relative; patch masks and points of every agreeing pair equal",
        100.0 * agreement
    );
    assert!(agreement >= 0.95, "{case}: agreement {agreement}");
}

#[test]
fn kitti_small_matching_matches_official() {
    check_case(CASES[0]);
}

#[test]
fn threedmatch_small_matching_matches_official() {
    check_case(CASES[1]);
}
