//! Writes the seed corpus `fuzz/seeds/<target>/` (deterministic): valid and near-valid inputs
//! of every surface, so that fuzzing starts past the first checks. The `.pth` seed of
//! `checkpoint_import` comes from `make_pth_seed.py` (Python's pickle and zipfile; no PyTorch).
//!
//! `cargo run --manifest-path fuzz/Cargo.toml --bin make_seeds`

use std::path::{Path, PathBuf};

use speal_core::tensor::DType;
use speal_exporter::blob::random_blob;
use speal_exporter::import::{StateDict, TensorData, write_safetensors};

fn put(dir: &Path, name: &str, bytes: &[u8]) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join(name), bytes).unwrap();
}

fn tagged(tag: u8, bytes: &[u8]) -> Vec<u8> {
    let mut v = vec![tag];
    v.extend_from_slice(bytes);
    v
}

const POINTS: [[f32; 3]; 4] = [
    [0.0, 0.0, 0.0],
    [1.5, -2.0, 0.25],
    [3.0, 1.0, -1.0],
    [0.5, 0.5, 9.0],
];

fn las_bytes(tmp: &Path, compressed: bool) -> Vec<u8> {
    use las::{Builder, Point, Writer};
    let path = tmp.join(if compressed { "s.laz" } else { "s.las" });
    let mut builder = Builder::from((1, 2));
    builder.point_format.is_compressed = compressed;
    let header = builder.into_header().unwrap();
    let mut w = Writer::from_path(&path, header).unwrap();
    for [x, y, z] in POINTS {
        w.write_point(Point {
            x: x as f64,
            y: y as f64,
            z: z as f64,
            ..Default::default()
        })
        .unwrap();
    }
    w.close().unwrap();
    std::fs::read(path).unwrap()
}

fn pcd_bytes(tmp: &Path, kind: pcd_rs::DataKind, name: &str) -> Vec<u8> {
    use pcd_rs::{DynRecord, DynWriter, Field, Schema, ValueKind, WriterInit};
    let path = tmp.join(name);
    let schema = [
        ("x", ValueKind::F32, 1u64),
        ("y", ValueKind::F32, 1),
        ("z", ValueKind::F32, 1),
    ];
    let mut w: DynWriter<_> = WriterInit {
        width: POINTS.len() as u64,
        height: 1,
        viewpoint: Default::default(),
        data_kind: kind,
        schema: Some(Schema::from_iter(schema)),
        version: None,
    }
    .create(&path)
    .unwrap();
    for p in POINTS {
        w.push(&DynRecord(p.iter().map(|&v| Field::F32(vec![v])).collect()))
            .unwrap();
    }
    w.finish().unwrap();
    std::fs::read(path).unwrap()
}

fn main() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("seeds");
    let tmp = tempdir();
    let blob = speal_fuzz::fuzz_blob().as_slice().to_vec();

    let d = root.join("model_open");
    put(&d, "blob_f32", &blob);
    put(
        &d,
        "blob_f16",
        &random_blob(&speal_fuzz::fuzz_config(), DType::F16, 2).unwrap(),
    );
    put(&d, "prefix_only", &blob[..32]);
    put(&d, "header_cut", &blob[..blob.len().min(400)]);
    put(&d, "junk", b"\x89SPEAL\r\n not a blob");

    let d = root.join("model_mutate");
    put(&d, "none", &[0]);
    put(&d, "one_header_byte", &[1, 40, 0, 0, 0, 0xff]);
    put(
        &d,
        "table_bytes",
        &[2, 0, 2, 0, 0, 0x10, 0x80, 3, 0, 0, 0x01],
    );
    put(&d, "payload_byte", &[1, 0, 0x40, 0, 0, 0x7f]);
    put(&d, "truncated", &[0, 1, 0, 4, 0, 0]);

    let d = root.join("cloud_read");
    let ply_ascii = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1.5 -2 0.25\n";
    put(&d, "ply_ascii", &tagged(0, ply_ascii));
    let mut ply_bin = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
    for p in &POINTS[..2] {
        for v in p {
            ply_bin.extend_from_slice(&v.to_le_bytes());
        }
    }
    put(&d, "ply_binary", &tagged(0, &ply_bin));
    put(
        &d,
        "pcd_ascii",
        &tagged(1, &pcd_bytes(&tmp, pcd_rs::DataKind::Ascii, "a.pcd")),
    );
    put(
        &d,
        "pcd_binary",
        &tagged(1, &pcd_bytes(&tmp, pcd_rs::DataKind::Binary, "b.pcd")),
    );
    put(&d, "las", &tagged(2, &las_bytes(&tmp, false)));
    put(&d, "laz", &tagged(3, &las_bytes(&tmp, true)));
    let kitti: Vec<u8> = POINTS
        .iter()
        .flat_map(|p| p.iter().chain([&0.5f32]).flat_map(|v| v.to_le_bytes()))
        .collect();
    put(&d, "kitti_bin", &tagged(4, &kitti));
    put(
        &d,
        "npy",
        &tagged(5, &speal_exporter::synth::npy_bytes(&POINTS).unwrap()),
    );
    put(
        &d,
        "xyz",
        &tagged(6, b"0 0 0\n1.5 -2 0.25\n# comment\n3,1,-1\n"),
    );

    let d = root.join("checkpoint_import");
    let mut sd = StateDict::default();
    sd.tensors.insert(
        "backbone.encoder1_1.KPConv.weights".into(),
        TensorData {
            shape: vec![2, 1, 2],
            values: vec![0.5, -0.25, 1.0, 2.0],
        },
    );
    sd.tensors.insert(
        "optimal_transport.alpha".into(),
        TensorData {
            shape: vec![],
            values: vec![1.0],
        },
    );
    let st = tmp.join("s.safetensors");
    write_safetensors(&sd, None, &st).unwrap();
    put(&d, "safetensors", &tagged(1, &std::fs::read(&st).unwrap()));
    let pth = root.join("../make_pth_seed.out");
    if let Ok(bytes) = std::fs::read(&pth) {
        put(&d, "pth_zip", &tagged(0, &bytes));
        let _ = std::fs::remove_file(pth);
    } else {
        eprintln!("(run fuzz/make_pth_seed.py first for the .pth seed)");
    }

    let d = root.join("register");
    let mut reg = vec![2u8, 0, 0, 0, 0, 0, 0];
    reg.extend_from_slice(&[200, 0, 180, 0, 3, 0xff, 0x7f]);
    reg.extend((0..3000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8));
    put(&d, "random_pair", &reg);
    put(&d, "empty", &[]);
    put(
        &d,
        "identical",
        &[2, 0, 0, 0, 0, 0, 0, 64, 0, 64, 0, 1, 1, 0, 1],
    );

    let d = root.join("c_abi");
    put(&d, "defaults", &[0u8; 64]);
    let mut c = vec![0xffu8; 8];
    c.extend((0..2000u32).map(|i| (i.wrapping_mul(40_503) >> 5) as u8));
    put(&d, "mixed", &c);
    let _ = std::fs::remove_dir_all(&tmp);
    println!("seeds written to {}", root.display());
}

fn tempdir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("speal-seeds-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}
