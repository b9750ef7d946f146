//! Matching: point-to-node partition, superpoint matching with dual normalisation (facts
//! §5.2–5.3) and the Correspondence Dual-Sampler (spec §4).
//!
//! [`match_coarse`] runs the stage on both clouds: the [`partition`] of each, superpoint
//! matching on the node features ([`superpoint`]), and with a skeleton branch the skeletal
//! matching, spectral denoising and hybrid set ([`cds`]); then every entry's patch pair. With
//! `num_skeleton = 0` the result is GeoTransformer's: superpoint entries with their node
//! patches only.

pub mod cds;
pub mod partition;
pub mod plan;
pub mod superpoint;
pub mod topk;

pub use cds::{CoarseCorrespondence, CorrKind, HybridSet, SkeletalSet};
pub use partition::{Partition, point_to_node_partition};
pub use superpoint::superpoint_matching;

use crate::arena::{Capacity, Carver};
use crate::config::ModelConfig;
use crate::error::{CloudId, Error, Resource, Result};
use crate::input::Point;
use crate::transformer::CloudFeatures;
use crate::transformer::geometry::sq_norms;
use cds::SpectralScratch;
use partition::{PartitionBuffers, PartitionScratch, check_finite};
use plan::index;
use superpoint::{Selection, Side};

/// The matching input of one cloud.
#[derive(Debug, Clone, Copy)]
pub struct MatchInput<'i> {
    /// Fine points (pyramid level 1).
    pub fine: &'i [Point],
    /// Nodes (superpoints, the coarsest level).
    pub nodes: &'i [Point],
    /// L2-normalised node features `H` (`nodes × output_dim`).
    pub feats: &'i [f32],
    /// Skeleton points `S` (`N_s`; empty without a skeleton branch).
    pub skeleton: &'i [Point],
    /// L2-normalised skeletal features `H_s` (`N_s × output_dim`).
    pub skeleton_feats: &'i [f32],
}

impl<'i> MatchInput<'i> {
    /// The input from the transformer's output of a cloud (tokens `[P̂; S]`, features
    /// `[H; H_s]`) and its fine points. Inconsistent lengths → [`Error::Internal`].
    pub fn from_features(
        config: &ModelConfig,
        fine: &'i [Point],
        features: &CloudFeatures<'i>,
    ) -> Result<Self> {
        let n = features.superpoints;
        let w = config.transformer.output_dim as usize;
        let (Some((nodes, skeleton)), Some((feats, skeleton_feats))) = (
            features.tokens.split_at_checked(n),
            features.feats.split_at_checked(n * w),
        ) else {
            return Err(Error::Internal);
        };
        Ok(MatchInput {
            fine,
            nodes,
            feats,
            skeleton,
            skeleton_feats,
        })
    }
}

/// The matching stage's output, borrowed from the workspace.
#[derive(Debug, Clone, Copy)]
pub struct Matching<'w> {
    /// Point-to-node partition of each cloud, `[ref, src]`.
    pub partitions: [Partition<'w>; 2],
    /// The skeletal sets, with a skeleton branch.
    pub skeletal: Option<SkeletalSet<'w>>,
    /// The hybrid coarse correspondences and their patches (what registration consumes).
    pub hybrid: HybridSet<'w>,
}

/// Checks one cloud's input against the model and the capacity: counts within capacity,
/// feature lengths `rows × output_dim`, `N_s` skeleton points, finite skeleton points.
fn check_input(
    config: &ModelConfig,
    cap: &Capacity,
    cloud: CloudId,
    input: &MatchInput<'_>,
) -> Result<()> {
    let exceeded = |what, needed: usize, capacity: u32| {
        if needed as u64 > capacity as u64 {
            Err(Error::CapacityExceeded {
                what,
                needed: needed as u64,
                capacity: capacity as u64,
            })
        } else {
            Ok(())
        }
    };
    exceeded(Resource::LevelPoints(1), input.fine.len(), cap.level(1))?;
    exceeded(
        Resource::Superpoints,
        input.nodes.len(),
        cap.superpoints(config),
    )?;
    let w = config.transformer.output_dim as usize;
    let ns = config.skeleton.num_skeleton as usize;
    if input.feats.len() != input.nodes.len() * w
        || input.skeleton.len() != ns
        || input.skeleton_feats.len() != ns * w
    {
        return Err(Error::Internal);
    }
    if !input
        .feats
        .iter()
        .chain(input.skeleton_feats)
        .all(|v| v.is_finite())
    {
        return Err(Error::NonFiniteFeature { cloud });
    }
    check_finite(cloud, input.skeleton)
}

/// Runs the matching stage on both clouds (`[ref, src]`). Takes the regions of
/// [`plan::region`] from `carver`, in order.
///
/// Errors: capacity exceeded ([`Error::CapacityExceeded`], fine points as
/// `LevelPoints(1)`), fewer fine points than `K` or no nodes ([`Error::TooFewPoints`]),
/// non-finite coordinates ([`Error::NonFiniteCoordinate`], the index within the offending
/// array: nodes, then fine points, then skeleton points), non-finite superpoint or skeletal
/// features ([`Error::NonFiniteFeature`]), inconsistent lengths ([`Error::Internal`]).
pub fn match_coarse<'w>(
    config: &ModelConfig,
    cap: &Capacity,
    inputs: [MatchInput<'_>; 2],
    carver: &mut Carver<'w>,
) -> Result<Matching<'w>> {
    let ids = [CloudId::Ref, CloudId::Src];
    for (id, input) in ids.iter().zip(&inputs) {
        check_input(config, cap, *id, input)?;
    }
    let elems = |i: usize, size: usize| -> Result<usize> {
        plan::region(config, cap, i)
            .map(|r| r.bytes / size)
            .ok_or(Error::Internal)
    };
    let start = carver.offset();
    let p2n = carver.take::<u32>(elems(index::POINT_TO_NODE, 4)?)?;
    let sizes = carver.take::<u32>(elems(index::NODE_SIZES, 4)?)?;
    let knn = carver.take::<u32>(elems(index::KNN, 4)?)?;
    let ref_index = carver.take::<u32>(elems(index::REF_INDEX, 4)?)?;
    let src_index = carver.take::<u32>(elems(index::SRC_INDEX, 4)?)?;
    let scores = carver.take::<f32>(elems(index::SCORES, 4)?)?;
    let ref_patches = carver.take::<u32>(elems(index::REF_PATCHES, 4)?)?;
    let src_patches = carver.take::<u32>(elems(index::SRC_PATCHES, 4)?)?;
    let sk_ref = carver.take::<u32>(elems(index::SKELETAL_REF, 4)?)?;
    let sk_src = carver.take::<u32>(elems(index::SKELETAL_SRC, 4)?)?;
    let sk_scores = carver.take::<f32>(elems(index::SKELETAL_SCORES, 4)?)?;
    let accepted = carver.take::<u32>(elems(index::ACCEPTED, 4)?)?;
    let keys = carver.take::<f32>(elems(index::KEYS, 4)?)?;
    let order = carver.take::<u32>(elems(index::ORDER, 4)?)?;
    let offsets = carver.take::<u32>(elems(index::OFFSETS, 4)?)?;
    let node_sq = carver.take::<f32>(elems(index::NODE_SQ, 4)?)?;
    let sums = carver.take::<f32>(elems(index::SUMS, 4)?)?;
    let eigen = carver.take::<f32>(elems(index::EIGEN, 4)?)?;
    let alive = carver.take::<u8>(elems(index::ALIVE, 1)?)?;
    let select = carver.take::<f32>(elems(index::SELECT, 4)?)?;
    if carver.offset() - start != plan::bytes(config, cap) {
        return Err(Error::Internal);
    }

    // Point-to-node partition of each cloud (facts §5.2).
    let k = config.matching.num_points_in_patch as usize;
    let (nf_cap, m_cap) = (cap.level(1) as usize, cap.superpoints(config) as usize);
    let (p2n, sizes, knn) = (
        p2n.split_at_mut_checked(nf_cap),
        sizes.split_at_mut_checked(m_cap),
        knn.split_at_mut_checked(m_cap * k),
    );
    let (Some(p2n), Some(sizes), Some(knn)) = (p2n, sizes, knn) else {
        return Err(Error::Internal);
    };
    let mut partition = |c: usize, out: PartitionBuffers<'w>| {
        point_to_node_partition(
            ids[c],
            inputs[c].fine,
            inputs[c].nodes,
            k,
            out,
            PartitionScratch {
                keys: &mut *keys,
                order: &mut *order,
                offsets: &mut *offsets,
                node_sq: &mut *node_sq,
            },
        )
    };
    let parts = [
        partition(
            0,
            PartitionBuffers {
                point_to_node: p2n.0,
                node_sizes: sizes.0,
                knn: knn.0,
            },
        )?,
        partition(
            1,
            PartitionBuffers {
                point_to_node: p2n.1,
                node_sizes: sizes.1,
                knn: knn.1,
            },
        )?,
    ];

    // Superpoint matching on the non-empty nodes (facts §5.3).
    let w = config.transformer.output_dim as usize;
    let dual = config.matching.dual_normalization;
    let side = |c: usize| Side {
        feats: inputs[c].feats,
        rows: inputs[c].nodes.len(),
        valid: move |i: usize| parts[c].node_mask(i),
    };
    let len = superpoint_matching(
        &side(0),
        &side(1),
        w,
        dual,
        &mut *sums,
        Selection {
            ref_index: &mut *ref_index,
            src_index: &mut *src_index,
            score: &mut *scores,
        },
    )?;

    // The Correspondence Dual-Sampler (spec §4).
    let skeletal = if config.has_skeleton() {
        let ns = config.skeleton.num_skeleton as usize;
        let all = |c: usize| Side {
            feats: inputs[c].skeleton_feats,
            rows: ns,
            valid: |_: usize| true,
        };
        let n = superpoint_matching(
            &all(0),
            &all(1),
            w,
            dual,
            &mut *sums,
            Selection {
                ref_index: &mut *sk_ref,
                src_index: &mut *sk_src,
                score: &mut *sk_scores,
            },
        )?;
        let (x, y) = eigen.split_at_mut(eigen.len() / 2);
        let count = cds::spectral_denoising(
            inputs[0].skeleton,
            inputs[1].skeleton,
            &sk_ref[..n],
            &sk_src[..n],
            config.skeleton.spectral_tau,
            SpectralScratch { x, y, alive },
            &mut *accepted,
        )?;
        let set = SkeletalSet {
            ref_index: &freeze(sk_ref)[..n],
            src_index: &freeze(sk_src)[..n],
            score: &freeze(sk_scores)[..n],
            accepted: &freeze(accepted)[..count],
        };
        Some(set)
    } else {
        None
    };
    let num_superpoint = match &skeletal {
        Some(set) => {
            let mut selection = Selection {
                ref_index: &mut *ref_index,
                src_index: &mut *src_index,
                score: &mut *scores,
            };
            cds::hybrid_set(&mut selection, len, set)?
        }
        None => len,
    };

    // Patches: node patches for superpoint entries, nearest fine points for skeleton ones.
    let ref_index = &freeze(ref_index)[..len];
    let src_index = &freeze(src_index)[..len];
    let patches = [ref_patches, src_patches].map(|p| p.get_mut(..len * k));
    let [Some(ref_patches), Some(src_patches)] = patches else {
        return Err(Error::Internal);
    };
    for (c, (patches, indices)) in [
        (&mut *ref_patches, ref_index),
        (&mut *src_patches, src_index),
    ]
    .into_iter()
    .enumerate()
    {
        let input = &inputs[c];
        let nf = input.fine.len();
        let fine_sq = keys.get_mut(..nf).ok_or(Error::Internal)?;
        if num_superpoint < len {
            sq_norms(input.fine, fine_sq);
        }
        for (p, (row, &i)) in patches.chunks_exact_mut(k).zip(indices).enumerate() {
            let i = i as usize;
            if p < num_superpoint {
                let node = parts[c]
                    .knn
                    .get(i * k..(i + 1) * k)
                    .ok_or(Error::Internal)?;
                row.copy_from_slice(node);
            } else {
                let y = input.skeleton.get(i).ok_or(Error::Internal)?;
                cds::nearest_fine_points(input.fine, fine_sq, y, row, select)?;
            }
        }
    }
    let hybrid = HybridSet {
        ref_index,
        src_index,
        score: &freeze(scores)[..len],
        num_superpoint,
        ref_patches: freeze(ref_patches),
        src_patches: freeze(src_patches),
        k,
        pad: [inputs[0].fine.len() as u32, inputs[1].fine.len() as u32],
    };
    Ok(Matching {
        partitions: parts,
        skeletal,
        hybrid,
    })
}

/// Ends the mutable phase of a workspace buffer.
fn freeze<T>(x: &mut [T]) -> &[T] {
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;

    #[test]
    fn transformer_output_splits_into_nodes_and_skeleton() {
        let mut config = Preset::SpealKittiSmall.config();
        config.transformer.output_dim = 2;
        let tokens = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let feats = [1.0, 0.0, 0.0, 1.0, 0.6, 0.8];
        let features = CloudFeatures {
            tokens: &tokens,
            superpoints: 2,
            feats: &feats,
        };
        let fine = [[0.5, 0.0, 0.0]];
        let input = MatchInput::from_features(&config, &fine, &features).unwrap();
        assert_eq!(input.nodes, &tokens[..2]);
        assert_eq!(input.skeleton, &tokens[2..]);
        assert_eq!(input.feats, &feats[..4]);
        assert_eq!(input.skeleton_feats, &feats[4..]);
        let short = CloudFeatures {
            feats: &feats[..3],
            ..features
        };
        assert_eq!(
            MatchInput::from_features(&config, &fine, &short).unwrap_err(),
            Error::Internal
        );
    }
}
