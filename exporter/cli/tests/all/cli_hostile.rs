//! The hostile-cloud table (`speal_testkit::hostile`, as `speal-host-tests`'
//! `hostile_clouds` runs it through `register` and the C ABI) through `speal register`: an
//! error exits with code 1 and a message that starts with the file of the cloud it is about; a
//! transform is printed as a proper rigid one. The firmware's pair and `speal-micro` blob.

use std::path::Path;

use speal_testkit::hostile::{Expect, Point, Side, cases, check_transform};

use super::cli_register::{firmware, register_json, write_npy_f64};

fn points(name: &str) -> Vec<Point> {
    let bytes = std::fs::read(firmware(name)).unwrap();
    bytes
        .chunks_exact(12)
        .map(|p| [0, 4, 8].map(|o| f32::from_le_bytes(p[o..o + 4].try_into().unwrap())))
        .collect()
}

#[test]
fn hostile_clouds_through_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let model = firmware("micro.speal");
    let voxel = 0.08;
    let mut failures = Vec::new();
    for (i, case) in cases(&points("src.f32"), &points("ref.f32"), 2048, voxel)
        .into_iter()
        .enumerate()
    {
        let write = |side: &str, cloud: &[Point]| {
            let path = dir.path().join(format!("case{i}_{side}.npy"));
            let wide: Vec<[f64; 3]> = cloud.iter().map(|p| p.map(f64::from)).collect();
            write_npy_f64(&path, &wide);
            path
        };
        let (src, reference) = (write("src", &case.src), write("ref", &case.reference));
        let json = dir.path().join(format!("case{i}.json"));
        let (doc, out) = register_json(&[Path::new("--model"), &model, &src, &reference], &json);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        let verdict = match case.cli_expect() {
            Expect::Error { side, .. } => {
                let file = match side {
                    Side::Src => &src,
                    Side::Ref => &reference,
                };
                let prefix = format!("speal register: {}:", file.display());
                if out.status.code() != Some(1) {
                    Err(format!("exit {:?}, expected 1 ({err})", out.status.code()))
                } else if !err.starts_with(&prefix) {
                    Err(format!("message does not start with {prefix}: {err}"))
                } else {
                    Ok(())
                }
            }
            expect => {
                if !out.status.success() {
                    Err(format!("exit {:?}: {err}", out.status.code()))
                } else {
                    let t = &doc["transform"];
                    let m: [[f32; 4]; 4] = std::array::from_fn(|r| {
                        std::array::from_fn(|c| t[r][c].as_f64().unwrap_or(f64::NAN) as f32)
                    });
                    check_transform(&m, expect)
                }
            }
        };
        println!("{}: exit {:?} {}", case.name, out.status.code(), err.trim());
        if let Err(m) = verdict {
            failures.push(format!("{}: {m}", case.name));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
