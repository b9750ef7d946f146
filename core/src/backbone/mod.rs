//! KPConv-FPN backbone (facts §2–§3): parameters, operators, the static memory plan and the
//! forward pass.

pub mod forward;
pub mod layout;
pub mod ops;
pub mod params;
pub mod plan;

pub use forward::{BackboneOutput, forward, run};
