//! The board's memory map (`memory.x` for cortex-m-rt's `link.x`) and a linker map file.
//!
//! Both MPS2 boards map 4 MiB at 0x0 (the image) and 4 MiB of RAM at 0x2000_0000 (data, bss,
//! stack); the arena goes to the board's 16 MiB PSRAM: 0x2100_0000 on AN386, 0x6000_0000 on
//! AN500.

use std::path::PathBuf;

fn main() {
    let an386 = std::env::var_os("CARGO_FEATURE_AN386").is_some();
    let an500 = std::env::var_os("CARGO_FEATURE_AN500").is_some();
    let psram = match (an386, an500) {
        (true, false) => "0x21000000",
        (false, true) => "0x60000000",
        _ => panic!("choose exactly one board feature: an386 or an500"),
    };
    let memory = format!(
        "MEMORY
{{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM : ORIGIN = 0x20000000, LENGTH = 4M
  PSRAM : ORIGIN = {psram}, LENGTH = 16M
}}

/* The registration arena: uninitialised (NOLOAD), zeroed by the firmware before use; placed
   before .data so that the location counter is back in RAM for the heap and stack symbols. */
SECTIONS
{{
  .arena (NOLOAD) : ALIGN(64)
  {{
    *(.arena .arena.*);
  }} > PSRAM
}} INSERT BEFORE .data;
"
    );
    let out = PathBuf::from(std::env::var_os("OUT_DIR").unwrap());
    std::fs::write(out.join("memory.x"), memory).unwrap();
    println!("cargo::rustc-link-search={}", out.display());
    println!("cargo::rustc-link-arg=-Tlink.x");
    // OUT_DIR is <target>/<triple>/<profile>/build/<pkg>-<hash>/out: the map goes beside the
    // binary, `speal-firmware.map`.
    let profile_dir = out.ancestors().nth(3).unwrap_or(&out);
    println!(
        "cargo::rustc-link-arg=-Map={}",
        profile_dir.join("speal-firmware.map").display()
    );
    println!("cargo::rerun-if-changed=build.rs");
}
