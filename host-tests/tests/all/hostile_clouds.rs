//! The hostile-cloud table (`speal_testkit::hostile`) through `speal_core::register` and the
//! C ABI's `speal_register`: every case gets its typed error (code and cloud) or a proper
//! rigid transform, never a panic or NaN. The firmware's pair and trained `speal-micro` blob,
//! with the firmware's capacity (`MICRO_CAPACITY`). The CLI runs the same table
//! (`speal-cli`'s `cli_register::hostile_clouds_through_the_cli`).

use speal_core::capi::{SpealCapacity, SpealResult, speal_model_storage_align, speal_register};
use speal_core::workspace::{MICRO_CAPACITY, workspace_bytes};
use speal_core::{Model, Options, register};
use speal_host_tests::firmware::{self, CModel, points};
use speal_testkit::hostile::{Case, Expect, Point, Side, cases, check_transform};

/// The table for the firmware pair.
pub fn table() -> Vec<Case> {
    let blob = firmware::blob();
    let model = Model::open(blob.as_slice()).unwrap();
    let voxel = model.config().backbone.init_voxel_size;
    cases(
        &points("src.f32"),
        &points("ref.f32"),
        MICRO_CAPACITY.points as usize,
        voxel,
    )
}

/// What a surface gave for a case: an error code with the cloud it names (where the surface
/// says), or a transform.
fn verdict(
    case: &Case,
    expect: Expect,
    got: Result<[[f32; 4]; 4], (i32, Option<Side>)>,
) -> Result<(), String> {
    match (expect, got) {
        (Expect::Error { code, side }, Err((c, s))) => {
            if c != code || s.is_some_and(|s| s != side) {
                return Err(format!(
                    "error {c} about {s:?}, expected {code} about {side:?}"
                ));
            }
            Ok(())
        }
        (Expect::Error { code, .. }, Ok(t)) => {
            Err(format!("a transform {t:?}, expected error {code}"))
        }
        (_, Err((c, s))) => Err(format!("error {c} about {s:?}, expected a transform")),
        (e, Ok(t)) => check_transform(&t, e),
    }
    .map_err(|m| format!("{}: {m}", case.name))
}

#[test]
fn hostile_clouds_through_register() {
    let blob = firmware::blob();
    let model = Model::open(blob.as_slice()).unwrap();
    let cap = MICRO_CAPACITY;
    let mut arena = vec![0u64; workspace_bytes(model.config(), &cap).div_ceil(8)];
    let mut failures = Vec::new();
    for case in table() {
        let out = register(
            &model,
            &cap,
            bytemuck::cast_slice_mut(&mut arena),
            &case.src,
            &case.reference,
            Options::default(),
        );
        let got = out.map(|o| o.transform).map_err(|e| {
            let side = e.cloud().map(|c| match c {
                speal_core::error::CloudId::Ref => Side::Ref,
                speal_core::error::CloudId::Src => Side::Src,
            });
            (e.code(), side)
        });
        println!("{}: {got:?}", case.name);
        if let Err(m) = verdict(&case, case.expect, got) {
            failures.push(m);
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
#[allow(unsafe_code)]
fn hostile_clouds_through_the_c_abi() {
    let blob = firmware::blob();
    assert!(speal_model_storage_align() <= 8);
    let bytes = blob.as_slice();
    let handle = CModel::open(bytes);
    let model = handle.model;
    let opened = Model::open(bytes).unwrap();
    let cap = SpealCapacity::from(MICRO_CAPACITY);
    let mut arena = vec![0u64; workspace_bytes(opened.config(), &MICRO_CAPACITY).div_ceil(8)];
    let mut failures = Vec::new();
    for case in table() {
        let mut result = SpealResult {
            transform: [f32::NAN; 16],
            inliers: 0,
            num_correspondences: 0,
            num_coarse: 0,
            num_skeleton: 0,
        };
        let flat = |c: &[Point]| -> Vec<f32> { c.iter().flatten().copied().collect() };
        let (s, r) = (flat(&case.src), flat(&case.reference));
        // An empty cloud goes in as a null pointer with length 0, as C callers pass it.
        let ptr = |v: &[f32]| {
            if v.is_empty() {
                std::ptr::null()
            } else {
                v.as_ptr()
            }
        };
        // SAFETY: every buffer is live, sized as passed, and unaliased; no outputs requested.
        let rc = unsafe {
            speal_register(
                model,
                &cap,
                arena.as_mut_ptr().cast(),
                arena.len() * 8,
                ptr(&s),
                case.src.len(),
                ptr(&r),
                case.reference.len(),
                std::ptr::null(),
                &mut result,
            )
        };
        let got = if rc == 0 {
            let t = result.transform;
            Ok(std::array::from_fn(|i| {
                std::array::from_fn(|j| t[i * 4 + j])
            }))
        } else {
            Err((rc, None))
        };
        if let Err(m) = verdict(&case, case.expect, got) {
            failures.push(m);
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
