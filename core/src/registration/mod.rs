//! Registration: patch scores and the learnable log-domain optimal transport (facts §5.4),
//! local-to-global registration (§5.5) and weighted Kabsch (§5.6).
//!
//! [`register`] streams the P selected patch pairs of the matching stage through the optimal
//! transport one pair at a time and returns the dense correspondences and the 4×4 transform;
//! its workspace regions are listed by [`plan::region`].

pub mod kabsch;
pub mod lgr;
pub mod optimal_transport;
pub mod plan;

pub use kabsch::{IDENTITY, Transform, weighted_kabsch};
pub use lgr::{FineCloud, Observed, PatchPairs, Registration, register};
pub use optimal_transport::{OtPath, SinkhornMode, alpha};
