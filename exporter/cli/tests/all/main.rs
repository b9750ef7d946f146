//! All tests of the `speal` tool in one binary (one link instead of one per file).

mod cli;
mod cli_baseline;
mod cli_hostile;
mod cli_register;
mod eval;
mod import_export;
mod synth;
mod train;
