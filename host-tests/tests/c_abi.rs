//! The C ABI: the committed header is what cbindgen generates now, and a C program compiled by
//! the system C compiler, linked against `libspeal.a`, agrees with the Rust API.

use std::path::{Path, PathBuf};
use std::process::Command;

use speal_core::tensor::DType;
use speal_core::workspace::{Capacity, workspace_bytes};
use speal_core::{Error, Model, Preset};
use speal_exporter::blob::{AlignedBytes, random_blob};
use speal_host_tests::workspace_root;

fn generate_header() -> String {
    let core = workspace_root().join("core");
    let config = cbindgen::Config::from_file(core.join("cbindgen.toml")).unwrap();
    let bindings = cbindgen::Builder::new()
        .with_config(config)
        .with_src(core.join("src/capi.rs"))
        .generate()
        .expect("cbindgen");
    let mut out = Vec::new();
    bindings.write(&mut out);
    String::from_utf8(out).unwrap()
}

fn header_path() -> PathBuf {
    workspace_root().join("core/include/speal.h")
}

#[test]
fn header_is_current() {
    let fresh = generate_header();
    if std::env::var_os("SPEAL_BLESS").is_some() {
        std::fs::write(header_path(), &fresh).unwrap();
    }
    let committed = std::fs::read_to_string(header_path()).unwrap_or_default();
    assert!(
        committed == fresh,
        "core/include/speal.h is stale; regenerate with \
         `SPEAL_BLESS=1 cargo test -p speal-host-tests --test c_abi header_is_current`"
    );
}

/// Builds `libspeal.a` in its own target directory (the outer cargo holds the main one).
fn build_staticlib() -> PathBuf {
    let root = workspace_root();
    let target = root.join("target").join("c-abi");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let status = Command::new(cargo)
        .current_dir(&root)
        .args(["build", "-q", "-p", "speal-ffi", "--target-dir"])
        .arg(&target)
        .status()
        .expect("running cargo");
    assert!(status.success(), "building speal-ffi failed");
    target.join("debug").join("libspeal.a")
}

fn compile_c(lib: &Path, out: &Path) {
    let root = workspace_root();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let status = Command::new(cc)
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-O1", "-I"])
        .arg(root.join("core/include"))
        .arg(root.join("host-tests/c/abi_smoke.c"))
        .arg(lib)
        .args(["-lpthread", "-ldl", "-lm", "-o"])
        .arg(out)
        .status()
        .expect("running the C compiler");
    assert!(status.success(), "compiling abi_smoke.c failed");
}

fn value<'a>(out: &'a str, key: &str) -> &'a str {
    out.lines()
        .find_map(|l| l.strip_prefix(key).and_then(|r| r.strip_prefix('=')))
        .unwrap_or_else(|| panic!("no {key} in:\n{out}"))
}

#[test]
fn c_program_matches_the_rust_api() {
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("abi_smoke");
    compile_c(&build_staticlib(), &exe);

    let config = Preset::SpealKittiSmall.config();
    let bytes = random_blob(&config, DType::F16, 11).unwrap();
    let blob_path = dir.path().join("model.speal");
    std::fs::write(&blob_path, &bytes).unwrap();
    let aligned = AlignedBytes::copy_from(&bytes);
    let model = Model::open(aligned.as_slice()).unwrap();

    let run = Command::new(&exe).arg(&blob_path).output().unwrap();
    let out = String::from_utf8(run.stdout).unwrap();
    assert!(
        run.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );

    assert_eq!(value(&out, "open"), "0");
    assert_eq!(value(&out, "num_stages"), "5");
    assert_eq!(value(&out, "num_skeleton"), "16");
    assert_eq!(value(&out, "coarse_channels"), "512");
    assert_eq!(
        value(&out, "tensor_count"),
        model.tensor_count().to_string()
    );
    assert_eq!(
        value(&out, "parameter_count"),
        model.parameter_count().to_string()
    );
    let ws = workspace_bytes(&config, &Capacity::for_points(20_000));
    assert_eq!(value(&out, "workspace"), "0");
    assert_eq!(value(&out, "workspace_bytes"), ws.to_string());
    let code = |e: Error| e.code().to_string();
    assert_eq!(
        value(&out, "bad_capacity"),
        code(Error::InvalidCapacity { field: "" })
    );
    assert_eq!(
        value(&out, "flipped"),
        code(Error::CrcMismatch {
            stored: 0,
            computed: 0
        })
    );
    assert_eq!(
        value(&out, "truncated"),
        code(Error::Truncated {
            needed: 0,
            available: 0
        })
    );
    assert_eq!(value(&out, "magic"), code(Error::BadMagic));
    assert_eq!(
        value(&out, "misaligned"),
        code(Error::Misaligned { required: 4 })
    );
    assert_eq!(value(&out, "small_storage"), "23");
    assert_eq!(value(&out, "null"), code(Error::NullArgument));
    assert_eq!(value(&out, "m2_untouched"), "1");
    assert_eq!(value(&out, "describe_0"), "ok");
    assert_eq!(value(&out, "describe_3"), Error::describe_code(3).unwrap());
    assert_eq!(
        value(&out, "describe_23"),
        Error::describe_code(23).unwrap()
    );
    assert_eq!(value(&out, "describe_30"), "null pointer argument");
    assert_eq!(value(&out, "describe_9999"), "unknown error code");
}
