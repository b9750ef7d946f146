//! `speal register` on the 3DMatch golden pair: the JSON transform equals the library's,
//! every dump file has its shape, RRE/RTE are reported; the embedded default model (or its
//! absence) without `--model`; and the failures (a missing cloud, a corrupted blob, a NaN
//! coordinate) exit with their codes and messages.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use speal_core::tensor::DType;
use speal_core::workspace::{Capacity, workspace_bytes};
use speal_core::{Model, Options, Preset, register};
use speal_exporter::blob::{AlignedBytes, blob_from_fn};
use speal_exporter::cloud::read_cloud;
use speal_exporter::import::read_safetensors;

/// The 3DMatch golden case in `../shared` beside the workspace.
fn case_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/golden/geotransformer_3dmatch_small")
}

fn speal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_speal"))
}

fn input(name: &str) -> PathBuf {
    case_dir().join("input").join(name)
}

fn golden_blob() -> Vec<u8> {
    let config = Preset::GeoTransformer3DMatchSmall.config();
    let sd = read_safetensors(&case_dir().join("model.safetensors")).unwrap();
    blob_from_fn(&config, DType::F32, |name, _| {
        sd.get(name).unwrap().values.clone()
    })
    .unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn npy_shape(path: &Path) -> (Vec<u64>, String) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    (npy.shape().to_vec(), npy.dtype().descr())
}

fn npy_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap();
    npyz::NpyFile::new(&bytes[..]).unwrap().into_vec().unwrap()
}

#[test]
fn register_golden_pair_matches_the_library() {
    let dir = tempfile::tempdir().unwrap();
    let model_path = dir.path().join("m.speal");
    let blob = golden_blob();
    std::fs::write(&model_path, &blob).unwrap();
    let json = dir.path().join("out.json");
    let dump = dir.path().join("d");
    let out = speal()
        .arg("register")
        .arg("--model")
        .arg(&model_path)
        .arg(input("src.npy"))
        .arg(input("ref.npy"))
        .arg("--json")
        .arg(&json)
        .arg("--dump")
        .arg(&dump)
        .arg("--gt")
        .arg(input("gt.npy"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", stderr(&out));
    assert!(
        stdout.contains("RRE:") && stdout.contains("RTE:"),
        "{stdout}"
    );
    assert!(stdout.contains("time: register"), "{stdout}");

    // The same registration through the library.
    let aligned = AlignedBytes::copy_from(&blob);
    let model = Model::open(aligned.as_slice()).unwrap();
    let src = read_cloud(&input("src.npy")).unwrap().points;
    let r = read_cloud(&input("ref.npy")).unwrap().points;
    let cap = Capacity::for_points(src.len().max(r.len()) as u32);
    let mut arena = vec![0u64; workspace_bytes(model.config(), &cap).div_ceil(8)];
    let want = register(
        &model,
        &cap,
        bytemuck::cast_slice_mut(&mut arena),
        &src,
        &r,
        Options::default(),
    )
    .unwrap();

    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let t: [[f32; 4]; 4] = serde_json::from_value(doc["transform"].clone()).unwrap();
    assert_eq!(t, want.transform);
    assert_eq!(doc["inliers"].as_u64(), Some(u64::from(want.inliers)));
    let c = &doc["correspondences"];
    assert_eq!(
        c["dense"].as_u64(),
        Some(want.correspondences.scores.len() as u64)
    );
    assert_eq!(c["coarse"].as_u64(), Some(want.coarse.len() as u64));
    let skel = (0..want.coarse.len())
        .filter(|&p| want.coarse.kind(p) == speal_core::matching::CorrKind::Skeleton)
        .count();
    assert_eq!(c["coarse_skeleton"].as_u64(), Some(skel as u64));
    assert!(doc["time"]["register_s"].as_f64().unwrap() > 0.0);
    let rre = doc["rre_deg"].as_f64().unwrap();
    let rte = doc["rte_m"].as_f64().unwrap();
    assert!((0.0..=180.0).contains(&rre) && rte >= 0.0, "{rre} {rte}");

    // RRE/RTE against the ground truth, recomputed here.
    let bytes = std::fs::read(input("gt.npy")).unwrap();
    let gt: Vec<f64> = npyz::NpyFile::new(&bytes[..]).unwrap().into_vec().unwrap();
    let tr: f64 = (0..3)
        .flat_map(|i| (0..3).map(move |k| (i, k)))
        .map(|(i, k)| gt[k * 4 + i] * f64::from(want.transform[k][i]))
        .sum();
    let want_rre = ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    let want_rte = (0..3)
        .map(|i| (f64::from(want.transform[i][3]) - gt[i * 4 + 3]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!((rre - want_rre).abs() < 1e-9, "{rre} vs {want_rre}");
    assert!((rte - want_rte).abs() < 1e-9, "{rte} vs {want_rte}");

    // Dumps.
    let [cr, cs] = want.clouds;
    let width_c = cr.feats_c.len() / cr.nodes.len();
    let width_f = cr.feats_f.len() / cr.fine.len();
    let p = want.coarse.len() as u64;
    let n = want.correspondences.scores.len() as u64;
    let f4 = "'<f4'";
    let i8 = "'<i8'";
    let expect: [(&str, Vec<u64>, &str); 15] = [
        ("ref_points_c", vec![cr.nodes.len() as u64, 3], f4),
        ("src_points_c", vec![cs.nodes.len() as u64, 3], f4),
        ("ref_points_f", vec![cr.fine.len() as u64, 3], f4),
        ("src_points_f", vec![cs.fine.len() as u64, 3], f4),
        (
            "ref_feats_c",
            vec![cr.nodes.len() as u64, width_c as u64],
            f4,
        ),
        (
            "src_feats_c",
            vec![cs.nodes.len() as u64, width_c as u64],
            f4,
        ),
        (
            "ref_feats_f",
            vec![cr.fine.len() as u64, width_f as u64],
            f4,
        ),
        (
            "src_feats_f",
            vec![cs.fine.len() as u64, width_f as u64],
            f4,
        ),
        ("ref_node_corr_indices", vec![p], i8),
        ("src_node_corr_indices", vec![p], i8),
        ("node_corr_scores", vec![p], f4),
        ("ref_corr_points", vec![n, 3], f4),
        ("src_corr_points", vec![n, 3], f4),
        ("corr_scores", vec![n], f4),
        ("estimated_transform", vec![4, 4], f4),
    ];
    for (name, shape, dtype) in &expect {
        let (s, d) = npy_shape(&dump.join(format!("{name}.npy")));
        assert_eq!(&s, shape, "{name}");
        assert_eq!(d, *dtype, "{name}");
    }
    assert!(!dump.join("ref_skeleton_points.npy").exists());
    let t_dump = npy_f32(&dump.join("estimated_transform.npy"));
    assert_eq!(t_dump, want.transform.as_flattened());
    assert_eq!(npy_f32(&dump.join("ref_feats_c.npy")), cr.feats_c);
    assert_eq!(
        npy_f32(&dump.join("corr_scores.npy")),
        want.correspondences.scores
    );
    let bytes = std::fs::read(dump.join("src_node_corr_indices.npy")).unwrap();
    let idx: Vec<i64> = npyz::NpyFile::new(&bytes[..]).unwrap().into_vec().unwrap();
    let want_idx: Vec<i64> = want
        .coarse
        .src_index
        .iter()
        .map(|&i| i64::from(i))
        .collect();
    assert_eq!(idx, want_idx);
}

/// The workspace root.
fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Without `--model` the command registers with the default model the build embedded from
/// `models/default/` — the README's main job on the shipped sample pair, within the sample's
/// thresholds — or, in a build without one, says so with exit code 3.
#[test]
fn register_without_model_uses_the_embedded_default() {
    let sample = root().join("data/sample");
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("out.json");
    let out = speal()
        .arg("register")
        .arg(sample.join("src.npy"))
        .arg(sample.join("ref.npy"))
        .arg("--gt")
        .arg(sample.join("gt.txt"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    if root().join("models/default/speal-lidar.speal").is_file() {
        assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert!(
            v["model"].as_str().unwrap().contains("embedded default"),
            "{v}"
        );
        let (rre, rte) = (v["rre_deg"].as_f64().unwrap(), v["rte_m"].as_f64().unwrap());
        assert!(rre < 5.0 && rte < 2.0, "RRE {rre}°, RTE {rte} m");
    } else {
        assert_eq!(out.status.code(), Some(3));
        let err = stderr(&out);
        assert!(
            err.contains("embeds no default model") && err.contains("--model"),
            "{err}"
        );
    }
}

#[test]
fn register_failures_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let model_path = dir.path().join("m.speal");
    let mut blob = golden_blob();
    std::fs::write(&model_path, &blob).unwrap();
    let run = |model: &Path, src: &Path, r: &Path| {
        speal()
            .arg("register")
            .arg("--model")
            .arg(model)
            .arg(src)
            .arg(r)
            .output()
            .unwrap()
    };

    let missing = dir.path().join("missing_src.ply");
    let out = run(&model_path, &missing, &input("ref.npy"));
    assert_eq!(out.status.code(), Some(1));
    let err = stderr(&out);
    assert!(err.contains("missing_src.ply"), "{err}");

    let bad = dir.path().join("bad.speal");
    let n = blob.len();
    blob[n - 5] ^= 0x10;
    std::fs::write(&bad, &blob).unwrap();
    let out = run(&bad, &input("src.npy"), &input("ref.npy"));
    assert_eq!(out.status.code(), Some(1));
    let err = stderr(&out);
    assert!(
        err.contains("bad.speal") && err.contains("CRC-32 mismatch"),
        "{err}"
    );

    let nan = dir.path().join("nan.xyz");
    let mut text = String::new();
    for i in 0..200 {
        let x = i as f32 * 0.05;
        text.push_str(&format!("{x} {} {}\n", (x * 3.0).sin(), (x * 2.0).cos()));
    }
    text.push_str("nan 0 0\n");
    std::fs::write(&nan, text).unwrap();
    let out = run(&model_path, &nan, &input("ref.npy"));
    assert_eq!(out.status.code(), Some(1));
    let err = stderr(&out);
    assert!(err.contains("nan.xyz") && err.contains("NaN"), "{err}");

    let tiny = dir.path().join("tiny.xyz");
    std::fs::write(&tiny, "0 0 0\n1 0 0\n0 1 0\n").unwrap();
    let out = run(&model_path, &tiny, &input("ref.npy"));
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let err = stderr(&out);
    assert!(err.contains("tiny.xyz"), "{err}");
}

/// Determinism (run to run, process to process): the library gives the same bits twice in one
/// process, and two `speal register --json` processes write the same bytes once the timings
/// are removed, the dump files included.
#[test]
fn register_is_deterministic_across_runs_and_processes() {
    let blob = AlignedBytes::copy_from(&golden_blob());
    let model = Model::open(blob.as_slice()).unwrap();
    let (r, s) = (
        read_cloud(&input("ref.npy")).unwrap().points,
        read_cloud(&input("src.npy")).unwrap().points,
    );
    let cap = Capacity::for_points(r.len().max(s.len()) as u32);
    let bits = || {
        let mut arena = vec![0u64; workspace_bytes(model.config(), &cap).div_ceil(8)];
        let arena = bytemuck::cast_slice_mut::<u64, u8>(&mut arena);
        let out = register(&model, &cap, arena, &s, &r, Options::default()).unwrap();
        let t: Vec<u32> = out
            .transform
            .iter()
            .flatten()
            .map(|v| v.to_bits())
            .collect();
        let c: Vec<u32> = out
            .correspondences
            .scores
            .iter()
            .map(|v| v.to_bits())
            .collect();
        (t, c, out.inliers)
    };
    assert_eq!(bits(), bits());

    let dir = tempfile::tempdir().unwrap();
    let model_path = dir.path().join("m.speal");
    std::fs::write(&model_path, blob.as_slice()).unwrap();
    let run = |k: usize| {
        let json = dir.path().join(format!("out{k}.json"));
        let dump = dir.path().join(format!("d{k}"));
        let out = speal()
            .arg("register")
            .arg("--model")
            .arg(&model_path)
            .arg(input("src.npy"))
            .arg(input("ref.npy"))
            .arg("--json")
            .arg(&json)
            .arg("--dump")
            .arg(&dump)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
        let mut doc: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        doc.as_object_mut().unwrap().remove("time");
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dump)
            .unwrap()
            .map(|e| {
                let p = e.unwrap().path();
                (
                    p.file_name().unwrap().to_string_lossy().into_owned(),
                    std::fs::read(&p).unwrap(),
                )
            })
            .collect();
        files.sort();
        (serde_json::to_vec(&doc).unwrap(), files)
    };
    let (a, b) = (run(0), run(1));
    assert!(a.0 == b.0, "the JSON differs beyond its timings");
    assert!(!a.1.is_empty() && a.1 == b.1, "the dump files differ");
}

pub(crate) fn write_npy_f64(path: &Path, points: &[[f64; 3]]) {
    speal_exporter::cloud::npy::write_points(path, points).unwrap();
}

pub(crate) fn register_json(args: &[&Path], json: &Path) -> (serde_json::Value, Output) {
    let out = speal()
        .arg("register")
        .args(args)
        .arg("--json")
        .arg(json)
        .output()
        .unwrap();
    let doc = std::fs::read_to_string(json)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    (doc, out)
}

/// The firmware's pair (3DMatch redkitchen 0 ← 5 at 8 cm, raw little-endian f32) and its
/// trained `speal-micro` blob, which registers it (RRE 0.85°, RTE 0.04 m).
pub(crate) fn firmware(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../host-tests/firmware/data")
        .join(name)
}

fn firmware_points(name: &str) -> Vec<[f64; 3]> {
    let bytes = std::fs::read(firmware(name)).unwrap();
    bytes
        .chunks_exact(12)
        .map(|p| [0, 4, 8].map(|o| f64::from(f32::from_le_bytes(p[o..o + 4].try_into().unwrap()))))
        .collect()
}

/// Georeferenced coordinates (UTM-like, where f32 has a 0.5 m step): a pair moved by
/// (4·10⁵, 4.3·10⁶, 50) m and written in f64 registers exactly as well as the same pair near the
/// origin — like with like: the near copy is moved by the whole metres that the CLI's local
/// origin (the reference's rounded centroid) leaves, so the engine sees the same f32 points —
/// with the transform composed back into the input frame; a cloud whose coordinates stay far
/// from the reference even then (scaled by 10³⁰) is refused with its name and coordinate range.
#[test]
fn register_georeferenced_pair_as_well_as_near_the_origin() {
    use speal_exporter::geometry::{apply, from_local, read_transform, to_local};
    let dir = tempfile::tempdir().unwrap();
    let model_path = firmware("micro.speal");
    let d = [4.0e5, 4.3e6, 50.0];
    let ref_points = firmware_points("ref.f32");
    let n = ref_points.len() as f64;
    let centre: [f64; 3] =
        std::array::from_fn(|i| (ref_points.iter().map(|p| p[i]).sum::<f64>() / n).round());
    let write = |name: &str, cloud: &str, shift: [f64; 3]| {
        let path = dir.path().join(format!("{name}.npy"));
        let points: Vec<[f64; 3]> = firmware_points(cloud)
            .iter()
            .map(|p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]])
            .collect();
        write_npy_f64(&path, &points);
        path
    };
    let near_shift = centre.map(|c| -c);
    let src = write("src", "src.f32", near_shift);
    let reference = write("ref", "ref.f32", near_shift);
    let src_utm = write("src_utm", "src.f32", d);
    let ref_utm = write("ref_utm", "ref.f32", d);
    let gt = read_transform(&firmware("gt.txt")).unwrap();
    let write_gt = |name: &str, t: &[[f64; 4]; 4]| {
        let path = dir.path().join(name);
        let text: Vec<String> = t.iter().flatten().map(|v| format!("{v:.15e}")).collect();
        std::fs::write(&path, text.join(" ")).unwrap();
        path
    };
    let gt_near = write_gt("gt_near.txt", &to_local(&gt, centre));
    let gt_utm = from_local(&gt, d);
    let gt_far = write_gt("gt_utm.txt", &gt_utm);

    let run = |src: &Path, reference: &Path, gt: &Path, json: &str| {
        register_json(
            &[
                Path::new("--model"),
                &model_path,
                src,
                reference,
                Path::new("--gt"),
                gt,
            ],
            &dir.path().join(json),
        )
    };
    let (near, out) = run(&src, &reference, &gt_near, "near.json");
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert!(near["local_origin"].is_null(), "{near}");
    let (far, out) = run(&src_utm, &ref_utm, &gt_far, "far.json");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", stderr(&out));
    assert!(stdout.contains("local origin: ("), "{stdout}");
    let origin: [f64; 3] = serde_json::from_value(far["local_origin"].clone()).unwrap();
    assert_eq!(origin, std::array::from_fn(|i| d[i] + centre[i]));

    let num = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    let (rre0, rte0) = (num(&near, "rre_deg"), num(&near, "rte_m"));
    let (rre1, rte1) = (num(&far, "rre_deg"), num(&far, "rte_m"));
    println!(
        "near the origin: RRE {rre0:.4}°, RTE {rte0:.5} m; moved: RRE {rre1:.4}°, RTE {rte1:.5} m"
    );
    assert!(
        rre0 < 2.0 && rte0 < 0.1,
        "the pair registers near the origin"
    );
    // Like with like, to the precision of the f64 files: at 4.3·10⁶ m an f64 holds coordinates
    // to 2⁻³¹ m, so the moved copy differs from the near one by up to that, and the f32
    // pipeline's outputs by its rounding (rotation entries by ~3·10⁻⁸, RRE by ~10⁻⁵°). Both
    // bounds are 100× above that, and 10³ below what f32 without the local origin loses.
    assert!((rre1 - rre0).abs() < 1e-3, "RRE {rre1} vs {rre0}");
    assert!((rte1 - rte0).abs() < 1e-4, "RTE {rte1} vs {rte0}");
    // The same registration, composed back into the input frame: about the local origin it
    // is the near copy's transform.
    let t_near: [[f64; 4]; 4] = serde_json::from_value(near["transform"].clone()).unwrap();
    let t_far: [[f64; 4]; 4] = serde_json::from_value(far["transform"].clone()).unwrap();
    let back = to_local(&t_far, origin);
    for (a, b) in back.iter().flatten().zip(t_near.iter().flatten()) {
        assert!((a - b).abs() < 1e-5, "{back:?} vs {t_near:?}");
    }
    // ... which maps a point beside the moved clouds near the ground truth's image of it.
    let p = [
        d[0] + centre[0] + 1.0,
        d[1] + centre[1] + 2.0,
        d[2] + centre[2],
    ];
    let (a, b) = (apply(&t_far, p), apply(&gt_utm, p));
    let dist = (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
    assert!(dist < 0.2, "{a:?} vs {b:?}");

    // Scaled by 1e30: refused, naming the cloud and its range.
    let huge: Vec<[f64; 3]> = firmware_points("src.f32")
        .iter()
        .map(|p| p.map(|c| c * 1e30))
        .collect();
    let huge_path = dir.path().join("src_huge.npy");
    write_npy_f64(&huge_path, &huge);
    let (_, out) = register_json(
        &[Path::new("--model"), &model_path, &huge_path, &reference],
        &dir.path().join("huge.json"),
    );
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("src_huge.npy: coordinates reach"), "{err}");
    assert!(err.contains("check the units"), "{err}");
}

/// `--headings 4` on the firmware pair with its source turned by a quarter turn about z (the
/// trained micro blob learned the pair in one attitude only): the search keeps the turn that
/// undoes it (270°), the transform maps the turned source as its ground truth says, and the
/// JSON reports the search; `--headings 0` is a usage error.
#[test]
fn register_heading_search_undoes_a_quarter_turn() {
    use speal_exporter::geometry::{axis_angle, compose, read_transform};
    let dir = tempfile::tempdir().unwrap();
    let quarter = std::f64::consts::FRAC_PI_2;
    let turn = axis_angle([0.0, 0.0, 1.0], quarter, [0.0; 3]);
    let src: Vec<[f64; 3]> = firmware_points("src.f32")
        .iter()
        .map(|p| speal_exporter::geometry::apply(&turn, *p))
        .collect();
    let src_path = dir.path().join("src_turned.npy");
    write_npy_f64(&src_path, &src);
    let ref_path = dir.path().join("ref.npy");
    write_npy_f64(&ref_path, &firmware_points("ref.f32"));
    let gt = read_transform(&firmware("gt.txt")).unwrap();
    let back = axis_angle([0.0, 0.0, 1.0], -quarter, [0.0; 3]);
    let gt_turned = compose(&gt, &back);
    let gt_path = dir.path().join("gt.txt");
    let text: Vec<String> = gt_turned
        .iter()
        .flatten()
        .map(|v| format!("{v:.15e}"))
        .collect();
    std::fs::write(&gt_path, text.join(" ")).unwrap();
    let model = firmware("micro.speal");
    let (doc, out) = register_json(
        &[
            Path::new("--model"),
            &model,
            &src_path,
            &ref_path,
            Path::new("--gt"),
            &gt_path,
            Path::new("--headings"),
            Path::new("4"),
        ],
        &dir.path().join("out.json"),
    );
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert_eq!(doc["heading"]["hypotheses"], 4, "{doc}");
    let turn_deg = doc["heading"]["turn_deg"].as_f64().unwrap();
    assert!((turn_deg - 270.0).abs() < 1e-3, "{doc}");
    let (rre, rte) = (
        doc["rre_deg"].as_f64().unwrap(),
        doc["rte_m"].as_f64().unwrap(),
    );
    assert!(rre < 15.0 && rte < 0.3, "RRE {rre}°, RTE {rte} m");
    let bad = speal()
        .args(["register", "--headings", "0"])
        .arg(&src_path)
        .arg(&ref_path)
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2), "{}", stderr(&bad));
}
