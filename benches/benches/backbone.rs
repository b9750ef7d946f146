//! Pyramid and KPConv-FPN backbone of the full KITTI layout (random weights of the official
//! shapes) on the benchmark pair (2 × 18.5k points, neighbour limits [55, 52, 47, 43, 52]).
//!
//! Budgets: core backbone ≤ 1.5 s on one thread (issue: pyramid and backbone), and at least
//! 130 GFLOP/s on the official FLOP count (issue: performance; one core's f32 peak is 160
//! GFLOP/s with AVX-512, about half that with AVX2 + FMA alone).

use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use speal_benches::{backbone_flops, bench_pair};
use speal_core::tensor::DType;
use speal_core::workspace::{Capacity, Carver};
use speal_core::{Model, ModelConfig, backbone, pyramid};
use speal_exporter::blob::{AlignedBytes, blob_from_fn};
use speal_exporter::import::{StateDict, TensorData};
use speal_trainer::reference::{self, burn::tensor::Tensor};

const BACKBONE_BUDGET_S: f64 = 1.5;
const BACKBONE_BUDGET_GFLOPS: f64 = 130.0;

fn bench(c: &mut Criterion) {
    let config = ModelConfig::geotransformer_kitti();
    let (r, s) = bench_pair();
    // Random weights of the official shapes, kept as a state dict for the reference too.
    let mut state = StateDict::default();
    let mut rng = speal_exporter::blob::SplitMix64(0);
    let bytes = blob_from_fn(&config, DType::F32, |name, shape| {
        let v: Vec<f32> = (0..shape.numel().unwrap())
            .map(|_| rng.next_f32())
            .collect();
        let dims = shape.dims().iter().map(|&d| d as usize).collect();
        state.tensors.insert(
            name.to_owned(),
            TensorData {
                shape: dims,
                values: v.clone(),
            },
        );
        v
    })
    .unwrap();
    let blob = AlignedBytes::copy_from(&bytes);
    let model = Model::open(blob.as_slice()).unwrap();

    // Size the workspace for exactly this input: level counts from a first build.
    let loose = Capacity::for_points(r.len().max(s.len()) as u32);
    let mut arena = vec![0u64; pyramid::build::bytes(&config, &loose) / 8 + 1];
    let counts: Vec<u32> = {
        let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
        let pyr = pyramid::build::build(&config, &loose, &mut carver, &r, &s).unwrap();
        pyr.levels
            .iter()
            .map(|l| l.n_ref.max(l.n_src()) as u32)
            .collect()
    };
    let mut cap = Capacity::for_points(counts[0]);
    for (i, &n) in counts.iter().enumerate().skip(1) {
        cap.level_points[i] = n;
    }
    let bb_bytes = backbone::plan::bytes(&config, &cap);
    let pyr_bytes = pyramid::build::bytes(&config, &cap);
    let total = pyr_bytes + bb_bytes;
    let mut arena = vec![0u64; total / 8 + 1];

    let mut g = c.benchmark_group("kitti_bench");
    g.sample_size(10);
    g.bench_function("pyramid", |b| {
        b.iter(|| {
            let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
            pyramid::build::build(&config, &cap, &mut carver, &r, &s).unwrap();
        })
    });
    g.bench_function("backbone_core", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                let (head, tail) =
                    bytemuck::cast_slice_mut::<u64, u8>(&mut arena).split_at_mut(pyr_bytes);
                let mut pc = Carver::new(head).unwrap();
                let pyr = pyramid::build::build(&config, &cap, &mut pc, &r, &s).unwrap();
                let mut bc = Carver::new(tail).unwrap();
                let t = Instant::now();
                backbone::forward(
                    &config,
                    &cap,
                    &model.weights().backbone,
                    &pyr,
                    &mut bc,
                    |_, _, _| {},
                )
                .unwrap();
                total += t.elapsed();
            }
            total
        })
    });
    g.finish();

    // Summary: one more timed run for the budget line and throughput.
    let (head, tail) = bytemuck::cast_slice_mut::<u64, u8>(&mut arena).split_at_mut(pyr_bytes);
    let mut pc = Carver::new(head).unwrap();
    let t = Instant::now();
    let pyr = pyramid::build::build(&config, &cap, &mut pc, &r, &s).unwrap();
    let t_pyr = t.elapsed().as_secs_f64();
    let mut bc = Carver::new(tail).unwrap();
    let t = Instant::now();
    backbone::forward(
        &config,
        &cap,
        &model.weights().backbone,
        &pyr,
        &mut bc,
        |_, _, _| {},
    )
    .unwrap();
    let t_bb = t.elapsed().as_secs_f64();
    let (kp, lin) = backbone_flops(&config, &pyr);
    // The std reference (burn, CPU backend) on the same pyramid and weights, one run.
    let device = reference::plain_device();
    let model_ref = reference::Backbone::load(&config, &state, &device).unwrap();
    let pt = reference::PyramidTensors::from_view(&pyr, &device).unwrap();
    let ones = Tensor::<2>::ones([pyr.levels[0].points.len(), 1], &device);
    let t = Instant::now();
    let out = model_ref.forward(ones, &pt);
    let _ = out.coarse.into_data();
    let t_ref = t.elapsed().as_secs_f64();
    println!(
        "levels per cloud (max) {counts:?}; workspace: pyramid {pyr_bytes} B + backbone {bb_bytes} B"
    );
    println!(
        "pyramid {t_pyr:.3} s (official 0.34 s); backbone {t_bb:.3} s (official 7.56 s, budget {BACKBONE_BUDGET_S} s: {}); \
         {:.1} GFLOP counted as the official code ({:.1} KPConv + {:.1} linear) → {:.1} GFLOP/s \
         (budget ≥ {BACKBONE_BUDGET_GFLOPS}: {})",
        if t_bb <= BACKBONE_BUDGET_S {
            "within"
        } else {
            "OVER"
        },
        (kp + lin) / 1e9,
        kp / 1e9,
        lin / 1e9,
        (kp + lin) / 1e9 / t_bb,
        if (kp + lin) / 1e9 / t_bb >= BACKBONE_BUDGET_GFLOPS {
            "within"
        } else {
            "UNDER"
        },
    );
    println!(
        "reference (burn) backbone {t_ref:.3} s in the same run: core is {:.1}× faster",
        t_ref / t_bb
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
