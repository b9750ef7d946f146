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
    // 448 512 scalars in all; the kernel points and div_term are buffers, as in PyTorch.
    let (mut params, mut buffers) = (0usize, 0usize);
    speal_core::model::schema::for_each_tensor(&config, |key, shape| {
        let n: usize = shape.dims().iter().map(|&d| d as usize).product();
        if speal_core::model::is_buffer(&key.to_string()) {
            buffers += n;
        } else {
            params += n;
        }
    })
    .unwrap();
    assert_eq!(params + buffers, 448_512);
    assert!(buffers > 0 && buffers < 2_000, "{buffers} buffer values");
    assert!(
        stdout.contains(&format!(
            "parameters: {params} (and {buffers} buffer values: kernel points, div_term)"
        )),
        "{stdout}"
    );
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

/// `speal export --print-config` writes the configuration `--config` reads (after `--set`),
/// `speal info --config-json` a blob's; an unknown `--set` key names the fields there are.
#[test]
fn configurations_print_as_json_and_take_dotted_overrides() {
    let print = |args: &[&str]| {
        let out = speal().arg("export").args(args).output().unwrap();
        (
            out.status.code(),
            String::from_utf8(out.stdout).unwrap(),
            String::from_utf8(out.stderr).unwrap(),
        )
    };
    let (code, json, err) = print(&["--preset", "geotransformer-3dmatch", "--print-config"]);
    assert_eq!(code, Some(0), "{err}");
    let parsed: speal_core::ModelConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(parsed, Preset::GeoTransformer3DMatch.config());

    let (code, json, err) = print(&[
        "--preset",
        "geotransformer-3dmatch",
        "--set",
        "backbone.group_norm=16",
        "--set",
        "matching.num_correspondences=128",
        "--print-config",
    ]);
    assert_eq!(code, Some(0), "{err}");
    let parsed: speal_core::ModelConfig = serde_json::from_str(&json).unwrap();
    let mut want = Preset::GeoTransformer3DMatch.config();
    want.backbone.group_norm = 16;
    want.matching.num_correspondences = 128;
    assert_eq!(parsed, want);

    // The printed file round-trips through --config.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("c.json");
    std::fs::write(&file, &json).unwrap();
    let (code, again, err) = print(&["--config", file.to_str().unwrap(), "--print-config"]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(again, json);

    let (code, _, err) = print(&[
        "--preset",
        "geotransformer-3dmatch",
        "--set",
        "backbone.groups=16",
        "--print-config",
    ]);
    assert_eq!(code, Some(1));
    assert!(err.contains("--set backbone.groups=16"), "{err}");
    assert!(err.contains("no field `groups` in backbone"), "{err}");
    assert!(err.contains("group_norm"), "{err}");
    let (code, _, err) = print(&[
        "--preset",
        "geotransformer-3dmatch",
        "--set",
        "backbone.group_norm=many",
        "--print-config",
    ]);
    assert_eq!(code, Some(1));
    assert!(err.contains("does not parse"), "{err}");

    // Without --print-config the weights and the output are required.
    let (code, _, err) = print(&["--preset", "geotransformer-3dmatch", "-o", "x.speal"]);
    assert_eq!(code, Some(2));
    assert!(err.contains("--from CKPT or --init SEED"), "{err}");

    let blob = dir.path().join("m.speal");
    let config = Preset::GeoTransformer3DMatchSmall.config();
    std::fs::write(&blob, random_blob(&config, DType::F32, 3).unwrap()).unwrap();
    let out = speal()
        .args(["info", "--config-json"])
        .arg(&blob)
        .output()
        .unwrap();
    assert!(out.status.success());
    let parsed: speal_core::ModelConfig = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(parsed, config);
}
