//! The burn reference backbone against the official outputs of the shared golden cases
//! (facts §3; `backbone.npz` and `backbone_blocks.npz`).

use speal_exporter::import::read_safetensors;
use speal_host_tests::golden::{Array, Golden, GoldenPyramid};
use speal_host_tests::golden_config;
use speal_trainer::reference::burn::tensor::Tensor;
use speal_trainer::reference::{Backbone, PyramidTensors, plain_device};

/// Element-wise tolerance: |a − b| ≤ TOL · max(1, |b|).
const TOL: f32 = 1e-4;

/// Largest absolute and largest scaled error of `got` against the golden `want` (its rows).
fn compare(name: &str, got: &Tensor<2>, want: &Array) -> f32 {
    let rows = want.shape[0];
    let [n, c] = got.dims();
    assert!(rows <= n, "{name}: {rows} golden rows, {n} computed");
    assert_eq!(c, want.shape[1], "{name}: channels");
    let got = got
        .clone()
        .slice([0..rows, 0..c])
        .try_into_vec_as::<f32>()
        .unwrap();
    let (mut abs, mut scaled) = (0f32, 0f32);
    for (i, (&a, &b)) in got.iter().zip(want.f32()).enumerate() {
        let e = (a - b).abs();
        if e > TOL * b.abs().max(1.0) && scaled <= TOL {
            println!("  {name}[{}, {}]: {a} vs golden {b}", i / c, i % c);
        }
        abs = abs.max(e);
        scaled = scaled.max(e / b.abs().max(1.0));
    }
    println!("  {name:<12} {rows:>6}×{c:<4} max |err| {abs:.3e}, scaled {scaled:.3e}");
    scaled
}

fn check(case: &str) {
    let config = golden_config(case);
    let golden = Golden::case(case);
    let state = read_safetensors(&golden.dir.join("model.safetensors")).unwrap();
    let device = plain_device();
    let model = Backbone::load(&config, &state, &device).unwrap();
    let pyramid = GoldenPyramid::load(&golden.npz("inputs"), config.num_stages());
    let tensors = PyramidTensors::from_view(&pyramid.view(), &device).unwrap();
    let feats = Tensor::ones([pyramid.points[0].len(), 1], &device);
    let out = model.forward(feats, &tensors);

    println!("{case}:");
    let backbone = golden.npz("backbone");
    let mut worst = compare("feats_f", &out.fine, backbone.get("feats_f"));
    worst = worst.max(compare("feats_c", &out.coarse, backbone.get("feats_c")));
    let blocks = golden.npz("backbone_blocks");
    assert_eq!(blocks.arrays.len(), out.blocks.len(), "block count");
    for (name, want) in &blocks.arrays {
        let got = out.block(name).unwrap_or_else(|| panic!("no block {name}"));
        worst = worst.max(compare(name, got, want));
    }
    println!("{case}: max scaled error {worst:.3e}");
    assert!(
        worst <= TOL,
        "{case}: scaled error {worst:.3e} above {TOL:.0e}"
    );
}

#[test]
fn kitti_small_backbone_matches_golden() {
    check("geotransformer_kitti_small");
}

#[test]
fn threedmatch_small_backbone_matches_golden() {
    check("geotransformer_3dmatch_small");
}
