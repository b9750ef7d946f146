//! # speal-core
//!
//! `no_std`, heap-free, f32 inference of SPEAL (skeletal-prior point cloud registration), built
//! on GeoTransformer. With the skeleton branch off (`num_skeleton = 0`) the network is exactly
//! GeoTransformer (SPEAL_SPEC rule zero).
//!
//! The pipeline, one module per stage:
//! pyramid → [`backbone`] → [`skeleton`] → [`transformer`] → [`matching`] →
//! [`registration`], chained end to end by [`register()`];
//! at the edges the weight [`blob`] format and the C ABI (`capi`, feature `capi`).
//!
//! * [`Model::open`] verifies a blob and resolves every tensor in place (no copy).
//! * [`workspace`] sizes the one caller-provided arena all inference runs in.
//! * [`Error`] is the single, `Copy` error type, with stable codes for C.
#![no_std]
#![deny(unsafe_code)]
#![warn(missing_docs)]

#[cfg(feature = "std")]
extern crate std;

#[cfg(target_endian = "big")]
compile_error!(
    "speal-core views little-endian blob tensors in place and needs a little-endian target"
);

pub mod arena;
pub mod backbone;
pub mod blob;
pub mod config;
pub mod error;
pub mod heading;
pub mod input;
pub mod linalg;
pub mod matching;
pub mod model;
pub mod nn;
pub mod pyramid;
pub mod register;
pub mod registration;
pub mod skeleton;
pub mod tensor;
pub mod transformer;
pub mod workspace;

#[cfg(feature = "capi")]
pub mod capi;

pub use config::{ModelConfig, Preset};
pub use error::{Error, Result};
pub use heading::{Heading, register_headings};
pub use model::Model;
pub use register::{Options, RegisterOutput, Stage, register, register_staged};
pub use workspace::{Capacity, workspace_bytes};
