//! The no_std build of the engine against the std build on this x86-64 host: one C program
//! (`host-tests/c/register.c`) linked against three builds of `libspeal.a` registers the
//! benchmark pair of `../shared/data/bench` (2 × 18.5k points) with two models — the full KITTI
//! layout (`geotransformer-kitti`, random weights of the official shapes, f32: the register
//! bench's model) and the shipped default (`models/default/speal-lidar.speal`, f16, narrow
//! layers) — and prints the fastest of 3 calls:
//!
//! * `std`: the engine's `std` feature, GEMM kernels chosen at run time (the Rust API's build);
//! * `no_std`: the bare-metal build, for the baseline x86-64 target: its SSE2 kernel (6 × 8,
//!   no FMA), the only vector kernel that target enables at compile time;
//! * `no_std +avx2,+fma` (and `+avx512f` where the CPU has it): the bare-metal build for a
//!   target that enables them (`-C target-feature`), the same kernels chosen at compile time.
//!
//! Budget (issue: performance): the no_std build within 2× of the std build's time; the
//! summary says which variant meets it. The three give the same transform up to the kernels'
//! summation (the fused kernels round once per multiply-add), printed as the largest
//! difference of its 16 entries (with random weights the registration is arbitrary, and that
//! rounding may pick another hypothesis: only the trained model's difference means anything).
//! Skipped, with a message, without a C compiler; the shipped model's rows are skipped where it
//! is absent.

use std::path::{Path, PathBuf};
use std::process::Command;

use speal_benches::bench_pair;
use speal_core::ModelConfig;
use speal_core::tensor::DType;
use speal_exporter::blob::random_blob;

const BUDGET_RATIO: f64 = 2.0;
const REPEATS: &str = "3";

/// One build of `libspeal.a`.
struct Variant {
    name: &'static str,
    /// With the engine's `std` feature.
    std: bool,
    /// `-C target-feature` list (empty: the target's defaults).
    features: &'static str,
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn command_exists(tool: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {tool}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Builds the variant's `libspeal.a` in its own target directory and links the C program.
fn build(v: &Variant, dir: &Path) -> PathBuf {
    let target = root()
        .join("target/nostd-bench")
        .join(v.name.replace([' ', '+', ','], "_"));
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.current_dir(root())
        .args([
            "build",
            "-q",
            "--release",
            "-p",
            "speal-ffi",
            "--target-dir",
        ])
        .arg(&target)
        .env_remove("CARGO_ENCODED_RUSTFLAGS")
        .env_remove("RUSTFLAGS");
    if v.std {
        cmd.args(["--features", "std"]);
    }
    if !v.features.is_empty() {
        cmd.env("RUSTFLAGS", format!("-C target-feature={}", v.features));
    }
    assert!(
        cmd.status().expect("cargo").success(),
        "building {}",
        v.name
    );
    let exe = dir.join(format!("register-{}", v.name.replace([' ', '+', ','], "_")));
    let status = Command::new("cc")
        .args(["-std=c11", "-O2", "-I"])
        .arg(root().join("core/include"))
        .arg(root().join("host-tests/c/register.c"))
        .arg(target.join("release/libspeal.a"))
        .args(["-lpthread", "-ldl", "-lm", "-o"])
        .arg(&exe)
        .status()
        .expect("cc");
    assert!(status.success(), "compiling register.c for {}", v.name);
    exe
}

fn value(out: &str, key: &str) -> Option<String> {
    out.lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix('=').map(str::to_owned))
}

/// Runs the program; (fastest call in seconds, the transform).
fn run(exe: &Path, blob: &Path, src: &Path, reference: &Path) -> (f64, [f64; 16]) {
    let out = Command::new(exe)
        .arg(blob)
        .arg(src)
        .arg(reference)
        .arg(REPEATS)
        .output()
        .expect("running register");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}: {text}", exe.display());
    let t = value(&text, "repeat_s").and_then(|s| s.parse().ok());
    let mut transform = [0.0; 16];
    for (i, x) in transform.iter_mut().enumerate() {
        let hex = value(&text, &format!("t{i}")).unwrap_or_default();
        *x = parse_hex_float(&hex).unwrap_or(f64::NAN);
    }
    (t.expect("repeat_s"), transform)
}

/// A C99 hex float (`%a`: `[-]0x1.8p+3`, `0x0p+0`).
fn parse_hex_float(s: &str) -> Option<f64> {
    let (neg, s) = s.strip_prefix('-').map_or((false, s), |r| (true, r));
    let s = s.strip_prefix("0x")?;
    let (mantissa, exp) = s.split_once('p')?;
    let (int, frac) = mantissa.split_once('.').unwrap_or((mantissa, ""));
    let mut m = u64::from_str_radix(int, 16).ok()? as f64;
    for (k, c) in frac.chars().enumerate() {
        m += f64::from(c.to_digit(16)?) / 16f64.powi(k as i32 + 1);
    }
    let v = m * 2f64.powi(exp.parse().ok()?);
    Some(if neg { -v } else { v })
}

fn write_raw(path: &Path, points: &[[f32; 3]]) {
    let bytes: Vec<u8> = points
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    std::fs::write(path, bytes).expect("writing a cloud");
}

fn main() {
    if !cfg!(target_arch = "x86_64") {
        println!("nostd: skipped, the comparison is for x86-64 hosts");
        return;
    }
    if !command_exists("cc") {
        println!("nostd: skipped, no C compiler (cc)");
        return;
    }
    let dir = std::env::temp_dir().join(format!("speal-nostd-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let (r, s) = bench_pair();
    let (src, reference) = (dir.join("src.f32"), dir.join("ref.f32"));
    write_raw(&src, &s);
    write_raw(&reference, &r);

    let mut variants = vec![
        Variant {
            name: "std",
            std: true,
            features: "",
        },
        Variant {
            name: "no_std",
            std: false,
            features: "",
        },
    ];
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            variants.push(Variant {
                name: "no_std +avx2,+fma",
                std: false,
                features: "+avx2,+fma",
            });
        }
        if std::is_x86_feature_detected!("avx512f") {
            variants.push(Variant {
                name: "no_std +avx512f",
                std: false,
                features: "+avx512f,+avx2,+fma",
            });
        }
    }
    let kitti = dir.join("geotransformer-kitti.speal");
    let bytes = random_blob(&ModelConfig::geotransformer_kitti(), DType::F32, 5).expect("blob");
    std::fs::write(&kitti, bytes).expect("writing the blob");
    let mut models = vec![("geotransformer-kitti (random weights, f32)", kitti)];
    let shipped = root().join("models/default/speal-lidar.speal");
    if shipped.is_file() {
        models.push(("speal-lidar (the shipped default, f16)", shipped));
    } else {
        println!("nostd: {} is absent, its rows skipped", shipped.display());
    }
    let exes: Vec<PathBuf> = variants.iter().map(|v| build(v, &dir)).collect();
    println!(
        "nostd: the bench pair, 2 × {} points, fastest of {REPEATS} calls, one thread",
        r.len().max(s.len())
    );
    for (label, blob) in &models {
        let results: Vec<(f64, [f64; 16])> = exes
            .iter()
            .map(|exe| run(exe, blob, &src, &reference))
            .collect();
        let (t_std, m_std) = results[0];
        println!("nostd {label}, std: {t_std:.3} s");
        for (v, &(t, m)) in variants.iter().zip(&results).skip(1) {
            let diff = m
                .iter()
                .zip(&m_std)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let ratio = t / t_std;
            println!(
                "nostd {label}, {}: {t:.3} s, {ratio:.2}× the std build (budget ≤ {BUDGET_RATIO}×: \
                 {}); transform within {diff:.1e} of std's",
                v.name,
                if ratio <= BUDGET_RATIO {
                    "within"
                } else {
                    "OVER"
                }
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
