//! The shipped LiDAR models (models/default/MODEL_CARD.md): the embedded default
//! `models/default/speal-lidar.speal` (SPEAL) and its GeoTransformer ablation
//! `models/geotransformer-lidar.speal`. Each opens in core and registers held-out synthetic
//! pairs — the first pairs of the `kitti` and `kitti-cs` test splits of the card's table
//! (`speal synth --split test --seed 0`), scenes that no training, validation or calibration
//! pair shares (the split is part of every scene's seed) — within the settings' thresholds
//! (5° / 2 m), as often as the card's table says, less the pairs whose outcome another CPU's
//! rounding may flip.

use speal_core::Model;
use speal_exporter::blob::AlignedBytes;
use speal_exporter::eval::run::{Engine, Registrar};
use speal_exporter::geometry::{rre_deg, rte_m};
use speal_exporter::synth::{Setting, Split, generate_pair, scene_seed};

/// Pairs checked per setting: the first of the test split.
const PAIRS: u64 = 10;

/// A shipped blob and what it did when it was shipped (x86-64, AVX2 + FMA).
struct Shipped {
    path: &'static str,
    /// Skeleton points of its configuration (SPEAL: 16, the ablation: 0).
    num_skeleton: u16,
    /// Pairs registered among the first `PAIRS` of `kitti`, then of `kitti-cs` (the card's
    /// table, its first rows).
    registered: [usize; 2],
    /// Of all those pairs, how many had RRE or RTE within 10 % of a threshold when shipped
    /// (their outcome may differ on another machine); at least one all the same.
    near_threshold: usize,
}

const SHIPPED: [Shipped; 2] = [
    // kitti but 003; kitti-cs but 002. None within 10 % of a threshold.
    Shipped {
        path: "models/default/speal-lidar.speal",
        num_skeleton: 16,
        registered: [9, 9],
        near_threshold: 0,
    },
    // All of kitti 000–009; kitti-cs but 002, which failed at RTE 2.03 m (within 10 % of the
    // threshold).
    Shipped {
        path: "models/geotransformer-lidar.speal",
        num_skeleton: 0,
        registered: [10, 9],
        near_threshold: 1,
    },
];

fn check(shipped: &Shipped) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(shipped.path);
    let bytes = std::fs::read(&path)
        .unwrap_or_else(|e| panic!("the shipped model {}: {e}", path.display()));
    let blob = AlignedBytes::copy_from(&bytes);
    let model = Model::open(blob.as_slice()).expect("the shipped blob opens in core");
    assert_eq!(
        model.config().skeleton.num_skeleton,
        shipped.num_skeleton,
        "{}",
        shipped.path
    );
    let mut engine = Engine::new(model);
    let mut registered = Vec::new();
    for setting in [Setting::Kitti, Setting::KittiCs] {
        let thresholds = setting.thresholds();
        for i in 0..PAIRS {
            let pair = generate_pair(setting, scene_seed(setting, Split::Test, 0, i));
            let out = engine
                .register(&pair.source, &pair.reference)
                .unwrap_or_else(|e| panic!("{} test pair {i:03}: {e}", setting.name()));
            let (rre, rte) = (
                rre_deg(&out.transform, &pair.transform),
                rte_m(&out.transform, &pair.transform),
            );
            if rre < thresholds.rre_deg && rte < thresholds.rte_m {
                registered.push(format!("{} {i:03}", setting.name()));
            }
        }
    }
    let expected: usize = shipped.registered.iter().sum();
    assert!(
        registered.len() + shipped.near_threshold.max(1) >= expected,
        "{}: registered {} of {} held-out pairs ({registered:?}); when shipped: {expected}",
        shipped.path,
        registered.len(),
        2 * PAIRS
    );
}

#[test]
fn the_embedded_default_registers_held_out_pairs() {
    check(&SHIPPED[0]);
}

#[test]
fn the_shipped_ablation_registers_held_out_pairs() {
    check(&SHIPPED[1]);
}
