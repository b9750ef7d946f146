//! The firmware's pair and trained `speal-micro` blob (`host-tests/firmware/data`), and that
//! blob opened through the C ABI.
#![allow(unsafe_code)]

use std::path::PathBuf;

use speal_core::capi::{SpealModel, speal_model_open, speal_model_storage_size};
use speal_exporter::blob::AlignedBytes;

/// A file of `host-tests/firmware/data`.
pub fn path(name: &str) -> PathBuf {
    crate::workspace_root()
        .join("host-tests/firmware/data")
        .join(name)
}

/// A raw little-endian `x, y, z` f32 cloud of the firmware's data (`ref.f32`, `src.f32`).
pub fn points(name: &str) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(path(name)).unwrap();
    crate::golden::points(&bytemuck::pod_collect_to_vec::<u8, f32>(&bytes))
}

/// The trained `speal-micro` blob.
pub fn blob() -> AlignedBytes {
    AlignedBytes::read(&path("micro.speal")).unwrap()
}

/// A blob opened with `speal_model_open`, with the storage it lives in.
#[derive(Debug)]
pub struct CModel {
    /// The handle for the C entry points (valid while `self` lives).
    pub model: *const SpealModel,
    _storage: Vec<u64>,
}

impl CModel {
    /// Opens `bytes` (which must outlive the handle's use) through the C ABI; panics on an
    /// error code.
    pub fn open(bytes: &[u8]) -> CModel {
        let mut storage = vec![0u64; speal_model_storage_size().div_ceil(8)];
        let mut model: *const SpealModel = std::ptr::null();
        // SAFETY: `bytes` and the storage are live and do not alias; `model` is writable.
        let rc = unsafe {
            speal_model_open(
                bytes.as_ptr(),
                bytes.len(),
                storage.as_mut_ptr().cast(),
                storage.len() * 8,
                &mut model,
            )
        };
        assert_eq!(rc, 0, "speal_model_open");
        CModel {
            model,
            _storage: storage,
        }
    }
}
