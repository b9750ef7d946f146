//! The heading search (`speal_core::heading`) on the firmware's pair and its trained
//! `speal-micro` blob: the source turned by a half turn about z is registered by the hypothesis
//! that turns it back, and the composed transform maps the turned source as the ground truth
//! says.

use speal_core::heading::turn_about_z;
use speal_core::workspace::{MICRO_CAPACITY, workspace_bytes};
use speal_core::{Model, Options, register, register_headings};
use speal_exporter::geometry::{self, Matrix4};
use speal_host_tests::firmware::{self, CModel, points};

type Point = [f32; 3];

/// 3DMatch's registration thresholds (facts §6.6): 15°, 0.3 m.
fn registered(t: &[[f32; 4]; 4], gt: &Matrix4) -> (f64, f64, bool) {
    let t = geometry::from_f32(t);
    let (rre, rte) = (geometry::rre_deg(&t, gt), geometry::rte_m(&t, gt));
    (rre, rte, rre < 15.0 && rte < 0.3)
}

#[test]
fn a_half_turned_source_is_registered_by_the_turn_back() {
    let blob = firmware::blob();
    let model = Model::open(blob.as_slice()).unwrap();
    let gt = geometry::read_transform(&firmware::path("gt.txt")).unwrap();
    let (src, reference) = (points("src.f32"), points("ref.f32"));
    let cap = MICRO_CAPACITY;
    let mut arena = vec![0u64; workspace_bytes(model.config(), &cap).div_ceil(8)];
    let arena: &mut [u8] = bytemuck::cast_slice_mut(&mut arena);

    // The pair as given registers (the blob was trained on it).
    let t0 = register(&model, &cap, arena, &src, &reference, Options::default())
        .unwrap()
        .transform;
    let (rre0, rte0, ok0) = registered(&t0, &gt);
    assert!(ok0, "the pair as given: RRE {rre0}°, RTE {rte0} m");

    // The source turned by 180° about z; its ground truth is gt · R_z(−180°).
    let half = std::f32::consts::PI;
    let mut turned_src = vec![[0.0; 3]; src.len()];
    turn_about_z(&src, half, &mut turned_src).unwrap();
    let back = geometry::axis_angle([0.0, 0.0, 1.0], -std::f64::consts::PI, [0.0; 3]);
    let gt_turned = geometry::compose(&gt, &back);

    let mut scratch = vec![[0.0; 3]; src.len()];
    let (out, heading) = register_headings(
        &model,
        &cap,
        arena,
        &mut scratch,
        &turned_src,
        &reference,
        Options::default(),
        4,
    )
    .unwrap();
    assert_eq!(heading.hypothesis, 2, "{heading:?}");
    let (rre, rte, ok) = registered(&out.transform, &gt_turned);
    assert!(ok, "heading search: RRE {rre}°, RTE {rte} m");
    println!(
        "as given: RRE {rre0:.3}°, RTE {rte0:.4} m; half-turned with 4 headings: RRE {rre:.3}°, \
         RTE {rte:.4} m, {} inliers",
        out.inliers
    );

    // One heading is the plain call, bit for bit.
    let (one, h) = register_headings(
        &model,
        &cap,
        arena,
        &mut [],
        &src,
        &reference,
        Options::default(),
        1,
    )
    .unwrap();
    assert_eq!((one.transform, h.hypothesis), (t0, 0));
}

/// The same search through the C ABI's `speal_register_headings`: the same transform and turn
/// as the library's, and a null scratch refused when there is more than one heading.
#[test]
#[allow(unsafe_code)]
fn the_c_abi_searches_the_same_headings() {
    use speal_core::capi::{SpealCapacity, SpealResult, speal_register_headings};
    let blob = firmware::blob();
    let bytes = blob.as_slice();
    let handle = CModel::open(bytes);
    let model = handle.model;
    let opened = Model::open(bytes).unwrap();
    let (src, reference) = (points("src.f32"), points("ref.f32"));
    let mut turned_src = vec![[0.0; 3]; src.len()];
    turn_about_z(&src, std::f32::consts::PI, &mut turned_src).unwrap();
    let c = MICRO_CAPACITY;
    let cap = SpealCapacity::from(c);
    let mut arena = vec![0u64; workspace_bytes(opened.config(), &c).div_ceil(8)];
    let (want, heading) = {
        let mut scratch = vec![[0.0; 3]; src.len()];
        let (out, h) = register_headings(
            &opened,
            &c,
            bytemuck::cast_slice_mut(&mut arena),
            &mut scratch,
            &turned_src,
            &reference,
            Options::default(),
            4,
        )
        .unwrap();
        (out.transform, h)
    };
    let flat = |p: &[Point]| -> Vec<f32> { p.iter().flatten().copied().collect() };
    let (s, r) = (flat(&turned_src), flat(&reference));
    let mut scratch = vec![0.0f32; s.len()];
    let mut result = SpealResult {
        transform: [f32::NAN; 16],
        inliers: 0,
        num_correspondences: 0,
        num_coarse: 0,
        num_skeleton: 0,
    };
    let mut turn = f32::NAN;
    let call = |scratch: *mut f32, result: &mut SpealResult, turn: &mut f32, arena: &mut [u64]| {
        // SAFETY: every buffer is live, sized as passed and unaliased; no outputs requested.
        unsafe {
            speal_register_headings(
                model,
                &cap,
                arena.as_mut_ptr().cast(),
                arena.len() * 8,
                scratch,
                s.as_ptr(),
                turned_src.len(),
                r.as_ptr(),
                reference.len(),
                4,
                std::ptr::null(),
                result,
                turn,
            )
        }
    };
    assert_eq!(
        call(scratch.as_mut_ptr(), &mut result, &mut turn, &mut arena),
        0
    );
    assert_eq!(turn, heading.angle);
    let got: Vec<f32> = result.transform.to_vec();
    assert_eq!(got, want.iter().flatten().copied().collect::<Vec<_>>());
    // Without scratch the search is refused (SPEAL_ERR_NULL_ARGUMENT).
    assert_eq!(
        call(std::ptr::null_mut(), &mut result, &mut turn, &mut arena),
        30
    );
}
