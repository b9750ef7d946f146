//! Core backbone against the official GeoTransformer outputs, fed the golden pyramid and the
//! golden weights: fine and coarse features and every stored block output within
//! 1e-4·max(1, |x|).

use speal_core::Model;
use speal_core::backbone::{self, plan};
use speal_core::model::schema::Scope;
use speal_core::tensor::DType;
use speal_core::workspace::{Capacity, Carver};
use speal_exporter::blob::{AlignedBytes, blob_from_fn};
use speal_exporter::import::read_safetensors;
use speal_host_tests::golden::{Golden, GoldenPyramid};
use speal_host_tests::golden_config;
use speal_testkit::{Tol, assert_close};

/// The worst error of `got` against `want` at 1e-4 ([`Tol::scaled`]); fails past it.
fn close(name: &str, got: &[f32], want: &[f32]) -> f32 {
    assert_close(name, got, want, Tol::scaled(1e-4)) as f32
}

fn run(case: &str, dtype: DType) {
    run_with(case, dtype, false);
}

/// Runs the golden case; returns (feats_f, feats_c). With `round`, weights are rounded to f16
/// before being stored as `dtype`.
fn run_with(case: &str, dtype: DType, round: bool) -> (Vec<f32>, Vec<f32>) {
    let g = Golden::case(case);
    let config = golden_config(case);
    let sd = read_safetensors(&g.dir.join("model.safetensors")).unwrap();
    let bytes = blob_from_fn(&config, dtype, |name, _| {
        let v = sd.get(name).unwrap().values.clone();
        if round {
            v.into_iter()
                .map(|x| half::f16::from_f32(x).to_f32())
                .collect()
        } else {
            v
        }
    })
    .unwrap();
    let blob = AlignedBytes::copy_from(&bytes);
    let model = Model::open(blob.as_slice()).unwrap();
    let inputs = g.npz("inputs");
    let pyr = GoldenPyramid::load(&inputs, config.num_stages());
    let view = pyr.view();
    let mut cap = Capacity::for_points(0);
    for (s, lv) in view.levels.iter().enumerate() {
        let most = lv.n_ref.max(lv.n_src()) as u32;
        if s == 0 {
            cap.points = most;
        } else {
            cap.level_points[s] = most;
        }
    }
    let mut arena = vec![0u64; plan::bytes(&config, &cap) / 8 + 1];
    let arena = bytemuck_bytes(&mut arena);
    let mut carver = Carver::new(arena).unwrap();
    let blocks = g.npz("backbone_blocks");
    let mut seen = 0;
    let check_blocks = !round;
    let mut worst_block = 0.0f32;
    let out = backbone::forward(
        &config,
        &cap,
        &model.weights().backbone,
        &view,
        &mut carver,
        |scope, x, width| {
            let name = match scope {
                Scope::Encoder { stage, block } => format!("encoder{}_{}", stage + 1, block + 1),
                Scope::Decoder { stage } => format!("decoder{}", stage + 1),
                _ => unreachable!(),
            };
            seen += 1;
            if !check_blocks {
                return;
            }
            let want = blocks.get(&name);
            assert_eq!(want.shape[1], width, "{name}");
            let rows = want.shape[0];
            worst_block = worst_block.max(close(&name, &x[..rows * width], want.f32()));
        },
    )
    .unwrap();
    assert_eq!(seen, blocks.arrays.len(), "every block observed");
    assert_eq!(carver.offset(), plan::bytes(&config, &cap));
    if round {
        return (out.feats_f.to_vec(), out.feats_c.to_vec());
    }
    let golden = g.npz("backbone");
    let wf = close("feats_f", out.feats_f, golden.get("feats_f").f32());
    let wc = close("feats_c", out.feats_c, golden.get("feats_c").f32());
    println!(
        "{case} {dtype:?}: worst relative error blocks {worst_block:.2e}, feats_f {wf:.2e}, feats_c {wc:.2e}"
    );
    (out.feats_f.to_vec(), out.feats_c.to_vec())
}

fn bytemuck_bytes(words: &mut [u64]) -> &mut [u8] {
    bytemuck::cast_slice_mut(words)
}

#[test]
fn kitti_small_backbone_matches_official() {
    run("geotransformer_kitti_small", DType::F32);
}

#[test]
fn threedmatch_small_backbone_matches_official() {
    run("geotransformer_3dmatch_small", DType::F32);
}

/// f16 weights are widened as the GEMM packs them, with the blocking of the f32 path: the
/// result equals the f32 path on the same (rounded) weights bit for bit.
#[test]
fn f16_weights_match_f32_on_rounded_weights() {
    let case = "geotransformer_3dmatch_small";
    let (f16f, f16c) = run_with(case, DType::F16, true);
    let (f32f, f32c) = run_with(case, DType::F32, true);
    assert_eq!(f16f.len() + f16c.len(), f32f.len() + f32c.len());
    for (a, b) in f16f.iter().chain(&f16c).zip(f32f.iter().chain(&f32c)) {
        assert_eq!(a.to_bits(), b.to_bits(), "{a} vs {b}");
    }
}

/// A pyramid larger than the capacity is refused before anything runs.
#[test]
fn pyramid_over_capacity_is_a_typed_error() {
    let case = "geotransformer_3dmatch_small";
    let g = Golden::case(case);
    let config = golden_config(case);
    let bytes = speal_exporter::blob::random_blob(&config, DType::F32, 5).unwrap();
    let blob = AlignedBytes::copy_from(&bytes);
    let model = Model::open(blob.as_slice()).unwrap();
    let pyr = GoldenPyramid::load(&g.npz("inputs"), config.num_stages());
    let view = pyr.view();
    let n1 = view.levels[1].n_ref.max(view.levels[1].n_src()) as u32;
    let cap = Capacity::for_points(view.levels[0].n_ref.max(view.levels[0].n_src()) as u32)
        .with_level(1, n1 - 1);
    let mut arena = vec![0u64; plan::bytes(&config, &cap) / 8 + 1];
    let mut carver = Carver::new(bytemuck_bytes(&mut arena)).unwrap();
    let r = backbone::forward(
        &config,
        &cap,
        &model.weights().backbone,
        &view,
        &mut carver,
        |_, _, _| {},
    );
    assert_eq!(
        r.err(),
        Some(speal_core::Error::CapacityExceeded {
            what: speal_core::error::Resource::LevelPoints(1),
            needed: n1 as u64,
            capacity: n1 as u64 - 1
        })
    );
}
