//! The trainer's integration tests in one binary.

mod reference_autodiff;
mod sinkhorn;
mod train_tiny;
