//! The `pipeline` binary: parse the command line, run, map errors to exit codes.

use std::process::ExitCode;

fn main() -> ExitCode {
    // Before any thread starts: the heart net's layer buffers reuse freed memory instead of
    // page-faulting fresh mmap'd blocks (tavr_infer::malloc).
    tavr_infer::malloc::retain_freed_memory();
    pipeline::cli::main()
}
