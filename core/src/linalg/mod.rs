//! Dense linear algebra on row-major f32 slices.

pub mod dense;
pub mod gemm;
pub mod kernels;

pub use gemm::{Elem, MatMut, MatRef, PACK_LEN, gemm, pack_floats};
