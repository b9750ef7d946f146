//! The embedded default model (feature `default-model`; header
//! `core/include/speal_default_model.h`): `models/default/speal-lidar.speal`, 64-byte aligned,
//! for `speal_model_open` without a file system.
#![allow(unsafe_code)]

static BLOB: &[u8] = speal_core::include_blob!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../models/default/speal-lidar.speal"
));

/// First byte of the embedded default model (64-byte aligned, static): pass it with
/// `speal_default_model_len()` to `speal_model_open`.
#[unsafe(no_mangle)]
pub extern "C" fn speal_default_model_data() -> *const u8 {
    BLOB.as_ptr()
}

/// Bytes of the embedded default model.
#[unsafe(no_mangle)]
pub extern "C" fn speal_default_model_len() -> usize {
    BLOB.len()
}
