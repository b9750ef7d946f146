//! `speal synth` end to end: the built binary writes a dataset whose manifest and clouds read
//! back; bad arguments are usage errors.

use std::process::Command;

use speal_exporter::cloud::read_cloud;
use speal_exporter::dataset::{Dataset, Manifest};

fn speal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_speal"))
}

#[test]
fn writes_a_dataset_that_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("forest-val");
    let status = speal()
        .args([
            "synth",
            "--setting",
            "forest",
            "--split",
            "val",
            "--pairs",
            "2",
            "--seed",
            "5",
            "-o",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let m = Manifest::read(&out).unwrap();
    assert_eq!(m.setting.as_deref(), Some("forest"));
    assert_eq!(m.pairs.len(), 2);
    assert_eq!(m.extra["split"], "val");
    for p in &m.pairs {
        for (path, key) in [(&p.ref_path, "ref_points"), (&p.src_path, "src_points")] {
            let cloud = read_cloud(&out.join(path)).unwrap();
            assert_eq!(
                cloud.points.len() as u64,
                p.extra[key].as_u64().unwrap(),
                "{path}"
            );
        }
        assert!(p.extra.contains_key("overlap") && p.extra.contains_key("scene_seed"));
    }
    let d = Dataset::open(&out).unwrap();
    for i in 0..d.len() {
        let pair = d.load(i).unwrap();
        assert!(!pair.ref_points.is_empty() && !pair.src_points.is_empty());
    }
}

#[test]
fn bad_arguments_are_usage_errors() {
    let dir = tempfile::tempdir().unwrap();
    for args in [
        vec![
            "synth",
            "--setting",
            "nuscenes",
            "--split",
            "val",
            "--pairs",
            "1",
            "-o",
        ],
        vec![
            "synth",
            "--setting",
            "kitti",
            "--split",
            "dev",
            "--pairs",
            "1",
            "-o",
        ],
        vec![
            "synth",
            "--setting",
            "kitti",
            "--split",
            "val",
            "--pairs",
            "0",
            "-o",
        ],
    ] {
        let out = speal().args(&args).arg(dir.path()).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}");
    }
}

#[test]
fn unwritable_output_fails_naming_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-folder");
    std::fs::write(&file, b"x").unwrap();
    let out = speal()
        .args([
            "synth",
            "--setting",
            "kitti",
            "--split",
            "test",
            "--pairs",
            "1",
            "-o",
        ])
        .arg(&file)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not-a-folder"), "{err}");
}
