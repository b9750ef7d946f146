//! libFuzzer entry of [`speal_fuzz::c_abi`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| speal_fuzz::c_abi(data));
