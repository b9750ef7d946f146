//! The trainer side of speal-rs: the burn reference model ([`reference`]), trainable on any burn
//! backend.

pub mod reference;
pub mod train;
