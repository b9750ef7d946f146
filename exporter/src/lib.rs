//! The std side of speal-rs: blob writer, point cloud I/O and the `speal` command-line tool.

pub mod blob;
pub mod cloud;
pub mod export;
pub mod import;
pub mod info;
pub mod reference;
