//! `speal eval` end to end with a random-weights tiny model: the JSON report has the schema of
//! `speal_exporter::eval::report`, an unreadable pair keeps its row with its error and counts as
//! a failure, the run finishes with exit code 0; a missing model or dataset exits with 1, a
//! missing flag with 2.

use std::path::Path;
use std::process::Command;

use serde_json::Value;
use speal_core::Preset;
use speal_core::tensor::DType;
use speal_exporter::blob::{SplitMix64, random_blob};
use speal_exporter::dataset::{Manifest, PairEntry, Thresholds};
use speal_exporter::geometry::{self, axis_angle};

fn speal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_speal"))
}

/// A LiDAR-like scene: a ground plane with scattered boxes, 30 m across.
fn scene(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut r = SplitMix64(seed);
    (0..n)
        .map(|i| {
            let (x, y) = (r.next_f32() * 15.0, r.next_f32() * 15.0);
            let z = if i % 3 == 0 {
                (r.next_f32() + 1.0) * 2.0
            } else {
                0.05 * r.next_f32()
            };
            [x, y, z]
        })
        .collect()
}

fn write_xyz(path: &Path, pts: &[[f32; 3]]) {
    let text: String = pts
        .iter()
        .map(|p| format!("{} {} {}\n", p[0], p[1], p[2]))
        .collect();
    std::fs::write(path, text).unwrap();
}

#[test]
fn eval_reports_every_pair_in_the_schema() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("tiny.speal");
    let blob = random_blob(&Preset::SpealTiny.config(), DType::F32, 7).unwrap();
    std::fs::write(&model, blob).unwrap();

    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let gt = axis_angle([0.0, 0.0, 1.0], 0.3, [1.0, -0.5, 0.0]);
    let reference = scene(3000, 1);
    let src: Vec<[f32; 3]> = reference
        .iter()
        .map(|p| geometry::apply_f32(&geometry::inverse(&gt), *p))
        .collect();
    write_xyz(&data.join("a_ref.xyz"), &reference);
    write_xyz(&data.join("a_src.xyz"), &src);
    let mut m = Manifest::new(Some("kitti"), Thresholds::default());
    for (id, r, s) in [
        ("a", "a_ref.xyz", "a_src.xyz"),
        ("b", "a_ref.xyz", "missing.xyz"),
    ] {
        m.pairs.push(PairEntry {
            id: id.into(),
            ref_path: r.into(),
            src_path: s.into(),
            transform: gt,
            extra: Default::default(),
        });
    }
    m.write(&data).unwrap();

    let json = dir.path().join("report.json");
    let out = speal()
        .args(["eval", "--model"])
        .arg(&model)
        .arg("--dataset")
        .arg(&data)
        .arg("--json")
        .arg(&json)
        .args(["--rre", "10", "--rte", "3"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("RR") && stdout.contains("missing.xyz"),
        "{stdout}"
    );

    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let summary = v["summary"].as_object().unwrap();
    let mut keys: Vec<&str> = summary.keys().map(String::as_str).collect();
    keys.sort_unstable();
    assert_eq!(keys, ["ir", "pairs", "rr", "rre_deg", "rte_m", "time_s"]);
    assert_eq!(summary["pairs"], 2);
    let rows = v["pairs"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for row in rows {
        for key in [
            "id", "success", "rre_deg", "rte_m", "ir", "inliers", "time_s",
        ] {
            assert!(row.get(key).is_some(), "{key} missing in {row}");
        }
    }
    // The readable pair either registered (numbers, no error) or was refused by the engine
    // (its error, a time); random weights decide which.
    let a = &rows[0];
    assert_eq!(a["id"], "a");
    if a.get("error").is_none() {
        assert!(a["rre_deg"].is_number() && a["rte_m"].is_number() && a["inliers"].is_number());
    }
    assert!(a["time_s"].is_number());
    let b = &rows[1];
    assert_eq!(b["id"], "b");
    assert_eq!(b["success"], false);
    assert!(b["rre_deg"].is_null() && b["time_s"].is_null());
    assert!(b["error"].as_str().unwrap().contains("missing.xyz"), "{b}");
    // RR counts the failed pair.
    let ok = u8::from(a["success"] == true);
    assert_eq!(summary["rr"].as_f64().unwrap(), f64::from(ok) / 2.0);

    // --limit 1 leaves the unreadable pair out.
    let out = speal()
        .args(["eval", "--model"])
        .arg(&model)
        .arg("--dataset")
        .arg(&data)
        .arg("--json")
        .arg(&json)
        .args(["--limit", "1"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["summary"]["pairs"], 1);

    // A missing model or dataset: 1, naming the path; a missing flag: 2.
    let out = speal()
        .args(["eval", "--model", "nope.speal", "--dataset"])
        .arg(&data)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.speal"));
    let out = speal()
        .args(["eval", "--model"])
        .arg(&model)
        .arg("--dataset")
        .arg(dir.path().join("nowhere"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nowhere"));
    let out = speal()
        .args(["eval", "--model"])
        .arg(&model)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}
