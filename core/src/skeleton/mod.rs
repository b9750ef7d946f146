//! Skeleton Extraction Module (spec §2).

pub mod params;
pub mod plan;
pub mod sem;

pub use sem::{Skeleton, extract};
