//! Times the phases of one training step of the reference model on the bench pair (spec §5,
//! facts §6): pyramid, backbone, SEM + transformer, patch gather + optimal transport on
//! random patch pairs, a scalar loss over all outputs and the backward pass, on the autodiff
//! device, for `speal-lidar` (N_s = 16) and `geotransformer-lidar` (N_s = 0).
//!
//! `cargo run --release -p speal-trainer --example step_profile -- [DIR] [POINTS] [STEPS] [OT]
//! [PRESET,...]` (DIR holds `ref.npy` and `src.npy`; default the bench pair of the shared data,
//! 8 000 points per cloud, 2 steps per preset, the first a warm-up; OT `fused` (default, the
//! training form: `train::sinkhorn`, labels on the diagonal), or the tensor forms `f32` and
//! `f64`; presets default `speal-lidar,geotransformer-lidar`).

use std::path::PathBuf;
use std::time::Instant;

use burn::tensor::{Bool, DType, Int, Tensor, TensorData};
use speal_core::Preset;
use speal_core::input::Point;
use speal_core::model::schema::for_each_tensor;
use speal_core::workspace::{Capacity, Carver};
use speal_exporter::blob::SplitMix64;
use speal_exporter::cloud::read_cloud;
use speal_exporter::import::{StateDict, TensorData as StateTensor};
use speal_trainer::reference::registration::{
    optimal_transport, optimal_transport_f32, patch_scores,
};
use speal_trainer::reference::{Reference, autodiff_device};
use speal_trainer::train::sinkhorn::{FusedInputs, attach, fused_point_matching};

type Ot = fn(Tensor<3>, Tensor<2, Bool>, Tensor<2, Bool>, f32, usize) -> Tensor<3>;

/// Pairs of patches in the point matching loss: 128 superpoint + 16 skeletal ground truth.
const PATCH_PAIRS: usize = 144;

fn random_subset(points: Vec<Point>, keep: usize, rng: &mut SplitMix64) -> Vec<Point> {
    let mut points = points;
    let keep = keep.min(points.len());
    for i in 0..keep {
        let j = i + (rng.next_u64() % (points.len() - i) as u64) as usize;
        points.swap(i, j);
    }
    points.truncate(keep);
    points
}

fn random_state(config: &speal_core::ModelConfig, seed: u64) -> StateDict {
    let mut rng = SplitMix64(seed);
    let mut state = StateDict::default();
    for_each_tensor(config, |key, shape| {
        let name = key.to_string();
        let mut values = rng.scaled_values(&name, shape);
        if name.ends_with("kernel_points") {
            values.iter_mut().for_each(|v| *v *= 0.5);
        }
        let dims = shape.dims().iter().map(|&d| d as usize).collect();
        state.tensors.insert(
            name,
            StateTensor {
                shape: dims,
                values,
            },
        );
    })
    .expect("schema");
    state
}

fn secs(t: Instant) -> f64 {
    t.elapsed().as_secs_f64()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = args.get(1).map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/bench"),
        PathBuf::from,
    );
    let keep: usize = args.get(2).map_or(8000, |s| s.parse().expect("POINTS"));
    let steps: usize = args.get(3).map_or(2, |s| s.parse().expect("STEPS"));
    let ot = match args.get(4).map_or("fused", String::as_str) {
        "fused" => None,
        "f32" => Some(optimal_transport_f32 as Ot),
        "f64" => Some(optimal_transport as Ot),
        other => panic!("OT must be fused, f32 or f64, not {other}"),
    };
    let read = |name: &str| {
        let path = dir.join(name);
        read_cloud(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .points
    };
    let mut rng = SplitMix64(2024);
    let ref_points = random_subset(read("ref.npy"), keep, &mut rng);
    let src_points = random_subset(read("src.npy"), keep, &mut rng);
    println!(
        "{} ref, {} src points; {PATCH_PAIRS} patch pairs",
        ref_points.len(),
        src_points.len()
    );
    let presets: Vec<Preset> = args
        .get(5)
        .map_or("speal-lidar,geotransformer-lidar", String::as_str)
        .split(',')
        .map(|n| Preset::from_name(n).unwrap_or_else(|| panic!("unknown preset {n}")))
        .collect();
    for preset in presets {
        let config = preset.config();
        let mut state = random_state(&config, 7);
        state.tensors.insert(
            "optimal_transport.alpha".into(),
            StateTensor {
                shape: Vec::new(),
                values: vec![1.0],
            },
        );
        let device = autodiff_device();
        let model = Reference::load(&config, &state, &device).expect("load");
        let k = config.matching.num_points_in_patch as usize;
        let iterations = config.matching.num_sinkhorn_iterations as usize;
        for step in 0..steps {
            let t = Instant::now();
            let cap = Capacity::for_points(ref_points.len().max(src_points.len()) as u32);
            let bytes = speal_core::pyramid::build::bytes(&config, &cap);
            let mut arena = vec![0u64; bytes / 8 + 1];
            let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).expect("arena");
            let pyramid =
                speal_core::pyramid::build(&config, &cap, &mut carver, &ref_points, &src_points)
                    .expect("pyramid");
            let t_pyr = secs(t);

            let t = Instant::now();
            let clouds = model.backbone_features(&pyramid).expect("backbone");
            let t_bb = secs(t);

            let t = Instant::now();
            let coarse = model.coarse(&clouds).expect("coarse");
            let t_coarse = secs(t);

            let t = Instant::now();
            let mut prng = SplitMix64(100 + step as u64);
            let mut gather = |n: usize, feats: &Tensor<2>| {
                let idx: Vec<i64> = (0..PATCH_PAIRS * k)
                    .map(|_| (prng.next_u64() % n as u64) as i64)
                    .collect();
                let idx =
                    Tensor::<1, Int>::from_data(TensorData::new(idx, [PATCH_PAIRS * k]), &device);
                let [_, c] = feats.dims();
                feats.clone().select(0, idx).reshape([PATCH_PAIRS, k, c])
            };
            let fr = gather(clouds[0].fine.len(), &clouds[0].feats_f);
            let fs = gather(clouds[1].fine.len(), &clouds[1].feats_f);
            let scores = patch_scores(fr, fs);
            let mut loss = match ot {
                Some(ot) => {
                    let valid = Tensor::<2, Int>::ones([PATCH_PAIRS, k], &device).equal_elem(1);
                    let valid: Tensor<2, Bool> = valid;
                    let q = ot(scores, valid.clone(), valid, model.alpha, iterations);
                    q.cast(DType::F32).mean().mul_scalar(1e-3)
                }
                None => {
                    let host = scores
                        .clone()
                        .into_data()
                        .try_to_vec::<f32>()
                        .expect("scores");
                    let n = k + 1;
                    let labels: Vec<bool> = (0..PATCH_PAIRS * n * n)
                        .map(|c| (c % (n * n)).is_multiple_of(n + 1) && c % (n * n) != n * n - 1)
                        .collect();
                    let valid = vec![true; PATCH_PAIRS * k];
                    let fused = fused_point_matching(&FusedInputs {
                        scores: &host,
                        ref_valid: &valid,
                        src_valid: &valid,
                        labels: &labels,
                        k,
                        alpha: model.alpha,
                        iterations,
                    })
                    .expect("fused");
                    let alpha =
                        Tensor::<1>::from_data(TensorData::new(vec![model.alpha], [1]), &device)
                            .require_grad();
                    attach(scores, alpha, &fused)
                }
            };
            let t_ot = secs(t);

            let t = Instant::now();
            for side in [&coarse.ref_, &coarse.src] {
                loss = loss + side.feats.clone().mean();
                if let Some(s) = &side.skeleton {
                    loss = loss + s.points.clone().mean() + s.radii.clone().mean();
                }
            }
            let grads = loss.backward();
            let t_bw = secs(t);
            drop(grads);
            let total = t_pyr + t_bb + t_coarse + t_ot + t_bw;
            println!(
                "{:<20} step {step}: pyramid {t_pyr:.3} s, backbone {t_bb:.3} s, SEM+transformer \
                 {t_coarse:.3} s, gather+OT {t_ot:.3} s, loss+backward {t_bw:.3} s, total {total:.3} s \
                 (levels {:?})",
                preset.name(),
                pyramid
                    .levels
                    .iter()
                    .map(|l| l.points.len())
                    .collect::<Vec<_>>()
            );
        }
    }
}
