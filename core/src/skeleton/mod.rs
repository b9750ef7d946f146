//! Skeleton Extraction Module (spec §2).

pub mod params;
