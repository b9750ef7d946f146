//! The `speal` binary: `info` on a real blob, the C header, errors, and the subcommands that
//! arrive with later work refusing with a clear message.

use std::process::Command;

use speal_core::Preset;
use speal_core::tensor::DType;
use speal_core::workspace::{Capacity, workspace_bytes};
use speal_exporter::blob::random_blob;

fn speal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_speal"))
}

#[test]
fn info_reports_config_tensors_and_workspace() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.speal");
    let config = Preset::GeoTransformer3DMatchSmall.config();
    std::fs::write(&path, random_blob(&config, DType::F32, 3).unwrap()).unwrap();
    let header = dir.path().join("model.h");
    let out = speal()
        .arg("info")
        .arg(&path)
        .args([
            "--max-points",
            "5000",
            "--level-points",
            "2000,800",
            "--c-header",
        ])
        .arg(&header)
        .output()
        .unwrap();
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cap = Capacity::geometric(5000, 2)
        .with_level(1, 2000)
        .with_level(2, 800);
    let ws = workspace_bytes(&config, &cap);
    assert!(stdout.contains("tensors: 269"), "{stdout}");
    assert!(stdout.contains("parameters: 448512"), "{stdout}");
    assert!(
        stdout.contains(&format!("workspace bytes: {ws}")),
        "{stdout}"
    );
    assert!(
        stdout.contains("neighbour limits: [38, 36, 36, 38]"),
        "{stdout}"
    );
    let h = std::fs::read_to_string(&header).unwrap();
    assert!(
        h.contains(&format!("#define SPEAL_WORKSPACE_BYTES {ws}u")),
        "{h}"
    );
    assert!(
        h.contains("#define SPEAL_CAPACITY_LEVEL2_POINTS 800u"),
        "{h}"
    );
    assert!(
        h.contains("#define SPEAL_CAPACITY_LEVEL3_POINTS 625u"),
        "{h}"
    );
}

#[test]
fn info_on_a_corrupted_blob_fails_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.speal");
    let mut b = random_blob(&Preset::GeoTransformer3DMatchSmall.config(), DType::F16, 3).unwrap();
    let n = b.len();
    b[n - 3] ^= 4;
    std::fs::write(&path, &b).unwrap();
    let out = speal().arg("info").arg(&path).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("bad.speal") && err.contains("CRC-32 mismatch"),
        "{err}"
    );

    let out = speal()
        .arg("info")
        .arg(dir.path().join("none.speal"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(
        String::from_utf8(out.stderr)
            .unwrap()
            .contains("none.speal")
    );
}
