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

use crate::cloud::{CloudError, read_cloud};
use crate::geometry::Matrix4;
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
        Ok(Pair {
            id: e.id.clone(),
            ref_points: self.cloud(&e.id, &e.ref_path)?,
            src_points: self.cloud(&e.id, &e.src_path)?,
            transform: e.transform,
        })
    }

    fn cloud(&self, id: &str, rel: &str) -> Result<Vec<Point>, DatasetError> {
        let path = self.root.join(rel);
        let cloud = read_cloud(&path).map_err(|source| DatasetError::Cloud {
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
        Ok(match self.source {
            Source::Kitti { voxel, .. } => voxel_downsample(&cloud.points, voxel),
            _ => cloud.points,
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
