//! Orchestration for the TAVR mesh pipeline: CLI, cohort schema, planner, store, executors, report.
//!
//! No science lives here: every numerical step is a function of a `stages/*` crate, wired in
//! through a small adapter in [`stages`]. See `src/README.md` for the module map.

pub mod cli;
pub mod cohort;
pub mod errors;
pub mod exec;
pub mod exit_codes;
pub mod key;
pub mod plan;
pub mod report;
pub mod stages;
pub mod store;
