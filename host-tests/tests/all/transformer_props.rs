//! Core SEM and Skeleton-Aware GeoTransformer against the burn reference (spec §2–§3) on random
//! layouts, weights and clouds — with the skeleton branch on or off, duplicate positions
//! included — in the exact and the tabulated embedding mode; SEM invariants; degenerate input.
//!
//! Like is compared with like: the discrete choices (angular and skeleton neighbours) come from
//! the same `transformer::geometry` helpers in both implementations, with exact ties broken by
//! index, so duplicated superpoints decide the same way. The two SEMs are compared with each
//! other; the reference transformer is then fed core's skeleton points and skeletal features,
//! bit for bit, because GeoTransformer's expanded distance is cancellation noise near a point's
//! own position and an ulp of a skeleton coordinate moves it (facts §8 item 22). The SEM's last
//! layer is drawn large enough that skeleton points spread out rather than collapse onto the
//! centroid.

use proptest::prelude::*;
use speal_core::error::{CloudId, Shortage};
use speal_core::input::Point;
use speal_core::tensor::DType;
use speal_core::transformer::{self, CloudInput, EmbeddingMode, Observed, plan};
use speal_core::workspace::{Capacity, Carver};
use speal_core::{Error, Model, ModelConfig, skeleton};
use speal_exporter::blob::{AlignedBytes, SplitMix64, blob_from_fn};
use speal_exporter::import::StateDict;
use speal_host_tests::{arb_config, random_state};
use speal_testkit::Tol;
use speal_trainer::reference::burn::tensor::{Tensor, TensorData as Data};
use speal_trainer::reference::{CoarseHead, plain_device};

/// Element-wise tolerance |a − b| ≤ TOL·max(1, |b|): the documented bound of both modes.
const TOL: f32 = 1e-4;

/// `n` points in a box of `extent` metres, every `dup`-th a copy of an earlier point, and
/// `[n, c]` features.
fn cloud(n: usize, c: usize, extent: f32, dup: usize, seed: u64) -> (Vec<Point>, Vec<f32>) {
    let mut rng = SplitMix64(seed);
    let mut points: Vec<Point> = Vec::with_capacity(n);
    for i in 0..n {
        if dup > 0 && i > 0 && i % dup == 0 {
            let j = (rng.next_f32().abs() * i as f32) as usize % i;
            points.push(points[j]);
        } else {
            points.push([
                extent * rng.next_f32(),
                extent * rng.next_f32(),
                0.2 * extent * rng.next_f32(),
            ]);
        }
    }
    let feats = (0..n * c).map(|_| 0.5 + 0.5 * rng.next_f32()).collect();
    (points, feats)
}

/// One cloud's SEM output: skeleton points, radii, convex weights, skeletal features.
type SkeletonOut = (Vec<Point>, Vec<f32>, Vec<f32>, Vec<f32>);

struct CoreRun {
    /// Per cloud: in_proj, every layer, out_proj (raw), normalised features.
    observed: Vec<(Observed, CloudId, Vec<f32>)>,
    feats: [Vec<f32>; 2],
    skeleton: Option<[SkeletonOut; 2]>,
}

fn run_core(
    config: &ModelConfig,
    model: &Model<'_>,
    clouds: [(&[Point], &[f32]); 2],
    mode: EmbeddingMode,
) -> Result<CoreRun, Error> {
    let n = clouds[0].0.len().max(clouds[1].0.len()) as u32;
    let cap = Capacity::for_points(n.max(1));
    let bytes = skeleton::plan::bytes(config, &cap) + plan::bytes(config, &cap);
    let mut arena = vec![0u64; bytes / 8 + 1];
    let mut carver = Carver::new(bytemuck::cast_slice_mut(&mut arena)).unwrap();
    let inputs = clouds.map(|(points, feats)| CloudInput { points, feats });
    let w = model.weights();
    let sk = skeleton::extract(config, &cap, w.sem.as_ref(), inputs, &mut carver)?;
    let skeleton = sk.as_ref().map(|s| {
        s.map(|c| {
            (
                c.points.to_vec(),
                c.radii.to_vec(),
                c.weights.to_vec(),
                c.feats.to_vec(),
            )
        })
    });
    let mut observed = Vec::new();
    let out = transformer::forward(
        config,
        &cap,
        &w.transformer,
        mode,
        inputs,
        sk.as_ref(),
        &mut carver,
        |what, cloud, x, _| observed.push((what, cloud, x.to_vec())),
    )?;
    assert_eq!(
        carver.offset(),
        bytes,
        "SEM and transformer take exactly their plan"
    );
    Ok(CoreRun {
        observed,
        feats: out.map(|o| o.feats.to_vec()),
        skeleton,
    })
}

fn values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.clone().try_into_vec_as::<f32>().unwrap()
}

/// Core against reference within `TOL` ([`Tol::scaled`]).
fn close(name: &str, got: &[f32], want: &[f32]) -> Result<(), TestCaseError> {
    speal_testkit::check(name, got, want, Tol::scaled(TOL.into()))?;
    Ok(())
}

fn blob_of(config: &ModelConfig, state: &StateDict) -> AlignedBytes {
    let bytes = blob_from_fn(config, DType::F32, |name, _| {
        state.get(name).unwrap().values.clone()
    })
    .unwrap();
    AlignedBytes::copy_from(&bytes)
}

/// SEM invariants (spec §2) on core's output: columns of W are convex weights, S = WᵀP̂ lies in
/// the hull of the superpoints (checked as that convex combination, and inside their bounding
/// box), radii are non-negative and at most the largest superpoint-to-skeleton distance.
fn check_sem(points: &[Point], s: &SkeletonOut) -> Result<(), TestCaseError> {
    let (skel, radii, w, _) = s;
    let n = points.len();
    let ns = skel.len();
    prop_assert_eq!(w.len(), n * ns);
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    for j in 0..ns {
        let col: Vec<f32> = (0..n).map(|i| w[i * ns + j]).collect();
        prop_assert!(col.iter().all(|&x| x >= 0.0));
        let sum: f64 = col.iter().map(|&x| x as f64).sum();
        prop_assert!((sum - 1.0).abs() <= 1e-5, "column {} sums to {}", j, sum);
        for a in 0..3 {
            let comb: f64 = (0..n).map(|i| col[i] as f64 * points[i][a] as f64).sum();
            let scale = (hi[a] - lo[a]).abs().max(1.0) as f64;
            prop_assert!((skel[j][a] as f64 - comb).abs() <= 1e-5 * scale);
            let slack = 1e-5 * scale as f32;
            prop_assert!(skel[j][a] >= lo[a] - slack && skel[j][a] <= hi[a] + slack);
        }
        let far = points
            .iter()
            .map(|p| speal_core::transformer::geometry::distance(p, &skel[j]))
            .fold(0.0f32, f32::max);
        prop_assert!(radii[j] >= 0.0 && radii[j] <= far * (1.0 + 1e-5) + 1e-6);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn core_matches_reference(
        mut config in arb_config(),
        sizes in (0usize..12, 0usize..12),
        extent in prop::sample::select(vec![2.0f32, 20.0, 150.0]),
        dup in prop::sample::select(vec![0usize, 3, 5]),
        seed in 0u64..1000,
    ) {
        // LayerNorm over a handful of channels is a sign function in disguise (two channels
        // normalise to ±1): its output is ill-conditioned and no two f32 implementations agree
        // on it. The test keeps every normalised width at 8 or more (real models: 32 and up).
        let t = &mut config.transformer;
        if t.hidden_dim < 8 {
            t.hidden_dim = 8 * t.num_heads as u16;
        }
        if config.has_skeleton() {
            config.skeleton.mlp_hidden = [16, 8];
        }
        let c = config.coarse_channels();
        let least = (config.transformer.angle_k as usize + 1).max(config.skeleton.num_skeleton as usize);
        let (nr, ns) = (least + sizes.0, least + sizes.1);
        let (pr, fr) = cloud(nr, c, extent, dup, seed);
        let (ps, fs) = cloud(ns, c, extent, dup, seed + 1);
        let state = random_state(&config, seed, 4.0);
        let blob = blob_of(&config, &state);
        let model = Model::open(blob.as_slice()).unwrap();
        let device = plain_device();
        let head = CoarseHead::load(&config, &state, &device).unwrap();
        let t = |v: &[f32], n| Tensor::<2>::from_data(Data::new(v.to_vec(), [n, c]), &device);
        let want = head.forward(&pr, t(&fr, nr), &ps, t(&fs, ns)).unwrap();
        for mode in [EmbeddingMode::Exact, EmbeddingMode::Tabulated] {
            let got = run_core(&config, &model, [(&pr, &fr), (&ps, &fs)], mode).unwrap();
            // The reference transformer on core's tokens and token features.
            let tokens: Vec<(Vec<Point>, Tensor<2>)> = [(&pr, &fr), (&ps, &fs)]
                .into_iter()
                .enumerate()
                .map(|(k, (p, f))| {
                    let mut y = p.to_vec();
                    let mut x = f.to_vec();
                    if let Some(sk) = &got.skeleton {
                        y.extend(&sk[k].0);
                        x.extend(&sk[k].3);
                    }
                    let rows = y.len();
                    (y, Tensor::<2>::from_data(Data::new(x, [rows, c]), &device))
                })
                .collect();
            let tw = head.transformer.forward([
                (&tokens[0].0, tokens[0].1.clone(), nr),
                (&tokens[1].0, tokens[1].1.clone(), ns),
            ]).unwrap();
            for (k, (w, pts)) in [(&want.ref_, &pr), (&want.src, &ps)].into_iter().enumerate() {
                let side = ["ref", "src"][k];
                if let Some(sk) = &got.skeleton {
                    let ws = w.skeleton.as_ref().unwrap();
                    let flat: Vec<f32> = sk[k].0.iter().flatten().copied().collect();
                    close(&format!("{side} skeleton points"), &flat, &values(&ws.points))?;
                    close(&format!("{side} radii"), &sk[k].1, &values(&ws.radii))?;
                    close(&format!("{side} weights"), &sk[k].2, &values(&ws.weights))?;
                    check_sem(pts, &sk[k])?;
                }
                let cloud = [CloudId::Ref, CloudId::Src][k];
                let w = &tw[k];
                let mine = |what: Observed| {
                    got.observed.iter().find(|(o, c, _)| *o == what && *c == cloud).unwrap().2.clone()
                };
                close(&format!("{mode:?} {side} in_proj"), &mine(Observed::InProj), &values(&w.in_proj))?;
                for (i, layer) in w.layers.iter().enumerate() {
                    close(&format!("{mode:?} {side} layer {i}"), &mine(Observed::Layer(i as u8)), &values(layer))?;
                }
                close(&format!("{mode:?} {side} out_proj"), &mine(Observed::OutProj), &values(&w.feats_raw))?;
                close(&format!("{mode:?} {side} feats"), &got.feats[k], &values(&w.feats))?;
            }
        }
    }
}

/// Fewer superpoints than N_s (skeleton models) or than angle_k + 1 is a typed error naming the
/// cloud; the SEM refuses before computing anything.
#[test]
fn too_few_superpoints_for_the_skeleton_is_a_typed_error() {
    let config = speal_core::Preset::SpealKittiSmall.config();
    let ns = config.skeleton.num_skeleton as usize;
    let c = config.coarse_channels();
    let state = random_state(&config, 3, 4.0);
    let blob = blob_of(&config, &state);
    let model = Model::open(blob.as_slice()).unwrap();
    let (pr, fr) = cloud(ns + 4, c, 20.0, 0, 1);
    for n in [0, 3, ns - 1] {
        let (ps, fs) = cloud(n, c, 20.0, 0, 2);
        let r = run_core(
            &config,
            &model,
            [(&pr, &fr), (&ps, &fs)],
            EmbeddingMode::Tabulated,
        );
        assert_eq!(
            r.err(),
            Some(Error::TooFewPoints {
                cloud: CloudId::Src,
                what: Shortage::Superpoints,
                needed: ns as u32,
                found: n as u32
            })
        );
    }
}

/// A non-finite superpoint is refused with its index.
#[test]
fn non_finite_superpoint_is_a_typed_error() {
    let config = speal_core::Preset::SpealKittiSmall.config();
    let c = config.coarse_channels();
    let state = random_state(&config, 4, 4.0);
    let blob = blob_of(&config, &state);
    let model = Model::open(blob.as_slice()).unwrap();
    let (mut pr, fr) = cloud(40, c, 20.0, 0, 1);
    let (ps, fs) = cloud(40, c, 20.0, 0, 2);
    pr[7][1] = f32::NAN;
    let r = run_core(
        &config,
        &model,
        [(&pr, &fr), (&ps, &fs)],
        EmbeddingMode::Exact,
    );
    assert_eq!(
        r.err(),
        Some(Error::NonFiniteCoordinate {
            cloud: CloudId::Ref,
            index: 7
        })
    );
}
