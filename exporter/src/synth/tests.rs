//! Tests of the generator: determinism, split disjointness, statistics against the ranges
//! documented in the README, sensor noise against the models' formulas, and that the
//! manifests' transforms align their clouds.

use std::collections::BTreeSet;
use std::ops::RangeInclusive;
use std::sync::OnceLock;

use nalgebra::SymmetricEigen;

use super::raycast::{Heightfield, Prim, Shape};
use super::*;
use crate::geometry::{self, IDENTITY};

/// Documented point counts per cloud (README, "Statistics").
const LIDAR_POINTS: RangeInclusive<usize> = 5_000..=35_000;
const STEREO_POINTS: RangeInclusive<usize> = 2_000..=30_000;
const ALS_POINTS: RangeInclusive<usize> = 2_000..=15_000;
const ULS_POINTS: RangeInclusive<usize> = 8_000..=40_000;
/// Documented density ratios (denser source over sparser, in a common region).
const CS_DENSITY: RangeInclusive<f64> = 1.5..=10.0;
const FOREST_DENSITY: RangeInclusive<f64> = 2.0..=10.0;

/// Two pairs of the test split per setting, generated once.
fn pairs(setting: Setting) -> &'static [Pair] {
    static CACHE: [OnceLock<Vec<Pair>>; 3] = [OnceLock::new(), OnceLock::new(), OnceLock::new()];
    CACHE[setting as usize].get_or_init(|| {
        (0..2u64)
            .into_par_iter()
            .map(|i| generate_pair(setting, scene_seed(setting, Split::Test, 7, i)))
            .collect()
    })
}

fn moved(points: &[[f32; 3]], t: &Matrix4) -> Vec<[f32; 3]> {
    points.iter().map(|&p| geometry::apply_f32(t, p)).collect()
}

/// The points more than 0.4 m above the lowest point of their 2 m × 2 m column.
fn above_ground(points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let cell = |p: &[f32; 3]| ((p[0] / 2.0).floor() as i64, (p[1] / 2.0).floor() as i64);
    let mut low = std::collections::BTreeMap::new();
    for p in points {
        let e = low.entry(cell(p)).or_insert(f32::INFINITY);
        *e = e.min(p[2]);
    }
    points
        .iter()
        .filter(|p| p[2] > low[&cell(p)] + 0.4)
        .copied()
        .collect()
}

/// Inside the forward camera's frustum (camera body frame), 3–30 m ahead.
fn in_frustum(q: &[f32; 3], far: f32) -> bool {
    let cam = stereo::StereoCamera::kitti();
    let tx = cam.width as f32 / 2.0 / cam.focal as f32;
    let tz = cam.height as f32 / 2.0 / cam.focal as f32;
    q[0] > 3.0 && q[0] < far && q[1].abs() < q[0] * tx && q[2].abs() < q[0] * tz
}

/// How well `t` aligns the pair: the fraction of the sparser side's above-ground points with
/// a point of the other cloud within `r`. The ground is left out (it lines up at the identity
/// too), except in `forest`, whose frames differ by a random offset and turn, and whose
/// ground under the crowns is the part that both seasons share. For `kitti-cs` the query is the LiDAR points inside the camera's frustum 3–20 m ahead
/// (where the stereo depth noise stays below 15 cm), against the stereo cloud with its
/// recorded scale error undone.
fn aligned(setting: Setting, pair: &Pair, t: &Matrix4) -> f64 {
    aligned_count(setting, pair, t).0
}

/// [`aligned`] and the number of query points.
fn aligned_count(setting: Setting, pair: &Pair, t: &Matrix4) -> (f64, usize) {
    let f =
        |q: &[[f32; 3]], target: &[[f32; 3]], r| (voxel::fraction_within(q, target, r), q.len());
    match setting {
        Setting::Kitti => f(
            &moved(&above_ground(&pair.source), t),
            &above_ground(&pair.reference),
            0.5,
        ),
        Setting::KittiCs => {
            let inv = geometry::inverse(t);
            let query: Vec<[f32; 3]> = above_ground(&pair.reference)
                .into_iter()
                .filter(|&q| in_frustum(&geometry::apply_f32(&inv, q), 20.0))
                .collect();
            let scale = pair.extra["src_scale"].as_f64().unwrap() as f32;
            let unscaled: Vec<[f32; 3]> =
                pair.source.iter().map(|p| p.map(|v| v / scale)).collect();
            f(&query, &moved(&unscaled, t), 0.25)
        }
        Setting::Forest => {
            let inv = geometry::inverse(t);
            f(&moved(&pair.reference, &inv), &pair.source, 0.5)
        }
    }
}

/// `t` followed by a rotation of `yaw_deg` about z and a shift of `shift` metres along x.
fn perturbed(t: &Matrix4, yaw_deg: f64, shift: f64) -> Matrix4 {
    let (s, c) = yaw_deg.to_radians().sin_cos();
    let d = [
        [c, -s, 0.0, shift],
        [s, c, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    geometry::compose(&d, t)
}

/// Residual standard deviation and unit normal of the least-squares plane through `points`.
fn plane_fit(points: &[[f64; 3]]) -> (f64, V3) {
    let n = points.len() as f64;
    let c = points.iter().fold(V3::zeros(), |a, p| a + V3::from(*p)) / n;
    let cov = points.iter().fold(nalgebra::Matrix3::zeros(), |a, p| {
        let d = V3::from(*p) - c;
        a + d * d.transpose()
    }) / n;
    let eig = SymmetricEigen::new(cov);
    let k = eig.eigenvalues.imin();
    (
        eig.eigenvalues[k].max(0.0).sqrt(),
        eig.eigenvectors.column(k).into_owned(),
    )
}

use raycast::V3;

#[test]
fn splits_never_share_a_scene() {
    for setting in Setting::ALL {
        let mut seen: Vec<BTreeSet<u64>> = Vec::new();
        for split in Split::ALL {
            let mut set = BTreeSet::new();
            for seed in 0..4 {
                for i in 0..500 {
                    assert!(
                        set.insert(scene_seed(setting, split, seed, i)),
                        "repeated seed"
                    );
                }
            }
            for other in &seen {
                assert!(
                    set.is_disjoint(other),
                    "{setting:?} {split:?} shares a scene"
                );
            }
            seen.push(set);
        }
    }
    let a = scene_seed(Setting::Kitti, Split::Train, 0, 0);
    assert_ne!(a, scene_seed(Setting::Forest, Split::Train, 0, 0));
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for sub in [dir.to_path_buf(), dir.join("clouds")] {
        let mut names: Vec<_> = std::fs::read_dir(&sub)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.is_file())
            .collect();
        names.sort();
        for p in names {
            out.push((
                p.strip_prefix(dir).unwrap().display().to_string(),
                std::fs::read(&p).unwrap(),
            ));
        }
    }
    out
}

#[test]
fn same_arguments_same_bytes_for_any_thread_count() {
    let opts = Options {
        setting: Setting::Forest,
        split: Split::Val,
        pairs: 2,
        seed: 3,
    };
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    one.install(|| write_dataset(&opts, a.path(), &|| {}))
        .unwrap();
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    two.install(|| write_dataset(&opts, b.path(), &|| {}))
        .unwrap();
    let (fa, fb) = (files(a.path()), files(b.path()));
    assert_eq!(fa.len(), 5, "manifest and four clouds");
    assert!(fa == fb, "same arguments gave different files");
    write_dataset(&Options { seed: 4, ..opts }, c.path(), &|| {}).unwrap();
    let fc = files(c.path());
    for ((name, x), (_, y)) in fa.iter().zip(&fc) {
        assert_ne!(x, y, "{name} did not change with the seed");
    }
    // The road settings, pair by pair.
    for setting in [Setting::Kitti, Setting::KittiCs] {
        let again = generate_pair(setting, scene_seed(setting, Split::Test, 7, 0));
        let first = &pairs(setting)[0];
        assert!(again.reference == first.reference && again.source == first.source);
        assert_eq!(again.transform, first.transform);
    }
}

#[test]
fn counts_and_densities_in_documented_ranges() {
    for p in pairs(Setting::Kitti) {
        assert!(
            LIDAR_POINTS.contains(&p.reference.len()),
            "{}",
            p.reference.len()
        );
        assert!(LIDAR_POINTS.contains(&p.source.len()), "{}", p.source.len());
        let d = p.extra["distance_m"].as_f64().unwrap();
        assert!(
            (KITTI_DISTANCE.0 - 0.5..=KITTI_DISTANCE.1 + 0.5).contains(&d),
            "{d}"
        );
        assert!((d - geometry::rte_m(&p.transform, &IDENTITY)).abs() < 1e-3);
    }
    for p in pairs(Setting::KittiCs) {
        assert!(
            LIDAR_POINTS.contains(&p.reference.len()),
            "{}",
            p.reference.len()
        );
        assert!(
            STEREO_POINTS.contains(&p.source.len()),
            "{}",
            p.source.len()
        );
        // Points per volume inside the camera's near frustum (3–20 m).
        let inv = geometry::inverse(&p.transform);
        let stereo = p.source.iter().filter(|q| in_frustum(q, 20.0)).count();
        let lidar = moved(&p.reference, &inv)
            .iter()
            .filter(|q| in_frustum(q, 20.0))
            .count();
        let ratio = stereo as f64 / lidar as f64;
        assert!(CS_DENSITY.contains(&ratio), "stereo/LiDAR density {ratio}");
        let scale = p.extra["src_scale"].as_f64().unwrap();
        assert!((0.95..=1.05).contains(&scale));
    }
    for p in pairs(Setting::Forest) {
        assert!(
            ALS_POINTS.contains(&p.reference.len()),
            "{}",
            p.reference.len()
        );
        assert!(ULS_POINTS.contains(&p.source.len()), "{}", p.source.len());
        // Both blocks cover 30 m × 30 m: the count ratio is the density ratio.
        let ratio = p.source.len() as f64 / p.reference.len() as f64;
        assert!(FOREST_DENSITY.contains(&ratio), "ULS/ALS density {ratio}");
        let o = p.extra["overlap"].as_f64().unwrap();
        assert!((FOREST_OVERLAP.0..=FOREST_OVERLAP.1).contains(&o), "{o}");
    }
}

#[test]
fn forest_blocks_overlap_as_drawn() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for k in 0..=100 {
        let o = FOREST_OVERLAP.0 + (FOREST_OVERLAP.1 - FOREST_OVERLAP.0) * k as f64 / 100.0;
        let (dx, dy) = block_offset(&mut rng, o);
        // Overlap of [0, 30]² and [dx, 30 + dx] × [dy, 30 + dy], counted on a 0.1 m lattice.
        let inside = |v: f64, d: f64| v >= d && v <= FOREST_BLOCK + d;
        let cells = (0..300)
            .flat_map(|i| (0..300).map(move |j| (i as f64 * 0.1 + 0.05, j as f64 * 0.1 + 0.05)))
            .filter(|&(x, y)| inside(x, dx) && inside(y, dy))
            .count();
        let measured = cells as f64 / 90_000.0;
        assert!(
            (measured - o).abs() < 0.01,
            "drawn {o}, measured {measured}"
        );
    }
}

#[test]
fn transforms_align_every_setting() {
    for setting in Setting::ALL {
        let mut strict = 0;
        for p in pairs(setting) {
            assert!(geometry::is_rigid(&p.transform, 1e-9));
            let gt = aligned(setting, p, &p.transform);
            let id = aligned(setting, p, &IDENTITY);
            // Forest blocks share only `overlap` of their area, and across seasons (leaf-on
            // ALS crowns over leaf-off ULS branches) little more than stems and some ground;
            // the road pairs share most of theirs.
            let margin = match setting {
                Setting::Forest => 0.1 * p.extra["overlap"].as_f64().unwrap(),
                _ => 0.2,
            };
            assert!(
                gt - id >= margin,
                "{setting:?}: {gt} at the truth, {id} at identity, {:?}",
                p.extra
            );
            let mut worse = 0.0;
            for (yaw, shift) in [(2.0, 0.0), (-2.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
                let off = aligned(setting, p, &perturbed(&p.transform, yaw, shift));
                assert!(
                    gt >= off,
                    "{setting:?}: {gt} at the truth, {off} {yaw}° / {shift} m off"
                );
                worse += off / 4.0;
            }
            // A strict optimum needs structure to pin it: a few hundred query points (a rural
            // kitti-cs frustum may hold open field only, which every shift along it fits).
            if aligned_count(setting, p, &p.transform).1 >= 200 {
                strict += 1;
                assert!(
                    gt > 1.1 * worse,
                    "{setting:?}: {gt} at the truth, {worse} 2° or 1 m off"
                );
            }
        }
        assert!(strict > 0, "{setting:?}: no pair with structure to test");
    }
    for p in pairs(Setting::Kitti) {
        assert!(p.extra["overlap"].as_f64().unwrap() > 0.3);
    }
}

fn wall_scene(distance: f64) -> raycast::Scene {
    let ground = Heightfield::from_fn(-100.0, -100.0, 1.0, 201, 201, |_, _| 0.0);
    let wall = Prim::solid(Shape::Box {
        center: V3::new(distance + 0.5, 0.0, 5.0),
        half: V3::new(0.5, 40.0, 30.0),
        yaw: 0.0,
    });
    raycast::Scene::new(ground, vec![wall], 4.0)
}

#[test]
fn lidar_noise_matches_the_data_sheet() {
    let lidar = lidar::SpinningLidar::hdl64e();
    let pose = Isometry3::translation(0.0, 0.0, LIDAR_HEIGHT);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let points = lidar.scan(&wall_scene(15.0), &pose, &mut rng, 0);
    let norm = |p: &[f64; 3]| V3::from(*p).norm();
    // Wall face at x = 15 (sensor frame); ground at z = −1.73 within 5–10 m.
    let wall: Vec<_> = points
        .iter()
        .filter(|p| p[0] > 13.0 && p[2] > -1.0 && p[1].abs() < 10.0)
        .copied()
        .collect();
    let ground: Vec<_> = points
        .iter()
        .filter(|p| p[2] < -1.0 && (5.0..10.0).contains(&norm(p)))
        .copied()
        .collect();
    assert!(
        wall.len() > 1000 && ground.len() > 1000,
        "{} {}",
        wall.len(),
        ground.len()
    );
    for (patch, axis) in [(&wall, 0), (&ground, 2)] {
        let (residual, normal) = plane_fit(patch);
        assert!(normal[axis].abs() > 0.999, "{normal:?}");
        // Range noise projected on the plane's normal.
        let rms_cos = (patch
            .iter()
            .map(|p| (p[axis] / norm(p)).powi(2))
            .sum::<f64>()
            / patch.len() as f64)
            .sqrt();
        let expected = lidar.range_sigma * rms_cos;
        assert!(
            (residual / expected - 1.0).abs() < 0.1,
            "residual {residual}, expected {expected}"
        );
    }
    // Dropouts: at most the base rate plus the far-range term lost, at least the base rate.
    let rays = lidar.columns * lidar.elevations_deg.len();
    let kept = points.len() as f64 / rays as f64;
    assert!(kept < 1.0 - lidar.dropout + 0.01, "{kept}");
}

#[test]
fn stereo_depth_noise_grows_with_the_square_of_depth() {
    let cam = stereo::StereoCamera {
        outliers: 0.0,
        bleed: 0.0,
        scale_error: 0.0,
        ..stereo::StereoCamera::kitti()
    };
    let pose = Isometry3::translation(0.0, 0.0, 20.0);
    let mut sigmas = Vec::new();
    for depth in [8.0, 16.0] {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (points, scale) = cam.reconstruct(&wall_scene(depth), &pose, &mut rng, 0);
        assert_eq!(scale, 1.0);
        let patch: Vec<_> = points
            .iter()
            .filter(|p| p[1].abs() < 3.0 && p[2].abs() < 1.5)
            .copied()
            .collect();
        assert!(patch.len() > 500, "{}", patch.len());
        let (residual, normal) = plane_fit(&patch);
        assert!(normal.x.abs() > 0.99, "{normal:?}");
        let expected = cam.disparity_sigma * depth * depth / (cam.focal * cam.baseline);
        assert!(
            (residual / expected - 1.0).abs() < 0.1,
            "depth {depth}: {residual} vs {expected}"
        );
        sigmas.push(residual);
    }
    assert!((3.5..4.5).contains(&(sigmas[1] / sigmas[0])));
}
