//! Feature `default-model`: embeds `models/default/speal-lidar.speal` (the shipped default
//! model); the build stops with a message when that file is absent.

use std::path::PathBuf;

fn main() {
    if std::env::var_os("CARGO_FEATURE_DEFAULT_MODEL").is_none() {
        return;
    }
    let path = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_default())
        .join("../../models/default/speal-lidar.speal");
    println!("cargo::rerun-if-changed={}", path.display());
    if !path.is_file() {
        panic!(
            "feature default-model: {} is absent (the default model is not in this checkout); \
             build without the feature and pass a blob to speal_model_open",
            path.display()
        );
    }
}
