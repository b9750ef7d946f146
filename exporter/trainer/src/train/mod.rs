//! Training-only parts (facts §6, spec §5): the ground truth a training step needs
//! ([`ground_truth`]: patch overlaps of node and skeleton pairs, the sampled patch pairs) and
//! the losses on burn tensors ([`loss`]).

pub mod ground_truth;
pub mod loss;
