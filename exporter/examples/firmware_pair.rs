//! Writes the point cloud pair the Cortex-M firmwares register (`host-tests/firmware/data/`):
//! 3DMatch's redkitchen fragments 0 (reference) and 5 (source) from `../shared/data/3dmatch`,
//! voxel-centroid downsampled at `speal-micro`'s 8 cm voxel, as little-endian `f32` `x, y, z`
//! triples (`ref.f32`, `src.f32`), and the ground-truth transform (`gt.txt`, 4 × 4 row-major,
//! mapping the source into the reference frame). With a third folder, also the same pair as a
//! one-pair speal-dataset/1 set (`manifest.json`, `ref.npy`, `src.npy`) for `speal train`.
//!
//! `cargo run --release -p speal-exporter --example firmware_pair -- ../shared/data/3dmatch host-tests/firmware/data [DATASET_DIR]`

use std::path::PathBuf;

use speal_core::Preset;
use speal_exporter::cloud::read_cloud;
use speal_exporter::dataset::voxel::voxel_downsample;

fn main() {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let (data, out, dataset) = match args.as_slice() {
        [data, out] => (data, out, None),
        [data, out, dataset] => (data, out, Some(dataset)),
        _ => {
            eprintln!("usage: firmware_pair 3DMATCH_DIR OUT_DIR [DATASET_DIR]");
            std::process::exit(2);
        }
    };
    let pairs: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("pairs.json")).expect("pairs.json"))
            .expect("pairs.json is JSON");
    let pair = pairs["pairs"]
        .as_array()
        .and_then(|p| {
            p.iter()
                .find(|p| p["name"] == "3dmatch_vox_7_s-redkitchen_0_5")
        })
        .expect("the redkitchen 0-5 pair");
    let voxel = Preset::SpealMicro.config().backbone.init_voxel_size;
    std::fs::create_dir_all(out).expect("creating the output folder");
    for (key, name) in [("target", "ref.f32"), ("source", "src.f32")] {
        let path = data.join(pair[key].as_str().expect("a cloud path"));
        let cloud = read_cloud(&path).expect("reading the fragment");
        let points = voxel_downsample(&cloud.points, voxel);
        let bytes: Vec<u8> = points
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        std::fs::write(out.join(name), bytes).expect("writing the cloud");
        if let Some(dir) = dataset {
            std::fs::create_dir_all(dir).expect("creating the dataset folder");
            let npy = speal_exporter::synth::npy_bytes(&points).expect("encoding .npy");
            std::fs::write(dir.join(name.replace(".f32", ".npy")), npy).expect("writing .npy");
        }
        println!(
            "{name}: {} points (from {})",
            points.len(),
            cloud.points.len()
        );
    }
    let rows: Vec<String> = pair["T"]
        .as_array()
        .expect("T")
        .iter()
        .map(|row| {
            let row: Vec<String> = row
                .as_array()
                .expect("a row")
                .iter()
                .map(|v| v.to_string())
                .collect();
            row.join(" ")
        })
        .collect();
    std::fs::write(out.join("gt.txt"), rows.join("\n") + "\n").expect("writing gt.txt");
    if let Some(dir) = dataset {
        let manifest = serde_json::json!({
            "format": "speal-dataset/1",
            "setting": "3dmatch",
            "thresholds": {"rre_deg": 2.0, "rte_m": 0.3},
            "pairs": [{"id": "redkitchen-0-5", "ref": "ref.npy", "src": "src.npy", "transform": pair["T"]}],
        });
        std::fs::write(
            dir.join("manifest.json"),
            serde_json::to_string_pretty(&manifest).expect("JSON"),
        )
        .expect("writing manifest.json");
    }
}
