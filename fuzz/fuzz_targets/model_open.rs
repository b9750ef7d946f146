//! libFuzzer entry of [`speal_fuzz::model_open`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| speal_fuzz::model_open(data));
