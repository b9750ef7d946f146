//! libFuzzer entry of [`speal_fuzz::register`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| speal_fuzz::register(data));
