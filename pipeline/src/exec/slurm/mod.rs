//! The Slurm executor: `pipeline submit` turns a cohort into array jobs, and each array task
//! runs the hidden `pipeline exec-task` worker for one stage group of K consecutive studies
//! (`--studies-per-task`) against the shared store, each study on its own.
//!
//! ```text
//! pure (unit + snapshot tests)          impure (spawns sbatch/squeue/scontrol; e2e tests)
//!   profile.rs    workflows/slurm/*.yaml  submit.rs  write runs/<id>/slurm/*, call sbatch
//!   layout.rs     groups, chunks          task.rs    the worker: lease, plan one study, run
//!   directives.rs #SBATCH, steps, deps    lease.rs   per-study lease (host, pid, Slurm job)
//!   script.rs     script text             queue.rs   squeue + scontrol → task states
//!   parse.rs      sbatch/squeue/scontrol  gres.rs    sinfo GRES → GPUs for the gpu group
//!                                                    (its parsing and decision are pure)
//! ```
//!
//! A submission (`runs/<id>/slurm/`): `studies.txt` (index → study), `<group>.sbatch`,
//! `report.sbatch`, `abaqus.sbatch`, `submit.sh` (the same sbatch calls as shell),
//! `jobs.json` (job ids, rewritten after every sbatch call), task logs `%x-%A_%a.log`.
//!
//! Task lifecycle: `PENDING → RUNNING → (COMPLETED | FAILED | CANCELLED | TIMEOUT …)`; a task
//! re-plans its study, exits 0 at once when the group's jobs are already in the store, and
//! otherwise runs them through the local executor (same publish protocol as `pipeline run`),
//! so a requeue, a duplicate or a re-submission never redoes or corrupts finished work.

pub mod directives;
pub mod gres;
pub mod layout;
pub mod lease;
pub mod parse;
pub mod profile;
pub mod queue;
pub mod script;
pub mod submit;
pub mod task;
pub mod view;

/// `pipeline submit`: an `sbatch` call failed (the jobs submitted before it were cancelled).
pub const SLURM_SUBMIT_FAILED: u8 = crate::exit_codes::PipelineExitCode::SLURM_SUBMIT_FAILED;

/// Version of `runs/<id>/slurm/jobs.json`: 2 added `studies_per_task` (and a chunk's
/// `per_task`/`studies`); format 1 files are read as one study per task.
pub const JOBS_FORMAT: u32 = 2;
