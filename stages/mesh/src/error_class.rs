//! What kind of failure an error is: the classes the orchestrator turns into its failure kinds
//! (summary, exit codes, retries). Every stage crate's error type classifies itself with a
//! `class()` over all its variants, so the pipeline's adapters never guess at the call site.

/// The failure class of a stage error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorClass {
    /// This study's data (CT, mesh, parameters, bundle) is unusable; running again will not help.
    Input,
    /// A numerical step failed (no convergence, a surface that cannot be meshed).
    Numerical,
    /// The environment failed: the file system, a missing or crashing external program.
    External,
    /// A bug: output the code itself made is inconsistent.
    Internal,
}
