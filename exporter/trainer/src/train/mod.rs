//! Training (spec §5, facts §6): initial weights ([`init`]), the parameters by state-dict key
//! ([`params`]), the ground truth of a training pair ([`ground_truth`]: patch overlaps of node
//! and skeleton pairs, the sampled patch pairs), the losses on burn tensors ([`loss`]), the
//! point matching loss fused with its optimal transport and backward ([`sinkhorn`]), one
//! training step ([`step`]), the optimiser ([`adam`]), the run folder ([`checkpoint`]) and the
//! loop ([`run`]).

pub mod adam;
pub mod checkpoint;
pub mod ground_truth;
pub mod init;
pub mod loss;
pub mod params;
pub mod run;
pub mod sinkhorn;
pub mod step;
