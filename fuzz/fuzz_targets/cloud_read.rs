//! libFuzzer entry of [`speal_fuzz::cloud_read`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| speal_fuzz::cloud_read(data));
