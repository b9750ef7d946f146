//! libFuzzer entry of [`speal_fuzz::checkpoint_import`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| speal_fuzz::checkpoint_import(data));
