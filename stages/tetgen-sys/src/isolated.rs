//! Crash-isolated TetGen calls: the parent writes a request file, spawns a worker process
//! (the pipeline binary's hidden `tetgen-worker` subcommand, or the crate's test binary), waits
//! with a timeout and reads the response file. A segfault, abort, hang or memory blow-up in
//! TetGen ends the worker, and the parent returns an error for that one study.
//!
//! The worker finds its files through environment variables, so it needs no argument parsing:
//! `TAVR_TETGEN_REQUEST`, `TAVR_TETGEN_RESPONSE`, and optionally `TAVR_TETGEN_MAX_MEMORY`
//! (bytes, `RLIMIT_AS`) and `TAVR_TETGEN_CPU_SECONDS` (`RLIMIT_CPU`, a backstop).
//!
//! A worker must not outlive its caller: `kill -9` of `pipeline run` during `ca_mesh` used to
//! leave the worker running to its end and its request/response directory in `$TMPDIR` for
//! ever (found by scripts/soak.sh). The worker now asks for SIGKILL when its parent dies
//! (`PR_SET_PDEATHSIG`, checked against `TAVR_TETGEN_PARENT`), and a caller can put the scratch
//! directory where its own crash cleanup finds it ([`WorkerCommand::scratch_in`]).

use std::ffi::OsString;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use crate::error::TetgenError;
use crate::mesher::{MeshError, tetrahedralize_unisolated};
use crate::status::TetgenStatus;
use crate::surface::{TetInput, TetMesh, check_surface};
use crate::switches;
use crate::wire::{self, WireError};

pub const ENV_REQUEST: &str = "TAVR_TETGEN_REQUEST";
pub const ENV_RESPONSE: &str = "TAVR_TETGEN_RESPONSE";
pub const ENV_MAX_MEMORY: &str = "TAVR_TETGEN_MAX_MEMORY";
pub const ENV_CPU_SECONDS: &str = "TAVR_TETGEN_CPU_SECONDS";
pub const ENV_PARENT: &str = "TAVR_TETGEN_PARENT";
/// Name prefix of the per-call scratch directory (request and response files).
pub const SCRATCH_PREFIX: &str = ".tavr-tetgen-";

/// Bytes of worker stdout/stderr kept for error messages.
const TAIL_BYTES: usize = 4096;

/// How to start a worker process: `program args…` with `env` added. The request and response
/// paths are passed in the environment (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerCommand {
    pub program: PathBuf,
    pub args: Vec<OsString>,
    pub env: Vec<(OsString, OsString)>,
    /// Address-space limit of the worker (`RLIMIT_AS`), if any.
    pub max_memory_bytes: Option<u64>,
    /// Where the per-call scratch directory goes (default: `std::env::temp_dir()`).
    pub scratch_dir: Option<PathBuf>,
}

impl WorkerCommand {
    /// `program args…`, no extra environment, no memory limit.
    pub fn new(
        program: impl Into<PathBuf>,
        args: impl IntoIterator<Item = impl Into<OsString>>,
    ) -> Self {
        WorkerCommand {
            program: program.into(),
            args: args.into_iter().map(Into::into).collect(),
            env: Vec::new(),
            max_memory_bytes: None,
            scratch_dir: None,
        }
    }

    /// Puts each call's scratch directory (`.tavr-tetgen-*`, removed when the call returns)
    /// inside `dir`, e.g. a job's output directory, whose crash cleanup then also covers it.
    #[must_use]
    pub fn scratch_in(mut self, dir: impl Into<PathBuf>) -> Self {
        self.scratch_dir = Some(dir.into());
        self
    }

    /// The running executable re-executed as `<exe> tetgen-worker` (the pipeline binary).
    pub fn current_exe_subcommand(subcommand: &str) -> std::io::Result<Self> {
        Ok(WorkerCommand::new(std::env::current_exe()?, [subcommand]))
    }
}

/// Meshes `input` with TetGen in a worker process, after the surface pre-checks (closed,
/// manifold, consistently oriented, not flat).
///
/// `study` only labels errors. `switches` is TetGen's switch string without `-` (for example
/// `pq1.2a0.05YQ`); see [`crate::switches`] for what is allowed. The worker is killed after
/// `timeout`.
pub fn tetrahedralize(
    study: &str,
    input: &TetInput,
    switches: &str,
    worker: &WorkerCommand,
    timeout: Duration,
) -> Result<TetMesh, TetgenError> {
    let report = check_surface(input);
    if !report.is_valid() {
        return Err(TetgenError::InvalidSurface {
            study: study.into(),
            switches: switches.into(),
            report: Box::new(report),
        });
    }
    tetrahedralize_unchecked(study, input, switches, worker, timeout)
}

/// [`tetrahedralize`] without the surface pre-checks (the worker still isolates crashes).
pub fn tetrahedralize_unchecked(
    study: &str,
    input: &TetInput,
    switches: &str,
    worker: &WorkerCommand,
    timeout: Duration,
) -> Result<TetMesh, TetgenError> {
    let ctx = || (study.to_string(), switches.to_string());
    switches::validate(switches).map_err(|err| TetgenError::Switches {
        study: ctx().0,
        switches: ctx().1,
        err,
    })?;
    let scratch = worker
        .scratch_dir
        .clone()
        .unwrap_or_else(std::env::temp_dir);
    let dir = tempfile::Builder::new()
        .prefix(SCRATCH_PREFIX)
        .tempdir_in(&scratch)
        .map_err(|source| TetgenError::Io {
            study: ctx().0,
            path: scratch.clone(),
            source,
        })?;
    let req = dir.path().join("request.bin");
    let res = dir.path().join("response.bin");
    std::fs::write(&req, wire::encode_request(input, switches)).map_err(|source| {
        TetgenError::Io {
            study: ctx().0,
            path: req.clone(),
            source,
        }
    })?;

    let mut cmd = Command::new(&worker.program);
    cmd.args(&worker.args)
        .envs(worker.env.iter().map(|(k, v)| (k, v)))
        .env(ENV_REQUEST, &req)
        .env(ENV_RESPONSE, &res)
        .env(ENV_CPU_SECONDS, (timeout.as_secs() + 5).to_string())
        .env(ENV_PARENT, std::process::id().to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    if let Some(m) = worker.max_memory_bytes {
        cmd.env(ENV_MAX_MEMORY, m.to_string());
    }
    let mut child = cmd.spawn().map_err(|source| TetgenError::Spawn {
        study: ctx().0,
        switches: ctx().1,
        program: worker.program.clone(),
        source,
    })?;
    let out = child.stdout.take().map(tail_reader);
    let err = child.stderr.take().map(tail_reader);

    let start = Instant::now();
    let status = loop {
        match child.try_wait() {
            Ok(Some(s)) => break Ok(s),
            Ok(None) if start.elapsed() >= timeout => {
                let _ = child.kill();
                let _ = child.wait();
                break Err(());
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(
                if start.elapsed() < Duration::from_secs(1) {
                    2
                } else {
                    20
                },
            )),
            Err(source) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(TetgenError::Io {
                    study: ctx().0,
                    path: worker.program.clone(),
                    source,
                });
            }
        }
    };
    let join = |h: Option<std::thread::JoinHandle<Vec<u8>>>| {
        h.and_then(|h| h.join().ok()).unwrap_or_default()
    };
    let mut output = join(out);
    output.extend(join(err));
    let output =
        String::from_utf8_lossy(&output[output.len().saturating_sub(TAIL_BYTES)..]).into_owned();

    let Ok(status) = status else {
        return Err(TetgenError::Timeout {
            study: ctx().0,
            switches: ctx().1,
            seconds: timeout.as_secs_f64(),
            output,
        });
    };
    if !status.success() {
        use std::os::unix::process::ExitStatusExt;
        if let Some(signal) = status.signal() {
            return Err(TetgenError::Crashed {
                study: ctx().0,
                switches: ctx().1,
                signal,
                output,
            });
        }
        return Err(TetgenError::WorkerFailed {
            study: ctx().0,
            switches: ctx().1,
            code: status.code().unwrap_or(-1),
            output,
        });
    }
    let bytes = std::fs::read(&res).map_err(|source| TetgenError::Io {
        study: ctx().0,
        path: res.clone(),
        source,
    })?;
    match wire::decode_response(&bytes) {
        Ok(Ok(mesh)) => Ok(mesh),
        Ok(Err(WireError {
            status,
            code,
            message,
        })) => Err(TetgenError::Rejected {
            study: ctx().0,
            switches: ctx().1,
            status: TetgenStatus::check(status, code)
                .err()
                .unwrap_or(TetgenStatus::Unknown(status)),
            message,
            output,
        }),
        Err(source) => Err(TetgenError::Io {
            study: ctx().0,
            path: res,
            source,
        }),
    }
}

/// Reads a pipe to the end on a thread, keeping its last [`TAIL_BYTES`] bytes.
fn tail_reader(mut r: impl Read + Send + 'static) -> std::thread::JoinHandle<Vec<u8>> {
    std::thread::spawn(move || {
        let mut keep = Vec::new();
        let mut buf = [0u8; 8192];
        while let Ok(n) = r.read(&mut buf) {
            if n == 0 {
                break;
            }
            keep.extend_from_slice(&buf[..n]);
            if keep.len() > 2 * TAIL_BYTES {
                keep.drain(..keep.len() - TAIL_BYTES);
            }
        }
        keep
    })
}

/// Exit codes of the worker.
pub mod exit {
    /// Response written (success or a refusal TetGen reported itself).
    pub const OK: u8 = 0;
    /// The environment does not name the request and response files.
    pub const USAGE: u8 = 2;
    /// The request could not be read or the response not written.
    pub const IO: u8 = 3;
    /// The parent named in `TAVR_TETGEN_PARENT` was already gone: nothing done.
    pub const ORPHANED: u8 = 4;
}

/// Entry point of the worker process: call it from the binary's hidden `tetgen-worker`
/// subcommand and return its exit code from `main`. Reads `TAVR_TETGEN_REQUEST`, runs TetGen
/// in this process, writes `TAVR_TETGEN_RESPONSE`.
pub fn worker_main() -> ExitCode {
    let (Some(req), Some(res)) = (
        std::env::var_os(ENV_REQUEST),
        std::env::var_os(ENV_RESPONSE),
    ) else {
        eprintln!(
            "tetgen-worker: {ENV_REQUEST} and {ENV_RESPONSE} must be set (this subcommand is internal)"
        );
        return ExitCode::from(exit::USAGE);
    };
    die_with_parent();
    apply_limits();
    match worker_run(Path::new(&req), Path::new(&res)) {
        Ok(()) => ExitCode::from(exit::OK),
        Err(e) => {
            eprintln!("tetgen-worker: {e}");
            ExitCode::from(exit::IO)
        }
    }
}

/// The worker's work, given the two file paths.
pub fn worker_run(request: &Path, response: &Path) -> std::io::Result<()> {
    let bytes = std::fs::read(request)?;
    let (input, switches) = wire::decode_request(&bytes)?;
    // SAFETY: this is the sacrificial worker process; a crash here is reported by the parent.
    let result = unsafe { tetrahedralize_unisolated(&input, &switches) }.map_err(|e| {
        let (status, code) = match &e {
            MeshError::Status(s) => s.to_raw(),
            MeshError::Switches(_) => TetgenStatus::BadSwitches.to_raw(),
            MeshError::TooLarge(_) => TetgenStatus::BadCount.to_raw(),
        };
        WireError {
            status,
            code,
            message: e.to_string(),
        }
    });
    // Write then rename, so the parent never reads half a response.
    let tmp = response.with_extension("tmp");
    std::fs::write(&tmp, wire::encode_response(&result))?;
    std::fs::rename(&tmp, response)
}

/// No core dumps from expected crashes; optional memory and CPU limits from the environment.
/// Asks the kernel for SIGKILL when the parent dies, and exits if that already happened
/// (the parent's pid is in `TAVR_TETGEN_PARENT`). Linux only; elsewhere the CPU limit is the
/// backstop.
fn die_with_parent() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: prctl(PR_SET_PDEATHSIG) takes a signal number and has no memory effects.
        unsafe {
            libc::prctl(
                libc::PR_SET_PDEATHSIG,
                libc::SIGKILL as libc::c_ulong,
                0,
                0,
                0,
            );
        }
        if let Some(parent) = std::env::var(ENV_PARENT)
            .ok()
            .and_then(|p| p.parse::<u32>().ok())
        {
            // SAFETY: getppid has no preconditions.
            let ppid = unsafe { libc::getppid() };
            if u32::try_from(ppid).ok() != Some(parent) {
                std::process::exit(i32::from(exit::ORPHANED));
            }
        }
    }
}

fn apply_limits() {
    let set = |res, v: u64| {
        let lim = libc::rlimit {
            rlim_cur: v as libc::rlim_t,
            rlim_max: v as libc::rlim_t,
        };
        // SAFETY: setrlimit with a valid pointer to a live struct.
        unsafe { libc::setrlimit(res, &lim) };
    };
    set(libc::RLIMIT_CORE, 0);
    let num = |k| std::env::var(k).ok().and_then(|v| v.parse::<u64>().ok());
    if let Some(m) = num(ENV_MAX_MEMORY) {
        set(libc::RLIMIT_AS, m);
    }
    if let Some(s) = num(ENV_CPU_SECONDS) {
        set(libc::RLIMIT_CPU, s.max(1));
    }
}
