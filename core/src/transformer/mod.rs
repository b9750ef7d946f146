//! Skeleton-Aware Geometric Transformer (facts §4, spec §3), streaming (spec §3.6).
//!
//! [`forward`] runs the blocks on both clouds' tokens `[superpoints; skeleton points]`:
//! structure embeddings row by row ([`embedding`], interpolation [`tables`]; the tabulated
//! skeleton terms as block products, [`skeletal`]), self and cross attention ([`attention`]),
//! `out_proj` and L2 normalisation. With `num_skeleton = 0` it is GeoTransformer's transformer.

pub mod attention;
pub mod basis;
pub mod embedding;
pub mod forward;
pub mod geometry;
pub mod params;
pub mod plan;
pub mod skeletal;
pub mod tables;

pub use embedding::EmbeddingMode;
pub use forward::{CloudFeatures, CloudInput, Observed, check_superpoints, forward};
