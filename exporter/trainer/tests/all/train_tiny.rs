//! The trainer on the smallest layout (`speal-tiny`) and a real-size LiDAR pair cut down to a
//! few thousand points: gradient routing, bit-identical resume, and an overfit that the core
//! engine then registers.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor, TensorData};
use speal_core::input::Point;
use speal_core::{Capacity, Model, Options, Preset, workspace_bytes};
use speal_exporter::blob::{AlignedBytes, SplitMix64};
use speal_exporter::cloud::read_cloud;
use speal_exporter::dataset::{Dataset, Manifest, PairEntry, Thresholds};
use speal_exporter::geometry::{self, Matrix4};
use speal_trainer::reference::{Reference, autodiff_device};
use speal_trainer::train::adam::AdamConfig;
use speal_trainer::train::checkpoint;
use speal_trainer::train::init::initial_state;
use speal_trainer::train::run::{TrainOptions, train};
use speal_trainer::train::step::losses;

fn bench(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/bench")
        .join(name)
}

fn gt() -> Matrix4 {
    speal_exporter::geometry::read_transform(&bench("gt.npy")).expect("bench gt")
}

/// The points within `radius` of the sensor (the cloud's origin), at most `n`, chosen by a
/// seeded shuffle.
fn cut(points: &[Point], radius: f32, n: usize, seed: u64) -> Vec<Point> {
    let mut near: Vec<Point> = points
        .iter()
        .copied()
        .filter(|p| p[0] * p[0] + p[1] * p[1] < radius * radius)
        .collect();
    let mut rng = SplitMix64(seed);
    for i in (1..near.len()).rev() {
        near.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
    }
    near.truncate(n);
    near
}

fn write_xyz(path: &Path, points: &[Point]) {
    let text: String = points
        .iter()
        .map(|p| format!("{} {} {}\n", p[0], p[1], p[2]))
        .collect();
    std::fs::write(path, text).unwrap();
}

/// A one-pair dataset of the bench pair cut to `n` points per cloud.
fn tiny_dataset(dir: &Path, n: usize) -> (Dataset, Vec<Point>, Vec<Point>) {
    let r = cut(&read_cloud(&bench("ref.npy")).unwrap().points, 25.0, n, 1);
    let s = cut(&read_cloud(&bench("src.npy")).unwrap().points, 25.0, n, 2);
    write_xyz(&dir.join("ref.xyz"), &r);
    write_xyz(&dir.join("src.xyz"), &s);
    let mut m = Manifest::new(Some("kitti"), Thresholds::default());
    m.pairs.push(PairEntry {
        id: "bench".into(),
        ref_path: "ref.xyz".into(),
        src_path: "src.xyz".into(),
        transform: gt(),
        extra: Default::default(),
    });
    m.write(dir).unwrap();
    (Dataset::open(dir).unwrap(), r, s)
}

fn options(steps: u64, lr: f64) -> TrainOptions {
    TrainOptions {
        seed: 11,
        steps,
        point_limit: 1 << 20,
        augmentation: None,
        // The official step decay (×0.95), every 40 steps (see the overfit test).
        adam: AdamConfig {
            lr,
            ..AdamConfig::official(40)
        },
        checkpoint_every_s: 1e9,
        validate_every: 1 << 40,
        val_limit: 0,
        init_from: None,
        progress: false,
    }
}

/// Whether each parameter got a nonzero gradient, by module path.
struct Reached<'a> {
    grads: &'a Gradients,
    path: Vec<String>,
    out: Vec<(String, bool)>,
}

impl ModuleVisitor for Reached<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.into());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        let nonzero = p.val().grad(self.grads).is_some_and(|g| {
            g.abs()
                .sum()
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .unwrap()[0]
                > 0.0
        });
        self.out.push((self.path.join("."), nonzero));
    }
}

fn reached(reference: &Reference, grads: &Gradients) -> (Vec<bool>, Vec<bool>) {
    let mut b = Reached {
        grads,
        path: Vec::new(),
        out: Vec::new(),
    };
    reference.backbone.visit(&mut b);
    let mut h = Reached {
        grads,
        path: Vec::new(),
        out: Vec::new(),
    };
    reference.head.visit(&mut h);
    let sem: Vec<bool> = h
        .out
        .iter()
        .filter(|(p, _)| p.starts_with("sem"))
        .map(|x| x.1)
        .collect();
    let rest: Vec<bool> = b
        .out
        .iter()
        .chain(h.out.iter().filter(|(p, _)| !p.starts_with("sem")))
        .map(|x| x.1)
        .collect();
    (sem, rest)
}

/// Spec §5: SEM learns from the skeleton loss alone, and the skeleton loss reaches nothing
/// else; the registration losses reach the backbone and the transformer but not SEM.
#[test]
fn gradient_routing() {
    let dir = tempfile::tempdir().unwrap();
    let (data, _, _) = tiny_dataset(dir.path(), 2500);
    let pair = data.load(0).unwrap();
    let config = Preset::SpealTiny.config();
    let state = initial_state(&config, 5).unwrap();
    let device = autodiff_device();
    let alpha =
        || Tensor::<1>::from_data(TensorData::new(vec![1.0f32], [1]), &device).require_grad();

    let reference = Reference::load(&config, &state, &device).unwrap();
    let (terms, _) = losses(&reference, alpha(), &pair, 3).unwrap();
    let skel = terms.skeleton.iter().cloned().reduce(|a, b| a + b).unwrap();
    let (sem, rest) = reached(&reference, &skel.backward());
    assert!(
        !sem.is_empty() && sem.iter().all(|&r| r),
        "SEM learns from the skeleton loss"
    );
    assert!(
        rest.iter().all(|&r| !r),
        "the skeleton loss reaches only SEM"
    );

    let reference = Reference::load(&config, &state, &device).unwrap();
    let (terms, _) = losses(&reference, alpha(), &pair, 3).unwrap();
    let mut reg = terms.coarse_nodes + terms.fine;
    if let Some(c) = terms.coarse_skeleton {
        reg = reg + c;
    }
    let (sem, rest) = reached(&reference, &reg.backward());
    assert!(
        sem.iter().all(|&r| !r),
        "no registration gradient reaches SEM"
    );
    let share = rest.iter().filter(|&&r| r).count() as f64 / rest.len() as f64;
    assert!(
        share > 0.9,
        "registration losses reach {share:.2} of the other parameters"
    );
}

/// A run resumed from its checkpoint ends with the same bits as an uninterrupted run.
#[test]
fn resume_is_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    let (data, _, _) = tiny_dataset(dir.path(), 2000);
    let config = Preset::SpealTiny.config();
    let stop = AtomicBool::new(false);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    train(&config, &options(4, 1e-3), &data, None, &a, false, &stop).unwrap();
    train(&config, &options(2, 1e-3), &data, None, &b, false, &stop).unwrap();
    train(&config, &options(4, 1e-3), &data, None, &b, true, &stop).unwrap();
    let (ca, cb) = (checkpoint::load(&a).unwrap(), checkpoint::load(&b).unwrap());
    assert_eq!(ca.state.step, 4);
    assert_eq!(cb.state.step, 4);
    let bits = |c: &checkpoint::Checkpoint| -> Vec<(String, Vec<u32>)> {
        c.weights
            .tensors
            .iter()
            .map(|(k, t)| (k.clone(), t.values.iter().map(|v| v.to_bits()).collect()))
            .collect()
    };
    assert_eq!(bits(&ca), bits(&cb));
    assert_eq!(ca.adam, cb.adam);
    let init = initial_state(&config, 11).unwrap();
    assert_ne!(ca.weights, init, "training changed the weights");
}

fn rre_rte(out: &[[f32; 4]; 4], gt: &Matrix4) -> (f64, f64) {
    let t = geometry::from_f32(out);
    (geometry::rre_deg(&t, gt), geometry::rte_m(&t, gt))
}

/// The tiny layout overfits one pair: the registration losses fall at least tenfold above
/// their floors, and the core engine then registers the pair with the trained blob within 1°.
///
/// "Above their floors": the circle loss can never reach 0 — every log-sum-exp keeps
/// exp(0) = 1 per entry (facts §6.3), so a perfect match still costs `softplus(2 ln N) / γ`
/// per line (`loss::circle_floor`) — and the point matching loss cannot either where the
/// positive radius gives a point two partners (`loss::point_matching_floor`, a lower bound:
/// 0.33 on this pair). The trainer logs both floors per step; the test compares the mean of
/// `coarse − coarse_floor + fine − fine_floor` over the first and the last ten steps.
///
/// The schedule matters more than it should: at a constant lr of 2e-3 the circle loss either
/// settles at its floor or stalls 0.5 above it, and which happened depended on rounding — the
/// same 500 steps ended 15×, 6×, 5× or 3.5× down for formulations equal to 1e-5 per step. At
/// lr 1e-3 with the step decay of `options` (×0.95 every 40 steps) both losses fall smoothly
/// (measured: 2.85 → 0.257 after 500 steps, 11×, the circle part at 0.03 and point matching
/// still falling), so the test runs 600 steps: 2.85 → 0.224 (12.8×), and the blob registers the
/// pair at RRE 0.11°, RTE 0.013 m.
#[test]
fn tiny_model_overfits_one_pair_and_registers_it() {
    let dir = tempfile::tempdir().unwrap();
    let (data, r, s) = tiny_dataset(dir.path(), 3000);
    let config = Preset::SpealTiny.config();
    let run = dir.path().join("run");
    let steps = 600;
    let stop = AtomicBool::new(false);
    let summary = train(
        &config,
        &options(steps, 1e-3),
        &data,
        None,
        &run,
        false,
        &stop,
    )
    .unwrap();
    assert_eq!(summary.steps, steps);
    let log = std::fs::read_to_string(run.join("log.jsonl")).unwrap();
    let reg: Vec<f64> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|v| {
            let (c, f) = (v["coarse"].as_f64()?, v["fine"].as_f64()?);
            let (cf, ff) = (v["coarse_floor"].as_f64()?, v["fine_floor"].as_f64()?);
            println!(
                "step {}: coarse {c:.4} (floor {cf:.4}), fine {f:.4} (floor {ff:.4})",
                v["step"]
            );
            Some(c - cf + f - ff)
        })
        .collect();
    assert_eq!(reg.len() as u64, steps);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (mean(&reg[..10]), mean(&reg[reg.len() - 10..]));
    println!("losses above their floors: first 10 steps {first:.4}, last 10 {last:.4}");
    assert!(
        first >= 10.0 * last,
        "registration loss fell from {first} to {last}"
    );

    let blob = AlignedBytes::read(&run.join("best.speal")).unwrap();
    let model = Model::open(blob.as_slice()).unwrap();
    let mut cap = Capacity::for_points(r.len().max(s.len()) as u32);
    cap.skeleton = cap.skeleton.max(u32::from(config.skeleton.num_skeleton));
    let mut arena = vec![0u64; workspace_bytes(&config, &cap).div_ceil(8)];
    let out = speal_core::register(
        &model,
        &cap,
        bytemuck::cast_slice_mut(&mut arena),
        &s,
        &r,
        Options::default(),
    )
    .unwrap();
    let (rre, rte) = rre_rte(&out.transform, &gt());
    println!(
        "registered: RRE {rre:.3}°, RTE {rte:.3} m, {} inliers",
        out.inliers
    );
    assert!(rre < 1.0, "RRE {rre}° (RTE {rte} m)");
}
