//! SEM and Skeleton-Aware GeoTransformer of the full KITTI layout (random weights of the
//! official shapes) on the superpoints of the benchmark pair (≈ 490 per cloud), with the
//! skeleton branch off (`geotransformer-kitti`, N_s = 0) and on (`speal-kitti`, N_s = 64).
//!
//! Budget (issue: transformer): ≤ 0.25 s with N_s = 0 and ≤ 0.4 s with N_s = 64 on one thread,
//! tabulated embeddings. The exact mode and the burn reference are timed once for comparison.

use std::time::Instant;

use criterion::{Criterion, criterion_group, criterion_main};
use speal_benches::bench_pair;
use speal_core::input::Point;
use speal_core::tensor::DType;
use speal_core::transformer::{self, CloudInput, EmbeddingMode};
use speal_core::workspace::{Capacity, Carver};
use speal_core::{Model, ModelConfig, pyramid, skeleton};
use speal_exporter::blob::{AlignedBytes, SplitMix64, blob_from_fn};
use speal_exporter::import::{StateDict, TensorData as StateTensor};
use speal_trainer::reference::{
    self,
    burn::tensor::{Tensor, TensorData},
};

const BUDGET_NS0_S: f64 = 0.25;
const BUDGET_NS64_S: f64 = 0.4;

/// Random weights of the official shapes, as a blob and as a state dict.
fn random_model(config: &ModelConfig, seed: u64) -> (AlignedBytes, StateDict) {
    let mut state = StateDict::default();
    let mut rng = SplitMix64(seed);
    let bytes = blob_from_fn(config, DType::F32, |name, shape| {
        let n = shape.numel().unwrap();
        // Uniform in ±1/√fan_in (PyTorch's Linear default scale) for weights, so activations
        // stay in the range a trained model sees.
        let fan_in = shape.dims().last().copied().unwrap_or(1).max(1) as f32;
        let s = if shape.dims().len() == 2 {
            1.0 / fan_in.sqrt()
        } else {
            1.0
        };
        let v: Vec<f32> = if name.ends_with("div_term") {
            let d = 2 * n;
            (0..n)
                .map(|i| (-(2.0 * i as f64) * (10000f64).ln() / d as f64).exp() as f32)
                .collect()
        } else {
            (0..n).map(|_| s * rng.next_f32()).collect()
        };
        let dims = shape.dims().iter().map(|&d| d as usize).collect();
        state.tensors.insert(
            name.to_owned(),
            StateTensor {
                shape: dims,
                values: v.clone(),
            },
        );
        v
    })
    .unwrap();
    (AlignedBytes::copy_from(&bytes), state)
}

/// Superpoints of the benchmark pair (the coarsest pyramid level of each cloud).
fn superpoints(config: &ModelConfig) -> [Vec<Point>; 2] {
    let (r, s) = bench_pair();
    let cap = Capacity::for_points(r.len().max(s.len()) as u32);
    let mut arena = vec![0u64; pyramid::build::bytes(config, &cap) / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let pyr = pyramid::build::build(config, &cap, &mut carver, &r, &s).unwrap();
    let last = pyr.levels[config.num_stages() - 1];
    [
        last.points[..last.n_ref].to_vec(),
        last.points[last.n_ref..].to_vec(),
    ]
}

struct Setup {
    config: ModelConfig,
    blob: AlignedBytes,
    state: StateDict,
    cap: Capacity,
    points: [Vec<Point>; 2],
    feats: [Vec<f32>; 2],
    bytes: usize,
}

fn setup(config: ModelConfig, points: &[Vec<Point>; 2]) -> Setup {
    let (blob, state) = random_model(&config, 7);
    let n = points[0].len().max(points[1].len()) as u32;
    let cap = Capacity::for_points(n);
    let c = config.coarse_channels();
    let mut rng = SplitMix64(11);
    let feats = [0, 1].map(|i| {
        (0..points[i].len() * c)
            .map(|_| rng.next_f32().max(0.0))
            .collect()
    });
    let bytes = skeleton::plan::bytes(&config, &cap) + transformer::plan::bytes(&config, &cap);
    Setup {
        config,
        blob,
        state,
        cap,
        points: points.clone(),
        feats,
        bytes,
    }
}

fn run(s: &Setup, model: &Model<'_>, arena: &mut [u64], mode: EmbeddingMode) -> Vec<f32> {
    let w = model.weights();
    let mut carver = Carver::new(bytemuck::cast_slice_mut(arena)).unwrap();
    let clouds = [0, 1].map(|i| CloudInput {
        points: &s.points[i],
        feats: &s.feats[i],
    });
    let sk = skeleton::extract(&s.config, &s.cap, w.sem.as_ref(), clouds, &mut carver).unwrap();
    transformer::forward(
        &s.config,
        &s.cap,
        &w.transformer,
        mode,
        clouds,
        sk.as_ref(),
        &mut carver,
        |_, _, _, _| {},
    )
    .unwrap()
    .iter()
    .flat_map(|c| c.feats.iter().copied())
    .collect()
}

fn bench(c: &mut Criterion) {
    let summary = std::env::var_os("SPEAL_BENCH_NO_SUMMARY").is_none();
    let points = superpoints(&ModelConfig::geotransformer_kitti());
    let setups = [
        ("ns0", setup(ModelConfig::geotransformer_kitti(), &points)),
        ("ns64", setup(ModelConfig::speal_kitti(), &points)),
    ];
    let mut g = c.benchmark_group("kitti_bench_transformer");
    g.sample_size(10);
    for (name, s) in &setups {
        let mut arena = vec![0u64; s.bytes / 8 + 1];
        let model = Model::open(s.blob.as_slice()).unwrap();
        g.bench_function(format!("core_{name}"), |b| {
            b.iter(|| run(s, &model, &mut arena, EmbeddingMode::Tabulated).len())
        });
    }
    g.finish();

    if !summary {
        return;
    }
    println!(
        "superpoints per cloud: ref {}, src {}",
        points[0].len(),
        points[1].len()
    );
    for ((name, s), budget) in setups.iter().zip([BUDGET_NS0_S, BUDGET_NS64_S]) {
        let mut arena = vec![0u64; s.bytes / 8 + 1];
        let model = Model::open(s.blob.as_slice()).unwrap();
        let time = |mode, arena: &mut [u64]| {
            let t = Instant::now();
            let feats = run(s, &model, arena, mode);
            (t.elapsed().as_secs_f64(), feats)
        };
        // The tabulated mode: the median of three runs (the first touches the arena).
        let mut runs = [0.0f64; 3];
        let mut f_fast = Vec::new();
        for r in runs.iter_mut() {
            (*r, f_fast) = time(EmbeddingMode::Tabulated, &mut arena);
        }
        runs.sort_by(f64::total_cmp);
        let fast = runs[1];
        let (exact, f_exact) = time(EmbeddingMode::Exact, &mut arena);
        // Error of the tabulated mode on this input: |tabulated − exact| over the normalised
        // features, relative to max(1, |exact|).
        let err = f_fast
            .iter()
            .zip(&f_exact)
            .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
            .fold(0.0f32, f32::max);
        // The burn reference (materialised L × L × d embeddings) on the same input, one run.
        let device = reference::plain_device();
        let head = reference::CoarseHead::load(&s.config, &s.state, &device).unwrap();
        let c = s.config.coarse_channels();
        let t = |i: usize| {
            Tensor::<2>::from_data(
                TensorData::new(s.feats[i].clone(), [s.points[i].len(), c]),
                &device,
            )
        };
        let (f0, f1) = (t(0), t(1));
        let t0 = Instant::now();
        let out = head.forward(&s.points[0], f0, &s.points[1], f1).unwrap();
        let _ = out.src.feats.into_data();
        let t_ref = t0.elapsed().as_secs_f64();
        println!(
            "{name}: tabulated {fast:.3} s (median of 3; budget {budget} s: {}), exact {exact:.3} s \
             (tabulated − exact: {err:.1e} on the final features), \
             reference (burn) {t_ref:.3} s → core {:.1}× faster; workspace SEM {} B + transformer {} B",
            if fast <= budget { "within" } else { "OVER" },
            t_ref / fast,
            skeleton::plan::bytes(&s.config, &s.cap),
            transformer::plan::bytes(&s.config, &s.cap),
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
