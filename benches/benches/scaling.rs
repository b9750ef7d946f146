//! Scaling of `register` with the input size (issue: performance, item 7): synthetic KITTI-like
//! LiDAR pairs (`speal synth`'s street scenes, 0.3 m voxels) of 5k, 10k, 20k, 40k, 80k and 100k
//! points per cloud, the full KITTI layout (`geotransformer-kitti`, random weights of the
//! official shapes), the workspace fitted to each pair (`speal_exporter::capacity::fit`, as
//! `speal register`). Larger pairs tile the scene: copies 400 m apart, the source's shifted by
//! `d` and the reference's by `R d`, so the ground truth holds for every tile; then a uniform
//! subset of exactly n points per cloud.
//!
//! Prints, per size, the median of 3 `register` calls, the superpoints and the workspace bytes;
//! budget: from 20k to 80k points at most 5× the time.

use std::time::Instant;

use speal_core::{Model, ModelConfig, Options, register, workspace_bytes};
use speal_exporter::blob::{AlignedBytes, SplitMix64, blob_from_fn};
use speal_exporter::capacity::fit;
use speal_exporter::synth::{Setting, generate_pair};

const SIZES: [usize; 6] = [5_000, 10_000, 20_000, 40_000, 80_000, 100_000];
const GROWTH_BUDGET: f64 = 5.0;

/// `n` points of `cloud` tiled `ceil(n / len)` times with `shift(k)`, uniformly thinned.
fn tiled(cloud: &[[f32; 3]], n: usize, shift: impl Fn(usize) -> [f32; 3]) -> Vec<[f32; 3]> {
    let tiles = n.div_ceil(cloud.len());
    let all: Vec<[f32; 3]> = (0..tiles)
        .flat_map(|k| {
            let d = shift(k);
            cloud
                .iter()
                .map(move |p| [p[0] + d[0], p[1] + d[1], p[2] + d[2]])
        })
        .collect();
    (0..n).map(|i| all[i * all.len() / n]).collect()
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let config = ModelConfig::geotransformer_kitti();
    let mut rng = SplitMix64(3);
    let bytes = blob_from_fn(&config, speal_core::tensor::DType::F32, |name, shape| {
        rng.scaled_values(name, shape)
    })
    .unwrap();
    let blob = AlignedBytes::copy_from(&bytes);
    let model = Model::open(blob.as_slice()).unwrap();
    // The first synthetic street pair with at least 20k points per cloud.
    let pair = (0..)
        .map(|seed| generate_pair(Setting::Kitti, seed))
        .find(|p| p.reference.len().min(p.source.len()) >= 20_000)
        .unwrap();
    let t = pair.transform;
    let rotate = |d: [f32; 3]| -> [f32; 3] {
        std::array::from_fn(|a| (0..3).map(|c| t[a][c] as f32 * d[c]).sum())
    };
    let shift = |k: usize| [400.0 * k as f32, 0.0, 0.0];
    println!(
        "size (points per cloud), register median of 3 (s), superpoints ref/src, workspace bytes"
    );
    let mut times = Vec::new();
    for n in SIZES {
        let src = tiled(&pair.source, n, shift);
        let reference = tiled(&pair.reference, n, |k| rotate(shift(k)));
        let fitted = fit(&config, &src, &reference, None).unwrap();
        let words = workspace_bytes(&config, &fitted.cap).div_ceil(8);
        let mut arena = vec![0u64; words];
        let mut runs = [0f64; 3];
        for r in runs.iter_mut() {
            let t0 = Instant::now();
            let out = register(
                &model,
                &fitted.cap,
                bytemuck::cast_slice_mut(&mut arena),
                &src,
                &reference,
                Options::default(),
            )
            .unwrap();
            *r = t0.elapsed().as_secs_f64();
            std::hint::black_box(out.inliers);
        }
        runs.sort_by(f64::total_cmp);
        let nodes = fitted.levels[config.num_stages() - 1];
        println!(
            "{n:>7} {:>8.3} {:>5}/{:<5} {:>12}",
            runs[1],
            nodes[0],
            nodes[1],
            words * 8
        );
        times.push((n, runs[1]));
    }
    let at = |n: usize| times.iter().find(|x| x.0 == n).map_or(f64::NAN, |x| x.1);
    let growth = at(80_000) / at(20_000);
    println!(
        "growth 20k → 80k: {growth:.2}× (budget {GROWTH_BUDGET}×: {})",
        if growth <= GROWTH_BUDGET {
            "within"
        } else {
            "OVER"
        }
    );
}
