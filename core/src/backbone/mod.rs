//! KPConv-FPN backbone (facts §2–§3): parameters, operators, workspace plan and forward pass.

pub mod forward;
pub mod ops;
pub mod params;
pub mod plan;

pub use forward::{BackboneOutput, OutputRegions, carve_outputs, forward, forward_into};
