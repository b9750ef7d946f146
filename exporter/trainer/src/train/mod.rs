//! Training (spec §5, facts §6): initial weights, parameters by key, the optimiser.

pub mod adam;
pub mod checkpoint;
pub mod init;
pub mod params;
