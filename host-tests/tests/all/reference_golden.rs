//! The burn reference backbone against the official outputs of the shared golden cases
//! (facts §3; `backbone.npz` and `backbone_blocks.npz`).

use speal_exporter::import::read_safetensors;
use speal_host_tests::golden::{Array, Golden, GoldenPyramid};
use speal_host_tests::golden_config;
use speal_testkit::{Mismatch, Tol};
use speal_trainer::reference::burn::tensor::Tensor;
use speal_trainer::reference::{Backbone, PyramidTensors, plain_device};

/// Element-wise tolerance: |a − b| ≤ TOL · max(1, |b|).
const TOL: f32 = 1e-4;

/// Worst scaled error of `got` against the golden `want` (its rows); ∞ past `TOL`.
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
    report(
        name,
        &format!("{rows}×{c}"),
        speal_testkit::check(name, &got, want.f32(), Tol::scaled(TOL.into())),
    )
}

/// Prints one comparison; its worst scaled error, ∞ where it failed.
fn report(name: &str, shape: &str, result: Result<f64, Box<Mismatch>>) -> f32 {
    match result {
        Ok(w) => {
            println!("  {name:<12} {shape:>12} worst scaled error {w:.3e}");
            w as f32
        }
        Err(m) => {
            println!("  {m}");
            f32::INFINITY
        }
    }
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
