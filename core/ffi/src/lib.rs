//! `libspeal.a`: the speal-core C ABI as a static library.
//!
//! On hosted targets the library links `std` (so a host C program needs `-lpthread -ldl -lm`);
//! on bare-metal targets (`target_os = "none"`, e.g. `thumbv7em-none-eabihf`) it is `no_std`
//! and brings a panic handler that parks the core. The engine never panics by design: every
//! failure is an error code, so the handler is a last line of defence only.
//!
//! Feature `default-model` adds the shipped default model (`speal_default_model_data` and
//! `speal_default_model_len`, header `core/include/speal_default_model.h`).
#![cfg_attr(target_os = "none", no_std)]

pub use speal_core::capi;

#[cfg(feature = "default-model")]
pub mod default_model;

#[cfg(target_os = "none")]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    loop {
        core::hint::spin_loop();
    }
}
