//! The engine's one error type: small, `Copy`, with stable numeric codes for the C ABI.

use core::ffi::CStr;
use core::fmt;

use crate::model::schema::TensorKey;
use crate::tensor::Shape;

/// Which of the two clouds of a registration an input error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum CloudId {
    /// The reference (target) cloud.
    Ref = 0,
    /// The source cloud, mapped into the reference frame by the result.
    Src = 1,
}

impl CloudId {
    /// Lower-case name, as in the facts sheet ("ref", "src").
    pub const fn name(self) -> &'static str {
        match self {
            CloudId::Ref => "ref",
            CloudId::Src => "src",
        }
    }
}

/// A sized resource of the static memory model (see [`crate::workspace::Capacity`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resource {
    /// Input points of one cloud (pyramid level 0).
    InputPoints,
    /// Points of one cloud at a pyramid level `> 0`.
    LevelPoints(u8),
    /// Superpoints (coarsest level) of one cloud.
    Superpoints,
    /// Skeleton points of one cloud.
    SkeletonPoints,
    /// Dense output correspondences.
    Correspondences,
    /// Caller memory handed to the engine (arena or model storage), in bytes.
    Bytes,
}

impl fmt::Display for Resource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Resource::InputPoints => f.write_str("input points per cloud"),
            Resource::LevelPoints(l) => write!(f, "points per cloud at pyramid level {l}"),
            Resource::Superpoints => f.write_str("superpoints per cloud"),
            Resource::SkeletonPoints => f.write_str("skeleton points per cloud"),
            Resource::Correspondences => f.write_str("correspondences"),
            Resource::Bytes => f.write_str("bytes of caller memory"),
        }
    }
}

/// What a cloud has too few of for the model to run (facts §8 item 44, spec §2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shortage {
    /// Points at a pyramid level.
    LevelPoints(u8),
    /// Fine (level-1) points, fewer than the patch size K.
    FinePoints,
    /// Superpoints: fewer than `angle_k + 1` (the structure embedding's k-NN) or than `N_s`.
    Superpoints,
}

impl fmt::Display for Shortage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Shortage::LevelPoints(l) => write!(f, "points at pyramid level {l}"),
            Shortage::FinePoints => f.write_str("fine points"),
            Shortage::Superpoints => f.write_str("superpoints"),
        }
    }
}

/// Every way the engine can fail. Each variant has a stable [`Error::code`] for C callers.
///
/// Blob errors come from [`crate::blob`] and [`crate::Model::open`]; input errors from
/// validating the clouds against the model and the [`crate::workspace::Capacity`].
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Error {
    /// The blob does not start with [`crate::blob::MAGIC`].
    BadMagic,
    /// The blob's format version is not one this engine reads.
    UnsupportedVersion {
        /// Version stored in the blob.
        found: u32,
    },
    /// The CRC-32 over header and payload does not match the stored one.
    CrcMismatch {
        /// CRC stored in the blob.
        stored: u32,
        /// CRC computed over the bytes.
        computed: u32,
    },
    /// The blob ends before the length its prefix announces.
    Truncated {
        /// Bytes the blob needs.
        needed: u64,
        /// Bytes available.
        available: u64,
    },
    /// The blob's first byte is not aligned as in-place f32 views require.
    Misaligned {
        /// Required alignment of the blob start, in bytes.
        required: u32,
    },
    /// The header passed the CRC but does not decode (a writer bug or a foreign file).
    MalformedHeader,
    /// A tensor-table entry is unusable: unknown dtype, bad rank, misaligned or out of the payload,
    /// or a duplicate name.
    BadTensorTable {
        /// Position of the entry in the table.
        entry: u32,
    },
    /// The configuration needs a tensor the blob lacks.
    MissingTensor {
        /// The tensor the configuration needs.
        key: TensorKey,
    },
    /// A tensor's shape disagrees with the configuration.
    IllShapedTensor {
        /// The tensor.
        key: TensorKey,
        /// Shape the configuration implies.
        expected: Shape,
        /// Shape stored in the blob.
        found: Shape,
    },
    /// The blob holds a tensor the configuration does not use (a blob of another layout).
    UnexpectedTensor {
        /// Position of the first such entry in the table.
        entry: u32,
    },
    /// A configuration field is out of its documented range (spec §6).
    InvalidConfig {
        /// Dotted field name, e.g. `backbone.group_norm`.
        field: &'static str,
    },
    /// A cloud has no points.
    EmptyCloud {
        /// Which cloud.
        cloud: CloudId,
    },
    /// A coordinate is NaN or infinite.
    NonFiniteCoordinate {
        /// Which cloud.
        cloud: CloudId,
        /// Index of the first offending point.
        index: u32,
    },
    /// A stage's features (or the skeleton derived from them) are NaN or infinite: the model's
    /// weights are not finite or overflow on this input.
    NonFiniteFeature {
        /// Which cloud.
        cloud: CloudId,
    },
    /// A cloud is too small for the model (e.g. fewer fine points than the patch size).
    TooFewPoints {
        /// Which cloud.
        cloud: CloudId,
        /// What it has too few of.
        what: Shortage,
        /// How many the model needs.
        needed: u32,
        /// How many there are.
        found: u32,
    },
    /// An input needs more than the capacity the workspace was planned for.
    CapacityExceeded {
        /// The exhausted resource.
        what: Resource,
        /// How many were needed.
        needed: u64,
        /// The capacity.
        capacity: u64,
    },
    /// Caller memory (arena or model storage) is not aligned as required.
    MemoryMisaligned {
        /// Required alignment in bytes.
        required: u32,
    },
    /// A required pointer argument of the C ABI is null.
    NullArgument,
    /// An internal consistency check failed (a bug in the engine, never an input problem).
    Internal,
    /// The capacity description itself is inconsistent (e.g. a level cap above the previous level's).
    InvalidCapacity {
        /// Dotted field name, e.g. `level_points[2]`.
        field: &'static str,
    },
    /// The workspace for the capacity does not fit in the target's address space (more than
    /// `isize::MAX` bytes, e.g. a large capacity on a 32-bit target).
    WorkspaceTooLarge,
    /// A coordinate lies farther from the origin than f32 resolves at the model's scale
    /// ([`crate::ModelConfig::coordinate_limit`]): georeferenced coordinates (UTM, ECEF) or
    /// the wrong units.
    CoordinateOutOfRange {
        /// Which cloud.
        cloud: CloudId,
        /// Index of the first offending point.
        index: u32,
        /// The offending coordinate, metres.
        value: f32,
        /// The model's limit, metres.
        limit: f32,
    },
}

impl Error {
    /// Stable numeric code (never 0; 0 means success in the C ABI). Codes are never reused.
    pub const fn code(&self) -> i32 {
        match self {
            Error::BadMagic => 1,
            Error::UnsupportedVersion { .. } => 2,
            Error::CrcMismatch { .. } => 3,
            Error::Truncated { .. } => 4,
            Error::Misaligned { .. } => 5,
            Error::MalformedHeader => 6,
            Error::BadTensorTable { .. } => 7,
            Error::MissingTensor { .. } => 8,
            Error::IllShapedTensor { .. } => 9,
            Error::InvalidConfig { .. } => 10,
            Error::UnexpectedTensor { .. } => 11,
            Error::EmptyCloud { .. } => 20,
            Error::NonFiniteCoordinate { .. } => 21,
            Error::TooFewPoints { .. } => 22,
            Error::CapacityExceeded { .. } => 23,
            Error::MemoryMisaligned { .. } => 24,
            Error::InvalidCapacity { .. } => 25,
            Error::NonFiniteFeature { .. } => 26,
            Error::WorkspaceTooLarge => 27,
            Error::CoordinateOutOfRange { .. } => 28,
            Error::NullArgument => 30,
            Error::Internal => 99,
        }
    }

    /// The cloud an input error is about, if it is about one.
    pub const fn cloud(&self) -> Option<CloudId> {
        match *self {
            Error::EmptyCloud { cloud }
            | Error::NonFiniteCoordinate { cloud, .. }
            | Error::CoordinateOutOfRange { cloud, .. }
            | Error::NonFiniteFeature { cloud }
            | Error::TooFewPoints { cloud, .. } => Some(cloud),
            _ => None,
        }
    }

    /// Every code with its one-line description (NUL-terminated for C), in code order.
    pub const CODES: &'static [(i32, &'static CStr)] = &[
        (1, c"bad magic: not a speal weight blob"),
        (2, c"unsupported blob format version"),
        (3, c"blob CRC-32 mismatch (corrupted blob)"),
        (4, c"blob truncated"),
        (5, c"blob misaligned: its start must be 4-byte aligned"),
        (6, c"malformed blob header"),
        (7, c"bad tensor table entry in blob"),
        (8, c"tensor missing from blob"),
        (9, c"tensor shape disagrees with the model configuration"),
        (10, c"model configuration out of range"),
        (
            11,
            c"blob holds a tensor the model configuration does not use",
        ),
        (20, c"empty point cloud"),
        (21, c"non-finite point coordinate"),
        (22, c"too few points for the model"),
        (23, c"capacity exceeded"),
        (24, c"caller memory misaligned"),
        (25, c"invalid capacity description"),
        (
            26,
            c"non-finite features: the model's weights are not finite or overflow",
        ),
        (
            27,
            c"the workspace for this capacity exceeds the address space: lower the capacity",
        ),
        (
            28,
            c"coordinate beyond the range f32 resolves at the model's scale",
        ),
        (30, c"null pointer argument"),
        (99, c"internal consistency check failed"),
    ];

    /// The one-line description of a numeric code, or `None` for an unknown code.
    pub fn describe_code(code: i32) -> Option<&'static str> {
        Self::describe_code_c(code).and_then(|d| d.to_str().ok())
    }

    /// [`Error::describe_code`] as a C string.
    pub fn describe_code_c(code: i32) -> Option<&'static CStr> {
        Self::CODES
            .iter()
            .find(|(c, _)| *c == code)
            .map(|(_, d)| *d)
    }

    /// The one-line description of this error's code.
    pub fn description(&self) -> &'static str {
        Self::describe_code(self.code()).unwrap_or("unknown error")
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.description())?;
        match *self {
            Error::BadMagic | Error::MalformedHeader | Error::NullArgument | Error::Internal => {
                Ok(())
            }
            Error::UnsupportedVersion { found } => {
                write!(
                    f,
                    ": found {found}, this engine reads {}",
                    crate::blob::FORMAT_VERSION
                )
            }
            Error::CrcMismatch { stored, computed } => {
                write!(f, ": stored {stored:#010x}, computed {computed:#010x}")
            }
            Error::Truncated { needed, available } => {
                write!(f, ": needs {needed} bytes, {available} available")
            }
            Error::Misaligned { required } | Error::MemoryMisaligned { required } => {
                write!(f, " (required alignment {required} bytes)")
            }
            Error::BadTensorTable { entry } | Error::UnexpectedTensor { entry } => {
                write!(f, ": entry {entry}")
            }
            Error::MissingTensor { key } => write!(f, ": {key}"),
            Error::IllShapedTensor {
                key,
                expected,
                found,
            } => write!(f, ": {key} is {found}, expected {expected}"),
            Error::InvalidConfig { field } | Error::InvalidCapacity { field } => {
                write!(f, ": {field}")
            }
            Error::EmptyCloud { cloud } | Error::NonFiniteFeature { cloud } => {
                write!(f, ": {} cloud", cloud.name())
            }
            Error::NonFiniteCoordinate { cloud, index } => {
                write!(f, ": {} cloud, point {index}", cloud.name())
            }
            Error::TooFewPoints {
                cloud,
                what,
                needed,
                found,
            } => write!(
                f,
                ": {} cloud has {found} {what}, the model needs at least {needed}",
                cloud.name()
            ),
            Error::CapacityExceeded {
                what,
                needed,
                capacity,
            } => write!(f, ": {needed} {what} needed, capacity {capacity}"),
            Error::CoordinateOutOfRange {
                cloud,
                index,
                value,
                limit,
            } => write!(
                f,
                ": {} cloud, point {index} has a coordinate of {value:e} m, beyond ±{limit} m \
                 (where the f32 step reaches 1/64 of the model's first voxel): subtract a \
                 common offset from both clouds in f64 first (e.g. the reference's centroid) \
                 and compose it back into the transform, or check the units",
                cloud.name()
            ),
            Error::WorkspaceTooLarge => write!(
                f,
                " (at most {} bytes on this {}-bit target)",
                isize::MAX,
                usize::BITS
            ),
        }
    }
}

#[cfg(feature = "std")]
extern crate std;

#[cfg(feature = "std")]
impl std::error::Error for Error {}

/// Result alias used throughout the engine.
pub type Result<T> = core::result::Result<T, Error>;
