//! Registration datasets: pairs of clouds with the ground-truth transform mapping src into ref.
//!
//! One abstraction, [`Dataset`], over the sources a user has, told apart by
//! [`Dataset::open`] from the folder's layout:
//! - the project's own format ([`manifest`], `speal-dataset/1`: `DIR/manifest.json`);
//! - the KITTI odometry layout ([`kitti`]: `DIR/sequences/NN/velodyne/*.bin`, `DIR/poses/`),
//!   whose raw scans are voxel-downsampled when loaded ([`voxel_downsample`]);
//! - 3DMatch / 3DLoMatch fragments with the benchmark's `gt.log` ([`threedmatch`]).
//!
//! Training adds [`augment`] (facts §6.5, and the point limit of §1.2) and the neighbour-limit
//! [`calibrate`]ion (facts §1.7).

pub mod augment;
pub mod calibrate;
pub mod kitti;
pub mod manifest;
pub mod threedmatch;
pub mod voxel;

use std::path::{Path, PathBuf};

use speal_core::input::Point;

use crate::cloud::{CloudError, CloudF64, read_cloud_f64};
use crate::geometry::{self, Matrix4};
pub use manifest::{Manifest, ManifestError, PairEntry, Thresholds};
pub use voxel::voxel_downsample;

/// One registration pair, loaded.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    /// The pair's identifier in its dataset.
    pub id: String,
    /// Reference cloud.
    pub ref_points: Vec<Point>,
    /// Source cloud.
    pub src_points: Vec<Point>,
    /// Ground truth mapping src into ref (`p_ref = R p_src + t`).
    pub transform: Matrix4,
}

/// Why a dataset or one of its pairs could not be read; the message names the file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The manifest is unreadable or invalid.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// A cloud could not be read.
    #[error("pair {id}: {source}")]
    Cloud {
        /// The pair.
        id: String,
        /// The reader's error (names the file).
        source: CloudError,
    },
    /// A cloud holds points with a non-finite coordinate, or none at all.
    #[error("pair {id}: {path}: {reason}")]
    BadCloud {
        /// The pair.
        id: String,
        /// The cloud.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The folder is no dataset this module reads.
    #[error("{path}: {reason}")]
    Layout {
        /// The folder.
        path: PathBuf,
        /// What is missing.
        reason: String,
    },
}

/// A dataset split (KITTI: train 00–05, val 06–07, test 08–10; facts §1.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Split {
    /// Training.
    Train,
    /// Validation.
    Val,
    /// Test (the default of [`Dataset::open`]).
    #[default]
    Test,
}

impl Split {
    /// `train`, `val` or `test`.
    pub const fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// Where a dataset's pairs come from, and how its clouds are loaded.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Source {
    /// A `speal-dataset/1` manifest: clouds as stored.
    #[default]
    Manifest,
    /// The KITTI odometry layout: raw scans, voxel-downsampled with `voxel` (metres) on load.
    Kitti {
        /// The split read.
        split: Split,
        /// Voxel of the downsampling on load.
        voxel: f32,
    },
    /// 3DMatch fragments: clouds as stored (already voxelised).
    ThreeDMatch {
        /// The benchmark read (`3DMatch`, `3DLoMatch`), or `None` for `pairs.json`.
        benchmark: Option<String>,
    },
}

/// How [`Dataset::open_with`] reads a folder; the defaults are those of [`Dataset::open`].
#[derive(Debug, Clone, PartialEq)]
pub struct OpenOptions {
    /// KITTI split (default test).
    pub split: Split,
    /// KITTI downsampling voxel (default 0.3 m, facts §1.1).
    pub kitti_voxel: f32,
    /// 3DMatch benchmark; `None`: `pairs.json` when the folder has one, else
    /// [`threedmatch::DEFAULT_BENCHMARK`].
    pub benchmark: Option<String>,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions {
            split: Split::Test,
            kitti_voxel: 0.3,
            benchmark: None,
        }
    }
}

/// A dataset of registration pairs.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The folder it was opened from.
    pub root: PathBuf,
    /// The setting (`kitti`, `kitti-cs`, `forest`, `3dmatch`, …), if known.
    pub setting: Option<String>,
    /// Success thresholds.
    pub thresholds: Thresholds,
    /// The pairs (clouds relative to [`Dataset::root`]).
    pub pairs: Vec<PairEntry>,
    /// The source, which decides how clouds are loaded.
    pub source: Source,
}

impl Dataset {
    /// Opens a dataset folder with the default [`OpenOptions`] (KITTI: the test split).
    /// The layout is detected: `DIR/manifest.json` (`speal-dataset/1`) first, then the KITTI
    /// odometry layout, then 3DMatch fragments.
    pub fn open(dir: &Path) -> Result<Self, DatasetError> {
        Self::open_with(dir, &OpenOptions::default())
    }

    /// Opens a dataset folder as [`Dataset::open`] with `opts`.
    pub fn open_with(dir: &Path, opts: &OpenOptions) -> Result<Self, DatasetError> {
        let root = dir.to_path_buf();
        if dir.join(manifest::FILE_NAME).is_file() {
            let m = Manifest::read(dir)?;
            return Ok(Dataset {
                root,
                setting: m.setting,
                thresholds: m.thresholds,
                pairs: m.pairs,
                source: Source::Manifest,
            });
        }
        if kitti::detect(dir) {
            return Ok(Dataset {
                pairs: kitti::pairs(dir, opts.split)?,
                root,
                setting: Some("kitti".into()),
                thresholds: Thresholds::default(),
                source: Source::Kitti {
                    split: opts.split,
                    voxel: opts.kitti_voxel,
                },
            });
        }
        if threedmatch::detect(dir) {
            let listed = opts.benchmark.is_none() && dir.join("pairs.json").is_file();
            let benchmark = (!listed).then(|| {
                opts.benchmark
                    .clone()
                    .unwrap_or_else(|| threedmatch::DEFAULT_BENCHMARK.into())
            });
            let pairs = match &benchmark {
                Some(b) => threedmatch::benchmark_pairs(dir, b)?,
                None => threedmatch::listed_pairs(dir)?,
            };
            return Ok(Dataset {
                root,
                setting: Some("3dmatch".into()),
                thresholds: threedmatch::THRESHOLDS,
                pairs,
                source: Source::ThreeDMatch { benchmark },
            });
        }
        Err(DatasetError::Layout {
            path: dir.to_path_buf(),
            reason: format!(
                "not a dataset: no {} (speal-dataset/1), no sequences/ with poses/ or metadata/ \
                 (KITTI odometry), no benchmarks/ with {} (3DMatch)",
                manifest::FILE_NAME,
                threedmatch::FRAGMENTS
            ),
        })
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.pairs.len()
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.pairs.is_empty()
    }

    /// Loads pair `i` (panics past [`Dataset::len`], as slice indexing).
    pub fn load(&self, i: usize) -> Result<Pair, DatasetError> {
        let e = &self.pairs[i];
        let reference = self.cloud(&e.id, &e.ref_path)?;
        let src = self.cloud(&e.id, &e.src_path)?;
        // Georeferenced clouds (UTM, ECEF) are moved to a local origin in f64 before f32, with
        // the ground truth: errors are then measured about the local origin, as `speal
        // register` reports them.
        let origin = geometry::local_origin(
            &reference.points,
            &src.points,
            geometry::LOCAL_ORIGIN_BEYOND_M,
        );
        let o = origin.unwrap_or([0.0; 3]);
        Ok(Pair {
            id: e.id.clone(),
            ref_points: self.local(&e.id, &e.ref_path, &reference, o)?,
            src_points: self.local(&e.id, &e.src_path, &src, o)?,
            transform: origin.map_or(e.transform, |o| geometry::to_local(&e.transform, o)),
        })
    }

    /// A cloud of the pair `id`, in f64, checked.
    fn cloud(&self, id: &str, rel: &str) -> Result<CloudF64, DatasetError> {
        let path = self.root.join(rel);
        let cloud = read_cloud_f64(&path).map_err(|source| DatasetError::Cloud {
            id: id.into(),
            source,
        })?;
        let bad = |reason: String| DatasetError::BadCloud {
            id: id.into(),
            path: path.clone(),
            reason,
        };
        if cloud.dropped_non_finite > 0 {
            return Err(bad(format!(
                "{} point(s) with a NaN or infinite coordinate",
                cloud.dropped_non_finite
            )));
        }
        if cloud.points.is_empty() {
            return Err(bad("the cloud has no points".into()));
        }
        Ok(cloud)
    }

    /// `cloud` in f32 about `origin` (voxel-downsampled for raw KITTI scans); a cloud that
    /// stays beyond [`geometry::LOCAL_ORIGIN_BEYOND_M`] of it is refused with its reach.
    fn local(
        &self,
        id: &str,
        rel: &str,
        cloud: &CloudF64,
        origin: [f64; 3],
    ) -> Result<Vec<Point>, DatasetError> {
        let reach = cloud
            .points
            .iter()
            .flat_map(|p| (0..3).map(move |k| (p[k] - origin[k]).abs()))
            .fold(0f64, f64::max);
        if reach > geometry::LOCAL_ORIGIN_BEYOND_M {
            return Err(DatasetError::BadCloud {
                id: id.into(),
                path: self.root.join(rel),
                reason: format!(
                    "coordinates reach {reach:.3e} m from the pair's local origin ({:.0}, {:.0}, \
                     {:.0}): both clouds must lie within {} m of each other, in metres",
                    origin[0],
                    origin[1],
                    origin[2],
                    geometry::LOCAL_ORIGIN_BEYOND_M
                ),
            });
        }
        let points = cloud.to_f32(origin).points;
        Ok(match self.source {
            Source::Kitti { voxel, .. } => voxel_downsample(&points, voxel),
            _ => points,
        })
    }
}

/// `../shared/data/<rel>` relative to the workspace root (or below `$SPEAL_SHARED` when set),
/// for tests on the shared data.
#[cfg(test)]
pub(crate) fn shared_data(rel: &str) -> PathBuf {
    let base = std::env::var_os("SPEAL_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared"));
    let path = base.join("data").join(rel);
    assert!(
        path.exists(),
        "{} missing: the shared data lives in ../shared beside the repository (or set SPEAL_SHARED)",
        path.display()
    );
    path
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::apply;

    fn write_f64(path: &Path, points: &[[f64; 3]]) {
        crate::cloud::npy::write_points(path, points).unwrap();
    }

    /// A pair translated to UTM-like coordinates loads as the same pair about a local origin:
    /// the points in f32 within millimetres of the reference's centroid, and the ground truth
    /// moved with them, so that it still maps src onto ref.
    #[test]
    fn georeferenced_pairs_load_about_a_local_origin() {
        let dir = tempfile::tempdir().unwrap();
        let far = [4.0e5, 4.3e6, 50.0];
        let (c, s) = (0.8f64.cos(), 0.8f64.sin());
        // src → ref: a rotation about z by 0.8 rad and a shift, about the far origin.
        let local_gt = [
            [c, -s, 0.0, 3.0],
            [s, c, 0.0, -2.0],
            [0.0, 0.0, 1.0, 0.5],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let gt = geometry::from_local(&local_gt, far);
        let src: Vec<[f64; 3]> = (0..300)
            .map(|i| {
                let t = f64::from(i);
                [
                    far[0] + (t * 0.37).sin() * 20.0,
                    far[1] + (t * 0.11).cos() * 30.0,
                    far[2] + t * 0.01,
                ]
            })
            .collect();
        let reference: Vec<[f64; 3]> = src.iter().map(|p| apply(&gt, *p)).collect();
        write_f64(&dir.path().join("ref.npy"), &reference);
        write_f64(&dir.path().join("src.npy"), &src);
        let mut m = Manifest::new(Some("kitti"), Thresholds::default());
        m.pairs.push(PairEntry {
            id: "far".into(),
            ref_path: "ref.npy".into(),
            src_path: "src.npy".into(),
            transform: gt,
            extra: Default::default(),
        });
        m.write(dir.path()).unwrap();
        let pair = Dataset::open(dir.path()).unwrap().load(0).unwrap();
        assert!(pair.ref_points.iter().flatten().all(|x| x.abs() < 100.0));
        let mut worst = 0f64;
        for (r, s) in pair.ref_points.iter().zip(&pair.src_points) {
            let m = apply(&pair.transform, s.map(f64::from));
            let d = (0..3)
                .map(|k| (m[k] - f64::from(r[k])).powi(2))
                .sum::<f64>()
                .sqrt();
            worst = worst.max(d);
        }
        assert!(worst < 1e-4, "the local ground truth misses by {worst} m");
        // Near the origin nothing moves.
        let near: Vec<[f64; 3]> = src
            .iter()
            .map(|p| [p[0] - far[0], p[1] - far[1], p[2]])
            .collect();
        write_f64(&dir.path().join("src.npy"), &near);
        write_f64(&dir.path().join("ref.npy"), &near);
        let pair = Dataset::open(dir.path()).unwrap().load(0).unwrap();
        assert_eq!(pair.transform, gt);
        assert_eq!(pair.src_points[5], near[5].map(|x| x as f32));
    }
}
