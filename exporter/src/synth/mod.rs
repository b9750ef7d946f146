//! `speal synth`: a deterministic synthetic dataset generator in the [`crate::dataset`]
//! format (`speal-dataset/1`), with three settings standing in for the paper's datasets:
//!
//! - `kitti` (KITTI Odometry, same source): procedural street and rural road scenes
//!   ([`scene`]) scanned by an HDL-64E-like spinning LiDAR ([`lidar`]) 1.73 m above the road
//!   at two poses 10–20 m apart along the road; ref and src each in their own sensor frame.
//! - `kitti-cs` (KITTI CrossSource): ref a LiDAR scan as in `kitti`, src a stereo-
//!   reconstruction-like cloud ([`stereo`]) of the forward camera from a pose 5–15 m further
//!   along the road, in the camera's body frame (x forward, y left, z up).
//! - `forest` (GermanyForest3D): forest plots ([`forest`]) scanned by an airborne ALS (ref)
//!   and a UAV-borne ULS (src) ([`airborne`]), each season leaf-on or leaf-off at random, cut
//!   into 30 m × 30 m blocks whose areas overlap by 10–90 %, each block in a frame with a
//!   random rigid offset.
//!
//! Every cloud is voxel-downsampled at 0.3 m ([`voxel`], the paper's preprocessing) and
//! written as `clouds/<id>_ref.npy` / `clouds/<id>_src.npy` (float32, N×3). The pair's
//! `transform` maps src into ref (`p_ref = R p_src + t`).
//!
//! Determinism: each pair is generated from its own scene seed ([`scene_seed`]) with a
//! ChaCha8 generator; pairs are independent, so generating them in parallel gives the same
//! bytes for any thread count. The scene seed carries the setting and the split in its top
//! bits, so no two splits (or settings) ever share a scene.
//!
//! Thresholds: `kitti` and `kitti-cs` 5° / 2 m (the paper's KITTI thresholds); `forest`
//! 0.5° / 0.3 m (the paper's GermanyForest3D thresholds).

pub mod airborne;
pub mod forest;
pub mod lidar;
mod noise;
pub mod raycast;
pub mod scene;
pub mod stereo;
pub mod voxel;

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde_json::{Map, Value, json};

use crate::dataset::{Manifest, ManifestError, PairEntry, Thresholds};
use crate::geometry::Matrix4;

/// The voxel size of every cloud, metres (the paper's preprocessing).
pub const VOXEL: f64 = 0.3;
/// A src point counts as overlapping when a ref point lies within this distance after the
/// true transform (two voxels), metres.
pub const OVERLAP_RADIUS: f32 = 0.6;
/// Height of the LiDAR above the road (KITTI's recording car), metres.
pub const LIDAR_HEIGHT: f64 = 1.73;
/// Position of the camera relative to the car's ground point below the LiDAR (KITTI: 0.27 m
/// ahead of the LiDAR, 1.65 m above the road), metres.
pub const CAMERA_MOUNT: [f64; 3] = [0.27, 0.0, 1.65];
/// Edge of a forest block, metres (the paper's 30 m blocks).
pub const FOREST_BLOCK: f64 = 30.0;
/// Range of the forest blocks' area overlap.
pub const FOREST_OVERLAP: (f64, f64) = (0.1, 0.9);
/// Distance between the two poses of a `kitti` pair along the road, metres.
pub const KITTI_DISTANCE: (f64, f64) = (10.0, 20.0);
/// Distance from the LiDAR pose to the camera pose of a `kitti-cs` pair, metres.
pub const KITTI_CS_DISTANCE: (f64, f64) = (5.0, 15.0);

/// A setting: which dataset the pairs stand for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Setting {
    /// KITTI Odometry-like LiDAR–LiDAR pairs.
    Kitti,
    /// KITTI CrossSource-like LiDAR–stereo pairs.
    KittiCs,
    /// GermanyForest3D-like ALS–ULS forest blocks.
    Forest,
}

impl Setting {
    /// All settings.
    pub const ALL: [Setting; 3] = [Setting::Kitti, Setting::KittiCs, Setting::Forest];

    /// The manifest's `setting` value and the CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Setting::Kitti => "kitti",
            Setting::KittiCs => "kitti-cs",
            Setting::Forest => "forest",
        }
    }

    /// Registration success thresholds of the setting.
    pub fn thresholds(self) -> Thresholds {
        match self {
            Setting::Kitti | Setting::KittiCs => Thresholds {
                rre_deg: 5.0,
                rte_m: 2.0,
            },
            Setting::Forest => Thresholds {
                rre_deg: 0.5,
                rte_m: 0.3,
            },
        }
    }
}

/// A dataset split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Split {
    /// Training pairs.
    Train,
    /// Validation pairs.
    Val,
    /// Test pairs.
    Test,
}

impl Split {
    /// All splits.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// The seed of pair `index`'s scene: the setting in bits 62–63, the split in bits 60–61 and
/// a hash of `(seed, index)` below, so that scenes of different splits (or settings) are
/// distinct by construction.
pub fn scene_seed(setting: Setting, split: Split, seed: u64, index: u64) -> u64 {
    let h = raycast::mix64(raycast::mix64(seed) ^ raycast::mix64(index.wrapping_add(0x5EED)));
    ((setting as u64) << 62) | ((split as u64) << 60) | (h >> 4)
}

/// What to generate.
#[derive(Debug, Clone, Copy)]
pub struct Options {
    /// The setting.
    pub setting: Setting,
    /// The split.
    pub split: Split,
    /// Number of pairs.
    pub pairs: usize,
    /// The seed.
    pub seed: u64,
}

/// One generated pair, before writing.
#[derive(Debug, Clone)]
pub struct Pair {
    /// The reference cloud, in its own frame.
    pub reference: Vec<[f32; 3]>,
    /// The source cloud, in its own frame.
    pub source: Vec<[f32; 3]>,
    /// Maps src into ref.
    pub transform: Matrix4,
    /// The pair's extra manifest keys.
    pub extra: Map<String, Value>,
}

/// Why a dataset could not be written; the message names the file.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A cloud could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The manifest could not be written.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// Nothing to generate.
    #[error("--pairs must be at least 1")]
    NoPairs,
}

fn to_matrix(t: &Isometry3<f64>) -> Matrix4 {
    let h = t.to_homogeneous();
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        for (k, v) in row.iter_mut().enumerate() {
            *v = h[(i, k)];
        }
    }
    m[3] = [0.0, 0.0, 0.0, 1.0];
    m
}

fn round4(v: f64) -> f64 {
    (v * 1e4).round() / 1e4
}

/// Maps world points into the frame whose pose (frame → world) is `pose`.
fn to_frame(pose: &Isometry3<f64>, points: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let inv = pose.inverse();
    points
        .iter()
        .map(|p| (inv * Point3::from(*p)).coords.into())
        .collect()
}

fn sym(rng: &mut impl Rng, half: f64) -> f64 {
    rng.random_range(-half..=half)
}

/// Generates the pair of scene seed `seed` in `setting`.
pub fn generate_pair(setting: Setting, seed: u64) -> Pair {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pair = match setting {
        Setting::Kitti | Setting::KittiCs => road_pair(setting, &mut rng, seed),
        Setting::Forest => forest_pair(&mut rng, seed),
    };
    let to_ref = pair.transform;
    let moved: Vec<[f32; 3]> = pair
        .source
        .iter()
        .map(|&p| crate::geometry::apply_f32(&to_ref, p))
        .collect();
    let overlap = voxel::fraction_within(&moved, &pair.reference, OVERLAP_RADIUS);
    pair.extra
        .insert("point_overlap".into(), json!(round4(overlap)));
    if setting != Setting::Forest {
        pair.extra.insert("overlap".into(), json!(round4(overlap)));
    }
    pair.extra.insert("scene_seed".into(), json!(seed));
    pair.extra
        .insert("ref_points".into(), json!(pair.reference.len()));
    pair.extra
        .insert("src_points".into(), json!(pair.source.len()));
    pair
}

fn road_pair(setting: Setting, rng: &mut ChaCha8Rng, seed: u64) -> Pair {
    let road = scene::RoadScene::generate(rng);
    let lidar = lidar::SpinningLidar::hdl64e();
    let x_a = rng.random_range(-10.0..10.0);
    let car = |rng: &mut ChaCha8Rng, x: f64| {
        let (roll, pitch) = (sym(rng, 1.0f64.to_radians()), sym(rng, 1.0f64.to_radians()));
        road.vehicle_pose(x, roll, pitch)
    };
    let mut extra = Map::new();
    extra.insert("scene".into(), json!(road.kind.name()));
    let (ref_pose, src_pose, reference, source) = if setting == Setting::Kitti {
        let d = rng.random_range(KITTI_DISTANCE.0..=KITTI_DISTANCE.1);
        let x_b = road.advance(x_a, d);
        let mount = Translation3::new(0.0, 0.0, LIDAR_HEIGHT);
        let mut a = car(rng, x_a) * mount;
        let mut b = car(rng, x_b) * mount;
        if rng.random_bool(0.5) {
            std::mem::swap(&mut a, &mut b);
        }
        let ra = lidar.scan(&road.scene, &a, rng, seed ^ 1);
        let rb = lidar.scan(&road.scene, &b, rng, seed ^ 2);
        extra.insert("ref_sensor".into(), json!("lidar-hdl64e"));
        extra.insert("src_sensor".into(), json!("lidar-hdl64e"));
        (
            a,
            b,
            voxel::downsample(&ra, VOXEL),
            voxel::downsample(&rb, VOXEL),
        )
    } else {
        let d = rng.random_range(KITTI_CS_DISTANCE.0..=KITTI_CS_DISTANCE.1);
        let x_b = road.advance(x_a, d);
        let a = car(rng, x_a) * Translation3::new(0.0, 0.0, LIDAR_HEIGHT);
        let [mx, my, mz] = CAMERA_MOUNT;
        let b = car(rng, x_b) * Translation3::new(mx, my, mz);
        let ra = lidar.scan(&road.scene, &a, rng, seed ^ 1);
        let camera = stereo::StereoCamera::kitti();
        let (rb, scale) = camera.reconstruct(&road.scene, &b, rng, seed ^ 2);
        extra.insert("ref_sensor".into(), json!("lidar-hdl64e"));
        extra.insert("src_sensor".into(), json!("stereo"));
        extra.insert("src_scale".into(), json!(round4(scale)));
        (
            a,
            b,
            voxel::downsample(&ra, VOXEL),
            voxel::downsample(&rb, VOXEL),
        )
    };
    let distance = (ref_pose.translation.vector - src_pose.translation.vector).norm();
    extra.insert("distance_m".into(), json!(round4(distance)));
    Pair {
        reference,
        source,
        transform: to_matrix(&(ref_pose.inverse() * src_pose)),
        extra,
    }
}

/// The offset of the src block's centre from the ref block's, for an area overlap `o`.
fn block_offset(rng: &mut impl Rng, o: f64) -> (f64, f64) {
    let ox = rng.random_range(o..=1.0);
    let oy = o / ox;
    let sx = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let sy = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    (
        sx * FOREST_BLOCK * (1.0 - ox),
        sy * FOREST_BLOCK * (1.0 - oy),
    )
}

fn forest_pair(rng: &mut ChaCha8Rng, seed: u64) -> Pair {
    let target = rng.random_range(FOREST_OVERLAP.0..=FOREST_OVERLAP.1);
    let (dx, dy) = block_offset(rng, target);
    let half_block = FOREST_BLOCK / 2.0;
    let block_overlap =
        (FOREST_BLOCK - dx.abs()) * (FOREST_BLOCK - dy.abs()) / (FOREST_BLOCK * FOREST_BLOCK);
    let plot = forest::Plot::generate(rng, 45.0);
    let (ref_leaf, src_leaf) = (rng.random_bool(0.5), rng.random_bool(0.5));
    let centres = [(-dx / 2.0, -dy / 2.0), (dx / 2.0, dy / 2.0)];
    let scanners = [
        airborne::AirborneScanner::als(),
        airborne::AirborneScanner::uls(),
    ];
    let mut clouds = Vec::new();
    let mut poses = Vec::new();
    for (k, ((cx, cy), (scanner, leaf_on))) in centres
        .iter()
        .zip(scanners.iter().zip([ref_leaf, src_leaf]))
        .enumerate()
    {
        let scene = plot.scene(leaf_on);
        let margin = 2.0;
        let area = [
            cx - half_block - margin,
            cx + half_block + margin,
            cy - half_block - margin,
            cy + half_block + margin,
        ];
        let raw = scanner.scan(
            &scene,
            area,
            plot.ground(*cx, *cy),
            rng,
            seed ^ (k as u64 + 1),
        );
        let block: Vec<[f64; 3]> = raw
            .into_iter()
            .filter(|p| (p[0] - cx).abs() <= half_block && (p[1] - cy).abs() <= half_block)
            .collect();
        let offset = Translation3::new(
            cx + sym(rng, 5.0),
            cy + sym(rng, 5.0),
            plot.ground(*cx, *cy) + sym(rng, 2.0),
        );
        let rot = UnitQuaternion::from_euler_angles(
            sym(rng, 3.0f64.to_radians()),
            sym(rng, 3.0f64.to_radians()),
            rng.random_range(0.0..std::f64::consts::TAU),
        );
        let pose = Isometry3::from_parts(offset, rot);
        clouds.push(voxel::downsample(&to_frame(&pose, &block), VOXEL));
        poses.push(pose);
    }
    let season = |on: bool| if on { "leaf-on" } else { "leaf-off" };
    let mut extra = Map::new();
    extra.insert("scene".into(), json!("forest-plot"));
    extra.insert("overlap".into(), json!(round4(block_overlap)));
    extra.insert("ref_sensor".into(), json!("als"));
    extra.insert("src_sensor".into(), json!("uls"));
    extra.insert("ref_season".into(), json!(season(ref_leaf)));
    extra.insert("src_season".into(), json!(season(src_leaf)));
    let source = clouds.pop().unwrap_or_default();
    let reference = clouds.pop().unwrap_or_default();
    Pair {
        reference,
        source,
        transform: to_matrix(&(poses[0].inverse() * poses[1])),
        extra,
    }
}

/// The bytes of a float32 N×3 `.npy` file.
pub fn npy_bytes(points: &[[f32; 3]]) -> std::io::Result<Vec<u8>> {
    crate::cloud::npy::npy_bytes(&[points.len() as u64, 3], points.as_flattened())
}

/// Generates `opts` into `dir` (`manifest.json` and `clouds/`), calling `progress` after
/// each pair; returns the manifest.
pub fn write_dataset(
    opts: &Options,
    dir: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<Manifest, SynthError> {
    if opts.pairs == 0 {
        return Err(SynthError::NoPairs);
    }
    let clouds = dir.join("clouds");
    std::fs::create_dir_all(&clouds).map_err(|source| SynthError::Io {
        path: clouds.clone(),
        source,
    })?;
    let width = opts.pairs.saturating_sub(1).to_string().len().max(3);
    let entries: Vec<Result<PairEntry, SynthError>> = (0..opts.pairs)
        .into_par_iter()
        .map(|i| {
            let seed = scene_seed(opts.setting, opts.split, opts.seed, i as u64);
            let pair = generate_pair(opts.setting, seed);
            let id = format!("{i:0width$}");
            let mut names = Vec::new();
            for (side, points) in [("ref", &pair.reference), ("src", &pair.source)] {
                let name = format!("clouds/{id}_{side}.npy");
                let path = dir.join(&name);
                let io = |source| SynthError::Io {
                    path: path.clone(),
                    source,
                };
                let bytes = npy_bytes(points).map_err(io)?;
                std::fs::write(&path, bytes).map_err(io)?;
                names.push(name);
            }
            progress();
            let src_path = names.pop().unwrap_or_default();
            let ref_path = names.pop().unwrap_or_default();
            Ok(PairEntry {
                id,
                ref_path,
                src_path,
                transform: pair.transform,
                extra: pair.extra,
            })
        })
        .collect();
    let mut manifest = Manifest::new(Some(opts.setting.name()), opts.setting.thresholds());
    for e in entries {
        manifest.pairs.push(e?);
    }
    manifest
        .extra
        .insert("generator".into(), json!("speal synth"));
    manifest
        .extra
        .insert("split".into(), json!(opts.split.name()));
    manifest.extra.insert("seed".into(), json!(opts.seed));
    manifest.extra.insert("voxel_size".into(), json!(VOXEL));
    manifest.write(dir)?;
    Ok(manifest)
}

#[cfg(test)]
mod tests;
