//! End to end: `speal_core::register` from raw clouds.
//!
//! * Golden: the official node correspondences are recovered as a set (nodes matched by
//!   coordinates, since grid subsampling orders voxels differently), ≥ 95 %, and the official
//!   `estimated_transform` (see the test for how a tie upstream is told apart).
//! * Translated copy: a real 3DMatch fragment against itself shifted by a multiple of the
//!   coarsest voxel size, random weights (the official initialisation of the 3DMatch golden
//!   case), with the skeleton branch off and on: the transform recovers the shift within 5 mm
//!   and 0.2°, and with skeletons CDS contributes skeletal correspondences that the shift
//!   maps onto each other.

use speal_core::input::Point;
use speal_core::tensor::DType;
use speal_core::workspace::{Capacity, workspace_bytes};
use speal_core::{Model, ModelConfig, Options, Preset, register};
use speal_exporter::blob::{AlignedBytes, SplitMix64, blob_from_fn};
use speal_exporter::import::read_safetensors;
use speal_host_tests::golden::Golden;
use speal_host_tests::{golden_blob, golden_config, shared_dir};
use speal_testkit::{Tol, check};

/// Element-wise tolerance of continuous results, as every reference test of the suite.
const TOL: f64 = 1e-4;

fn points(flat: &[f32]) -> Vec<Point> {
    flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

fn arena_for(config: &ModelConfig, cap: &Capacity) -> Vec<u64> {
    vec![0u64; workspace_bytes(config, cap) / 8 + 1]
}

/// `register(src, ref)` with the default options in `arena`.
fn run<'w>(
    model: &Model<'_>,
    cap: &Capacity,
    arena: &'w mut [u64],
    src: &[Point],
    reference: &[Point],
) -> Result<speal_core::RegisterOutput<'w>, speal_core::Error> {
    let bytes = bytemuck::cast_slice_mut(arena);
    register(model, cap, bytes, src, reference, Options::default())
}

/// Index of the golden node at (bitwise or nearly) the same position as `p`.
fn golden_node(nodes: &[Point], p: &Point) -> Option<usize> {
    nodes
        .iter()
        .position(|q| (0..3).all(|a| (q[a] - p[a]).abs() <= 1e-5 * p[a].abs().max(1.0)))
}

#[test]
fn golden_node_correspondences_from_raw_input() {
    for case in ["geotransformer_kitti_small", "geotransformer_3dmatch_small"] {
        let config = golden_config(case);
        let blob = golden_blob(case);
        let model = Model::open(blob.as_slice()).unwrap();
        let g = Golden::case(case);
        let inputs = g.npz("inputs");
        let r = points(inputs.get("ref_points_raw").f32());
        let s = points(inputs.get("src_points_raw").f32());
        let cap = Capacity::for_points(r.len().max(s.len()) as u32);
        let mut arena = arena_for(&config, &cap);
        let out = run(&model, &cap, &mut arena, &s, &r).unwrap();
        let last = config.num_stages() - 1;
        let nodes = points(inputs.get(&format!("points_{last}")).f32());
        let n_ref = inputs.get(&format!("lengths_{last}")).i64()[0] as usize;
        let (g_ref, g_src) = nodes.split_at(n_ref);
        let coarse = g.npz("coarse");
        let want: Vec<(i64, i64)> = coarse
            .get("ref_node_corr_indices")
            .i64()
            .iter()
            .zip(coarse.get("src_node_corr_indices").i64())
            .map(|(&a, &b)| (a, b))
            .collect();
        let [cr, cs] = out.clouds;
        let got: Vec<(i64, i64)> = (0..out.coarse.len())
            .map(|p| {
                let c = out.coarse.get(p).unwrap();
                let a =
                    golden_node(g_ref, &cr.nodes[c.ref_index as usize]).map_or(-1, |x| x as i64);
                let b =
                    golden_node(g_src, &cs.nodes[c.src_index as usize]).map_or(-1, |x| x as i64);
                (a, b)
            })
            .collect();
        assert_eq!(got.len(), want.len(), "{case}: correspondence count");
        let agree = got.iter().filter(|p| want.contains(p)).count();
        println!(
            "{case}: {agree}/{} node correspondences as a set; {} dense correspondences, {} inliers",
            want.len(),
            out.correspondences.scores.len(),
            out.inliers
        );
        assert!(
            agree * 100 >= want.len() * 95,
            "{case}: only {agree}/{} node correspondences agree",
            want.len()
        );
        // The transform, compared by what it does: the images of the source points. Where the
        // dense correspondences are the official ones (same count), within `TOL`·max(1, |x|);
        // where a tie upstream changed them (the raw pyramid's neighbour rows at exact ties,
        // see `pyramid_golden`), the official estimate must be exactly as good on the engine's
        // own correspondences (LGR's criterion, facts §5.5: inliers within the acceptance
        // radius) — the two estimates part at a tie of that criterion, nothing else.
        let official = g.npz("fine");
        let t_want = official.get("estimated_transform").f32();
        let t_got: Vec<f32> = out.transform.iter().flatten().copied().collect();
        let image = |t: &[f32], p: &Point| -> [f64; 3] {
            std::array::from_fn(|a| {
                (0..3)
                    .map(|c| f64::from(t[a * 4 + c]) * f64::from(p[c]))
                    .sum::<f64>()
                    + f64::from(t[a * 4 + 3])
            })
        };
        let images = |t: &[f32]| -> Vec<f64> { s.iter().flat_map(|p| image(t, p)).collect() };
        let radius = f64::from(config.registration.acceptance_radius);
        let c = &out.correspondences;
        let inliers = |t: &[f32]| {
            c.ref_points
                .iter()
                .zip(c.src_points)
                .filter(|(x, y)| {
                    let m = image(t, y);
                    (0..3)
                        .map(|a| (f64::from(x[a]) - m[a]).powi(2))
                        .sum::<f64>()
                        < radius * radius
                })
                .count()
        };
        let (mine, theirs) = (inliers(&t_got), inliers(t_want));
        let official_count = official.get("corr_scores").f32().len();
        let same = check("images", &images(&t_got), &images(t_want), Tol::scaled(TOL));
        println!(
            "{case}: {} dense correspondences (official {official_count}); transform images {}; \
             inliers on the engine's correspondences: engine {mine}, official estimate {theirs}",
            c.scores.len(),
            match &same {
                Ok(w) => format!("within {w:.1e}"),
                Err(m) => m.to_string(),
            }
        );
        if c.scores.len() == official_count {
            assert!(same.is_ok(), "{case}: {}", same.unwrap_err());
        } else {
            assert_eq!(
                mine, theirs,
                "{case}: the estimates differ beyond a tie of the inlier count"
            );
        }
    }
}

/// The official random initialisation of the 3DMatch golden case (KPConv kernel points
/// included, which plain random numbers would put outside every kernel radius), and for the
/// tensors it lacks (the skeleton branch) [`SplitMix64::scaled_values`].
fn random_blob(config: &ModelConfig, seed: u64) -> AlignedBytes {
    let g = Golden::case("geotransformer_3dmatch_small");
    let sd = read_safetensors(&g.dir.join("model.safetensors")).unwrap();
    let mut rng = SplitMix64(seed);
    let bytes = blob_from_fn(config, DType::F32, |name, shape| match sd.get(name) {
        Some(t) => t.values.clone(),
        None => rng.scaled_values(name, shape),
    })
    .unwrap();
    AlignedBytes::copy_from(&bytes)
}

fn translated_copy(config: ModelConfig, name: &str) {
    let path =
        shared_dir().join("data/3dmatch/fragments_2p5cm/7-scenes-redkitchen/cloud_bin_0.npy");
    let r = speal_exporter::cloud::read_cloud(&path).unwrap().points;
    let v = config.backbone.init_voxel_size * (1u32 << (config.num_stages() - 1)) as f32;
    let shift = [2.0 * v, -v, 3.0 * v];
    let s: Vec<Point> = r
        .iter()
        .map(|p| [p[0] - shift[0], p[1] - shift[1], p[2] - shift[2]])
        .collect();
    let blob = random_blob(&config, 5);
    let model = Model::open(blob.as_slice()).unwrap();
    let cap = Capacity::for_points(r.len() as u32);
    let mut arena = arena_for(&config, &cap);
    let out = run(&model, &cap, &mut arena, &s, &r).unwrap();
    let t = out.transform;
    let te: Vec<f32> = (0..3).map(|a| t[a][3] - shift[a]).collect();
    let rte = (te[0] * te[0] + te[1] * te[1] + te[2] * te[2]).sqrt();
    let trace = t[0][0] + t[1][1] + t[2][2];
    let rre = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    println!(
        "{name}: RTE {:.2} mm, RRE {rre:.4}°, {} correspondences, {} inliers, {} skeleton entries",
        rte * 1e3,
        out.correspondences.scores.len(),
        out.inliers,
        out.coarse.len() - out.coarse.num_superpoint
    );
    assert!(rte < 5e-3, "{name}: translation error {rte} m");
    assert!(rre < 0.2, "{name}: rotation error {rre}°");
    // With a skeleton branch, CDS (spec §4) must contribute skeletal correspondences, and each
    // must pair skeleton points that the shift maps onto each other (within the model's
    // acceptance radius: the skeletons of a shifted copy are the shifted skeletons).
    let c = &out.coarse;
    if config.has_skeleton() {
        let [sr, ss] = [&out.clouds[0], &out.clouds[1]].map(|cl| cl.skeleton.expect("skeleton"));
        assert!(
            c.len() > c.num_superpoint,
            "{name}: no skeletal correspondence"
        );
        let radius = config.registration.acceptance_radius;
        for p in c.num_superpoint..c.len() {
            let (a, b) = (
                sr.points[c.ref_index[p] as usize],
                ss.points[c.src_index[p] as usize],
            );
            let d = (0..3)
                .map(|k| (a[k] - (b[k] + shift[k])).powi(2))
                .sum::<f32>()
                .sqrt();
            assert!(
                d < radius,
                "{name}: skeletal correspondence {p} ({} ↔ {}) is {d} m off",
                c.ref_index[p],
                c.src_index[p]
            );
        }
    } else {
        assert_eq!(
            c.len(),
            c.num_superpoint,
            "{name}: skeletal entries without a skeleton"
        );
    }
}

#[test]
fn translated_copy_recovers_the_shift() {
    translated_copy(
        Preset::GeoTransformer3DMatchSmall.config(),
        "geotransformer-3dmatch-small",
    );
}

#[test]
fn translated_copy_recovers_the_shift_with_skeletons() {
    let mut c = Preset::GeoTransformer3DMatchSmall.config();
    let v = c.backbone.init_voxel_size * (1u32 << (c.num_stages() - 1)) as f32;
    c.skeleton.num_skeleton = 16;
    c.skeleton.k_s = 3;
    c.skeleton.sigma_d = c.transformer.sigma_d;
    c.skeleton.sigma_a = c.transformer.sigma_a;
    c.skeleton.mlp_hidden = [32, 16];
    c.skeleton.num_correspondences = 16;
    c.skeleton.num_kept = 8;
    c.skeleton.spectral_tau = v;
    c.validate().unwrap();
    translated_copy(c, "3dmatch-small with 16 skeleton points");
}

/// Weights that are not finite give a typed error from the first stage that sees the
/// features, never NaN results: the coarse head's output projection (superpoint features),
/// then the last decoder layer (fine features only).
#[test]
fn non_finite_weights_give_a_typed_error() {
    let config = Preset::GeoTransformer3DMatchSmall.config();
    let g = Golden::case("geotransformer_3dmatch_small");
    let sd = read_safetensors(&g.dir.join("model.safetensors")).unwrap();
    let path =
        shared_dir().join("data/3dmatch/fragments_2p5cm/7-scenes-redkitchen/cloud_bin_0.npy");
    let r = speal_exporter::cloud::read_cloud(&path).unwrap().points;
    let s: Vec<Point> = r.iter().map(|p| [p[0] + 0.3, p[1], p[2]]).collect();
    let cap = Capacity::for_points(r.len() as u32);
    let mut arena = arena_for(&config, &cap);
    for (poisoned, value) in [
        ("transformer.out_proj.weight", f32::NAN),
        ("backbone.decoder2.mlp.weight", f32::INFINITY),
    ] {
        let bytes = blob_from_fn(&config, DType::F32, |name, _| {
            let mut v = sd.get(name).unwrap().values.clone();
            if name == poisoned {
                v[3] = value;
            }
            v
        })
        .unwrap();
        let blob = AlignedBytes::copy_from(&bytes);
        let model = Model::open(blob.as_slice()).unwrap();
        let err = run(&model, &cap, &mut arena, &s, &r)
            .map(|o| o.transform)
            .unwrap_err();
        assert_eq!(
            err,
            speal_core::Error::NonFiniteFeature {
                cloud: speal_core::error::CloudId::Ref
            },
            "{poisoned}"
        );
        assert_eq!(err.code(), 26);
    }
}
