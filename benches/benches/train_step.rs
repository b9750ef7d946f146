//! One training step of the compact LiDAR layout (`speal-lidar`, and its GeoTransformer
//! ablation `geotransformer-lidar`) on the benchmark pair cut to a random 8 000 points per cloud:
//! the forward pass (pyramid, backbone, SEM, transformer, ground truth, circle, point matching
//! and skeleton losses), the backward pass, and the Adam update of the host weights.
//!
//! Budget (issue: trainer): ≤ 2 s per step on one thread of this 2-core machine. The summary
//! prints the median of 3 steps per layout with the loss terms.

use std::time::Instant;

use criterion::{Criterion, criterion_group, criterion_main};
use speal_benches::{bench_data, bench_pair};
use speal_core::Preset;
use speal_core::input::Point;
use speal_exporter::blob::SplitMix64;
use speal_exporter::dataset::Pair;
use speal_trainer::train::adam::{AdamConfig, AdamState};
use speal_trainer::train::init::initial_state;
use speal_trainer::train::params::param_keys;
use speal_trainer::train::step::train_step;

const BUDGET_S: f64 = 2.0;
const POINTS: usize = 8_000;

fn subset(points: &[Point], n: usize, seed: u64) -> Vec<Point> {
    let mut p = points.to_vec();
    let mut rng = SplitMix64(seed);
    for i in (1..p.len()).rev() {
        p.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
    }
    p.truncate(n);
    p
}

fn gt() -> [[f64; 4]; 4] {
    speal_exporter::geometry::read_transform(&bench_data("gt.npy")).expect("bench gt")
}

fn bench(c: &mut Criterion) {
    // One thread, as each of the two runs that share this 2-core machine gets (rayon's global
    // pool serves burn's kernels and the fused optimal transport alike).
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global()
    {
        eprintln!("train_step: rayon's pool was already built ({e}); timings use its threads");
    }
    let (r, s) = bench_pair();
    let pair = Pair {
        id: "bench".into(),
        ref_points: subset(&r, POINTS, 1),
        src_points: subset(&s, POINTS, 2),
        transform: gt(),
    };
    let setups = [Preset::SpealLidar, Preset::GeoTransformerLidar];
    let mut g = c.benchmark_group("train_step_8k");
    g.sample_size(10);
    let mut summaries = Vec::new();
    for preset in setups {
        let config = preset.config();
        let keys = param_keys(&config).expect("keys");
        let adam = AdamConfig::official(1000);
        let mut weights = initial_state(&config, 7351).expect("init");
        let mut state = AdamState::default();
        let mut step = |seed: u64| {
            let out = train_step(&config, &weights, &keys, &pair, seed).expect("step");
            state
                .update(&adam, &mut weights, &out.grads)
                .expect("update");
            out.losses
        };
        let mut times = [0.0f64; 3];
        let mut last = None;
        for (i, t) in times.iter_mut().enumerate() {
            let t0 = Instant::now();
            last = Some(step(i as u64));
            *t = t0.elapsed().as_secs_f64();
        }
        times.sort_by(f64::total_cmp);
        summaries.push((preset.name(), times[1], last));
        g.bench_function(preset.name(), |b| {
            let mut seed = 100;
            b.iter(|| {
                seed += 1;
                step(seed).total
            })
        });
    }
    g.finish();
    println!(
        "points per cloud: ref {}, src {}",
        pair.ref_points.len(),
        pair.src_points.len()
    );
    for (name, median, losses) in summaries {
        println!(
            "{name}: train step {median:.3} s median of 3 (budget {BUDGET_S} s: {}); losses {:?}",
            if median <= BUDGET_S { "within" } else { "OVER" },
            losses
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
