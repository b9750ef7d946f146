//! Shared helpers of the host test suites: random configurations and the golden cases.

use std::path::PathBuf;

pub mod firmware;
pub mod golden;
pub mod kabsch;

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

/// The official weights of a golden case (`model.safetensors`) as an f32 blob of
/// [`golden_config`].
pub fn golden_blob(case: &str) -> speal_exporter::blob::AlignedBytes {
    let g = golden::Golden::case(case);
    let config = golden_config(case);
    let sd = speal_exporter::import::read_safetensors(&g.dir.join("model.safetensors")).unwrap();
    let bytes =
        speal_exporter::blob::blob_from_fn(&config, speal_core::tensor::DType::F32, |name, _| {
            sd.get(name).unwrap().values.clone()
        })
        .unwrap();
    speal_exporter::blob::AlignedBytes::copy_from(&bytes)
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
                // The first block is self-attention (the configuration requires it).
                let mut kinds = [BlockKind::SelfAttention; MAX_BLOCKS];
                for (k, &cross) in kinds.iter_mut().zip(&blocks).skip(1) {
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

/// A random state dict of `config`'s schema, scaled like PyTorch's initialisation (linear
/// weights uniform in ±1/√fan_in, norms near 1, small biases, the exact `div_term` buffer);
/// the SEM's logit layer `sem.mlp.6` is scaled by `sem_logit_spread` more.
pub fn random_state(
    config: &ModelConfig,
    seed: u64,
    sem_logit_spread: f32,
) -> speal_exporter::import::StateDict {
    use speal_exporter::import::{StateDict, TensorData, validate::dims};
    let mut rng = speal_exporter::blob::SplitMix64(seed);
    let mut state = StateDict::default();
    let d = config.transformer.hidden_dim as usize;
    speal_core::model::schema::for_each_tensor(config, |key, shape| {
        let name = key.to_string();
        let shape = dims(&shape);
        let numel: usize = shape.iter().product();
        let values: Vec<f32> = if name.ends_with("div_term") {
            (0..numel)
                .map(|i| (2.0 * i as f64 * -(10000f64.ln()) / d as f64).exp() as f32)
                .collect()
        } else if name.ends_with(".weight") && shape.len() == 2 {
            let spread = if name == "sem.mlp.6.weight" {
                sem_logit_spread
            } else {
                1.0
            };
            let scale = spread / (shape[1] as f32).sqrt();
            (0..numel).map(|_| rng.next_f32() * scale).collect()
        } else if name.ends_with(".weight") && shape.len() == 1 {
            (0..numel).map(|_| 1.0 + 0.1 * rng.next_f32()).collect()
        } else {
            (0..numel).map(|_| 0.1 * rng.next_f32()).collect()
        };
        state.tensors.insert(name, TensorData { shape, values });
    })
    .expect("the schema of a valid configuration");
    state
}
