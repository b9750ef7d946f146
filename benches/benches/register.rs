//! End-to-end `register` of the full KITTI layout on the benchmark pair (random weights of the
//! official shapes), with the skeleton branch off (`geotransformer-kitti`) and on
//! (`speal-kitti`).
//!
//! Budgets (issue: performance): end to end ≤ 1.0 s for `geotransformer-kitti` and ≤ 1.1 s for
//! `speal-kitti` on one thread, workspace ≤ 48 MiB for both at a capacity of 2 × 20k input
//! points, levels shrinking by 5/2 (`Capacity::geometric_ratio(20_000, 5, 2)`, the subsampling
//! of LiDAR scans: 2.27–2.64× per level on this pair; weights read in place, not counted); and
//! the whole `speal register` process on the pair, loading included, ≤ 1.3 s (the tool of this
//! build, `target/release/speal` or `$SPEAL_BIN`; skipped when it is absent). The summary prints both and the workspace this input needs, then runs the burn
//! reference (`speal_trainer::reference::Reference::register`, the same weights) once per setup
//! on the same pair and prints its time and the ratio core / reference. The reference is slow
//! (minutes for the full layouts); `SPEAL_BENCH_NO_REFERENCE` skips it, and
//! `SPEAL_BENCH_REFERENCE=geotransformer_kitti` runs it for that setup only.

use std::time::Instant;

use criterion::{Criterion, criterion_group, criterion_main};
use speal_benches::bench_pair;
use speal_core::tensor::DType;
use speal_core::workspace::{Capacity, workspace_bytes};
use speal_core::{Model, ModelConfig, Options, register};
use speal_exporter::blob::{AlignedBytes, SplitMix64, blob_from_fn};
use speal_exporter::import::{StateDict, TensorData};
use speal_trainer::reference::{Reference, plain_device};

/// (setup, end-to-end budget in seconds).
const BUDGET_S: [(&str, f64); 2] = [("geotransformer_kitti", 1.0), ("speal_kitti", 1.1)];
const BUDGET_BYTES: usize = 48 << 20;
const PROCESS_BUDGET_S: f64 = 1.3;

/// Random weights of `config`'s shapes ([`SplitMix64::scaled_values`]) as a blob and as the
/// state dict the reference loads.
fn random_model(config: &ModelConfig, seed: u64) -> (AlignedBytes, StateDict) {
    let mut rng = SplitMix64(seed);
    let mut state = StateDict::default();
    let bytes = blob_from_fn(config, DType::F32, |name, shape| {
        let values = rng.scaled_values(name, shape);
        let dims = shape.dims().iter().map(|&d| d as usize).collect();
        state.tensors.insert(
            name.to_owned(),
            TensorData {
                shape: dims,
                values: values.clone(),
            },
        );
        values
    })
    .unwrap();
    (AlignedBytes::copy_from(&bytes), state)
}

fn bench(c: &mut Criterion) {
    let (r, s) = bench_pair();
    // The capacity of the budget (the pair has 18 479 and 18 468 points).
    let cap = Capacity::geometric_ratio(20_000, 5, 2);
    let setups = [
        ("geotransformer_kitti", ModelConfig::geotransformer_kitti()),
        ("speal_kitti", ModelConfig::speal_kitti()),
    ];
    let models: Vec<(AlignedBytes, StateDict)> =
        setups.iter().map(|(_, c)| random_model(c, 3)).collect();
    let mut g = c.benchmark_group("kitti_bench_register");
    g.sample_size(10);
    for ((name, config), (blob, _)) in setups.iter().zip(&models) {
        let model = Model::open(blob.as_slice()).unwrap();
        let mut arena = vec![0u64; workspace_bytes(config, &cap) / 8 + 1];
        g.bench_function(*name, |b| {
            b.iter(|| {
                let out = register(
                    &model,
                    &cap,
                    bytemuck::cast_slice_mut(&mut arena),
                    &s,
                    &r,
                    Options::default(),
                )
                .unwrap();
                out.inliers
            })
        });
    }
    g.finish();
    if std::env::var_os("SPEAL_BENCH_NO_SUMMARY").is_some() {
        return;
    }
    println!("points: ref {}, src {}", r.len(), s.len());
    let only = std::env::var("SPEAL_BENCH_REFERENCE").ok();
    let with_reference = std::env::var_os("SPEAL_BENCH_NO_REFERENCE").is_none();
    for ((name, config), (blob, state)) in setups.iter().zip(&models) {
        let model = Model::open(blob.as_slice()).unwrap();
        let mut arena = vec![0u64; workspace_bytes(config, &cap) / 8 + 1];
        let mut runs = [0.0f64; 3];
        let mut summary = (0, 0);
        for t in runs.iter_mut() {
            let t0 = Instant::now();
            let out = register(
                &model,
                &cap,
                bytemuck::cast_slice_mut(&mut arena),
                &s,
                &r,
                Options::default(),
            )
            .unwrap();
            *t = t0.elapsed().as_secs_f64();
            summary = (out.correspondences.scores.len(), out.inliers);
        }
        runs.sort_by(f64::total_cmp);
        let planned = workspace_bytes(config, &cap);
        let budget_s = BUDGET_S
            .iter()
            .find(|(n, _)| n == name)
            .map_or(f64::INFINITY, |b| b.1);
        println!(
            "{name}: {:.3} s median of 3 (budget {budget_s} s: {}), {} correspondences, {} inliers; \
             workspace at 2×20k points (levels ÷5/2) {planned} B (budget {BUDGET_BYTES} B: {}); with levels halving {} B",
            runs[1],
            if runs[1] <= budget_s {
                "within"
            } else {
                "OVER"
            },
            summary.0,
            summary.1,
            if planned <= BUDGET_BYTES {
                "within"
            } else {
                "OVER"
            },
            workspace_bytes(config, &Capacity::geometric(20_000, 2)),
        );
        if *name == "geotransformer_kitti"
            && let Some(t) = process_seconds(blob)
        {
            println!(
                "{name}: speal register process {t:.3} s median of 3, loading included (budget \
                 {PROCESS_BUDGET_S} s: {})",
                if t <= PROCESS_BUDGET_S {
                    "within"
                } else {
                    "OVER"
                }
            );
        }
        if !with_reference || only.as_deref().is_some_and(|o| o != *name) {
            continue;
        }
        let device = plain_device();
        let reference = Reference::load(config, state, &device).unwrap();
        let t0 = Instant::now();
        let out = reference.register(&s, &r);
        let elapsed = t0.elapsed().as_secs_f64();
        match out {
            Ok(out) => println!(
                "{name}: burn reference {elapsed:.1} s (one run, same pair and weights), core / \
                 reference {:.4} ({:.0}× faster); reference {} correspondences, {} inliers",
                runs[1] / elapsed,
                elapsed / runs[1],
                out.registration.corr_scores.len(),
                out.inliers,
            ),
            Err(e) => println!("{name}: burn reference failed after {elapsed:.1} s: {e}"),
        }
    }
}

/// The whole `speal register` process on the bench pair with `blob` as its model: the median
/// wall time of 3 runs, loading, workspace fitting and output included (`None` when the tool
/// of this build is absent).
fn process_seconds(blob: &AlignedBytes) -> Option<f64> {
    let tool = std::env::var_os("SPEAL_BIN").map_or_else(
        || std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/release/speal"),
        std::path::PathBuf::from,
    );
    if !tool.is_file() {
        println!(
            "speal register process: {} is absent (cargo build --release -p speal-cli, or set SPEAL_BIN)",
            tool.display()
        );
        return None;
    }
    let dir = std::env::temp_dir().join(format!("speal-bench-register-{}", std::process::id()));
    std::fs::create_dir_all(&dir).ok()?;
    let model = dir.join("model.speal");
    std::fs::write(&model, blob.as_slice()).ok()?;
    let mut runs = [0.0f64; 3];
    for t in runs.iter_mut() {
        let t0 = Instant::now();
        let out = std::process::Command::new(&tool)
            .arg("register")
            .arg("--model")
            .arg(&model)
            .arg(speal_benches::bench_data("src.npy"))
            .arg(speal_benches::bench_data("ref.npy"))
            .arg("--json")
            .arg(dir.join("out.json"))
            .output()
            .ok()?;
        *t = t0.elapsed().as_secs_f64();
        if !out.status.success() {
            println!(
                "speal register process failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            return None;
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    runs.sort_by(f64::total_cmp);
    Some(runs[1])
}

criterion_group!(benches, bench);
criterion_main!(benches);
