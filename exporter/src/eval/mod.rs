//! Evaluation of registrations against ground truth (facts §6.6): per-pair errors, success and
//! the summary, in the JSON schema that `speal eval` and `speal baseline` share ([`report`]).

pub mod report;

pub use report::{PairReport, Report, Summary};
