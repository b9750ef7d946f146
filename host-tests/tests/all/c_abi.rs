//! The C ABI: the committed header is what cbindgen generates now, and a C program compiled by
//! the system C compiler, linked against `libspeal.a`, agrees with the Rust API.

use std::path::{Path, PathBuf};
use std::process::Command;

use speal_core::tensor::DType;
use speal_core::workspace::{Capacity, workspace_bytes};
use speal_core::{Error, Model, Preset};
use speal_exporter::blob::{AlignedBytes, random_blob};
use speal_host_tests::workspace_root;

/// The headers cbindgen generates: `(committed path, crate folder, source file)`.
const HEADERS: [(&str, &str, &str); 2] = [
    ("core/include/speal.h", "core", "src/capi.rs"),
    (
        "core/include/speal_default_model.h",
        "core/ffi",
        "src/default_model.rs",
    ),
];

fn generate_header(krate: &str, source: &str) -> String {
    let dir = workspace_root().join(krate);
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).unwrap();
    let bindings = cbindgen::Builder::new()
        .with_config(config)
        .with_src(dir.join(source))
        .generate()
        .expect("cbindgen");
    let mut out = Vec::new();
    bindings.write(&mut out);
    String::from_utf8(out).unwrap()
}

#[test]
fn headers_are_current() {
    for (header, krate, source) in HEADERS {
        let fresh = generate_header(krate, source);
        let path = workspace_root().join(header);
        if std::env::var_os("SPEAL_BLESS").is_some() {
            std::fs::write(&path, &fresh).unwrap();
        }
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            committed == fresh,
            "{header} is stale; regenerate with \
             `SPEAL_BLESS=1 cargo test -p speal-host-tests --test all c_abi::headers_are_current`"
        );
    }
}

/// The C firmware's sizes (`host-tests/firmware/data/micro_model.h`) are what `speal info
/// --max-points 2048 --max-skeleton 16 --c-header` writes for its blob now.
#[test]
fn firmware_header_is_current() {
    let data = workspace_root().join("host-tests/firmware/data");
    let info = speal_exporter::info::inspect(
        &data.join("micro.speal"),
        speal_core::workspace::MICRO_CAPACITY,
    )
    .unwrap();
    let fresh = info.c_header();
    let path = data.join("micro_model.h");
    if std::env::var_os("SPEAL_BLESS").is_some() {
        std::fs::write(&path, &fresh).unwrap();
    }
    assert!(
        std::fs::read_to_string(&path).unwrap_or_default() == fresh,
        "micro_model.h is stale; regenerate with `speal info host-tests/firmware/data/micro.speal \
         --max-points 2048 --max-skeleton 16 --c-header host-tests/firmware/data/micro_model.h`"
    );
}

/// Builds `libspeal.a` in its own target directory (the outer cargo holds the main one):
/// the debug build of the no_std engine, or (`hosted`) the release build with the engine's
/// `std` feature, which runs the same kernels as the Rust API in these tests.
fn build_staticlib(hosted: bool) -> PathBuf {
    let target = workspace_root()
        .join("target")
        .join(if hosted { "c-abi-std" } else { "c-abi" });
    let mut cmd = ffi_build(&target);
    if hosted {
        cmd.args(["--release", "--features", "std"]);
    }
    let status = cmd.status().expect("running cargo");
    assert!(status.success(), "building speal-ffi failed");
    target
        .join(if hosted { "release" } else { "debug" })
        .join("libspeal.a")
}

/// `cargo build -q -p speal-ffi --target-dir TARGET`, run from the workspace root.
fn ffi_build(target: &Path) -> Command {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.current_dir(workspace_root())
        .args(["build", "-q", "-p", "speal-ffi", "--target-dir"])
        .arg(target);
    cmd
}

fn compile_c(source: &str, lib: &Path, out: &Path) {
    compile_c_with(source, lib, out, &[]);
}

/// [`compile_c`] with extra compiler flags (e.g. `-DSPEAL_WITH_DEFAULT_MODEL`).
fn compile_c_with(source: &str, lib: &Path, out: &Path, flags: &[&str]) {
    let root = workspace_root();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let status = Command::new(cc)
        .args(flags)
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-O1", "-I"])
        .arg(root.join("core/include"))
        .arg(root.join("host-tests/c").join(source))
        .arg(lib)
        .args(["-lpthread", "-ldl", "-lm", "-o"])
        .arg(out)
        .status()
        .expect("running the C compiler");
    assert!(status.success(), "compiling {source} failed");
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
    compile_c("abi_smoke.c", &build_staticlib(false), &exe);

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

/// Hex float as C's `%a` prints it, for exact comparison.
fn hex(x: f64) -> String {
    if x == 0.0 {
        return if x.is_sign_negative() {
            "-0x0p+0"
        } else {
            "0x0p+0"
        }
        .into();
    }
    let bits = x.to_bits();
    let sign = if bits >> 63 == 1 { "-" } else { "" };
    let exp = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let mut mant = bits & ((1u64 << 52) - 1);
    let mut digits = 13;
    while digits > 0 && mant & 0xf == 0 {
        mant >>= 4;
        digits -= 1;
    }
    if digits == 0 {
        format!("{sign}0x1p{exp:+}")
    } else {
        format!("{sign}0x1.{mant:0digits$x}p{exp:+}")
    }
}

/// Runs the C `register` program on `src`/`reference` (written as raw f32 files next to `exe`)
/// with `model_args` naming the model, and asserts that its report equals the Rust API's
/// registration with `model`: transform bits, counts, sums, the coarse hash. Returns the report
/// and the transform.
fn run_against_rust(
    exe: &Path,
    model_args: &[&std::ffi::OsStr],
    model: &Model<'_>,
    src: &[[f32; 3]],
    reference: &[[f32; 3]],
) -> (String, [[f32; 4]; 4]) {
    use speal_core::{Options, register};
    let dir = exe.parent().unwrap();
    let write = |name: &str, p: &[[f32; 3]]| {
        let path = dir.join(name);
        std::fs::write(&path, bytemuck::cast_slice::<[f32; 3], u8>(p)).unwrap();
        path
    };
    let (src_path, ref_path) = (write("src.f32", src), write("ref.f32", reference));
    let run = Command::new(exe)
        .args(model_args)
        .args([&src_path, &ref_path])
        .output()
        .unwrap();
    let out = String::from_utf8(run.stdout).unwrap();
    assert!(
        run.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );

    let cap = Capacity::for_points(src.len().max(reference.len()) as u32);
    let config = model.config();
    let bytes = workspace_bytes(config, &cap);
    assert_eq!(value(&out, "workspace_bytes"), bytes.to_string());
    let mut arena = vec![0u64; bytes / 8 + 1];
    let r = register(
        model,
        &cap,
        bytemuck::cast_slice_mut(&mut arena),
        src,
        reference,
        Options::default(),
    )
    .unwrap();
    assert_eq!(value(&out, "register"), "0");
    for (i, &t) in r.transform.iter().flatten().enumerate() {
        assert_eq!(
            value(&out, &format!("t{i}")),
            hex(t as f64),
            "transform entry {i}"
        );
    }
    let c = &r.correspondences;
    assert_eq!(value(&out, "inliers"), r.inliers.to_string());
    assert_eq!(
        value(&out, "num_correspondences"),
        c.scores.len().to_string()
    );
    assert_eq!(value(&out, "num_coarse"), r.coarse.len().to_string());
    let score_sum: f64 = c.scores.iter().map(|&s| s as f64).sum();
    let mut point_sum = 0.0f64;
    for (a, b) in c.ref_points.iter().zip(c.src_points) {
        for k in 0..3 {
            point_sum += a[k] as f64 - b[k] as f64;
        }
    }
    assert_eq!(value(&out, "score_sum"), hex(score_sum));
    assert_eq!(value(&out, "point_sum"), hex(point_sum));
    let mut hash = 0u64;
    for p in 0..r.coarse.len() {
        let e = r.coarse.get(p).unwrap();
        hash = hash
            .wrapping_mul(1_000_003)
            .wrapping_add((e.ref_index as u64).wrapping_mul(65_599))
            .wrapping_add(e.src_index as u64)
            .wrapping_add(e.kind as u64);
    }
    assert_eq!(value(&out, "coarse_hash"), hash.to_string());
    println!(
        "C and Rust agree: {} correspondences, {} inliers, transform {:?}",
        c.scores.len(),
        r.inliers,
        r.transform
    );
    (out, r.transform)
}

#[test]
fn c_program_registers_a_real_pair_as_the_rust_api_does() {
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("register");
    compile_c("register.c", &build_staticlib(true), &exe);

    let case = "geotransformer_3dmatch_small";
    let blob = speal_host_tests::golden_blob(case);
    let blob_path = dir.path().join("model.speal");
    std::fs::write(&blob_path, blob.as_slice()).unwrap();
    let model = Model::open(blob.as_slice()).unwrap();
    let data =
        speal_host_tests::shared_dir().join("data/3dmatch/fragments_2p5cm/7-scenes-redkitchen");
    let load = |n: &str| {
        speal_exporter::cloud::read_cloud(&data.join(n))
            .unwrap()
            .points
    };
    let (src, reference) = (load("cloud_bin_5.npy"), load("cloud_bin_0.npy"));

    let (out, _) = run_against_rust(&exe, &[blob_path.as_os_str()], &model, &src, &reference);

    let code = |e: Error| e.code().to_string();
    assert_eq!(value(&out, "null"), code(Error::NullArgument));
    let exceeded = code(Error::CapacityExceeded {
        what: speal_core::error::Resource::Bytes,
        needed: 0,
        capacity: 0,
    });
    assert_eq!(value(&out, "small_workspace"), exceeded);
    assert_eq!(
        value(&out, "nan"),
        code(Error::NonFiniteCoordinate {
            cloud: speal_core::error::CloudId::Src,
            index: 1
        })
    );
    assert_eq!(value(&out, "short_outputs"), exceeded);
    assert_eq!(
        value(&out, "few_points"),
        code(Error::TooFewPoints {
            cloud: speal_core::error::CloudId::Src,
            what: speal_core::error::Shortage::FinePoints,
            needed: 0,
            found: 0
        })
    );
    assert_eq!(value(&out, "result_untouched"), "1");
}

/// The C example on the embedded default model (`libspeal.a` with feature `default-model`):
/// with `models/default/speal-lidar.speal` in the checkout, `register --default SRC REF`
/// registers the sample pair (`data/sample/`) within 5° / 2 m and agrees with the Rust API
/// bit for bit; without the file, the feature's build stops and names it.
#[test]
fn c_program_registers_the_sample_with_the_embedded_default() {
    let root = workspace_root();
    let blob_file = root.join("models/default/speal-lidar.speal");
    let target = root.join("target/c-abi-default");
    let mut build = ffi_build(&target);
    build.args(["--release", "--features", "std default-model"]);
    if !blob_file.is_file() {
        let out = build.output().expect("running cargo");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert!(err.contains("speal-lidar.speal is absent"), "{err}");
        return;
    }
    assert!(build.status().expect("running cargo").success());
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("register");
    compile_c_with(
        "register.c",
        &target.join("release/libspeal.a"),
        &exe,
        &["-DSPEAL_WITH_DEFAULT_MODEL"],
    );
    let bytes = AlignedBytes::copy_from(&std::fs::read(&blob_file).unwrap());
    let model = Model::open(bytes.as_slice()).unwrap();
    let sample = root.join("data/sample");
    let load = |n: &str| {
        speal_exporter::cloud::read_cloud(&sample.join(n))
            .unwrap()
            .points
    };
    let (src, reference) = (load("src.npy"), load("ref.npy"));
    let flag = std::ffi::OsStr::new("--default");
    let (_, t) = run_against_rust(&exe, &[flag], &model, &src, &reference);
    let gt = speal_exporter::geometry::read_transform(&sample.join("gt.txt")).unwrap();
    let est = t.map(|row| row.map(f64::from));
    let (rre, rte) = (
        speal_exporter::geometry::rre_deg(&est, &gt),
        speal_exporter::geometry::rte_m(&est, &gt),
    );
    assert!(rre < 5.0 && rte < 2.0, "RRE {rre}°, RTE {rte} m");
}
