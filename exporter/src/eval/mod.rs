//! Evaluation of registrations against ground truth (facts §6.6): per-pair errors, success and
//! the summary, in the JSON schema that `speal eval` and `speal baseline` share ([`report`]);
//! the runner over a dataset with the core engine or any other [`run::Registrar`] ([`run`]).

pub mod report;
pub mod run;

pub use report::{PairReport, Report, Summary};
pub use run::{Engine, EvalOptions, Registered, Registrar, evaluate};
