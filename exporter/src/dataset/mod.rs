//! Registration datasets: pairs of clouds with the ground-truth transform mapping src into ref.
//!
//! One abstraction, [`Dataset`], over the sources a user has: the project's own format
//! ([`manifest`], `speal-dataset/1`).

pub mod manifest;

use std::path::{Path, PathBuf};

use speal_core::input::Point;

use crate::cloud::{CloudError, read_cloud};
use crate::geometry::Matrix4;
pub use manifest::{Manifest, ManifestError, PairEntry, Thresholds};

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
}

impl Dataset {
    /// Opens a dataset folder: `DIR/manifest.json` (`speal-dataset/1`).
    pub fn open(dir: &Path) -> Result<Self, DatasetError> {
        if dir.join(manifest::FILE_NAME).is_file() {
            let m = Manifest::read(dir)?;
            return Ok(Dataset {
                root: dir.to_path_buf(),
                setting: m.setting,
                thresholds: m.thresholds,
                pairs: m.pairs,
            });
        }
        Err(DatasetError::Layout {
            path: dir.to_path_buf(),
            reason: format!("no {} (a speal-dataset/1 folder)", manifest::FILE_NAME),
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
        Ok(cloud.points)
    }
}
