//! The complete model configuration stored in every blob (SPEAL_SPEC §6), with named presets.
//!
//! Every field is plain data with a fixed size, so a configuration is `Copy`, `const`-constructible
//! and encodes to a few hundred postcard bytes. Derived quantities (per-stage radii, channel widths)
//! are methods, computed the way the official code computes them (facts §1.4, §3.3).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Most pyramid stages a configuration may describe.
pub const MAX_STAGES: usize = 8;
/// Most transformer blocks a configuration may describe.
pub const MAX_BLOCKS: usize = 16;

/// Attention block kind of the (Skeleton-Aware) GeoTransformer (facts §4.3–4.4, spec §3.3–3.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[repr(u8)]
pub enum BlockKind {
    /// Self-attention with relative (geometric, and skeleton-aware) positional embedding.
    SelfAttention = 0,
    /// Cross-attention between the clouds, sequential (ref updated first).
    CrossAttention = 1,
}

/// How the angular embedding is reduced over the `angle_k` reference neighbours (facts §4.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[repr(u8)]
pub enum Reduction {
    /// Maximum over the neighbours (the official configuration).
    Max = 0,
    /// Mean over the neighbours.
    Mean = 1,
}

/// KPConv-FPN backbone and pyramid (facts §1.4, §2, §3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BackboneConfig {
    /// Pyramid stages L (KITTI 5, 3DMatch 4); `3..=MAX_STAGES`.
    pub num_stages: u8,
    /// Voxel size v of stage 0 in metres; stage s subsamples with v·2^s.
    pub init_voxel_size: f32,
    /// KPConv radius factor: init_radius = base_radius · v.
    pub base_radius: f32,
    /// KPConv sigma factor: init_sigma = base_sigma · v.
    pub base_sigma: f32,
    /// Stage-0 neighbour radius r (computed in f64 by the exporter, rounded once).
    pub init_radius: f32,
    /// Stage-0 KPConv influence extent σ.
    pub init_sigma: f32,
    /// Kernel points per KPConv (15).
    pub kernel_size: u8,
    /// Input feature width (1: all-ones features).
    pub input_dim: u16,
    /// Width of the first KPConv; stage s outputs `init_dim · 2^(s+1)` channels.
    pub init_dim: u16,
    /// Width of the fine features (decoder2 output).
    pub output_dim: u16,
    /// GroupNorm group count.
    pub group_norm: u16,
    /// Neighbour limit per stage (first `num_stages` entries; the rest 0).
    pub neighbor_limits: [u16; MAX_STAGES],
}

/// The list of transformer blocks (at most [`MAX_BLOCKS`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct BlockList {
    /// Number of blocks in use.
    pub len: u8,
    /// Block kinds; entries past `len` are ignored (written as `SelfAttention`).
    pub kinds: [BlockKind; MAX_BLOCKS],
}

impl BlockList {
    /// `[self, cross] × n`, GeoTransformer's block list for n = 3.
    pub const fn self_cross(n: usize) -> BlockList {
        let mut kinds = [BlockKind::SelfAttention; MAX_BLOCKS];
        let mut i = 0;
        while i < n && 2 * i + 1 < MAX_BLOCKS {
            kinds[2 * i + 1] = BlockKind::CrossAttention;
            i += 1;
        }
        BlockList {
            len: (2 * n) as u8,
            kinds,
        }
    }

    /// The blocks in use.
    pub fn as_slice(&self) -> &[BlockKind] {
        &self.kinds[..(self.len as usize).min(MAX_BLOCKS)]
    }
}

/// Geometric (and skeleton-aware) transformer (facts §4, spec §3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TransformerConfig {
    /// Width of the coarse backbone features (`init_dim · 2^L`).
    pub input_dim: u16,
    /// Hidden width d.
    pub hidden_dim: u16,
    /// Output width of `out_proj`.
    pub output_dim: u16,
    /// Attention heads H (d divisible by H).
    pub num_heads: u8,
    /// Block list.
    pub blocks: BlockList,
    /// Distance scale σ_d of the structure embedding, metres.
    pub sigma_d: f32,
    /// Angle scale σ_a, degrees.
    pub sigma_a: f32,
    /// Angular reference neighbours k.
    pub angle_k: u8,
    /// Reduction of the angular embedding.
    pub reduction_a: Reduction,
}

/// Skeleton branch: SEM, skeleton-aware embedding and the CDS (spec §2–§4). `num_skeleton = 0`
/// switches it off: the network is then exactly GeoTransformer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SkeletonConfig {
    /// Skeleton points N_s per cloud (0 = branch off).
    pub num_skeleton: u16,
    /// Skeleton neighbours k_s of every token.
    pub k_s: u8,
    /// σ^s_d of the skeleton distance embedding.
    pub sigma_d: f32,
    /// σ^s_a of the skeleton angular embedding, degrees.
    pub sigma_a: f32,
    /// SEM weight-MLP hidden widths h1, h2.
    pub mlp_hidden: [u16; 2],
    /// Skeletal correspondences N_cs taken by superpoint matching on H_s.
    pub num_correspondences: u16,
    /// Most skeletal correspondences N_k kept by spectral denoising.
    pub num_kept: u16,
    /// Compatibility scale τ of spectral denoising, metres.
    pub spectral_tau: f32,
}

/// Superpoint matching, patches and optimal transport (facts §5.2–5.4).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MatchingConfig {
    /// Superpoint correspondences N_c (top-k of the dual-normalised scores).
    pub num_correspondences: u16,
    /// Dual (row × column) normalisation of the superpoint scores.
    pub dual_normalization: bool,
    /// Points per patch K.
    pub num_points_in_patch: u16,
    /// Sinkhorn iterations.
    pub num_sinkhorn_iterations: u16,
}

/// Local-to-global registration (facts §5.5–5.6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RegistrationConfig {
    /// Mutual top-k per row/column.
    pub topk: u8,
    /// Inlier radius, metres.
    pub acceptance_radius: f32,
    /// Require row and column top-k (mutual).
    pub mutual: bool,
    /// Score threshold (strict).
    pub confidence_threshold: f32,
    /// Correspondences a patch needs to propose a hypothesis.
    pub correspondence_threshold: u16,
    /// Cap on verification correspondences (0 = none, the official setting).
    pub correspondence_limit: u32,
    /// Global refinement rounds.
    pub num_refinement_steps: u8,
}

/// Training-time radii and loss parameters (facts §6, spec §5); unused by inference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrainingConfig {
    /// Patch-overlap radius of the GT node correspondences, metres.
    pub ground_truth_matching_radius: f32,
    /// GT node pairs sampled for point matching.
    pub num_targets: u16,
    /// Overlap above which a node pair is positive.
    pub overlap_threshold: f32,
    /// Circle loss: positive margin, negative margin, positive optimum, negative optimum.
    pub circle_margins: [f32; 4],
    /// Circle loss log scale γ.
    pub circle_log_scale: f32,
    /// Point matching loss positive radius, metres.
    pub fine_positive_radius: f32,
    /// Evaluation inlier radius (IR/FMR), metres.
    pub eval_acceptance_radius: f32,
    /// Weight of the skeleton loss.
    pub skeleton_loss_weight: f32,
}

/// The complete model configuration (SPEAL_SPEC §6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Pyramid and backbone.
    pub backbone: BackboneConfig,
    /// Transformer.
    pub transformer: TransformerConfig,
    /// Skeleton branch.
    pub skeleton: SkeletonConfig,
    /// Matching head.
    pub matching: MatchingConfig,
    /// Registration head.
    pub registration: RegistrationConfig,
    /// Training-only values.
    pub training: TrainingConfig,
}

/// A named preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// Official GeoTransformer KITTI layout (5 stages, 2048-d coarse features).
    GeoTransformerKitti,
    /// Official GeoTransformer 3DMatch layout (4 stages, 1024-d coarse features).
    GeoTransformer3DMatch,
    /// The KITTI layout with the skeleton branch (N_s = 64).
    SpealKitti,
    /// KITTI layout with reduced widths (init 16, GN 8, hidden 32, out 64).
    GeoTransformerKittiSmall,
    /// 3DMatch layout with reduced widths (init 16, GN 8, hidden 32, out 64).
    GeoTransformer3DMatchSmall,
    /// `SpealKittiSmall`: the reduced KITTI layout with a 16-point skeleton branch.
    SpealKittiSmall,
    /// Compact SPEAL layout for LiDAR, trained on CPU (6 stages from 0.3 m, init 16, hidden 64,
    /// N_s 16).
    SpealLidar,
    /// The GeoTransformer ablation of [`Preset::SpealLidar`] (N_s = 0).
    GeoTransformerLidar,
    /// The smallest SPEAL layout, for tests (init 8, one self/cross block, N_s 8).
    SpealTiny,
    /// SPEAL for microcontrollers: 2 × 2 048 points of indoor scans at 8 cm voxels, 4 stages,
    /// init 8, N_s 16 (blob under 1 MiB in f16, arena under 12 MiB).
    SpealMicro,
}

impl Preset {
    /// Every preset.
    pub const ALL: [Preset; 10] = [
        Preset::GeoTransformerKitti,
        Preset::GeoTransformer3DMatch,
        Preset::SpealKitti,
        Preset::GeoTransformerKittiSmall,
        Preset::GeoTransformer3DMatchSmall,
        Preset::SpealKittiSmall,
        Preset::SpealLidar,
        Preset::GeoTransformerLidar,
        Preset::SpealTiny,
        Preset::SpealMicro,
    ];

    /// Preset name as used on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Preset::GeoTransformerKitti => "geotransformer-kitti",
            Preset::GeoTransformer3DMatch => "geotransformer-3dmatch",
            Preset::SpealKitti => "speal-kitti",
            Preset::GeoTransformerKittiSmall => "geotransformer-kitti-small",
            Preset::GeoTransformer3DMatchSmall => "geotransformer-3dmatch-small",
            Preset::SpealKittiSmall => "speal-kitti-small",
            Preset::SpealLidar => "speal-lidar",
            Preset::GeoTransformerLidar => "geotransformer-lidar",
            Preset::SpealTiny => "speal-tiny",
            Preset::SpealMicro => "speal-micro",
        }
    }

    /// Looks a preset up by name.
    pub fn from_name(name: &str) -> Option<Preset> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    /// The preset's configuration.
    pub const fn config(self) -> ModelConfig {
        match self {
            Preset::GeoTransformerKitti => ModelConfig::geotransformer_kitti(),
            Preset::GeoTransformer3DMatch => ModelConfig::geotransformer_3dmatch(),
            Preset::SpealKitti => ModelConfig::speal_kitti(),
            Preset::GeoTransformerKittiSmall => ModelConfig::geotransformer_kitti().small(),
            Preset::GeoTransformer3DMatchSmall => ModelConfig::geotransformer_3dmatch().small(),
            Preset::SpealKittiSmall => {
                let mut c = ModelConfig::speal_kitti().small();
                c.skeleton.num_skeleton = 16;
                c.skeleton.mlp_hidden = [64, 32];
                c.skeleton.num_correspondences = 16;
                c.skeleton.num_kept = 8;
                c
            }
            Preset::SpealLidar => ModelConfig::speal_lidar(),
            Preset::GeoTransformerLidar => {
                let mut c = ModelConfig::speal_lidar();
                c.skeleton.num_skeleton = 0;
                c
            }
            Preset::SpealTiny => ModelConfig::speal_tiny(),
            Preset::SpealMicro => ModelConfig::speal_micro(),
        }
    }
}

const fn limits<const N: usize>(l: [u16; N]) -> [u16; MAX_STAGES] {
    let mut out = [0u16; MAX_STAGES];
    let mut i = 0;
    while i < N {
        out[i] = l[i];
        i += 1;
    }
    out
}

const SKELETON_OFF: SkeletonConfig = SkeletonConfig {
    num_skeleton: 0,
    k_s: 3,
    sigma_d: 4.8,
    sigma_a: 15.0,
    mlp_hidden: [256, 128],
    num_correspondences: 64,
    num_kept: 32,
    spectral_tau: 4.8,
};

impl ModelConfig {
    /// Official KITTI configuration (facts Appendix A).
    ///
    /// The official KITTI neighbour limits were never published (facts §1.7); this preset carries
    /// `[55, 52, 47, 43, 52]`, calibrated (facts §1.7) on the synthetic KITTI-like benchmark pair.
    /// Calibrate on your own data and override them when exporting a trained model.
    pub const fn geotransformer_kitti() -> ModelConfig {
        ModelConfig {
            backbone: BackboneConfig {
                num_stages: 5,
                init_voxel_size: 0.3,
                base_radius: 4.25,
                base_sigma: 2.0,
                init_radius: 1.275,
                init_sigma: 0.6,
                kernel_size: 15,
                input_dim: 1,
                init_dim: 64,
                output_dim: 256,
                group_norm: 32,
                neighbor_limits: limits([55, 52, 47, 43, 52]),
            },
            transformer: TransformerConfig {
                input_dim: 2048,
                hidden_dim: 128,
                output_dim: 256,
                num_heads: 4,
                blocks: BlockList::self_cross(3),
                sigma_d: 4.8,
                sigma_a: 15.0,
                angle_k: 3,
                reduction_a: Reduction::Max,
            },
            skeleton: SKELETON_OFF,
            matching: MatchingConfig {
                num_correspondences: 256,
                dual_normalization: true,
                num_points_in_patch: 128,
                num_sinkhorn_iterations: 100,
            },
            registration: RegistrationConfig {
                topk: 2,
                acceptance_radius: 0.6,
                mutual: true,
                confidence_threshold: 0.05,
                correspondence_threshold: 3,
                correspondence_limit: 0,
                num_refinement_steps: 5,
            },
            training: TrainingConfig {
                ground_truth_matching_radius: 0.6,
                num_targets: 128,
                overlap_threshold: 0.1,
                circle_margins: [0.1, 1.4, 0.1, 1.4],
                circle_log_scale: 40.0,
                fine_positive_radius: 0.6,
                eval_acceptance_radius: 1.0,
                skeleton_loss_weight: 1.0,
            },
        }
    }

    /// Official 3DMatch configuration (facts §9), neighbour limits `[38, 36, 36, 38]`.
    pub const fn geotransformer_3dmatch() -> ModelConfig {
        let mut c = Self::geotransformer_kitti();
        c.backbone.num_stages = 4;
        c.backbone.init_voxel_size = 0.025;
        c.backbone.base_radius = 2.5;
        c.backbone.init_radius = 0.0625;
        c.backbone.init_sigma = 0.05;
        c.backbone.neighbor_limits = limits([38, 36, 36, 38]);
        c.transformer.input_dim = 1024;
        c.transformer.hidden_dim = 256;
        c.transformer.sigma_d = 0.2;
        c.skeleton.sigma_d = 0.2;
        c.skeleton.spectral_tau = 0.2;
        c.matching.num_points_in_patch = 64;
        c.registration.topk = 3;
        c.registration.acceptance_radius = 0.1;
        c.training.ground_truth_matching_radius = 0.05;
        c.training.circle_log_scale = 24.0;
        c.training.fine_positive_radius = 0.05;
        c.training.eval_acceptance_radius = 0.1;
        c
    }

    /// SPEAL on the KITTI layout (spec §2–§4 defaults: N_s 64, k_s 3, N_cs 64, N_k 32, τ 4.8 m).
    pub const fn speal_kitti() -> ModelConfig {
        let mut c = Self::geotransformer_kitti();
        c.skeleton.num_skeleton = 64;
        c
    }

    /// Compact SPEAL layout for LiDAR scans at 0.3 m voxels, sized so that a training step at
    /// 8 000 points per cloud takes under 2 s on one CPU core: the KITTI pyramid with a sixth
    /// stage, so that the superpoints lie on a 9.6 m grid (about 150 per scan instead of 500:
    /// the transformer's pair terms cost a tenth), σ_d = σ^s_d = τ = 9.6 m (the superpoint
    /// spacing, as KITTI's 4.8 m); backbone init 8 (GroupNorm 4), fine 64, coarse 512;
    /// transformer 512 → 64 (4 heads) → 128, `[self, cross] × 3`; N_s 16 (MLP 128, 64; N_cs 16,
    /// N_k 8: a stereo frustum of 3–20 m holds only 25–35 superpoints, and SEM needs at least
    /// N_s); patches of 32 points on the 0.6 m fine level (the optimal transport of a training
    /// step costs a quarter of 64-point patches). Neighbour limits are placeholders until
    /// calibrated on training data (facts §1.7). LGR accepts correspondences within 2.0 m, not
    /// KITTI's 0.6 m: calibrated on held-out pairs (`models/calibrate.sh`), where the ablation's
    /// dense correspondences at step 5 000 (inlier ratio ~0.1 at 1 m) registered 50 % of `kitti`
    /// pairs at 0.6 m and 92 % at 2.0 m. The shipped blobs carry the radius calibrated for their
    /// own checkpoint (models/default/MODEL_CARD.md).
    pub const fn speal_lidar() -> ModelConfig {
        let mut c = Self::speal_kitti();
        c.backbone.num_stages = 6;
        c.backbone.init_dim = 8;
        c.backbone.group_norm = 4;
        c.backbone.output_dim = 64;
        c.backbone.neighbor_limits = limits([55, 52, 47, 43, 52, 52]);
        c.transformer.input_dim = 8 << 6;
        c.transformer.hidden_dim = 64;
        c.transformer.output_dim = 128;
        c.transformer.sigma_d = 9.6;
        c.skeleton.sigma_d = 9.6;
        c.skeleton.spectral_tau = 9.6;
        c.skeleton.num_skeleton = 16;
        c.skeleton.mlp_hidden = [128, 64];
        c.skeleton.num_correspondences = 16;
        c.skeleton.num_kept = 8;
        c.matching.num_points_in_patch = 32;
        c.registration.acceptance_radius = 2.0;
        c
    }

    /// The smallest SPEAL layout, for tests: the 5-stage KITTI pyramid (superpoints on a 4.8 m
    /// grid) with init 8 (GroupNorm 4), fine 32, transformer 256 → 32 (2 heads) → 32, one self
    /// and one cross block, N_s 8 (MLP 32, 16; N_cs 8, N_k 4), 128 superpoint
    /// correspondences, patches of 32.
    pub const fn speal_tiny() -> ModelConfig {
        let mut c = Self::speal_kitti();
        c.backbone.init_dim = 8;
        c.backbone.group_norm = 4;
        c.backbone.output_dim = 32;
        c.transformer.input_dim = 8 << 5;
        c.transformer.hidden_dim = 32;
        c.transformer.output_dim = 32;
        c.transformer.num_heads = 2;
        c.transformer.blocks = BlockList::self_cross(1);
        c.skeleton.num_skeleton = 8;
        c.skeleton.mlp_hidden = [32, 16];
        c.skeleton.num_correspondences = 8;
        c.skeleton.num_kept = 4;
        c.matching.num_correspondences = 128;
        c.matching.num_points_in_patch = 32;
        c
    }

    /// SPEAL for microcontrollers (`speal-micro`): the 3DMatch layout (4 stages, radius 2.5 v,
    /// neighbour limits `[38, 36, 36, 38]`: the neighbour counts of voxelised surfaces do not
    /// depend on the voxel) at v = 8 cm, so that an indoor fragment of a few metres holds about
    /// 2 000 points (3DMatch's redkitchen fragments: 1 800–2 000) and 40–80 superpoints on the
    /// 64 cm grid; σ_d = σ^s_d = τ = 0.64 m (the superpoint spacing). Backbone init 8 (GroupNorm
    /// 4), fine 32, coarse 128; transformer 128 → 32 (2 heads) → 32, `[self, cross] × 2`; N_s 16
    /// (MLP 32, 16; N_cs 16, N_k 8); 64 superpoint correspondences, patches of 32 points; radii
    /// scaled with the voxel (inlier and positive radii 2 v).
    pub const fn speal_micro() -> ModelConfig {
        let mut c = Self::geotransformer_3dmatch();
        let v = 0.08;
        c.backbone.init_voxel_size = v;
        c.backbone.init_radius = 2.5 * v;
        c.backbone.init_sigma = 2.0 * v;
        c.backbone.init_dim = 8;
        c.backbone.group_norm = 4;
        c.backbone.output_dim = 32;
        c.transformer.input_dim = 8 << 4;
        c.transformer.hidden_dim = 32;
        c.transformer.output_dim = 32;
        c.transformer.num_heads = 2;
        c.transformer.blocks = BlockList::self_cross(2);
        c.transformer.sigma_d = 8.0 * v;
        c.skeleton.num_skeleton = 16;
        c.skeleton.sigma_d = 8.0 * v;
        c.skeleton.spectral_tau = 8.0 * v;
        c.skeleton.mlp_hidden = [32, 16];
        c.skeleton.num_correspondences = 16;
        c.skeleton.num_kept = 8;
        c.matching.num_correspondences = 64;
        c.matching.num_points_in_patch = 32;
        c.registration.acceptance_radius = 2.0 * v;
        c.training.ground_truth_matching_radius = 2.0 * v;
        c.training.fine_positive_radius = 2.0 * v;
        c.training.eval_acceptance_radius = 2.0 * v;
        c
    }

    /// The same layout with reduced widths: init 16, GroupNorm 8, fine 64, hidden 32, output 64
    /// (the widths of the shared golden cases).
    pub const fn small(mut self) -> ModelConfig {
        self.backbone.init_dim = 16;
        self.backbone.group_norm = 8;
        self.backbone.output_dim = 64;
        self.transformer.input_dim = 16 << self.backbone.num_stages;
        self.transformer.hidden_dim = 32;
        self.transformer.output_dim = 64;
        self
    }

    /// Whether the skeleton branch is on (N_s > 0).
    pub const fn has_skeleton(&self) -> bool {
        self.skeleton.num_skeleton > 0
    }

    /// Pyramid stage count L.
    pub const fn num_stages(&self) -> usize {
        self.backbone.num_stages as usize
    }

    /// The largest |coordinate| the model accepts, metres: `init_voxel_size · 2¹⁷`, where the
    /// f32 step reaches 1/64 of the first voxel (3.3 km at 2.5 cm voxels, 39 km at 0.3 m).
    /// Beyond it grid cells and neighbour radii lose their meaning, so inputs are refused
    /// ([`crate::Error::CoordinateOutOfRange`]) rather than registered wrong.
    pub const fn coordinate_limit(&self) -> f32 {
        self.backbone.init_voxel_size * 131_072.0
    }

    /// Grid-subsampling voxel of stage `s` (stage 0 is the input as given).
    pub const fn voxel_size(&self, s: usize) -> f32 {
        self.backbone.init_voxel_size * (1u32 << s) as f32
    }

    /// Neighbour radius r_s of stage `s`.
    pub const fn radius(&self, s: usize) -> f32 {
        self.backbone.init_radius * (1u32 << s) as f32
    }

    /// KPConv influence extent σ_s of stage `s`.
    pub const fn sigma(&self, s: usize) -> f32 {
        self.backbone.init_sigma * (1u32 << s) as f32
    }

    /// Neighbour limit of stage `s`.
    pub const fn neighbor_limit(&self, s: usize) -> usize {
        self.backbone.neighbor_limits[s] as usize
    }

    /// Output channels of encoder stage `s`: `init_dim · 2^(s+1)` (facts §3.3).
    pub const fn stage_channels(&self, s: usize) -> usize {
        (self.backbone.init_dim as usize) << (s + 1)
    }

    /// Channels of the coarse (superpoint) features.
    pub const fn coarse_channels(&self) -> usize {
        self.stage_channels(self.num_stages() - 1)
    }

    /// Checks every field against its documented range; the first offending field is named.
    pub fn validate(&self) -> Result<()> {
        let b = &self.backbone;
        let t = &self.transformer;
        let s = &self.skeleton;
        let m = &self.matching;
        let r = &self.registration;
        let bad = |field| Err(Error::InvalidConfig { field });
        let pos = |x: f32| x.is_finite() && x > 0.0;

        let l = b.num_stages as usize;
        if !(3..=MAX_STAGES).contains(&l) {
            return bad("backbone.num_stages");
        }
        if !pos(b.init_voxel_size) {
            return bad("backbone.init_voxel_size");
        }
        if !pos(b.base_radius) {
            return bad("backbone.base_radius");
        }
        if !pos(b.base_sigma) {
            return bad("backbone.base_sigma");
        }
        if !pos(b.init_radius) || !close(b.init_radius, b.base_radius * b.init_voxel_size) {
            return bad("backbone.init_radius");
        }
        if !pos(b.init_sigma) || !close(b.init_sigma, b.base_sigma * b.init_voxel_size) {
            return bad("backbone.init_sigma");
        }
        // Radii and voxels must stay finite up to the coarsest stage.
        if !pos(self.radius(l - 1)) || !pos(self.voxel_size(l - 1)) {
            return bad("backbone.init_voxel_size");
        }
        if b.kernel_size == 0 {
            return bad("backbone.kernel_size");
        }
        if b.input_dim == 0 {
            return bad("backbone.input_dim");
        }
        if b.output_dim == 0 {
            return bad("backbone.output_dim");
        }
        let g = b.group_norm as usize;
        // Every normalised width is a multiple of init_dim / 2 (encoder1_2's bottleneck), and the
        // coarse width init_dim·2^L must fit in u16.
        if b.init_dim < 2
            || !b.init_dim.is_multiple_of(2)
            || (b.init_dim as usize) << l > u16::MAX as usize
        {
            return bad("backbone.init_dim");
        }
        if g == 0 || !(b.init_dim as usize / 2).is_multiple_of(g) {
            return bad("backbone.group_norm");
        }
        if b.neighbor_limits[..l].contains(&0) || b.neighbor_limits[l..].iter().any(|&n| n != 0) {
            return bad("backbone.neighbor_limits");
        }

        if t.input_dim as usize != self.coarse_channels() {
            return bad("transformer.input_dim");
        }
        if t.num_heads == 0 {
            return bad("transformer.num_heads");
        }
        let d = t.hidden_dim as usize;
        if d == 0 || !d.is_multiple_of(2) || !d.is_multiple_of(t.num_heads as usize) {
            return bad("transformer.hidden_dim");
        }
        if t.output_dim == 0 {
            return bad("transformer.output_dim");
        }
        if t.blocks.len == 0 || t.blocks.len as usize > MAX_BLOCKS {
            return bad("transformer.blocks");
        }
        // The structure embeddings E (and E′) are computed for the self-attention blocks: a
        // cross block before any self block would read them unset (facts §4.3, spec §3.4).
        if t.blocks.as_slice().first() != Some(&BlockKind::SelfAttention) {
            return bad("transformer.blocks");
        }
        if !pos(t.sigma_d) {
            return bad("transformer.sigma_d");
        }
        if !pos(t.sigma_a) {
            return bad("transformer.sigma_a");
        }
        if t.angle_k == 0 {
            return bad("transformer.angle_k");
        }

        if s.num_skeleton > 0 {
            if s.k_s == 0 || s.k_s as u16 >= s.num_skeleton {
                return bad("skeleton.k_s");
            }
            if !pos(s.sigma_d) {
                return bad("skeleton.sigma_d");
            }
            if !pos(s.sigma_a) {
                return bad("skeleton.sigma_a");
            }
            if s.mlp_hidden.contains(&0) {
                return bad("skeleton.mlp_hidden");
            }
            if s.num_correspondences == 0 {
                return bad("skeleton.num_correspondences");
            }
            if s.num_kept == 0 || s.num_kept > m.num_correspondences {
                return bad("skeleton.num_kept");
            }
            if !pos(s.spectral_tau) {
                return bad("skeleton.spectral_tau");
            }
        }

        if m.num_correspondences == 0 {
            return bad("matching.num_correspondences");
        }
        if m.num_points_in_patch == 0 {
            return bad("matching.num_points_in_patch");
        }
        if m.num_sinkhorn_iterations == 0 {
            return bad("matching.num_sinkhorn_iterations");
        }

        if r.topk == 0 || r.topk as u16 > m.num_points_in_patch {
            return bad("registration.topk");
        }
        if !pos(r.acceptance_radius) {
            return bad("registration.acceptance_radius");
        }
        if !r.confidence_threshold.is_finite() {
            return bad("registration.confidence_threshold");
        }
        if r.correspondence_threshold == 0 {
            return bad("registration.correspondence_threshold");
        }
        let tr = &self.training;
        let radii = [
            tr.ground_truth_matching_radius,
            tr.fine_positive_radius,
            tr.eval_acceptance_radius,
        ];
        if !radii.iter().all(|&x| pos(x)) {
            return bad("training.radii");
        }
        if !tr.overlap_threshold.is_finite()
            || !tr.circle_log_scale.is_finite()
            || !tr.skeleton_loss_weight.is_finite()
            || !tr.circle_margins.iter().all(|x| x.is_finite())
        {
            return bad("training");
        }
        Ok(())
    }
}

/// Relative agreement within 1e-5 (the exporter rounds f64 products once; a recomputation in f32
/// differs by an ulp or so).
fn close(a: f32, b: f32) -> bool {
    let scale = if a.abs() > b.abs() { a.abs() } else { b.abs() };
    (a - b).abs() <= 1e-5 * scale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate() {
        for p in Preset::ALL {
            assert_eq!(p.config().validate(), Ok(()), "{}", p.name());
            assert_eq!(Preset::from_name(p.name()), Some(p));
        }
    }

    #[test]
    fn kitti_derived_values_follow_the_facts_sheet() {
        let c = ModelConfig::geotransformer_kitti();
        assert_eq!(c.coarse_channels(), 2048);
        assert_eq!(c.radius(4), 20.4);
        assert_eq!(c.voxel_size(4), 4.8);
        assert_eq!(c.sigma(1), 1.2);
        let c = ModelConfig::geotransformer_3dmatch();
        assert_eq!(c.coarse_channels(), 1024);
        assert_eq!(c.radius(3), 0.5);
    }

    #[test]
    fn a_cross_block_before_any_self_block_is_refused() {
        let mut c = ModelConfig::speal_kitti();
        c.transformer.blocks.kinds[0] = BlockKind::CrossAttention;
        assert_eq!(
            c.validate(),
            Err(Error::InvalidConfig {
                field: "transformer.blocks"
            })
        );
        c.transformer.blocks.kinds[1] = BlockKind::SelfAttention;
        assert!(c.validate().is_err());
        c.transformer.blocks.kinds[0] = BlockKind::SelfAttention;
        assert_eq!(c.validate(), Ok(()));
    }

    #[test]
    fn out_of_range_fields_are_named() {
        let mut c = ModelConfig::geotransformer_kitti();
        c.backbone.group_norm = 3;
        assert_eq!(
            c.validate(),
            Err(Error::InvalidConfig {
                field: "backbone.group_norm"
            })
        );
        let mut c = ModelConfig::geotransformer_kitti();
        c.transformer.input_dim = 1024;
        assert_eq!(
            c.validate(),
            Err(Error::InvalidConfig {
                field: "transformer.input_dim"
            })
        );
        let mut c = ModelConfig::speal_kitti();
        c.skeleton.k_s = 64;
        assert_eq!(
            c.validate(),
            Err(Error::InvalidConfig {
                field: "skeleton.k_s"
            })
        );
        let mut c = ModelConfig::geotransformer_kitti();
        c.backbone.init_voxel_size = f32::NAN;
        assert!(c.validate().is_err());
    }
}
