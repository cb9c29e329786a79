//! The content-keyed store under a cohort's `work_dir` (layout and formats: README.md here).
//!
//! A job writes into `store/.tmp/<key>.<pid>.<n>/out/`; on success the orchestrator fsyncs
//! the outputs, writes `job.json` (the completion record, last) and renames the whole temp
//! directory to `store/<k0k1>/<key>/`. A killed job therefore leaves only a `.tmp` entry,
//! which nothing reads and the next run removes.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

use crate::key::{CacheKey, KeyParts};

pub mod digest;
pub mod lock;

/// Name prefix of every temp file the orchestrator creates outside `store/.tmp` (atomic
/// writes, link swaps); [`Store::clean_tmp`] sweeps them after a crash.
pub const TEMP_PREFIX: &str = ".tmp-";

/// Version of `job.json` and `state/*.json`.
pub const RECORD_FORMAT: u32 = 1;

/// `store/<k0k1>/<key>/job.json`: the completion record of a published job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    /// [`RECORD_FORMAT`].
    pub record_format: u32,
    /// The job's key (must equal the directory name).
    pub key: CacheKey,
    /// The parts it was computed from.
    pub parts: KeyParts,
    /// Every file under `out/`, sorted.
    pub outputs: Vec<OutputFile>,
}

/// One output file.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct OutputFile {
    /// Path relative to `out/`, `/`-separated.
    pub path: String,
    /// Bytes.
    pub size: u64,
    /// BLAKE3 hex.
    pub blake3: String,
}

/// `state/<study>/<stage>.json`: the last key planned to completion for a study × stage,
/// and how it ended. Lets a re-plan say *which part* of a key changed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LastKey {
    /// [`RECORD_FORMAT`].
    pub record_format: u32,
    /// Key parts of the last attempt.
    pub parts: KeyParts,
    /// `None` when it succeeded, else the error text.
    pub error: Option<String>,
}

/// Paths and operations of one work directory.
#[derive(Clone, Debug)]
pub struct Store {
    root: PathBuf,
}

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

impl Store {
    /// The store of `work_dir` (nothing is created until needed).
    pub fn new(work_dir: &Path) -> Store {
        Store {
            root: work_dir.to_owned(),
        }
    }

    /// `store/<k0k1>/<key>`.
    pub fn entry_dir(&self, key: &CacheKey) -> PathBuf {
        self.root
            .join("store")
            .join(key.0.get(..2).unwrap_or("xx"))
            .join(&key.0)
    }

    /// `store/<k0k1>/<key>/out`: what downstream jobs and `studies/` links see.
    pub fn out_dir(&self, key: &CacheKey) -> PathBuf {
        self.entry_dir(key).join("out")
    }

    /// `store/.tmp`.
    pub fn tmp_root(&self) -> PathBuf {
        self.root.join("store").join(".tmp")
    }

    /// `studies/<id>/<name>` (a job's name: `deck`, or `deck/<variant>`).
    pub fn study_link(&self, study: &str, stage: &str) -> PathBuf {
        self.root.join("studies").join(study).join(stage)
    }

    /// `state/<study>/<name>.json` (a variant's: `state/<study>/deck/<variant>.json`).
    pub fn last_key_path(&self, study: &str, stage: &str) -> PathBuf {
        self.root
            .join("state")
            .join(study)
            .join(format!("{stage}.json"))
    }

    /// `cache/digests.json`.
    pub fn digest_cache_path(&self) -> PathBuf {
        self.root.join("cache").join("digests.json")
    }

    /// `runs/`.
    pub fn runs_dir(&self) -> PathBuf {
        self.root.join("runs")
    }

    /// The completion record of `key`, if the entry is published and intact. Output sizes
    /// are checked (cheap); contents are trusted (`job.json` is written last, after fsync).
    pub fn lookup(&self, key: &CacheKey) -> Lookup {
        let dir = self.entry_dir(key);
        let bytes = match std::fs::read(dir.join("job.json")) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Lookup::Absent,
            Err(e) => return Lookup::Corrupt(format!("cannot read job.json: {e}")),
        };
        let rec: JobRecord = match serde_json::from_slice(&bytes) {
            Ok(r) => r,
            Err(e) => return Lookup::Corrupt(format!("job.json does not parse: {e}")),
        };
        if rec.record_format != RECORD_FORMAT || &rec.key != key {
            return Lookup::Corrupt("job.json is for another key or format".into());
        }
        for o in &rec.outputs {
            match std::fs::metadata(dir.join("out").join(&o.path)) {
                Ok(m) if m.len() == o.size => {}
                _ => {
                    return Lookup::Corrupt(format!(
                        "output `{}` is missing or has the wrong size",
                        o.path
                    ));
                }
            }
        }
        Lookup::Done(Box::new(rec))
    }

    /// A fresh temp job directory `store/.tmp/<key>.<pid>.<n>/` with an empty `out/`.
    pub fn new_tmp(&self, key: &CacheKey) -> std::io::Result<PathBuf> {
        let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = self
            .tmp_root()
            .join(format!("{}.{}.{n}", key.0, std::process::id()));
        std::fs::create_dir_all(dir.join("out"))?;
        Ok(dir)
    }

    /// Whether an interrupted attempt of `key` left a temp directory behind.
    pub fn has_leftover(&self, key: &CacheKey) -> bool {
        let prefix = format!("{}.", key.0);
        std::fs::read_dir(self.tmp_root())
            .map(|rd| {
                rd.flatten()
                    .any(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            })
            .unwrap_or(false)
    }

    /// Removes every temp directory and every stray temp file of an interrupted atomic
    /// write (call with the work-dir lock held, before running).
    pub fn clean_tmp(&self) -> std::io::Result<usize> {
        let mut n = 0;
        let mut dirs = vec![
            self.root.clone(),
            self.root.join("cache"),
            self.root.join("runs"),
        ];
        for top in ["state", "studies"] {
            if let Ok(rd) = std::fs::read_dir(self.root.join(top)) {
                for study in rd.flatten().map(|e| e.path()) {
                    // A stage's variants live one level down (`studies/<id>/deck/<variant>`).
                    if let Ok(inner) = std::fs::read_dir(&study) {
                        dirs.extend(
                            inner
                                .flatten()
                                .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
                                .map(|e| e.path()),
                        );
                    }
                    dirs.push(study);
                }
            }
        }
        // A run killed while writing `runs/<id>/plan.json` or `summary.json` (or a submission's
        // `runs/<id>/slurm/` files) leaves its temp file there (found by scripts/soak.sh).
        // Real directories only: `runs/latest` is a link to one of them.
        if let Ok(rd) = std::fs::read_dir(self.runs_dir()) {
            for e in rd.flatten() {
                if e.file_type().is_ok_and(|t| t.is_dir()) {
                    dirs.push(e.path().join("slurm"));
                    dirs.push(e.path());
                }
            }
        }
        for dir in dirs {
            let Ok(rd) = std::fs::read_dir(&dir) else {
                continue;
            };
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(TEMP_PREFIX) {
                    remove_any(&e.path())?;
                    n += 1;
                }
            }
        }
        match std::fs::read_dir(self.tmp_root()) {
            Ok(rd) => {
                for e in rd.flatten() {
                    remove_any(&e.path())?;
                    n += 1;
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
        Ok(n)
    }

    /// Seals a finished temp directory and publishes it as the entry of `parts.key()`.
    ///
    /// Order: fsync every output and its directory, write + fsync `job.json` (the completion
    /// record), rename the temp directory into place, fsync the parent. An existing entry
    /// for the same key (a `--force`d re-run) is moved aside first and removed after.
    pub fn publish(&self, tmp: &Path, parts: &KeyParts) -> std::io::Result<JobRecord> {
        let key = parts.key();
        let out = tmp.join("out");
        let mut outputs = Vec::new();
        collect_outputs(&out, &out, &mut outputs)?;
        outputs.sort_by(|a, b| a.path.cmp(&b.path));
        let record = JobRecord {
            record_format: RECORD_FORMAT,
            key: key.clone(),
            parts: parts.clone(),
            outputs,
        };
        let bytes = serde_json::to_vec_pretty(&record).map_err(std::io::Error::other)?;
        write_synced(&tmp.join("job.json"), &bytes)?;
        // Drop worker scratch (logs, spec, result) that is not part of the artifact.
        for scratch in ["spec.json", "result.json", "stdout.log", "stderr.log"] {
            let _ = std::fs::remove_file(tmp.join(scratch));
        }
        sync_dir(tmp)?;
        let dest = self.entry_dir(&key);
        let parent = dest
            .parent()
            .ok_or_else(|| std::io::Error::other("entry has no parent"))?;
        std::fs::create_dir_all(parent)?;
        let aside = if dest.exists() {
            let aside = tmp.with_extension("replaced");
            std::fs::rename(&dest, &aside)?;
            Some(aside)
        } else {
            None
        };
        std::fs::rename(tmp, &dest)?;
        sync_dir(parent)?;
        if let Some(aside) = aside {
            remove_any(&aside)?;
        }
        Ok(record)
    }

    /// Points `studies/<id>/<name>` at the entry's `out/` (relative symlink, replaced
    /// atomically). `name` is a job's name: a stage id, or `<stage>/<variant>`, whose link
    /// lives in the real directory `studies/<id>/<stage>/` (a link left there by the stage's
    /// one job before it had variants is removed first, and the other way round).
    pub fn link_study(&self, study: &str, name: &str, key: &CacheKey) -> std::io::Result<()> {
        let link = self.study_link(study, name);
        let dir = link
            .parent()
            .ok_or_else(|| std::io::Error::other("link has no parent"))?;
        if std::fs::symlink_metadata(dir).is_ok_and(|m| m.file_type().is_symlink()) {
            std::fs::remove_file(dir)?;
        }
        std::fs::create_dir_all(dir)?;
        if std::fs::symlink_metadata(&link).is_ok_and(|m| m.is_dir()) {
            std::fs::remove_dir_all(&link)?;
        }
        let mut target = PathBuf::from("../..");
        for _ in 1..Path::new(name).components().count() {
            target.push("..");
        }
        let target = target
            .join("store")
            .join(key.0.get(..2).unwrap_or("xx"))
            .join(&key.0)
            .join("out");
        if std::fs::read_link(&link).ok().as_deref() == Some(target.as_path()) {
            return Ok(());
        }
        let file = link
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = dir.join(format!("{TEMP_PREFIX}{file}.link.{}", std::process::id()));
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(&target, &tmp)?;
        std::fs::rename(&tmp, &link)
    }

    /// Removes `studies/<id>/<name>` if present (a directory of variant links too: they
    /// only hold links, whose targets stay).
    pub fn unlink_study(&self, study: &str, name: &str) -> std::io::Result<()> {
        let link = self.study_link(study, name);
        let r = match std::fs::symlink_metadata(&link) {
            Ok(m) if m.is_dir() => std::fs::remove_dir_all(&link),
            _ => std::fs::remove_file(&link),
        };
        match r {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    }

    /// Removes the variant links of `studies/<id>/<stage>/` whose names are not in `keep`
    /// (a grid that lost a value), and the directory once it holds none.
    pub fn prune_variant_links(
        &self,
        study: &str,
        stage: &str,
        keep: &std::collections::BTreeSet<&str>,
    ) -> std::io::Result<()> {
        let dir = self.study_link(study, stage);
        if !std::fs::symlink_metadata(&dir).is_ok_and(|m| m.is_dir()) {
            return Ok(());
        }
        let mut left = 0;
        for e in std::fs::read_dir(&dir)?.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if keep.contains(name.as_str()) {
                left += 1;
            } else if e.file_type().is_ok_and(|t| t.is_symlink()) {
                std::fs::remove_file(e.path())?;
            }
        }
        if left == 0 {
            let _ = std::fs::remove_dir(&dir);
        }
        Ok(())
    }

    /// The last-key record of a study × stage (unreadable → `None`).
    pub fn last_key(&self, study: &str, stage: &str) -> Option<LastKey> {
        let bytes = std::fs::read(self.last_key_path(study, stage)).ok()?;
        serde_json::from_slice::<LastKey>(&bytes)
            .ok()
            .filter(|r| r.record_format == RECORD_FORMAT)
    }

    /// Records how the job with `parts` ended.
    pub fn record_last_key(
        &self,
        study: &str,
        stage: &str,
        parts: &KeyParts,
        error: Option<String>,
    ) -> std::io::Result<()> {
        let rec = LastKey {
            record_format: RECORD_FORMAT,
            parts: parts.clone(),
            error,
        };
        let bytes = serde_json::to_vec_pretty(&rec).map_err(std::io::Error::other)?;
        write_atomic(&self.last_key_path(study, stage), &bytes)
    }

    /// Every published entry key (for `clean`).
    pub fn entries(&self) -> Vec<CacheKey> {
        let mut out = Vec::new();
        let Ok(rd) = std::fs::read_dir(self.root.join("store")) else {
            return out;
        };
        for shard in rd.flatten() {
            let name = shard.file_name();
            if name.to_string_lossy().starts_with('.') {
                continue;
            }
            if let Ok(inner) = std::fs::read_dir(shard.path()) {
                out.extend(
                    inner
                        .flatten()
                        .map(|e| CacheKey(e.file_name().to_string_lossy().into_owned()))
                        .filter(CacheKey::is_valid),
                );
            }
        }
        out.sort();
        out
    }

    /// Deletes a published entry.
    pub fn remove_entry(&self, key: &CacheKey) -> std::io::Result<()> {
        remove_any(&self.entry_dir(key))
    }
}

/// Result of [`Store::lookup`].
#[derive(Debug)]
pub enum Lookup {
    /// Published and intact.
    Done(Box<JobRecord>),
    /// Never published (or removed).
    Absent,
    /// Present but unusable; treated as absent and re-run.
    Corrupt(String),
}

fn collect_outputs(root: &Path, dir: &Path, out: &mut Vec<OutputFile>) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let p = e.path();
        let meta = std::fs::symlink_metadata(&p)?;
        if meta.is_dir() {
            collect_outputs(root, &p, out)?;
            sync_dir(&p)?;
        } else if meta.is_file() {
            std::fs::File::open(&p)?.sync_all()?;
            let rel = p.strip_prefix(root).map_err(std::io::Error::other)?;
            let rel = rel
                .components()
                .map(|c| c.as_os_str().to_string_lossy())
                .collect::<Vec<_>>()
                .join("/");
            out.push(OutputFile {
                path: rel,
                size: meta.len(),
                blake3: digest::hash_file(&p)?,
            });
        } else {
            return Err(std::io::Error::other(format!(
                "output `{}` is not a regular file",
                p.display()
            )));
        }
    }
    sync_dir(dir)
}

fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let mut f = std::fs::File::create(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// fsyncs a directory so a rename or create inside it is durable.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// Writes a file atomically: temp file in the same directory, fsync, rename, fsync parent.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .ok_or_else(|| std::io::Error::other("path has no parent"))?;
    std::fs::create_dir_all(dir)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!("{TEMP_PREFIX}{name}.{}.{n}", std::process::id()));
    write_synced(&tmp, bytes)?;
    std::fs::rename(&tmp, path)?;
    sync_dir(dir)
}

fn remove_any(p: &Path) -> std::io::Result<()> {
    let r = match std::fs::symlink_metadata(p) {
        Ok(m) if m.is_dir() => std::fs::remove_dir_all(p),
        Ok(_) => std::fs::remove_file(p),
        Err(e) => Err(e),
    };
    match r {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::key::KEY_FORMAT;

    fn parts(stage: &str) -> KeyParts {
        KeyParts {
            key_format: KEY_FORMAT,
            stage: stage.into(),
            stage_version: 1,
            study: "s1".into(),
            params: serde_json::json!({}),
            source: None,
            bundle: None,
            weights: None,
            cohort: None,
            upstream: Default::default(),
        }
    }

    #[test]
    fn publish_then_lookup_then_detect_truncation() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::new(dir.path());
        let p = parts("a");
        let key = p.key();
        assert!(matches!(store.lookup(&key), Lookup::Absent));
        let tmp = store.new_tmp(&key).expect("tmp");
        std::fs::create_dir_all(tmp.join("out/sub")).expect("mkdir");
        std::fs::write(tmp.join("out/a.txt"), b"abc").expect("write");
        std::fs::write(tmp.join("out/sub/b.txt"), b"de").expect("write");
        assert!(store.has_leftover(&key));
        let rec = store.publish(&tmp, &p).expect("publish");
        assert!(!store.has_leftover(&key));
        assert_eq!(
            rec.outputs
                .iter()
                .map(|o| o.path.as_str())
                .collect::<Vec<_>>(),
            ["a.txt", "sub/b.txt"]
        );
        assert!(matches!(store.lookup(&key), Lookup::Done(r) if *r == rec));
        store.link_study("s1", "a", &key).expect("link");
        assert_eq!(
            std::fs::read(store.study_link("s1", "a").join("a.txt")).expect("via link"),
            b"abc"
        );
        // A truncated output is detected.
        std::fs::write(store.out_dir(&key).join("a.txt"), b"a").expect("write");
        assert!(matches!(store.lookup(&key), Lookup::Corrupt(_)));
        // Republishing the same key replaces the entry.
        let tmp = store.new_tmp(&key).expect("tmp");
        std::fs::write(tmp.join("out/a.txt"), b"xyz").expect("write");
        store.publish(&tmp, &p).expect("republish");
        assert!(matches!(store.lookup(&key), Lookup::Done(_)));
        assert_eq!(store.entries(), vec![key]);
        assert_eq!(store.clean_tmp().expect("clean"), 0);
        // Stray temp files of interrupted atomic writes are swept, real files kept.
        std::fs::create_dir_all(dir.path().join("state/s1")).expect("mkdir");
        std::fs::write(dir.path().join("state/s1/.tmp-a.json.1.2"), b"{").expect("write");
        std::fs::write(dir.path().join("state/s1/a.json"), b"{}").expect("write");
        assert_eq!(store.clean_tmp().expect("clean"), 1);
        assert!(dir.path().join("state/s1/a.json").exists());
        // Also inside a run's record dir (a run killed while writing plan.json / summary.json),
        // through neither `runs/latest` twice nor a miss. See: scripts/soak.sh (issue 12).
        let run = dir.path().join("runs/20261213T120000Z-1");
        std::fs::create_dir_all(run.join("slurm")).expect("mkdir");
        std::fs::write(run.join(".tmp-plan.json.1.0"), b"{").expect("write");
        std::fs::write(run.join("slurm/.tmp-cpu.sbatch.1.1"), b"#").expect("write");
        std::fs::write(run.join("events.jsonl"), b"").expect("write");
        std::os::unix::fs::symlink("20261213T120000Z-1", dir.path().join("runs/latest"))
            .expect("link");
        assert_eq!(store.clean_tmp().expect("clean"), 2);
        assert!(run.join("events.jsonl").exists() && !run.join(".tmp-plan.json.1.0").exists());
    }

    #[test]
    fn a_torn_record_is_corrupt() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::new(dir.path());
        let p = parts("a");
        let key = p.key();
        std::fs::create_dir_all(store.entry_dir(&key)).expect("mkdir");
        std::fs::write(store.entry_dir(&key).join("job.json"), b"{\"record_fo").expect("write");
        assert!(matches!(store.lookup(&key), Lookup::Corrupt(_)));
    }

    #[test]
    fn last_key_round_trips() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::new(dir.path());
        assert!(store.last_key("s1", "a").is_none());
        store
            .record_last_key("s1", "a", &parts("a"), Some("boom".into()))
            .expect("write");
        let rec = store.last_key("s1", "a").expect("read");
        assert_eq!(rec.error.as_deref(), Some("boom"));
        assert_eq!(rec.parts, parts("a"));
    }
}
