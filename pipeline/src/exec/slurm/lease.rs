//! Per-study lease of a Slurm task: `<work_dir>/leases/<study>.json`, created `O_EXCL`,
//! holding `{host, pid, slurm_job, restart}`: a lock file, not `flock`, because over NFS, where
//! cluster work dirs usually live, `flock` is emulated with byte-range locks and depends on the
//! server's lock manager (flock(2), NOTES).
//!
//! Array tasks of different studies share the work dir, so they cannot take the work-dir
//! lock; the lease keeps two tasks (a duplicate, or an old submission still running) off the
//! same study. A lease is stale when its holder is provably gone: same host and dead pid,
//! our own Slurm job id (a requeue restarts the script under the same id, so the previous
//! incarnation is over), or a Slurm job that `squeue` no longer lists as active. No `flock`
//! (unreliable on NFS).

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::store::lock::pid_alive;

/// A held lease; dropped → removed.
#[derive(Debug)]
pub struct Lease {
    path: PathBuf,
}

/// Who holds a lease.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Holder {
    /// Host name.
    pub host: String,
    /// Process id on that host.
    pub pid: u32,
    /// `SLURM_ARRAY_JOB_ID_SLURM_ARRAY_TASK_ID`, or `SLURM_JOB_ID`, when under Slurm.
    pub slurm_job: Option<String>,
    /// `SLURM_RESTART_COUNT`.
    pub restart: Option<u32>,
}

/// Why a lease could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum LeaseError {
    #[error("study `{study}` is being processed by pid {} on {}{} (waited {waited_s} s; hint: wait for that task or `scancel` it)", holder.pid, holder.host, holder.slurm_job.as_ref().map(|j| format!(", Slurm job {j}")).unwrap_or_default())]
    Held {
        study: String,
        holder: Holder,
        waited_s: u64,
    },
    #[error("failed to create lease `{path}`")]
    Io {
        path: PathBuf,
        #[source]
        err: std::io::Error,
    },
}

impl Holder {
    /// This process.
    pub fn me() -> Holder {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let slurm_job = match (var("SLURM_ARRAY_JOB_ID"), var("SLURM_ARRAY_TASK_ID")) {
            (Some(a), Some(t)) => Some(format!("{a}_{t}")),
            _ => var("SLURM_JOB_ID"),
        };
        Holder {
            host: hostname(),
            pid: std::process::id(),
            slurm_job,
            restart: var("SLURM_RESTART_COUNT").and_then(|r| r.parse().ok()),
        }
    }
}

/// Whether `holder` is provably gone, seen from `me`. `slurm_active(job)` answers whether a
/// Slurm job is still queued or running (`None`: cannot tell).
pub fn is_stale(holder: &Holder, me: &Holder, slurm_active: &dyn Fn(&str) -> Option<bool>) -> bool {
    if holder.host == me.host && !pid_alive(holder.pid) {
        return true;
    }
    match &holder.slurm_job {
        Some(job) if me.slurm_job.as_ref() == Some(job) => {
            holder.restart != me.restart || holder.host != me.host
        }
        Some(job) => slurm_active(job) == Some(false),
        None => false,
    }
}

impl Lease {
    /// Takes the lease of `study`, waiting up to `wait` for a live holder.
    pub fn acquire(work_dir: &Path, study: &str, wait: Duration) -> Result<Lease, LeaseError> {
        let path = work_dir.join("leases").join(format!("{study}.json"));
        let io = |err| LeaseError::Io {
            path: path.clone(),
            err,
        };
        std::fs::create_dir_all(path.parent().unwrap_or(work_dir)).map_err(io)?;
        let me = Holder::me();
        let t0 = Instant::now();
        loop {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut f) => {
                    let body = serde_json::to_vec(&me).map_err(|e| io(std::io::Error::other(e)))?;
                    f.write_all(&body).and_then(|()| f.sync_all()).map_err(io)?;
                    return Ok(Lease { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let text = std::fs::read_to_string(&path).unwrap_or_default();
                    let stale = match serde_json::from_str::<Holder>(&text) {
                        Ok(h) => {
                            if is_stale(&h, &me, &super::queue::job_active) {
                                true
                            } else if t0.elapsed() >= wait {
                                return Err(LeaseError::Held {
                                    study: study.into(),
                                    holder: h,
                                    waited_s: wait.as_secs(),
                                });
                            } else {
                                false
                            }
                        }
                        // Torn: the holder died between create and write; give it a moment.
                        Err(_) => {
                            std::thread::sleep(Duration::from_millis(200));
                            std::fs::read_to_string(&path).unwrap_or_default() == text
                        }
                    };
                    if stale {
                        eprintln!("lease: breaking stale lease of `{study}`: {}", text.trim());
                        // Rename first so only one breaker wins.
                        let aside = path.with_extension(format!("stale.{}", std::process::id()));
                        if std::fs::rename(&path, &aside).is_ok() {
                            let _ = std::fs::remove_file(&aside);
                        }
                    } else {
                        std::thread::sleep(Duration::from_millis(500));
                    }
                }
                Err(e) => return Err(io(e)),
            }
        }
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "localhost".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn holder(host: &str, pid: u32, job: Option<&str>, restart: Option<u32>) -> Holder {
        Holder {
            host: host.into(),
            pid,
            slurm_job: job.map(String::from),
            restart,
        }
    }

    #[test]
    fn staleness_rules() {
        let me = holder("n1", std::process::id(), Some("10_3"), Some(1));
        let never = |_: &str| None;
        // Dead pid on this host.
        assert!(is_stale(
            &holder("n1", u32::MAX - 1, None, None),
            &me,
            &never
        ));
        // Live pid on this host, no Slurm job: held.
        assert!(!is_stale(
            &holder("n1", std::process::id(), None, None),
            &me,
            &never
        ));
        // Other host, our own job id after a requeue: the old incarnation is gone.
        assert!(is_stale(
            &holder("n2", 1, Some("10_3"), Some(0)),
            &me,
            &never
        ));
        // Other host, another job: ask Slurm.
        assert!(is_stale(&holder("n2", 1, Some("9_3"), None), &me, &|_| {
            Some(false)
        }));
        assert!(!is_stale(&holder("n2", 1, Some("9_3"), None), &me, &|_| {
            Some(true)
        }));
        assert!(!is_stale(&holder("n2", 1, Some("9_3"), None), &me, &never));
    }

    #[test]
    fn acquire_release_and_stale_break() {
        let dir = tempfile::tempdir().expect("tempdir");
        let l = Lease::acquire(dir.path(), "s1", Duration::ZERO).expect("first");
        // Held by us (live pid, same host): a second acquire fails after the wait.
        let e = Lease::acquire(dir.path(), "s1", Duration::ZERO).expect_err("held");
        assert!(e.to_string().contains("is being processed"), "{e}");
        drop(l);
        let _l = Lease::acquire(dir.path(), "s1", Duration::ZERO).expect("released");
        // A dead holder is broken.
        let p = dir.path().join("leases/s2.json");
        let dead = Holder {
            pid: u32::MAX - 1,
            ..Holder::me()
        };
        std::fs::write(&p, serde_json::to_vec(&dead).expect("json")).expect("write");
        let _l2 = Lease::acquire(dir.path(), "s2", Duration::ZERO).expect("stale broken");
    }
}
