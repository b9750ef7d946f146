//! One training step (spec §5, facts §6): the pyramid, the backbone, SEM and the transformer on
//! the autodiff device; the ground truth; the coarse circle losses on the superpoint and the
//! skeleton blocks, the point matching loss on the GT-sampled patch pairs, the skeleton loss;
//! the backward pass, and the gradients read back by state-dict key.
//!
//! Gradient routing (spec §5): SEM sees the backbone features detached, and S, R and W reach
//! the transformer only as detached values (token positions are read back to the host, and
//! `F̂_s = W.detach()ᵀ F̂`), so SEM learns from the skeleton loss alone and no gradient reaches
//! the backbone through SEM.

use burn::tensor::{Tensor, TensorData};
use speal_core::ModelConfig;
use speal_core::input::Point;
use speal_core::workspace::{Capacity, Carver};
use speal_exporter::dataset::Pair;
use speal_exporter::import::StateDict;

use super::ground_truth::{GroundTruthCloud, ground_truth, sample_pairs};
use super::loss::{
    CircleParams, LossTerms, PatchBatch, circle_floor, circle_loss, point_matching_floor,
    point_matching_labels, skeleton_loss,
};
use super::params::{ALPHA, gradients};
use super::sinkhorn::{FusedInputs, attach, fused_point_matching};
use crate::reference::matching::superpoint_matching;
use crate::reference::registration::{FineCloud, gather_patches, patch_scores};
use crate::reference::{Reference, training_device};

/// Loss values of a step, and the coarse precision of its predicted superpoint matches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossValues {
    /// The total loss.
    pub total: f64,
    /// Circle losses (superpoint + skeleton blocks).
    pub coarse: f64,
    /// The skeleton block's share of `coarse` (0 without a skeleton branch).
    pub coarse_skeleton: f64,
    /// The least `coarse` can reach on this pair (`loss::circle_floor` of both blocks).
    pub coarse_floor: f64,
    /// A lower bound of `fine` on this pair (`loss::point_matching_floor`).
    pub fine_floor: f64,
    /// Point matching loss.
    pub fine: f64,
    /// Skeleton loss (both clouds; 0 without a skeleton branch).
    pub skeleton: f64,
    /// PIR: fraction of the predicted superpoint correspondences (facts §5.3) that are GT pairs
    /// with overlap > 0 (facts §6.6).
    pub pir: f64,
}

/// What a step returns.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// Gradients by key (the parameters the loss reaches, and α).
    pub grads: Vec<(String, Vec<f32>)>,
    /// The loss values.
    pub losses: LossValues,
}

/// Why a step failed; the pair is skipped.
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    /// The reference model or its inputs refused the pair.
    #[error("{0}")]
    Model(String),
}

fn err(e: impl std::fmt::Display) -> StepError {
    StepError::Model(e.to_string())
}

fn scalar(t: &Tensor<1>) -> Result<f64, StepError> {
    let v = t
        .clone()
        .into_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .map_err(|e| err(format!("{e:?}")))?;
    v.first().copied().ok_or_else(|| err("empty loss"))
}

/// The forward pass and the losses of `pair` (ref, src, GT) with `reference` on its device;
/// `alpha` is the dustbin score as a tensor (trainable on an autodiff device).
pub fn losses(
    reference: &Reference,
    alpha: Tensor<1>,
    pair: &Pair,
    seed: u64,
) -> Result<(LossTerms, f64), StepError> {
    let config = &reference.config;
    let n = pair.ref_points.len().max(pair.src_points.len()).max(1);
    let cap = Capacity::for_points(n as u32);
    let bytes = speal_core::pyramid::build::bytes(config, &cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).map_err(err)?;
    let pyramid = speal_core::pyramid::build(
        config,
        &cap,
        &mut carver,
        &pair.ref_points,
        &pair.src_points,
    )
    .map_err(|e| err(format!("pyramid: {e}")))?;
    let clouds = reference.backbone_features(&pyramid).map_err(err)?;
    let coarse = reference.coarse(&clouds).map_err(err)?;
    let sides = [&coarse.ref_, &coarse.src];
    let n_sp = [clouds[0].nodes.len(), clouds[1].nodes.len()];
    let skeleton: [&[Point]; 2] = [&sides[0].tokens[n_sp[0]..], &sides[1].tokens[n_sp[1]..]];
    let k = config.matching.num_points_in_patch as usize;
    let gt = ground_truth(
        [0, 1].map(|c| GroundTruthCloud {
            fine: &clouds[c].fine,
            nodes: &clouds[c].nodes,
            skeleton: skeleton[c],
        }),
        k,
        &pair.transform,
        config.training.ground_truth_matching_radius,
    )
    .map_err(err)?;
    let feats = |c: usize| sides[c].feats.clone();
    let h = [0, 1].map(|c| feats(c).narrow(0, 0, n_sp[c]));
    let params = CircleParams::from_config(&config.training);
    let coarse_nodes = circle_loss(h[0].clone(), h[1].clone(), &gt.nodes, &params).map_err(err)?;
    let mut coarse_floor = circle_floor(n_sp[0], n_sp[1], &gt.nodes, &params).map_err(err)?;
    let ns = skeleton[0].len();
    let coarse_skeleton = if config.has_skeleton() && ns > 0 {
        let hs = [0, 1].map(|c| feats(c).narrow(0, n_sp[c], ns));
        coarse_floor += circle_floor(ns, skeleton[1].len(), &gt.skeleton, &params).map_err(err)?;
        Some(circle_loss(hs[0].clone(), hs[1].clone(), &gt.skeleton, &params).map_err(err)?)
    } else {
        None
    };

    // Point matching on the GT-sampled superpoint and skeleton patch pairs (facts §6.1).
    let (targets, skel_targets) = sample_pairs(config, &gt, seed);
    let mut slots: [Vec<u32>; 2] = [Vec::new(), Vec::new()];
    for (pairs, which) in [(&targets, 0), (&skel_targets, 1)] {
        for p in 0..pairs.len() {
            for (c, centre) in [(0, pairs.ref_index[p]), (1, pairs.src_index[p])] {
                let table = if which == 0 {
                    &gt.patches[c].nodes
                } else {
                    &gt.patches[c].skeleton
                };
                let start = centre as usize * k;
                slots[c].extend_from_slice(&table[start..start + k]);
            }
        }
    }
    let (fine_loss, fine_floor) = if slots[0].is_empty() {
        (Tensor::<1>::zeros([1], &reference.device), 0.0)
    } else {
        let fine = [0, 1].map(|c| FineCloud {
            points: &clouds[c].fine,
            feats: clouds[c].feats_f.clone(),
        });
        let (fr, vr) = gather_patches(&fine[0], &slots[0], k).map_err(err)?;
        let (fs, vs) = gather_patches(&fine[1], &slots[1], k).map_err(err)?;
        let batch = PatchBatch {
            ref_fine: &clouds[0].fine,
            src_fine: &clouds[1].fine,
            ref_knn: &slots[0],
            src_knn: &slots[1],
            k,
        };
        let labels = point_matching_labels(
            &batch,
            &pair.transform,
            config.training.fine_positive_radius,
        )
        .map_err(err)?;
        let floor = point_matching_floor(&labels, k);
        // The optimal transport and the loss, fused on the host with their own backward
        // (`sinkhorn`; the same values and gradients as the tensor form).
        let scores = patch_scores(fr, fs);
        let host_scores = scores
            .clone()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .map_err(|e| err(format!("{e:?}")))?;
        let alpha_value = alpha
            .clone()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .map_err(|e| err(format!("{e:?}")))?;
        let fused = fused_point_matching(&FusedInputs {
            scores: &host_scores,
            ref_valid: &vr,
            src_valid: &vs,
            labels: &labels,
            k,
            alpha: alpha_value.first().copied().unwrap_or_default(),
            iterations: config.matching.num_sinkhorn_iterations as usize,
        })
        .map_err(err)?;
        (attach(scores, alpha, &fused), floor)
    };
    let mut skel_losses = Vec::new();
    for (c, side) in sides.iter().enumerate() {
        if let Some(sem) = &side.skeleton {
            skel_losses.push(
                skeleton_loss(&clouds[c].nodes, sem.points.clone(), sem.radii.clone())
                    .map_err(err)?,
            );
        }
    }

    // PIR of the predicted superpoint correspondences (facts §5.3, §6.6).
    let valid = |c: usize| -> Vec<bool> {
        (0..n_sp[c])
            .map(|m| (gt.patches[c].nodes[m * k] as usize) < clouds[c].fine.len())
            .collect()
    };
    let pred = superpoint_matching(
        h[0].clone().inner(),
        &valid(0),
        h[1].clone().inner(),
        &valid(1),
        config.matching.num_correspondences as usize,
        config.matching.dual_normalization,
    )
    .map_err(err)?;
    let gt_pairs: std::collections::BTreeSet<(u32, u32)> = gt
        .nodes
        .ref_index
        .iter()
        .copied()
        .zip(gt.nodes.src_index.iter().copied())
        .collect();
    let hits = pred
        .ref_index
        .iter()
        .zip(&pred.src_index)
        .filter(|&(&r, &s)| gt_pairs.contains(&(r, s)))
        .count();
    let pir = hits as f64 / pred.ref_index.len().max(1) as f64;
    Ok((
        LossTerms {
            coarse_nodes,
            coarse_skeleton,
            fine: fine_loss,
            skeleton: skel_losses,
            coarse_floor,
            fine_floor,
        },
        pir,
    ))
}

/// One training step on `pair` with the weights `weights` (keys from
/// [`super::params::param_keys`] of `config`): the gradients by key and the loss values.
/// `seed` draws the GT patch pairs.
pub fn train_step(
    config: &ModelConfig,
    weights: &StateDict,
    keys: &[String],
    pair: &Pair,
    seed: u64,
) -> Result<StepOutput, StepError> {
    let device = training_device().map_err(err)?;
    let reference = Reference::load(config, weights, &device).map_err(err)?;
    let alpha = weights
        .get(ALPHA)
        .and_then(|t| t.values.first().copied())
        .ok_or_else(|| err(format!("no {ALPHA}")))?;
    let alpha = Tensor::<1>::from_data(TensorData::new(vec![alpha], [1]), &device).require_grad();
    let (terms, pir) = losses(&reference, alpha.clone(), pair, seed)?;
    let total = terms.total(&config.training);
    let mut skel = 0.0;
    for s in &terms.skeleton {
        skel += scalar(s)?;
    }
    let coarse_skeleton = match &terms.coarse_skeleton {
        Some(c) => scalar(c)?,
        None => 0.0,
    };
    let values = LossValues {
        total: scalar(&total)?,
        coarse: scalar(&terms.coarse_nodes)? + coarse_skeleton,
        coarse_skeleton,
        coarse_floor: terms.coarse_floor,
        fine_floor: terms.fine_floor,
        fine: scalar(&terms.fine)?,
        skeleton: skel,
        pir,
    };
    if !values.total.is_finite() {
        return Err(err(format!("non-finite loss {values:?}")));
    }
    let grads = total.backward();
    let mut by_key = gradients(&reference, keys, &grads).map_err(err)?;
    if let Some(g) = alpha.grad(&grads) {
        let v = g
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .map_err(|e| err(format!("{e:?}")))?;
        by_key.push((ALPHA.to_string(), v));
    }
    Ok(StepOutput {
        grads: by_key,
        losses: values,
    })
}
