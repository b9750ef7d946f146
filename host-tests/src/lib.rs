//! Shared helpers of the host test suites: random configurations and the golden cases.

use std::path::PathBuf;

pub mod golden;

use proptest::prelude::*;
use speal_core::config::{BlockKind, BlockList, MAX_BLOCKS, MAX_STAGES, ModelConfig, Reduction};

/// `../shared` relative to the workspace root.
pub fn shared_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared")
}

/// The workspace root.
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Configuration of a shared golden case, from its `meta.json`-documented overrides.
pub fn golden_config(case: &str) -> ModelConfig {
    match case {
        "geotransformer_kitti_small" => {
            let mut c = speal_core::Preset::GeoTransformerKittiSmall.config();
            c.backbone.neighbor_limits = [59, 59, 60, 55, 57, 0, 0, 0];
            c
        }
        "geotransformer_3dmatch_small" => speal_core::Preset::GeoTransformer3DMatchSmall.config(),
        other => panic!("unknown golden case {other}"),
    }
}

/// Random valid configurations with small widths (blobs of a few hundred kB at most).
pub fn arb_config() -> impl Strategy<Value = ModelConfig> {
    (
        3usize..=5,
        prop::sample::select(vec![2u16, 4, 8]),
        any::<bool>(),
        1usize..=4,
        prop::collection::vec(any::<bool>(), 1..=6),
        0u16..=3,
        1u16..=5,
    )
        .prop_flat_map(|(stages, init, _, heads, blocks, skel, out)| {
            (
                Just((stages, init, heads, blocks, skel, out)),
                // group count dividing init/2
                prop::sample::select(
                    (1..=(init / 2))
                        .filter(|g| (init / 2) % g == 0)
                        .collect::<Vec<_>>(),
                ),
                1u16..=3,
                prop::collection::vec(1u16..=40, stages),
            )
        })
        .prop_map(
            |((stages, init, heads, blocks, skel, out), g, half, limits)| {
                let mut c = ModelConfig::geotransformer_kitti();
                let b = &mut c.backbone;
                b.num_stages = stages as u8;
                b.init_dim = init;
                b.group_norm = g;
                b.output_dim = 4 * out;
                b.kernel_size = 15;
                b.neighbor_limits = [0; MAX_STAGES];
                b.neighbor_limits[..stages].copy_from_slice(&limits);
                let t = &mut c.transformer;
                t.input_dim = init << stages;
                t.num_heads = heads as u8;
                t.hidden_dim = 2 * half * heads as u16;
                t.output_dim = 3 * out;
                let mut kinds = [BlockKind::SelfAttention; MAX_BLOCKS];
                for (k, &cross) in kinds.iter_mut().zip(&blocks) {
                    if cross {
                        *k = BlockKind::CrossAttention;
                    }
                }
                t.blocks = BlockList {
                    len: blocks.len() as u8,
                    kinds,
                };
                t.reduction_a = if out % 2 == 0 {
                    Reduction::Max
                } else {
                    Reduction::Mean
                };
                if skel > 0 {
                    let s = &mut c.skeleton;
                    s.num_skeleton = 2 + 2 * skel;
                    s.k_s = 1 + (skel as u8 % 2);
                    s.mlp_hidden = [3 + skel, 2 + skel];
                    s.num_correspondences = 4;
                    s.num_kept = 2;
                }
                c
            },
        )
        .prop_filter("valid", |c| c.validate().is_ok())
}
