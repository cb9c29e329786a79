//! Atomic file publication: write a temporary file in the destination directory, fsync it,
//! rename it over the destination, then fsync the directory.
//!
//! Readers (and a crashed or killed writer) therefore never see a half-written mesh or deck: the
//! destination is either the old file or the complete new one. The directory fsync is what makes
//! the rename itself durable (POSIX `rename(2)` and `fsync(2)`; see lwn.net/Articles/457667).

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes `bytes` to `path` atomically.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_pending(path, bytes)?.commit()
}

/// A complete, fsynced temporary file beside its destination, not yet published: [`commit`]
/// renames it into place; dropping it uncommitted removes it. Lets a writer overlap the write
/// and fsync with checks of the same bytes and publish only if they pass.
///
/// [`commit`]: PendingWrite::commit
#[derive(Debug)]
pub struct PendingWrite {
    tmp: PathBuf,
    dest: PathBuf,
    dir: PathBuf,
    done: bool,
}

/// Steps 1–2 of the atomic write (temporary file in the destination directory, fsync).
pub fn write_pending(path: &Path, bytes: &[u8]) -> io::Result<PendingWrite> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "path has no file name"))?;
    // The pid and a process-wide counter keep concurrent writers (threads or processes) from
    // sharing a temporary file; `create_new` refuses to reuse a stale one.
    let tmp = dir.join(format!(
        ".{}.tmp.{}.{}",
        name.to_string_lossy(),
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let pending = PendingWrite {
        tmp,
        dest: path.to_path_buf(),
        dir,
        done: false,
    };
    let mut f = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&pending.tmp)?;
    f.write_all(bytes)?;
    f.sync_all()?;
    Ok(pending)
}

impl PendingWrite {
    /// Steps 3–4: rename over the destination, fsync the directory.
    pub fn commit(mut self) -> io::Result<()> {
        fs::rename(&self.tmp, &self.dest)?;
        self.done = true;
        // The rename is only durable once the directory entry is on disk.
        if let Ok(d) = File::open(&self.dir) {
            let _ = d.sync_all();
        }
        Ok(())
    }
}

impl Drop for PendingWrite {
    fn drop(&mut self) {
        if !self.done {
            let _ = fs::remove_file(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.txt");
        atomic_write(&p, b"one").expect("first write");
        atomic_write(&p, b"two").expect("second write");
        assert_eq!(fs::read(&p).expect("read"), b"two");
        let names: Vec<_> = fs::read_dir(dir.path())
            .expect("read_dir")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn pending_write_publishes_only_on_commit() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.txt");
        let count = || fs::read_dir(dir.path()).expect("read_dir").count();
        drop(write_pending(&p, b"dropped").expect("pending"));
        assert_eq!(count(), 0, "an uncommitted write leaves nothing");
        let w = write_pending(&p, b"kept").expect("pending");
        assert!(!p.exists());
        w.commit().expect("commit");
        assert_eq!(fs::read(&p).expect("read"), b"kept");
        assert_eq!(count(), 1);
    }

    #[test]
    fn atomic_write_into_missing_dir_fails_cleanly() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("missing").join("a.txt");
        assert!(atomic_write(&p, b"x").is_err());
    }
}
