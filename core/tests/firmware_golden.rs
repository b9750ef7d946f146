//! The golden result of the Cortex-M firmwares (`host-tests/firmware/`): `speal-micro`
//! (`data/micro.speal`, trained on this one pair: see the firmware README) registers the
//! 3DMatch redkitchen pair voxelised at 8 cm (`data/ref.f32`, `data/src.f32`) at
//! [`MICRO_CAPACITY`] within 2° and 0.3 m of the ground truth (`data/gt.txt`), and the no_std
//! build of the engine on this host (the GEMM's bit-exact mode, no FMA) must give the transform and the
//! inlier count of `data/expected.bin` bit for bit: the firmwares compare against the same
//! file on the emulated boards.
//!
//! Regenerate the golden (only when the engine's arithmetic changes on purpose):
//! `SPEAL_BLESS=1 cargo test -p speal-core --release --test firmware_golden`.
//! With the `std` feature (the GEMM's fast mode: FMA kernels) the bits differ by design; the transform is
//! then compared within 1e-4 per entry.

use std::path::PathBuf;

use speal_core::workspace::MICRO_CAPACITY;
use speal_core::{Model, Options, Preset, register, workspace_bytes};

fn data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../host-tests/firmware/data")
}

fn points(name: &str) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(data().join(name)).unwrap();
    bytes
        .chunks_exact(12)
        .map(|c| {
            core::array::from_fn(|i| f32::from_le_bytes(c[4 * i..4 * i + 4].try_into().unwrap()))
        })
        .collect()
}

/// `expected.bin`: the 16 transform entries (row-major) as f32 bits, then the inlier count,
/// all little-endian u32.
fn encode(transform: &[f32; 16], inliers: u32) -> Vec<u8> {
    transform
        .iter()
        .map(|v| v.to_bits())
        .chain([inliers])
        .flat_map(u32::to_le_bytes)
        .collect()
}

/// `data/gt.txt`: 4 × 4 row-major.
fn ground_truth() -> [[f64; 4]; 4] {
    let text = std::fs::read_to_string(data().join("gt.txt")).unwrap();
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|w| w.parse().unwrap())
        .collect();
    core::array::from_fn(|r| core::array::from_fn(|c| v[4 * r + c]))
}

/// Rotation error (degrees) and translation error (metres) of `t` against `gt`.
fn errors(t: &[[f32; 4]; 4], gt: &[[f64; 4]; 4]) -> (f64, f64) {
    // trace(Rᵀ R_gt) = Σ R_ij R_gt,ij
    let mut trace = 0.0;
    let mut rte = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            trace += t[i][j] as f64 * gt[i][j];
        }
        rte += (t[i][3] as f64 - gt[i][3]).powi(2);
    }
    let cos = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0);
    (cos.acos().to_degrees(), rte.sqrt())
}

#[test]
fn no_std_build_reproduces_the_firmware_golden() {
    let blob = std::fs::read(data().join("micro.speal")).unwrap();
    // The engine views tensors in place: give the blob an aligned home.
    let mut words = vec![0u64; blob.len().div_ceil(8)];
    bytemuck::cast_slice_mut::<u64, u8>(&mut words)[..blob.len()].copy_from_slice(&blob);
    let model = Model::open(&bytemuck::cast_slice::<u64, u8>(&words)[..blob.len()]).unwrap();
    assert_eq!(*model.config(), Preset::SpealMicro.config());
    let (r, s) = (points("ref.f32"), points("src.f32"));
    let bytes = workspace_bytes(model.config(), &MICRO_CAPACITY);
    let mut arena = vec![0u64; bytes.div_ceil(8)];
    let arena = bytemuck::cast_slice_mut::<u64, u8>(&mut arena);
    let out = register(&model, &MICRO_CAPACITY, arena, &s, &r, Options::default()).unwrap();
    let m: [f32; 16] = core::array::from_fn(|i| out.transform[i / 4][i % 4]);
    let got = encode(&m, out.inliers);
    println!("transform {m:?} inliers {}", out.inliers);
    let path = data().join("expected.bin");
    let (rre, rte) = errors(&out.transform, &ground_truth());
    assert!(rre < 2.0 && rte < 0.3, "RRE {rre}° RTE {rte} m");
    if cfg!(not(feature = "std")) && std::env::var_os("SPEAL_BLESS").is_some() {
        std::fs::write(&path, &got).unwrap();
        let rows: Vec<String> = m
            .chunks(4)
            .map(|r| {
                r.iter()
                    .map(|v| format!("{v:e}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            })
            .collect();
        let text = format!(
            "# SPEAL_BLESS=1 cargo test -p speal-core --release --test firmware_golden\n\
             # (the no_std build of speal-core on x86-64): speal-micro trained on this pair,\n\
             # redkitchen 0 (ref) and 5 (src) at 8 cm. The transform maps src into ref.\n\
             {}\ninliers {}\nRRE {rre:.4} deg, RTE {rte:.4} m\n",
            rows.join("\n"),
            out.inliers
        );
        std::fs::write(data().join("expected.txt"), text).unwrap();
    }
    let want = std::fs::read(&path).expect("expected.bin (bless it first)");
    if cfg!(feature = "std") {
        let w: Vec<f32> = want[..64]
            .chunks_exact(4)
            .map(|c| f32::from_bits(u32::from_le_bytes(c.try_into().unwrap())))
            .collect();
        for (a, b) in m.iter().zip(&w) {
            assert!((a - b).abs() <= 1e-4, "std kernels: {m:?} against {w:?}");
        }
    } else {
        assert_eq!(got, want, "the no_std engine's bits moved: {m:?}");
    }
}
