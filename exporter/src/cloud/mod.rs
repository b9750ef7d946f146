//! Point cloud loading for the `speal` command-line tool.
//!
//! [`read_cloud`] picks the format from the file extension, [`read_cloud_as`] takes it
//! explicitly. Every reader returns `f32` XYZ points; points with a non-finite coordinate
//! (NaN or infinity, including values that overflow `f32`) are dropped and counted in
//! [`Cloud::dropped_non_finite`]. [`read_cloud_f64`] keeps the file's `f64` precision
//! (georeferenced coordinates: UTM or ECEF, where `f32` has a 0.5 m step), so that a caller
//! can move the cloud to a local origin before it converts ([`CloudF64::to_f32`]). Every
//! failure is a [`CloudError`] whose message names the file and the reason; no input makes
//! the readers panic.
//!
//! Supported formats:
//! - PLY (`.ply`): ascii, binary little- and big-endian; `vertex` element with scalar
//!   `x`, `y`, `z` properties of any numeric type, other properties and elements ignored.
//! - PCD (`.pcd`): ascii, binary and binary_compressed; fields `x`, `y`, `z` of type
//!   `F` size 4 or 8, other fields ignored.
//! - LAS / LAZ (`.las`, `.laz`): coordinates scaled with the header's scale and offset.
//! - KITTI velodyne (`.bin`): little-endian `f32` records `x, y, z, reflectance`.
//! - NumPy (`.npy`): `float32` or `float64`, shape `N×k` with `k ≥ 3` (first three
//!   columns), C or Fortran order.
//! - Text (`.xyz`, `.txt`): whitespace- or comma-separated, at least three numeric columns
//!   per line; blank lines and lines starting with `#` or `//` are skipped.

use std::fs::File;
use std::io::{self, Read};
use std::path::{Path, PathBuf};

mod kitti;
mod las;
pub mod npy;
mod pcd;
mod ply;
mod xyz;

/// A point cloud file format understood by [`read_cloud_as`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloudFormat {
    /// Stanford PLY (ascii, binary little-endian or binary big-endian).
    Ply,
    /// Point Cloud Library PCD (ascii, binary or binary_compressed).
    Pcd,
    /// ASPRS LAS, or its LASzip-compressed form LAZ.
    Las,
    /// KITTI velodyne scan: raw little-endian `f32` records `x, y, z, reflectance`.
    KittiBin,
    /// NumPy `.npy` array of shape `N×k`, `k ≥ 3`.
    Npy,
    /// Plain text, one point per line.
    Xyz,
}

impl CloudFormat {
    /// Guesses the format from the file extension (case-insensitive).
    ///
    /// `.ply`, `.pcd`, `.las`, `.laz`, `.bin`, `.npy`, `.xyz` and `.txt` are recognised;
    /// anything else gives `None`.
    pub fn from_path(path: &Path) -> Option<CloudFormat> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "ply" => Some(CloudFormat::Ply),
            "pcd" => Some(CloudFormat::Pcd),
            "las" | "laz" => Some(CloudFormat::Las),
            "bin" => Some(CloudFormat::KittiBin),
            "npy" => Some(CloudFormat::Npy),
            "xyz" | "txt" => Some(CloudFormat::Xyz),
            _ => None,
        }
    }

    /// A short human-readable name of the format, as used in error messages.
    pub fn name(self) -> &'static str {
        match self {
            CloudFormat::Ply => "PLY",
            CloudFormat::Pcd => "PCD",
            CloudFormat::Las => "LAS/LAZ",
            CloudFormat::KittiBin => "KITTI bin",
            CloudFormat::Npy => "NPY",
            CloudFormat::Xyz => "XYZ text",
        }
    }
}

/// A loaded point cloud.
#[derive(Debug, Clone)]
pub struct Cloud {
    /// The finite points, in file order.
    pub points: Vec<[f32; 3]>,
    /// How many points were dropped because a coordinate was NaN or infinite.
    pub dropped_non_finite: usize,
    /// The format the file was read as.
    pub format: CloudFormat,
}

/// A loaded point cloud in `f64`, as precise as the file (see [`read_cloud_f64`]).
#[derive(Debug, Clone)]
pub struct CloudF64 {
    /// The finite points, in file order.
    pub points: Vec<[f64; 3]>,
    /// How many points were dropped because a coordinate was NaN or infinite.
    pub dropped_non_finite: usize,
    /// The format the file was read as.
    pub format: CloudFormat,
}

impl CloudF64 {
    /// The cloud in `f32` relative to `origin`: `p − origin` in `f64`, then rounded. Points
    /// whose relative coordinates overflow `f32` are dropped and counted with the non-finite
    /// ones.
    #[allow(clippy::cast_possible_truncation)]
    pub fn to_f32(&self, origin: [f64; 3]) -> Cloud {
        let mut points = Vec::with_capacity(self.points.len());
        let mut dropped = self.dropped_non_finite;
        for p in &self.points {
            let q = [0, 1, 2].map(|i| (p[i] - origin[i]) as f32);
            if q.iter().all(|c| c.is_finite()) {
                points.push(q);
            } else {
                dropped += 1;
            }
        }
        Cloud {
            points,
            dropped_non_finite: dropped,
            format: self.format,
        }
    }
}

/// Why a point cloud file could not be read. Every message names the file.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    /// The file could not be opened or read.
    #[error("{}: cannot read file: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying I/O error.
        error: io::Error,
    },
    /// The extension does not name a supported format.
    #[error(
        "{}: unknown point cloud file extension (expected .ply, .pcd, .las, .laz, .bin, .npy, .xyz or .txt)",
        path.display()
    )]
    UnknownExtension {
        /// The file.
        path: PathBuf,
    },
    /// The file has no bytes at all.
    #[error("{}: file is empty", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// The file is not a valid file of its format.
    #[error("{}: malformed {} file: {reason}", path.display(), format.name())]
    Malformed {
        /// The file.
        path: PathBuf,
        /// The format it was read as.
        format: CloudFormat,
        /// What is wrong with it.
        reason: String,
    },
    /// The file is valid but uses a layout or type this loader does not handle.
    #[error("{}: unsupported {} file: {reason}", path.display(), format.name())]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// The format it was read as.
        format: CloudFormat,
        /// What is not supported.
        reason: String,
    },
    /// A line of a text file is not a point.
    #[error("{}: line {line}: {reason}", path.display())]
    BadLine {
        /// The file.
        path: PathBuf,
        /// The 1-based line number.
        line: usize,
        /// What is wrong with the line.
        reason: String,
    },
}

impl CloudError {
    pub(crate) fn malformed(path: &Path, format: CloudFormat, reason: impl Into<String>) -> Self {
        CloudError::Malformed {
            path: path.to_path_buf(),
            format,
            reason: reason.into(),
        }
    }

    pub(crate) fn unsupported(path: &Path, format: CloudFormat, reason: impl Into<String>) -> Self {
        CloudError::Unsupported {
            path: path.to_path_buf(),
            format,
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: &Path, error: io::Error) -> Self {
        CloudError::Io {
            path: path.to_path_buf(),
            error,
        }
    }
}

/// Reads a point cloud, choosing the format from the file extension.
///
/// See [`CloudFormat::from_path`] for the recognised extensions.
pub fn read_cloud(path: &Path) -> Result<Cloud, CloudError> {
    let format = format_of(path)?;
    read_cloud_as(path, format)
}

/// [`read_cloud`] in `f64`: the coordinates as the file holds them, for a caller that moves
/// them to a local origin before converting ([`CloudF64::to_f32`]).
pub fn read_cloud_f64(path: &Path) -> Result<CloudF64, CloudError> {
    let format = format_of(path)?;
    read_cloud_f64_as(path, format)
}

fn format_of(path: &Path) -> Result<CloudFormat, CloudError> {
    CloudFormat::from_path(path).ok_or_else(|| CloudError::UnknownExtension {
        path: path.to_path_buf(),
    })
}

/// Reads a point cloud in the given format, whatever the file's extension.
///
/// A well-formed file with no points gives an empty [`Cloud`]; a file of zero bytes is an
/// error.
pub fn read_cloud_as(path: &Path, format: CloudFormat) -> Result<Cloud, CloudError> {
    Ok(read_cloud_f64_as(path, format)?.to_f32([0.0; 3]))
}

/// [`read_cloud_as`] in `f64` (see [`read_cloud_f64`]).
pub fn read_cloud_f64_as(path: &Path, format: CloudFormat) -> Result<CloudF64, CloudError> {
    let file = File::open(path).map_err(|e| CloudError::io(path, e))?;
    let len = file.metadata().map_err(|e| CloudError::io(path, e))?.len();
    if len == 0 {
        return Err(CloudError::Empty {
            path: path.to_path_buf(),
        });
    }
    let input = Input { path, file, len };
    let sink = match format {
        CloudFormat::Ply => ply::read(input)?,
        CloudFormat::Pcd => pcd::read(input)?,
        CloudFormat::Las => las::read(input)?,
        CloudFormat::KittiBin => kitti::read(input)?,
        CloudFormat::Npy => npy::read(input)?,
        CloudFormat::Xyz => xyz::read(input)?,
    };
    Ok(CloudF64 {
        points: sink.points,
        dropped_non_finite: sink.dropped,
        format,
    })
}

/// An opened, non-empty input file.
pub(crate) struct Input<'a> {
    pub(crate) path: &'a Path,
    pub(crate) file: File,
    pub(crate) len: u64,
}

impl Input<'_> {
    /// Reads the whole file into memory.
    pub(crate) fn read_all(mut self) -> Result<Vec<u8>, CloudError> {
        let mut bytes = Vec::with_capacity(usize::try_from(self.len).unwrap_or(0));
        self.file
            .read_to_end(&mut bytes)
            .map_err(|e| CloudError::io(self.path, e))?;
        Ok(bytes)
    }
}

/// Collects points, dropping and counting the non-finite ones.
#[derive(Debug, Default)]
pub(crate) struct PointSink {
    points: Vec<[f64; 3]>,
    dropped: usize,
}

impl PointSink {
    /// A sink with room for `capacity` points (capped, since headers may lie).
    pub(crate) fn with_capacity(capacity: usize) -> Self {
        PointSink {
            points: Vec::with_capacity(capacity.min(1 << 20)),
            dropped: 0,
        }
    }

    /// Adds a point given in `f32`.
    pub(crate) fn push(&mut self, p: [f32; 3]) {
        self.push_f64(p.map(f64::from));
    }

    /// Adds a point given in `f64` (kept in `f64`; [`CloudF64::to_f32`] converts).
    pub(crate) fn push_f64(&mut self, p: [f64; 3]) {
        if p.iter().all(|c| c.is_finite()) {
            self.points.push(p);
        } else {
            self.dropped += 1;
        }
    }
}
