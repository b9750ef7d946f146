//! Core backbone against the std reference (burn) on random clouds, random weights and random
//! layouts. GroupNorm shifts are drawn positive so that no feature sum sits near zero: the
//! KPConv normaliser counts positive sums (facts §2 step 6), a discrete step that must not
//! be compared across a tie.

use proptest::prelude::*;
use speal_core::config::MAX_STAGES;
use speal_core::tensor::DType;
use speal_core::workspace::{Capacity, Carver};
use speal_core::{Model, ModelConfig, backbone, pyramid};
use speal_exporter::blob::{AlignedBytes, SplitMix64, blob_from_fn};
use speal_exporter::import::{StateDict, TensorData};
use speal_testkit::{Tol, check};
use speal_trainer::reference::burn::tensor::Tensor;
use speal_trainer::reference::{Backbone, PyramidTensors, plain_device};

fn config(stages: usize, init: u16, groups: u16, limits: &[u16]) -> ModelConfig {
    let mut c = ModelConfig::geotransformer_3dmatch();
    c.backbone.num_stages = stages as u8;
    c.backbone.init_voxel_size = 0.1;
    c.backbone.init_radius = 0.25;
    c.backbone.init_sigma = 0.2;
    c.backbone.init_dim = init;
    c.backbone.group_norm = groups;
    c.backbone.output_dim = 2 * init;
    c.backbone.neighbor_limits = [0; MAX_STAGES];
    c.backbone.neighbor_limits[..stages].copy_from_slice(&limits[..stages]);
    c.transformer.input_dim = init << stages;
    c.transformer.hidden_dim = 16;
    c.transformer.output_dim = 16;
    c.matching.num_points_in_patch = 4;
    c.registration.topk = 2;
    c
}

/// Weights: uniform, scaled by fan-in; norms γ ∈ [0.5, 1], β ∈ [1, 2].
fn weights(config: &ModelConfig, seed: u64) -> StateDict {
    let mut rng = SplitMix64(seed);
    let mut sd = StateDict::default();
    let _ = blob_from_fn(config, DType::F32, |name, shape| {
        let n = shape.numel().unwrap();
        let dims = shape.dims();
        let v: Vec<f32> = if name.ends_with("kernel_points") {
            (0..n).map(|_| rng.next_f32() * 0.25).collect()
        } else if name.contains("norm") && name.ends_with("weight") {
            (0..n).map(|_| 0.75 + 0.25 * rng.next_f32()).collect()
        } else if name.contains("norm") && name.ends_with("bias") {
            (0..n).map(|_| 1.5 + 0.5 * rng.next_f32()).collect()
        } else {
            let fan_in = if dims.len() == 3 {
                dims[0] * dims[1]
            } else {
                dims.last().copied().unwrap_or(1)
            };
            let s = 1.0 / (fan_in as f32).sqrt();
            (0..n).map(|_| s * rng.next_f32()).collect()
        };
        sd.tensors.insert(
            name.to_owned(),
            TensorData {
                shape: dims.iter().map(|&d| d as usize).collect(),
                values: v.clone(),
            },
        );
        v
    })
    .unwrap();
    sd
}

fn cloud(rng: &mut SplitMix64, n: usize, extent: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            [
                extent * rng.next_f32(),
                extent * rng.next_f32(),
                0.5 * extent * rng.next_f32(),
            ]
        })
        .collect()
}

fn to_vec(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]

    #[test]
    fn core_matches_reference(
        stages in 3usize..=4,
        init in prop::sample::select(vec![4u16, 8]),
        gsel in 0usize..2,
        limits in prop::collection::vec(6u16..=24, 4),
        n_ref in 250usize..500,
        n_src in 250usize..500,
        seed in any::<u64>(),
    ) {
        let groups = [1u16, init / 2][gsel];
        let config = config(stages, init, groups, &limits);
        // Every layout drawn is valid (groups 1 or init/2 divide the GroupNorm width).
        prop_assert_eq!(config.validate(), Ok(()));
        let mut rng = SplitMix64(seed);
        let r = cloud(&mut rng, n_ref, 2.0);
        let s = cloud(&mut rng, n_src, 2.0);
        let cap = Capacity::for_points(500);
        let bytes = pyramid::build::bytes(&config, &cap) + backbone::plan::bytes(&config, &cap);
        let mut arena = vec![0u64; bytes / 8 + 1];
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut arena);
        let mut carver = Carver::new(bytes).unwrap();
        let pyr = match pyramid::build::build(&config, &cap, &mut carver, &r, &s) {
            Ok(p) => p,
            // Too coarse a cloud for this layout (too few points at a level): not what this
            // property is about. Any other error fails the case.
            Err(e @ speal_core::Error::TooFewPoints { .. }) => {
                let reason = e.to_string();
                prop_assume!(false, "{}", reason);
                unreachable!()
            }
            Err(e) => {
                prop_assert!(false, "pyramid: {}", e);
                unreachable!()
            }
        };
        let sd = weights(&config, seed ^ 0x5eed);
        let blob = AlignedBytes::copy_from(
            &blob_from_fn(&config, DType::F32, |name, _| sd.get(name).unwrap().values.clone()).unwrap(),
        );
        let model = Model::open(blob.as_slice()).unwrap();
        let core = backbone::forward(&config, &cap, &model.weights().backbone, &pyr, &mut carver, |_, _, _| {}).unwrap();

        let device = plain_device();
        let reference = Backbone::load(&config, &sd, &device).unwrap();
        let pt = PyramidTensors::from_view(&pyr, &device).unwrap();
        let n0 = pyr.levels[0].points.len();
        let ones = Tensor::<2>::ones([n0, config.backbone.input_dim as usize], &device);
        let out = reference.forward(ones, &pt);
        for (name, got, want) in [("fine", core.feats_f, to_vec(out.fine)), ("coarse", core.feats_c, to_vec(out.coarse))] {
            check(name, got, &want, Tol::scaled(1e-4))?;
        }
    }
}
