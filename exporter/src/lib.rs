//! The std side of speal-rs without burn: blob writer, checkpoint import, point cloud I/O and
//! the library behind the `speal` command-line tool (crate `speal-cli`).

pub mod baseline;
pub mod blob;
pub mod capacity;
pub mod cloud;
pub mod dataset;
pub mod eval;
pub mod export;
pub mod geometry;
pub mod import;
pub mod info;
pub mod synth;
pub mod view;
