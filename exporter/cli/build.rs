//! Embeds the default model when `models/default/speal-lidar.speal` exists (cfg
//! `speal_default_model`); without it `speal register` needs `--model`.

use std::path::PathBuf;

fn main() {
    let dir = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_default())
        .join("../../models/default");
    println!("cargo::rustc-check-cfg=cfg(speal_default_model)");
    println!("cargo::rerun-if-changed={}", dir.display());
    if dir.join("speal-lidar.speal").is_file() {
        println!("cargo::rustc-cfg=speal_default_model");
    }
}
