//! TetGen 1.5 (Debian `libtet1.5-dev`, AGPL-3.0) through a small C++ shim (`csrc/`), with every
//! call run in a crash-isolated worker process.
//!
//! TetGen 1.5.0 segfaults on self-intersecting input with `Y`, aborts on an assertion for
//! all-coplanar input and returns 0 tets without an error for an open surface (what we saw when
//! running it), so [`tetrahedralize`] writes the input to a temporary file, starts
//! a worker ([`WorkerCommand`]: normally the pipeline binary's hidden `tetgen-worker`
//! subcommand, which calls [`worker_main`]), and reads the result back. A crash, a timeout or a
//! refusal is a [`TetgenError`] naming the study and the switch string; the calling process
//! lives on.
//!
//! ```no_run
//! # fn main() -> Result<(), tavr_tetgen_sys::TetgenError> {
//! use std::time::Duration;
//! use tavr_tetgen_sys::{cube, tetrahedralize, WorkerCommand};
//! let worker = WorkerCommand::new("/usr/local/bin/pipeline", ["tetgen-worker"]);
//! let mesh = tetrahedralize("study-1", &cube([0.0; 3], [1.0; 3]), "pq1.2YQ", &worker, Duration::from_secs(30))?;
//! assert_eq!(&mesh.points[..8], &cube([0.0; 3], [1.0; 3]).points[..]);
//! # Ok(()) }
//! ```

mod error;
mod ffi;
mod isolated;
mod mesher;
mod status;
mod surface;
pub mod switches;
mod wire;

pub use error::TetgenError;
pub use isolated::{
    ENV_CPU_SECONDS, ENV_MAX_MEMORY, ENV_PARENT, ENV_REQUEST, ENV_RESPONSE, SCRATCH_PREFIX,
    WorkerCommand, exit, tetrahedralize, tetrahedralize_unchecked, worker_main, worker_run,
};
pub use mesher::{MeshError, tetrahedralize_unisolated};
pub use status::TetgenStatus;
pub use surface::{SurfaceReport, TetInput, TetMesh, check_surface, cube};
