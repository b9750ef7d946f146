//! Skeleton-Aware Geometric Transformer (facts §4, spec §3).

pub mod geometry;
pub mod params;
