//! End-to-end registration (spec §1): pyramid → backbone → SEM → transformer → matching →
//! registration, every stage in the one caller arena laid out by [`crate::workspace::region`]:
//! the pyramid's points first, then the static plan of [`crate::backbone::layout`], whose last
//! buffer the head stages carve in order.

use crate::backbone;
use crate::backbone::layout::{self, Kind, Steps, head_step, typed};
use crate::error::{Error, Result};
use crate::input::Point;
use crate::matching::{self, HybridSet, MatchInput};
use crate::model::Model;
use crate::pyramid;
use crate::registration::{self, FineCloud, PatchPairs, SinkhornMode, Transform};
use crate::skeleton::{self, Skeleton};
use crate::transformer::{self, CloudFeatures, CloudInput, EmbeddingMode};
use crate::workspace::{Capacity, Carver};

/// How the numerically equivalent variants of two stages are evaluated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Options {
    /// Structure embeddings (spec §3.6); the tabulated default is within 1e-6 of the exact
    /// mode on the final features.
    pub embedding: EmbeddingMode,
    /// Optimal transport (facts §5.4); the fast default is within 1e-5 of the 100-iteration
    /// log-domain result.
    pub sinkhorn: SinkhornMode,
}

/// The per-cloud intermediate results a caller may want to inspect (`[ref, src]` each).
#[derive(Debug, Clone, Copy)]
pub struct CloudResults<'w> {
    /// Superpoints (the coarsest pyramid level).
    pub nodes: &'w [Point],
    /// Fine points (pyramid level 1).
    pub fine: &'w [Point],
    /// L2-normalised superpoint features `H` (`nodes × output_dim`).
    pub feats_c: &'w [f32],
    /// Fine features (`fine × backbone output_dim`, unnormalised).
    pub feats_f: &'w [f32],
    /// The cloud's skeleton (skeleton models).
    pub skeleton: Option<Skeleton<'w>>,
    /// L2-normalised skeletal features `H_s` (`N_s × output_dim`; empty without a skeleton).
    pub skeleton_feats: &'w [f32],
}

/// The pipeline's stages in the order [`register_staged`] finishes them (spec §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Stage {
    /// Grid subsampling and neighbour tables of every level.
    Pyramid = 0,
    /// KPConv-FPN encoder and decoder.
    Backbone = 1,
    /// Skeleton Extraction Module (nothing to do without a skeleton branch).
    Skeleton = 2,
    /// (Skeleton-aware) geometric transformer.
    Transformer = 3,
    /// Superpoint and skeletal matching, the hybrid correspondence set (CDS).
    Matching = 4,
    /// Patch optimal transport and local-to-global registration.
    Registration = 5,
}

impl Stage {
    /// Every stage, in pipeline order.
    pub const ALL: [Stage; 6] = [
        Stage::Pyramid,
        Stage::Backbone,
        Stage::Skeleton,
        Stage::Transformer,
        Stage::Matching,
        Stage::Registration,
    ];

    /// Lower-case name.
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Pyramid => "pyramid",
            Stage::Backbone => "backbone",
            Stage::Skeleton => "skeleton",
            Stage::Transformer => "transformer",
            Stage::Matching => "matching",
            Stage::Registration => "registration",
        }
    }
}

/// What [`register`] returns, borrowed from the arena.
#[derive(Debug, Clone, Copy)]
pub struct RegisterOutput<'w> {
    /// The rigid transform mapping the source cloud into the reference frame.
    pub transform: Transform,
    /// Inlier count of the winning hypothesis (facts §5.5).
    pub inliers: u32,
    /// Dense correspondences: reference points, source points, scores.
    pub correspondences: registration::Registration<'w>,
    /// The hybrid coarse correspondences with their kind (spec §4).
    pub coarse: HybridSet<'w>,
    /// Intermediate results of the reference cloud, then the source cloud.
    pub clouds: [CloudResults<'w>; 2],
}

/// Registers `src` to `ref_points`: the transform mapping `src` into the frame of
/// `ref_points`, with everything in between, computed in `arena`
/// ([`crate::workspace_bytes`] bytes for `model.config()` and `cap`).
///
/// Errors: every input check of the stages (non-finite coordinates, too few points at a
/// level, capacities exceeded, correspondences beyond the capacity), a too short or
/// misaligned arena ([`Error::CapacityExceeded`] with `Bytes`, [`Error::Misaligned`]), a
/// capacity whose workspace exceeds the address space ([`Error::WorkspaceTooLarge`]).
pub fn register<'w>(
    model: &Model<'_>,
    cap: &Capacity,
    arena: &'w mut [u8],
    src: &[Point],
    ref_points: &[Point],
    options: Options,
) -> Result<RegisterOutput<'w>> {
    register_staged(model, cap, arena, src, ref_points, options, |_| {})
}

/// [`register`], calling `on_stage` as each [`Stage`] finishes (firmware reads a cycle
/// counter there); the results are the same bits as [`register`]'s.
pub fn register_staged<'w>(
    model: &Model<'_>,
    cap: &Capacity,
    arena: &'w mut [u8],
    src: &[Point],
    ref_points: &[Point],
    options: Options,
    mut on_stage: impl FnMut(Stage),
) -> Result<RegisterOutput<'w>> {
    let config = model.config();
    let weights = model.weights();
    let needed =
        crate::workspace::checked_workspace_bytes(config, cap).ok_or(Error::WorkspaceTooLarge)?;
    if arena.len() < needed {
        return Err(Error::CapacityExceeded {
            what: crate::error::Resource::Bytes,
            needed: needed as u64,
            capacity: arena.len() as u64,
        });
    }
    let mut carver = Carver::new(arena)?;
    // The pyramid's points live for the whole call; everything else is in the static plan
    // (`backbone::layout`): per-level tables and working buffers, the fine and coarse
    // features, and the head's regions.
    let points = pyramid::build::carve_points(config, cap, &mut carver)?;
    let plan = crate::workspace::plan(config, cap);
    let mut steps = Steps::new(carver.take_bytes(plan.bytes)?, plan)?;
    let levels = {
        let [keys] = steps.get([layout::KEYS])?;
        pyramid::build::levels_into(config, cap, points, typed(keys)?, ref_points, src)?
    };
    on_stage(Stage::Pyramid);
    backbone::run(
        config,
        &weights.backbone,
        &levels,
        None,
        &mut steps,
        |_, _, _| {},
    )?;
    on_stage(Stage::Backbone);
    let l = config.num_stages();
    steps.at(head_step(config))?;
    let [fine_b, coarse_b, head] =
        steps.into_parts([Kind::Features(1), Kind::Features((l - 1) as u8), Kind::Head])?;
    let out = backbone::forward::outputs(config, &levels, fine_b, coarse_b)?;
    let mut carver = Carver::new(head)?;
    let carver = &mut carver;
    let last = config.num_stages() - 1;
    let split = |level: usize, feats: &'w [f32], width: usize| -> Result<_> {
        let lv = levels.get(level).ok_or(Error::Internal)?;
        let (pr, ps) = lv
            .points
            .split_at_checked(lv.n_ref)
            .ok_or(Error::Internal)?;
        let (fr, fs) = feats
            .split_at_checked(lv.n_ref * width)
            .ok_or(Error::Internal)?;
        Ok(([pr, ps], [fr, fs]))
    };
    let (nodes, feats_c) = split(last, out.feats_c, config.coarse_channels())?;
    let (fine, feats_f) = split(1, out.feats_f, config.backbone.output_dim as usize)?;
    let clouds = [0, 1].map(|c| CloudInput {
        points: nodes[c],
        feats: feats_c[c],
    });
    let skeletons = skeleton::extract(config, cap, weights.sem.as_ref(), clouds, carver)?;
    on_stage(Stage::Skeleton);
    let features: [CloudFeatures<'w>; 2] = transformer::forward(
        config,
        cap,
        &weights.transformer,
        options.embedding,
        clouds,
        skeletons.as_ref(),
        carver,
        |_, _, _, _| {},
    )?;
    on_stage(Stage::Transformer);
    let inputs = [
        MatchInput::from_features(config, fine[0], &features[0])?,
        MatchInput::from_features(config, fine[1], &features[1])?,
    ];
    let m = matching::match_coarse(config, cap, inputs, carver)?;
    on_stage(Stage::Matching);
    let alpha = registration::alpha(weights)?;
    let fine_clouds = [0, 1].map(|c| FineCloud {
        points: fine[c],
        feats: feats_f[c],
    });
    let pairs = PatchPairs {
        ref_patches: m.hybrid.ref_patches,
        src_patches: m.hybrid.src_patches,
    };
    let reg = registration::register(
        config,
        cap,
        alpha,
        options.sinkhorn,
        fine_clouds,
        pairs,
        carver,
        |_| {},
    )?;
    on_stage(Stage::Registration);
    let results = [0, 1].map(|c| CloudResults {
        nodes: nodes[c],
        fine: fine[c],
        feats_c: inputs[c].feats,
        feats_f: feats_f[c],
        skeleton: skeletons.map(|s| s[c]),
        skeleton_feats: inputs[c].skeleton_feats,
    });
    Ok(RegisterOutput {
        transform: reg.transform,
        inliers: reg.inliers,
        correspondences: reg,
        coarse: m.hybrid,
        clouds: results,
    })
}
