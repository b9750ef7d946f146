//! `speal baseline` on the five real 3DMatch pairs of `../shared/data/3dmatch` (converted into a
//! speal-dataset/1 folder in a temporary directory), and `speal view` / the failures of both.
//!
//! The shared folder is `../shared` beside the repository root, or `$SPEAL_SHARED_DIR`.
//!
//! Success criterion for 3DMatch pairs here: RRE < 15° and RTE < 0.3 m (the per-pair criterion
//! used with these pairs; 3DMatch's registration recall proper uses RMSE < 0.2 m).

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{Value, json};

fn shared() -> PathBuf {
    match std::env::var_os("SPEAL_SHARED_DIR") {
        Some(d) => PathBuf::from(d),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared"),
    }
}

fn speal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_speal"))
}

/// The nearest rotation (SVD projection) of a rotation given to 9 digits, so that the manifest's
/// rigidity check holds.
fn orthonormalise(t: &mut [[f64; 4]; 4]) {
    // rotation(H) = V Uᵀ for H = U Σ Vᵀ; with H = Mᵀ that is the nearest rotation to M.
    let mt = [0, 1, 2].map(|i| [0, 1, 2].map(|j| t[j][i]));
    let r = speal_core::registration::kabsch::rotation(&mt);
    for i in 0..3 {
        for j in 0..3 {
            assert!(
                (r[i][j] - t[i][j]).abs() < 1e-3,
                "the given rotation is far from rigid"
            );
            t[i][j] = r[i][j];
        }
    }
}

/// `pairs.json` (`source`, `target`, `T` with p_tgt = R p_src + t) as a speal-dataset/1
/// folder: target → `ref`, source → `src`, the clouds copied in.
fn dataset_3dmatch(dir: &Path) {
    let root = shared().join("data/3dmatch");
    let text = std::fs::read_to_string(root.join("pairs.json"))
        .unwrap_or_else(|e| panic!("{}: {e} (set SPEAL_SHARED_DIR)", root.display()));
    let doc: Value = serde_json::from_str(&text).unwrap();
    let mut pairs = Vec::new();
    for p in doc["pairs"].as_array().unwrap() {
        let mut names = Vec::new();
        for key in ["target", "source"] {
            let rel = p[key].as_str().unwrap();
            let name = rel.replace('/', "__");
            let dst = dir.join(&name);
            if !dst.exists() {
                std::fs::copy(root.join(rel), &dst).unwrap();
            }
            names.push(name);
        }
        let mut t: [[f64; 4]; 4] = serde_json::from_value(p["T"].clone()).unwrap();
        orthonormalise(&mut t);
        pairs.push(json!({"id": p["name"], "ref": names[0], "src": names[1], "transform": t}));
    }
    let manifest = json!({
        "format": "speal-dataset/1",
        "setting": "3dmatch",
        "thresholds": {"rre_deg": 15.0, "rte_m": 0.3},
        "pairs": pairs,
    });
    std::fs::write(dir.join("manifest.json"), manifest.to_string()).unwrap();
}

#[test]
fn baseline_registers_the_five_3dmatch_pairs() {
    let dir = tempfile::tempdir().unwrap();
    dataset_3dmatch(dir.path());
    let json = dir.path().join("report.json");
    let out = speal()
        .args(["baseline", "--dataset"])
        .arg(dir.path())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = r["pairs"].as_array().unwrap();
    assert_eq!(rows.len(), 5);
    for row in rows {
        assert_eq!(row["success"], true, "{row}");
        assert!(row["rre_deg"].as_f64().unwrap() < 15.0);
        assert!(row["rte_m"].as_f64().unwrap() < 0.3);
        let ir = row["ir"].as_f64().unwrap();
        assert!(ir > 0.0 && ir <= 1.0, "{row}");
        assert!(row["inliers"].as_u64().unwrap() >= 3);
        assert!(row["time_s"].as_f64().unwrap() > 0.0);
    }
    assert_eq!(r["summary"]["pairs"], 5);
    assert_eq!(r["summary"]["rr"], 1.0);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("RR 1.000"), "{stdout}");
}

#[test]
fn baseline_limit_and_icp_and_failures() {
    let dir = tempfile::tempdir().unwrap();
    dataset_3dmatch(dir.path());
    let json = dir.path().join("r.json");
    let out = speal()
        .args([
            "baseline",
            "--icp",
            "--limit",
            "1",
            "--seed",
            "5",
            "--dataset",
        ])
        .arg(dir.path())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(r["pairs"].as_array().unwrap().len(), 1);
    assert_eq!(r["pairs"][0]["success"], true);

    // No dataset: exit 1, the message names the folder.
    let missing = dir.path().join("nothing-here");
    let out = speal()
        .args(["baseline", "--dataset"])
        .arg(&missing)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing-here"));
    // A voxel that is not a length: exit 1.
    let out = speal()
        .args(["baseline", "--voxel=0", "--dataset"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A missing cloud keeps its row as a failure with the file named.
    let first = dir
        .path()
        .join("fragments_2p5cm__7-scenes-redkitchen__cloud_bin_0.npy");
    std::fs::remove_file(&first).unwrap();
    let out = speal()
        .args(["baseline", "--limit", "1", "--dataset"])
        .arg(dir.path())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success());
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(r["pairs"][0]["success"], false);
    assert!(
        r["pairs"][0]["error"]
            .as_str()
            .unwrap()
            .contains("cloud_bin_0.npy")
    );
    assert_eq!(r["summary"]["rr"], 0.0);
}

#[test]
fn view_renders_two_clouds_in_their_colours() {
    let root = shared().join("data/3dmatch/fragments_2p5cm/7-scenes-redkitchen");
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("v.png");
    let out = speal()
        .arg("view")
        .arg(root.join("cloud_bin_0.npy"))
        .arg(root.join("cloud_bin_5.npy"))
        .arg("--png")
        .arg(&png)
        .args(["--width", "500", "--height", "400"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (1000, 400));
    let has = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    assert!(has(speal_exporter::view::palette(0)) > 1000);
    assert!(has(speal_exporter::view::palette(1)) > 1000);

    let out = speal()
        .arg("view")
        .arg(dir.path().join("absent.ply"))
        .arg("--png")
        .arg(&png)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("absent.ply"));
    let out = speal().arg("view").arg("--png").arg(&png).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "no cloud is a usage error");
}

#[test]
fn register_png_draws_the_pair_and_its_correspondences() {
    let case = shared().join("golden/geotransformer_3dmatch_small");
    let dir = tempfile::tempdir().unwrap();
    let blob = dir.path().join("m.speal");
    let out = speal()
        .arg("export")
        .arg("--from")
        .arg(case.join("model.safetensors"))
        .args(["--preset", "geotransformer-3dmatch-small", "-o"])
        .arg(&blob)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let png = dir.path().join("r.png");
    let out = speal()
        .arg("register")
        .arg("--model")
        .arg(&blob)
        .arg(case.join("input/src.npy"))
        .arg(case.join("input/ref.npy"))
        .arg("--png")
        .arg(&png)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let img = image::open(&png).unwrap().to_rgb8();
    let style = speal_exporter::view::Style::default();
    assert_eq!(img.dimensions(), (2 * style.panel.0, 2 * style.panel.1));
    let has = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    assert!(has(speal_exporter::view::palette(0)) > 1000);
    assert!(has(speal_exporter::view::palette(1)) > 1000);
    assert!(
        has(speal_exporter::view::LINE_COLOR) > 500,
        "correspondence lines"
    );
}
