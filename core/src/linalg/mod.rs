//! Dense linear algebra on row-major f32 slices.

pub mod dense;
pub mod gemm;

pub use gemm::{MatMut, MatRef, gemm};
