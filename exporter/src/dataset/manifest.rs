//! The project's dataset format, `speal-dataset/1`: a folder with `manifest.json` and the clouds
//! it names.
//!
//! ```json
//! {"format": "speal-dataset/1", "setting": "kitti", "thresholds": {"rre_deg": 5.0, "rte_m": 2.0},
//!  "pairs": [{"id": "000", "ref": "clouds/000_ref.npy", "src": "clouds/000_src.npy",
//!             "transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}]}
//! ```
//!
//! `transform` maps src into ref's frame (`p_ref = R p_src + t`). Paths are relative to the
//! folder; clouds are in any format [`crate::cloud::read_cloud`] reads. `setting` and
//! `thresholds` are optional (default 5° / 2 m); extra keys, at the top and in each pair, are
//! kept as they are through a read and a write.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::geometry::{self, Matrix4};

/// The `format` value of this version.
pub const FORMAT: &str = "speal-dataset/1";
/// The manifest's file name inside a dataset folder.
pub const FILE_NAME: &str = "manifest.json";

/// Registration success thresholds (facts §6.6: KITTI 5° and 2 m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Thresholds {
    /// Largest rotation error of a successful registration, degrees.
    pub rre_deg: f64,
    /// Largest translation error of a successful registration, metres.
    pub rte_m: f64,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds {
            rre_deg: 5.0,
            rte_m: 2.0,
        }
    }
}

/// One pair of a manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairEntry {
    /// Identifier, unique within the manifest.
    pub id: String,
    /// Reference cloud, relative to the dataset folder.
    #[serde(rename = "ref")]
    pub ref_path: String,
    /// Source cloud, relative to the dataset folder.
    #[serde(rename = "src")]
    pub src_path: String,
    /// Ground truth mapping src into ref.
    pub transform: Matrix4,
    /// Other keys (`overlap`, `scene`, …), kept.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// A whole manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always [`FORMAT`].
    pub format: String,
    /// The setting the pairs stand for (`kitti`, `kitti-cs`, `forest`, `3dmatch`, …).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setting: Option<String>,
    /// Success thresholds.
    #[serde(default)]
    pub thresholds: Thresholds,
    /// The pairs.
    pub pairs: Vec<PairEntry>,
    /// Other keys, kept.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// Why a manifest could not be read or is invalid; the message names the file.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The manifest.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Not valid JSON, or not of the schema.
    #[error("{path}: not a {FORMAT} manifest: {reason}")]
    Invalid {
        /// The manifest.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

impl Manifest {
    /// An empty manifest of `setting`.
    pub fn new(setting: Option<&str>, thresholds: Thresholds) -> Self {
        Manifest {
            format: FORMAT.into(),
            setting: setting.map(Into::into),
            thresholds,
            pairs: Vec::new(),
            extra: Map::new(),
        }
    }

    /// Reads `DIR/manifest.json` and checks it (format, unique ids, rigid transforms, finite
    /// positive thresholds, relative cloud paths).
    pub fn read(dir: &Path) -> Result<Self, ManifestError> {
        let path = dir.join(FILE_NAME);
        let text = std::fs::read_to_string(&path).map_err(|source| ManifestError::Io {
            path: path.clone(),
            source,
        })?;
        let invalid = |reason: String| ManifestError::Invalid {
            path: path.clone(),
            reason,
        };
        let m: Manifest = serde_json::from_str(&text).map_err(|e| invalid(e.to_string()))?;
        m.check().map_err(invalid)?;
        Ok(m)
    }

    /// What is wrong with the manifest, if anything.
    pub fn check(&self) -> Result<(), String> {
        if self.format != FORMAT {
            return Err(format!("format {:?}, expected {FORMAT:?}", self.format));
        }
        let t = self.thresholds;
        if !(t.rre_deg.is_finite() && t.rre_deg > 0.0 && t.rte_m.is_finite() && t.rte_m > 0.0) {
            return Err(format!("thresholds {t:?} must be finite and positive"));
        }
        let mut ids = std::collections::BTreeSet::new();
        for p in &self.pairs {
            if !ids.insert(p.id.as_str()) {
                return Err(format!("pair id {:?} appears twice", p.id));
            }
            if !geometry::is_rigid(&p.transform, 1e-4) {
                return Err(format!(
                    "pair {:?}: transform is not rigid (R orthonormal with det 1, last row 0 0 0 1)",
                    p.id
                ));
            }
            for c in [&p.ref_path, &p.src_path] {
                if c.is_empty() || Path::new(c).is_absolute() {
                    return Err(format!(
                        "pair {:?}: cloud path {c:?} must be relative to the dataset folder",
                        p.id
                    ));
                }
            }
        }
        Ok(())
    }

    /// Writes `DIR/manifest.json` (pretty JSON, the pairs in order), creating `DIR`.
    pub fn write(&self, dir: &Path) -> Result<(), ManifestError> {
        let path = dir.join(FILE_NAME);
        let io = |source| ManifestError::Io {
            path: path.clone(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(io)?;
        let mut text = serde_json::to_string_pretty(self).map_err(|e| ManifestError::Invalid {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        text.push('\n');
        std::fs::write(&path, text).map_err(io)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = r#"{"format": "speal-dataset/1", "setting": "kitti", "scene_seed": 7,
        "thresholds": {"rre_deg": 5.0, "rte_m": 2.0},
        "pairs": [{"id": "000", "ref": "clouds/000_ref.npy", "src": "clouds/000_src.npy",
                   "overlap": 0.42,
                   "transform": [[1, 0, 0, 1.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}]}"#;

    #[test]
    fn round_trip_keeps_extra_keys() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(FILE_NAME), TEXT).unwrap();
        let m = Manifest::read(dir.path()).unwrap();
        assert_eq!(m.setting.as_deref(), Some("kitti"));
        assert_eq!(m.pairs[0].transform[0][3], 1.5);
        assert_eq!(m.pairs[0].extra["overlap"], 0.42);
        assert_eq!(m.extra["scene_seed"], 7);
        let out = tempfile::tempdir().unwrap();
        m.write(out.path()).unwrap();
        assert_eq!(Manifest::read(out.path()).unwrap(), m);
    }

    #[test]
    fn defaults_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let minimal = r#"{"format": "speal-dataset/1", "pairs": []}"#;
        std::fs::write(dir.path().join(FILE_NAME), minimal).unwrap();
        let m = Manifest::read(dir.path()).unwrap();
        assert_eq!(m.thresholds, Thresholds::default());
        assert_eq!(m.setting, None);
        for (bad, what) in [
            (TEXT.replace("speal-dataset/1", "other/2"), "format"),
            (
                TEXT.replace("[1, 0, 0, 1.5]", "[2, 0, 0, 1.5]"),
                "not rigid",
            ),
            (TEXT.replace("clouds/000_ref.npy", "/abs.npy"), "relative"),
            (
                TEXT.replace("\"rte_m\": 2.0", "\"rte_m\": -1"),
                "thresholds",
            ),
            (TEXT.replace("\"id\": \"000\",", ""), "id"),
        ] {
            std::fs::write(dir.path().join(FILE_NAME), bad).unwrap();
            let e = Manifest::read(dir.path()).unwrap_err().to_string();
            assert!(e.contains(what) && e.contains(FILE_NAME), "{e}");
        }
    }
}
