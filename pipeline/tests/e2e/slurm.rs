//! `pipeline submit`: a dry run of 2,500 studies, and a real single-node Slurm.
//!
//! The real-Slurm test starts its own cluster with `scripts/slurm-up.sh` (private state dir,
//! free ports) and stops it by PID with `scripts/slurm-down.sh`. It needs root and the Slurm
//! packages of scripts/setup.sh, so it is `#[ignore]`d: the harness counts it as ignored, not
//! passed, where it does not run. `scripts/test.sh` runs it (`-- --ignored real_slurm`) under
//! `CI=true` or `PIPELINE_SLURM_TESTS=1`; once asked to run, a cluster that cannot start fails it.

use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::util::{Cohort, bin, json, run, snapshot};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repo root")
        .to_path_buf()
}

fn ci_profile() -> PathBuf {
    repo().join("workflows/slurm/ci.yaml")
}

#[test]
fn dry_run_of_2500_studies_respects_max_array_size() {
    let c = Cohort::new(&["s"]);
    let ct = c.path("ct/s.nii.gz");
    // 2,500 entries over one CT file: planning digests it once.
    let mut text = format!(
        "cohort: big\nwork_dir: {}\nstudies:\n",
        c.path("work").display()
    );
    for i in 0..2500 {
        text.push_str(&format!("  - {{ id: s{i:04}, ct: {} }}\n", ct.display()));
    }
    let cohort = c.path("cohort.yaml");
    std::fs::write(&cohort, text).expect("write cohort");
    let t0 = Instant::now();
    let (code, out, err) = run(&[
        "submit",
        cohort.to_str().expect("utf8"),
        "--dry-run",
        "--json",
        "--throttle",
        "50",
        "--studies-per-task",
        "1",
    ]);
    assert_eq!(code, 0, "{err}");
    eprintln!(
        "dry-run submit of 2,500 studies: {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    let jobs: serde_json::Value = serde_json::from_str(&out).expect("jobs json");
    assert_eq!(jobs["dry_run"], true);
    assert_eq!(jobs["studies"].as_array().map(Vec::len), Some(2500));
    let steps = jobs["steps"].as_array().expect("steps");
    let groups: Vec<&str> = jobs["groups"]
        .as_array()
        .expect("groups")
        .iter()
        .filter_map(|g| g["name"].as_str())
        .collect();
    for g in &groups {
        let arrays: Vec<&serde_json::Value> = steps.iter().filter(|s| s["kind"] == *g).collect();
        let mut next = 0;
        for a in &arrays {
            let count = a["chunk"]["count"].as_u64().expect("count") as usize;
            assert!(count <= 1001, "{a}");
            assert_eq!(a["chunk"]["studies"].as_u64(), Some(count as u64), "{a}");
            assert_eq!(a["chunk"]["offset"].as_u64(), Some(next as u64));
            assert_eq!(a["array"], format!("0-{}%50", count - 1));
            assert!(a["job_id"].is_null());
            next += count;
        }
        assert_eq!(next, 2500, "group {g} covers every study once");
        assert_eq!(arrays.len(), 3);
    }
    // The report waits for every array.
    let report = steps.last().expect("report");
    assert_eq!(report["kind"], "report");
    assert_eq!(
        report["after"].as_array().map(Vec::len),
        Some(steps.len() - 1)
    );
    // The scripts are there and are valid shell.
    let slurm = c
        .path("work/runs")
        .read_dir()
        .expect("runs")
        .flatten()
        .next()
        .expect("run dir")
        .path()
        .join("slurm");
    for g in groups.iter().copied().chain(["report", "abaqus"]) {
        let script = slurm.join(format!("{g}.sbatch"));
        let ok = Command::new("bash")
            .arg("-n")
            .arg(&script)
            .status()
            .expect("bash");
        assert!(ok.success(), "{}", script.display());
    }
    let sh = std::fs::read_to_string(slurm.join("submit.sh")).expect("submit.sh");
    assert_eq!(sh.matches("sbatch --parsable").count(), steps.len());
    assert!(
        !sh.contains("--gres"),
        "default profile puts --gres in the gpu script only"
    );
}

/// A private cluster; stopped by PID on drop.
struct Cluster {
    base: tempfile::TempDir,
    conf: PathBuf,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg(repo().join("scripts/slurm-down.sh"))
            .arg(self.base.path())
            .status();
    }
}

fn free_port_pair() -> u16 {
    for _ in 0..50 {
        let l = std::net::TcpListener::bind(("127.0.0.1", 0)).expect("bind");
        let p = l.local_addr().expect("addr").port();
        if p < 60000 && std::net::TcpListener::bind(("127.0.0.1", p + 1)).is_ok() {
            return p;
        }
    }
    panic!("no free port pair");
}

fn cluster(test: &str) -> Cluster {
    let base = tempfile::Builder::new()
        .prefix("pipeline-slurm-test.")
        .tempdir()
        .expect("tempdir");
    let out = Command::new("bash")
        .arg(repo().join("scripts/slurm-up.sh"))
        .arg(base.path())
        .env("PIPELINE_SLURM_PORT", free_port_pair().to_string())
        .output()
        .expect("run slurm-up.sh");
    let conf = base.path().join("etc/slurm.conf");
    let c = Cluster { base, conf };
    assert!(
        out.status.success(),
        "{test}: scripts/slurm-up.sh failed ({}); the real-Slurm test needs root and the Slurm packages of scripts/setup.sh\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    c
}

impl Cluster {
    fn cmd(&self, exe: &str) -> Command {
        let mut c = Command::new(exe);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn pipeline(&self, args: &[&str]) -> (i32, String, String) {
        let out = bin()
            .env("SLURM_CONF", &self.conf)
            .args(args)
            .output()
            .expect("spawn pipeline");
        (
            out.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }

    fn submit(&self, cohort: &Path, profile: &Path) -> serde_json::Value {
        let (code, out, err) = self.pipeline(&[
            "submit",
            cohort.to_str().expect("utf8"),
            "--profile",
            profile.to_str().expect("utf8"),
            "--json",
        ]);
        assert_eq!(code, 0, "submit failed:\n{out}\n{err}");
        serde_json::from_str(&out).expect("jobs json")
    }

    /// Polls `squeue` every 0.2 s until none of `ids` is queued or running.
    fn wait(&self, ids: &[String], limit: Duration) {
        let t0 = Instant::now();
        loop {
            let out = self
                .cmd("squeue")
                .args(["-h", "-j", &ids.join(","), "-o", "%i %T"])
                .output()
                .expect("squeue");
            if String::from_utf8_lossy(&out.stdout).trim().is_empty() {
                return;
            }
            assert!(
                t0.elapsed() < limit,
                "jobs {ids:?} still queued after {limit:?}:\n{}",
                String::from_utf8_lossy(&out.stdout)
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// `JobState` of every task of `id` (`scontrol show job -o`; finished tasks stay visible
    /// for MinJobAge = 300 s).
    fn states(&self, id: &str) -> Vec<String> {
        let out = self
            .cmd("scontrol")
            .args(["show", "job", "-o", id])
            .output()
            .expect("scontrol");
        String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .filter_map(|w| w.strip_prefix("JobState=").map(String::from))
            .collect()
    }

    fn logs(&self, work: &Path) -> String {
        let mut s = String::new();
        for d in work.join("runs").read_dir().into_iter().flatten().flatten() {
            for f in d
                .path()
                .join("slurm")
                .read_dir()
                .into_iter()
                .flatten()
                .flatten()
            {
                if f.path().extension().is_some_and(|e| e == "log") {
                    s.push_str(&format!(
                        "--- {}\n{}",
                        f.path().display(),
                        std::fs::read_to_string(f.path()).unwrap_or_default()
                    ));
                }
            }
        }
        s.push_str(
            &std::fs::read_to_string(self.base.path().join("log/slurmctld.log"))
                .unwrap_or_default(),
        );
        s
    }
}

fn ids(jobs: &serde_json::Value) -> Vec<String> {
    jobs["steps"]
        .as_array()
        .expect("steps")
        .iter()
        .map(|s| s["job_id"].as_u64().expect("submitted").to_string())
        .collect()
}

/// Store, links and last-key records (not runs/, caches, locks or leases).
fn artifacts(work: &Path) -> BTreeMap<String, Vec<u8>> {
    snapshot(work, &["runs", "cache", "leases"])
}

/// (inode, mtime) of every published entry's `job.json`.
fn entry_stamps(work: &Path) -> BTreeMap<String, (u64, i64, i64)> {
    let mut out = BTreeMap::new();
    for shard in work
        .join("store")
        .read_dir()
        .into_iter()
        .flatten()
        .flatten()
        // `store/.tmp` holds unpublished attempts (a killed task's), not entries.
        .filter(|d| d.file_name() != ".tmp")
    {
        for e in shard.path().read_dir().into_iter().flatten().flatten() {
            if let Ok(m) = std::fs::metadata(e.path().join("job.json")) {
                out.insert(
                    e.file_name().to_string_lossy().into_owned(),
                    (m.ino(), m.mtime(), m.mtime_nsec()),
                );
            }
        }
    }
    out
}

const STUDIES: [&str; 3] = ["p001", "p002", "p003"];

#[test]
#[ignore = "real_slurm: needs root and scripts/setup.sh's Slurm packages; scripts/test.sh runs it under CI=true or PIPELINE_SLURM_TESTS=1 (or: cargo test --release --workspace --test e2e -- --ignored real_slurm)"]
fn real_slurm_submit_matches_local_run_and_cancel_resubmit_is_idempotent() {
    let cl = cluster("real_slurm_submit_matches_local_run_and_cancel_resubmit_is_idempotent");
    let c = Cohort::new(&STUDIES);
    let none = |_: &str| String::new();
    let (slurm_work, local_work, cancel_work) = (
        c.path("work-slurm"),
        c.path("work-local"),
        c.path("work-cancel"),
    );
    let slurm_cohort = c.cohort("slurm.yaml", &slurm_work, &STUDIES, &none, "jobs: 1");
    let local_cohort = c.cohort("local.yaml", &local_work, &STUDIES, &none, "jobs: 1");
    let cancel_cohort = c.cohort("cancel.yaml", &cancel_work, &STUDIES, &none, "jobs: 1");

    // 1. Submit → done, then compare with a local run of the same cohort.
    let t0 = Instant::now();
    let jobs = cl.submit(&slurm_cohort, &ci_profile());
    let all = ids(&jobs);
    cl.wait(&all, Duration::from_secs(180));
    let secs = t0.elapsed().as_secs_f64();
    eprintln!(
        "slurm: submit → done for 3 studies: {secs:.2} s ({} jobs)",
        all.len()
    );
    for id in &all {
        let states = cl.states(id);
        assert!(
            !states.is_empty() && states.iter().all(|s| s == "COMPLETED"),
            "job {id}: {states:?}\n{}",
            cl.logs(&slurm_work)
        );
    }
    let run_id = jobs["run_id"].as_str().expect("run id");
    let report = json(&slurm_work.join("runs").join(run_id).join("report.json"));
    assert!(
        report["jobs"].as_array().is_some_and(|j| j
            .iter()
            .all(|j| j["action"]["action"] == "fresh" || j["action"]["action"] == "not_selected")),
        "{report}"
    );
    let (code, _, err) = run(&["run", local_cohort.to_str().expect("utf8"), "-q"]);
    assert_eq!(code, 0, "{err}");
    let (a, b) = (artifacts(&slurm_work), artifacts(&local_work));
    assert!(
        a.keys().any(|k| k.starts_with("store/")),
        "store is empty: {:?}",
        a.keys().collect::<Vec<_>>()
    );
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    assert!(a == b, "Slurm and local artifacts differ");

    // A re-submission of a finished cohort submits nothing.
    let (code, out, err) = cl.pipeline(&[
        "submit",
        slurm_cohort.to_str().expect("utf8"),
        "--profile",
        ci_profile().to_str().expect("utf8"),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("nothing to submit"), "{out}");

    // 2. scancel a running array, re-submit: finishes without redoing finished jobs. One
    // study per task (the default would pack all 3 into one), one task at a time, each
    // sleeping 2 s first, so the cancel lands mid-array.
    let slow = c.path("slow.yaml");
    let profile = std::fs::read_to_string(ci_profile()).expect("ci profile");
    std::fs::write(
        &slow,
        format!("{profile}throttle: 1\nstudies_per_task: 1\nsetup: [\"sleep 2\"]\n"),
    )
    .expect("write profile");
    let t0 = Instant::now();
    let jobs = cl.submit(&cancel_cohort, &slow);
    let first = ids(&jobs);
    let array = first[0].clone();
    // Done = the link and the last-key record, which the executor writes after the entry and
    // the link, so the cancel cannot land between them (a study killed there keeps a stray temp file in
    // `state/` that no re-submission would look at).
    let done = |s: &str| {
        cancel_work.join(format!("studies/{s}/crop")).exists()
            && cancel_work.join(format!("state/{s}/crop.json")).exists()
    };
    while !STUDIES.iter().any(|s| done(s)) {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no study finished:\n{}",
            cl.logs(&cancel_work)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let st = cl.cmd("scancel").arg(&array).status().expect("scancel");
    assert!(st.success());
    cl.wait(&first, Duration::from_secs(60));
    let finished: Vec<&str> = STUDIES.iter().copied().filter(|s| done(s)).collect();
    assert!(
        finished.len() < STUDIES.len(),
        "every study finished before the cancel"
    );
    let states = cl.states(&array);
    assert!(states.iter().any(|s| s == "CANCELLED"), "{states:?}");
    let before = entry_stamps(&cancel_work);

    let jobs = cl.submit(&cancel_cohort, &ci_profile());
    let resubmitted: Vec<&str> = jobs["studies"]
        .as_array()
        .expect("studies")
        .iter()
        .filter_map(|s| s.as_str())
        .collect();
    assert_eq!(
        resubmitted.len(),
        STUDIES.len() - finished.len(),
        "finished studies are not resubmitted: {resubmitted:?}"
    );
    assert!(finished.iter().all(|f| !resubmitted.contains(f)));
    let second = ids(&jobs);
    cl.wait(&second, Duration::from_secs(120));
    for id in &second {
        let states = cl.states(id);
        assert!(
            states.iter().all(|s| s == "COMPLETED"),
            "job {id}: {states:?}\n{}",
            cl.logs(&cancel_work)
        );
    }
    eprintln!(
        "slurm: cancel after {} of 3 studies, resubmit of {} → done: {:.2} s in all",
        finished.len(),
        resubmitted.len(),
        t0.elapsed().as_secs_f64()
    );
    let after = entry_stamps(&cancel_work);
    for (key, stamp) in &before {
        assert_eq!(after.get(key), Some(stamp), "entry {key} was rewritten");
    }
    let c = artifacts(&cancel_work);
    let differ: Vec<&String> = c
        .keys()
        .chain(b.keys())
        .filter(|k| c.get(*k) != b.get(*k))
        .collect();
    assert!(
        differ.is_empty(),
        "cancelled + resubmitted artifacts differ from the local run: {differ:?}"
    );
    // Nothing left in store/.tmp or leases/.
    assert!(
        cancel_work
            .join("store/.tmp")
            .read_dir()
            .map_or(true, |mut d| d.next().is_none())
    );

    // pipeline status shows the Slurm side of the last submission.
    let (code, out, err) = cl.pipeline(&["status", cancel_cohort.to_str().expect("utf8")]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("slurm: "), "{out}");
}

fn twelve() -> Vec<String> {
    (0..12).map(|i| format!("q{i:02}")).collect()
}

#[test]
fn dry_run_packs_studies_per_task_and_says_why_the_gpu_group_runs_on_cpus() {
    let names = twelve();
    let studies: Vec<&str> = names.iter().map(String::as_str).collect();
    let c = Cohort::new(&studies);
    let none = |_: &str| String::new();
    let cohort = c.cohort("c.yaml", &c.path("work"), &studies, &none, "jobs: 1");
    let cohort = cohort.to_str().expect("utf8");

    // Default packing: no earlier run to time, so the fallback estimate (60 s per study)
    // against the 20 min target: all 12 in one task.
    let (code, out, err) = run(&["submit", cohort, "--dry-run", "--json"]);
    assert_eq!(code, 0, "{err}");
    let jobs: serde_json::Value = serde_json::from_str(&out).expect("jobs json");
    assert_eq!(jobs["studies_per_task"], 12, "{jobs}");
    let packing = jobs["packing"].as_str().expect("packing");
    assert!(
        packing.contains("20 min target") && packing.contains("60 s per study"),
        "{packing}"
    );
    // The cohort runs the heart net on flex: the gpu group asks for no GPU, and says why.
    assert!(err.contains("runs on CPUs without --gres"), "{err}");
    assert!(err.contains("`flex`"), "{err}");

    // --studies-per-task 4: 3 tasks per group, the same in every group.
    let (code, out, err) = run(&[
        "submit",
        cohort,
        "--dry-run",
        "--json",
        "--studies-per-task",
        "4",
    ]);
    assert_eq!(code, 0, "{err}");
    let jobs: serde_json::Value = serde_json::from_str(&out).expect("jobs json");
    assert_eq!(jobs["studies_per_task"], 4);
    let steps = jobs["steps"].as_array().expect("steps");
    for s in steps.iter().filter(|s| s["kind"] != "report") {
        assert_eq!(s["array"], "0-2", "{s}");
        assert_eq!(s["chunk"]["per_task"], 4, "{s}");
        assert_eq!(s["chunk"]["studies"], 12, "{s}");
    }
    let run_id = jobs["run_id"].as_str().expect("run id");
    let slurm = c.path("work/runs").join(run_id).join("slurm");
    let gpu = std::fs::read_to_string(slurm.join("gpu.sbatch")).expect("gpu.sbatch");
    assert!(!gpu.contains("--gres"), "{gpu}");
    assert!(gpu.contains("--count \"$k\""), "{gpu}");
    let sh = std::fs::read_to_string(slurm.join("submit.sh")).expect("submit.sh");
    assert!(sh.contains("gpu.sbatch 0 4)"), "{sh}");
}

impl Cluster {
    fn pipeline_env(&self, args: &[&str], env: &[(&str, &str)]) -> (i32, String, String) {
        let mut c = bin();
        c.env("SLURM_CONF", &self.conf).args(args);
        for (k, v) in env {
            c.env(k, v);
        }
        let out = c.output().expect("spawn pipeline");
        (
            out.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }

    /// Task index → `JobState` of an array (`scontrol show job -o`).
    fn task_states(&self, id: &str) -> BTreeMap<u32, String> {
        let out = self
            .cmd("scontrol")
            .args(["show", "job", "-o", id])
            .output()
            .expect("scontrol");
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| {
                let field = |k: &str| {
                    l.split_whitespace()
                        .find_map(|w| w.strip_prefix(k).map(String::from))
                };
                Some((field("ArrayTaskId=")?.parse().ok()?, field("JobState=")?))
            })
            .collect()
    }
}

fn step_id(jobs: &serde_json::Value, name: &str) -> String {
    jobs["steps"]
        .as_array()
        .expect("steps")
        .iter()
        .find(|s| s["name"] == name)
        .and_then(|s| s["job_id"].as_u64())
        .unwrap_or_else(|| panic!("no submitted step {name}: {jobs}"))
        .to_string()
}

#[test]
#[ignore = "real_slurm: needs root and scripts/setup.sh's Slurm packages; scripts/test.sh runs it under CI=true or PIPELINE_SLURM_TESTS=1 (or: cargo test --release --workspace --test e2e -- --ignored real_slurm)"]
fn real_slurm_packs_12_studies_in_3_tasks_isolates_a_failure_and_resubmits_only_the_rest() {
    let cl = cluster("real_slurm_packs_12_studies_in_3_tasks");
    let names = twelve();
    let studies: Vec<&str> = names.iter().map(String::as_str).collect();
    let c = Cohort::new(&studies);
    // q05's CT is not a NIfTI file: its load fails, and q04, q06, q07 share its task.
    std::fs::write(c.path("ct/q05.nii.gz"), b"not a NIfTI file").expect("corrupt CT");
    let none = |_: &str| String::new();
    let work = c.path("work");
    let cohort = c.cohort("packed.yaml", &work, &studies, &none, "jobs: 1");
    let cohort_s = cohort.to_str().expect("utf8");
    // q02's lease is held by this live process: task 0 does q00 and q01, then waits for it,
    // and is killed there, mid-way through its studies.
    let lease = work.join("leases/q02.json");
    std::fs::create_dir_all(lease.parent().expect("dir")).expect("mkdir");
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").expect("hostname");
    std::fs::write(
        &lease,
        serde_json::json!({"host": host.trim(), "pid": std::process::id(), "slurm_job": null, "restart": null})
            .to_string(),
    )
    .expect("write lease");

    // No --profile: the cluster has no GPUs (sinfo), the submission says so.
    let t0 = Instant::now();
    let wait = [("PIPELINE_LEASE_WAIT_S", "600")];
    let (code, out, err) = cl.pipeline_env(
        &["submit", cohort_s, "--studies-per-task", "4", "--json"],
        &wait,
    );
    assert_eq!(code, 0, "submit failed:\n{out}\n{err}");
    assert!(
        err.contains("no node of this cluster has a `gpu` GRES"),
        "{err}"
    );
    let jobs: serde_json::Value = serde_json::from_str(&out).expect("jobs json");
    assert_eq!(jobs["studies_per_task"], 4);
    let groups: Vec<String> = jobs["groups"]
        .as_array()
        .expect("groups")
        .iter()
        .filter_map(|g| g["name"].as_str().map(String::from))
        .collect();
    for g in &groups {
        let s = jobs["steps"]
            .as_array()
            .expect("steps")
            .iter()
            .find(|s| s["name"] == format!("{g}_0"))
            .expect("array");
        assert_eq!(s["array"], "0-2", "12 studies in 3 tasks: {s}");
    }
    let run_dir = work
        .join("runs")
        .join(jobs["run_id"].as_str().expect("run id"));
    let gpu_script = std::fs::read_to_string(run_dir.join("slurm/gpu.sbatch")).expect("gpu.sbatch");
    assert!(!gpu_script.contains("--gres"), "{gpu_script}");
    let all = ids(&jobs);
    let gpu = step_id(&jobs, "gpu_0");

    let done = |s: &str| work.join(format!("studies/{s}/crop")).exists();
    while !(done("q00") && done("q01")) {
        assert!(
            t0.elapsed() < Duration::from_secs(180),
            "task 0 did not get to q02:\n{}",
            cl.logs(&work)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(!done("q02") && !done("q03"));
    let st = cl
        .cmd("scancel")
        .arg(format!("{gpu}_0"))
        .status()
        .expect("scancel");
    assert!(st.success());
    cl.wait(&all, Duration::from_secs(240));
    eprintln!(
        "slurm: 12 studies in 3 tasks per group, task 0 killed after 2 of its 4: {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    let logs = cl.logs(&work);
    // The killed task: q00, q01 done, q02, q03 not; tasks 1 and 2 completed, q05's failure
    // notwithstanding, and so did their cpu-group tasks.
    for s in [
        "q00", "q01", "q04", "q06", "q07", "q08", "q09", "q10", "q11",
    ] {
        assert!(done(s), "{s} not done\n{logs}");
    }
    assert!(!done("q02") && !done("q03") && !done("q05"), "{logs}");
    for g in &groups {
        let states = cl.task_states(&step_id(&jobs, &format!("{g}_0")));
        assert_eq!(
            states.get(&1).map(String::as_str),
            Some("COMPLETED"),
            "{g}: {states:?}\n{logs}"
        );
        assert_eq!(
            states.get(&2).map(String::as_str),
            Some("COMPLETED"),
            "{g}: {states:?}\n{logs}"
        );
        assert_eq!(
            states.get(&0).map(String::as_str),
            Some("CANCELLED"),
            "{g}: {states:?}\n{logs}"
        );
    }
    assert!(logs.contains("q05/gpu: FAILED"), "{logs}");
    assert!(
        logs.contains("q04/gpu: done") && logs.contains("q06/gpu: done"),
        "{logs}"
    );
    assert!(
        logs.contains("task: 3 of 4 studies have the gpu group done"),
        "{logs}"
    );

    // The tasks recorded their stage times, which the next submission's default packing
    // uses instead of the fallback estimate.
    assert!(run_dir.join("slurm/times-gpu-4.json").is_file(), "{logs}");
    // ... the killed task too, for the studies it finished before it was killed.
    let killed = json(&run_dir.join("slurm/times-gpu-0.json"));
    let timed: Vec<&str> = killed["studies"]
        .as_array()
        .expect("studies")
        .iter()
        .filter_map(|s| s["id"].as_str())
        .collect();
    assert_eq!(timed, ["q00", "q01"], "{killed}");
    let (code, out, err) = cl.pipeline(&["submit", cohort_s, "--dry-run", "--json"]);
    assert_eq!(code, 0, "{err}");
    let dry: serde_json::Value = serde_json::from_str(&out).expect("jobs json");
    assert!(
        dry["packing"]
            .as_str()
            .is_some_and(|p| p.contains("the median of this work dir's earlier runs")),
        "{dry}"
    );

    // Re-submit: only what is not done (q02, q03 and the failing q05), and nothing finished
    // is rewritten.
    std::fs::remove_file(&lease).expect("release lease");
    let before = entry_stamps(&work);
    let (code, out, err) = cl.pipeline(&["submit", cohort_s, "--studies-per-task", "4", "--json"]);
    assert_eq!(code, 0, "resubmit failed:\n{out}\n{err}");
    let jobs: serde_json::Value = serde_json::from_str(&out).expect("jobs json");
    assert_eq!(
        jobs["studies"],
        serde_json::json!(["q02", "q03", "q05"]),
        "{jobs}"
    );
    let second = ids(&jobs);
    cl.wait(&second, Duration::from_secs(180));
    for id in &second {
        let states = cl.states(id);
        assert!(
            states.iter().all(|s| s == "COMPLETED"),
            "job {id}: {states:?}\n{}",
            cl.logs(&work)
        );
    }
    let after = entry_stamps(&work);
    for (key, stamp) in &before {
        assert_eq!(after.get(key), Some(stamp), "entry {key} was rewritten");
    }
    assert!(done("q02") && done("q03") && !done("q05"));
    // `pipeline status` maps the packed task back to each of its studies.
    let (code, out, err) = cl.pipeline(&["status", cohort_s]);
    assert!(code == 0 || code == 100, "{err}");
    for s in ["q02", "q03", "q05"] {
        assert!(
            out.lines()
                .any(|l| l.trim_start().starts_with(s) && l.contains("gpu:COMPLETED")),
            "{s}:\n{out}"
        );
    }
    // The store matches a local run of the same cohort, failing study aside.
    let local = c.path("work-local");
    let local_cohort = c.cohort("local.yaml", &local, &studies, &none, "jobs: 1");
    let (code, _, err) = run(&["run", local_cohort.to_str().expect("utf8"), "-q"]);
    assert_eq!(code, 100, "the local run fails q05 too: {err}");
    let healthy = |m: BTreeMap<String, Vec<u8>>| -> BTreeMap<String, Vec<u8>> {
        m.into_iter().filter(|(k, _)| !k.contains("q05")).collect()
    };
    let (a, b) = (healthy(artifacts(&work)), healthy(artifacts(&local)));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    assert!(a == b, "Slurm and local artifacts differ");
}

/// A test double of the Abaqus launcher: appends `<study> restart=<n> <args>` to `log`, and
/// fakes what the job script looks at. `datacheck` fails for the studies named in `fail`;
/// the analysis writes the restart (`tavr.res`), state (`tavr.abq`) and results (`tavr.odb`)
/// files and, for the studies named in `slow`, then sleeps (to be requeued); `recover` needs
/// those files; `python` (the metric extraction) writes its last argument, a metrics JSON.
fn fake_abaqus(dir: &Path, log: &Path, fail: &Path, slow: &Path) -> PathBuf {
    let exe = dir.join("abaqus");
    let text = format!(
        r#"#!/bin/bash
study=$(basename "$PWD")
echo "$study restart=${{SLURM_RESTART_COUNT:-0}} $*" >> '{log}'
job=
for a in "$@"; do case "$a" in job=*) job=${{a#job=}} ;; esac; done
case " $* " in
" python "*)
    [ -f tavr.odb ] || {{ echo "no odb" >&2; exit 3; }}
    echo '{{"format": 1, "frame_radial_force_n": 12.5}}' > "${{@: -1}}"
    ;;
*" datacheck "*)
    if grep -qx "$study" '{fail}'; then echo " ***ERROR: fake datacheck error" > "$job.dat"; exit 1; fi
    echo " fake datacheck" > "$job.dat"
    ;;
*" recover "*)
    [ -f tavr.res ] && [ -f tavr.abq ] || {{ echo "no restart files" >&2; exit 3; }}
    echo " THE ANALYSIS HAS COMPLETED SUCCESSFULLY" >> tavr.sta
    ;;
*)
    : > tavr.res; : > tavr.abq; : > tavr.lck; : > tavr.odb
    echo " STEP 1 INCREMENT 10" > tavr.sta
    if grep -qx "$study" '{slow}'; then sleep 600; fi
    rm -f tavr.lck
    echo " THE ANALYSIS HAS COMPLETED SUCCESSFULLY" >> tavr.sta
    ;;
esac
"#,
        log = log.display(),
        fail = fail.display(),
        slow = slow.display()
    );
    std::fs::write(&exe, text).expect("write fake abaqus");
    use std::os::unix::fs::PermissionsExt as _;
    std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    exe
}

#[test]
#[ignore = "real_slurm: needs root and scripts/setup.sh's Slurm packages; scripts/test.sh runs it under CI=true or PIPELINE_SLURM_TESTS=1 (or: cargo test --release --workspace --test e2e -- --ignored real_slurm)"]
fn real_slurm_abaqus_runs_datacheck_first_and_recovers_on_requeue() {
    let cl = cluster("real_slurm_abaqus_runs_datacheck_first_and_recovers_on_requeue");
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("cohort");
    // Two phantom studies with real decks (all stages run locally first; the arrays of the
    // pipeline's own groups then find everything done): phantom-000's analysis is requeued
    // mid-way, phantom-001's deck fails the (fake) datacheck.
    let cohort = crate::util::phantom_cohort(&out, 2, 5, &dir.path().join("model"));
    let cohort_s = cohort.to_str().expect("utf8");
    let (code, _, err) = run(&["run", cohort_s, "-q", "--no-report"]);
    assert_eq!(code, 0, "{err}");
    let work = out.join("work");
    let studies = ["phantom-000", "phantom-001"];
    for s in studies {
        assert!(
            work.join(format!("studies/{s}/deck/tavr.inp")).is_file(),
            "{s}: no deck"
        );
    }
    let log = dir.path().join("abaqus-args.log");
    let (fail, slow) = (dir.path().join("fail.txt"), dir.path().join("slow.txt"));
    std::fs::write(&fail, "phantom-001\n").expect("write");
    std::fs::write(&slow, "phantom-000\n").expect("write");
    let exe = fake_abaqus(dir.path(), &log, &fail, &slow);
    let profile = dir.path().join("abaqus.yaml");
    std::fs::write(
        &profile,
        format!(
            "partition: debug\ngroups:\n  gpu: {{ gpus: 0, cpus: 1, time: \"00:10:00\" }}\n  cpu: {{ cpus: 1, time: \"00:10:00\" }}\n\
             report: {{ cpus: 1, time: \"00:05:00\" }}\n\
             abaqus: {{ command: {}, licenses: abaqus, cpus: 1, time: \"00:10:00\" }}\n",
            exe.display()
        ),
    )
    .expect("write profile");

    let submit = || {
        let (code, o, err) = cl.pipeline(&[
            "submit",
            cohort_s,
            "--profile",
            profile.to_str().expect("utf8"),
            "--with-abaqus",
            "--json",
        ]);
        assert_eq!(code, 0, "submit failed:\n{o}\n{err}");
        serde_json::from_str::<serde_json::Value>(&o).expect("jobs json")
    };
    let t0 = Instant::now();
    let jobs = submit();
    let all = ids(&jobs);
    let abaqus = step_id(&jobs, "abaqus_0");
    // The analysis's licence tokens on 1 core: floor(5 * 1^0.422) = 5, asked of Slurm.
    let show = cl
        .cmd("scontrol")
        .args(["show", "job", "-o", &abaqus])
        .output()
        .expect("scontrol");
    let show = String::from_utf8_lossy(&show.stdout).into_owned();
    assert!(show.contains("Licenses=abaqus:5"), "{show}");
    let index = jobs["studies"]
        .as_array()
        .expect("studies")
        .iter()
        .position(|s| s == "phantom-000")
        .expect("phantom-000 submitted");
    let lines = || std::fs::read_to_string(&log).unwrap_or_default();
    // Requeue phantom-000's task while its analysis runs.
    while !lines()
        .lines()
        .any(|l| l.starts_with("phantom-000 restart=0 job=tavr input="))
    {
        assert!(
            t0.elapsed() < Duration::from_secs(180),
            "phantom-000's analysis did not start:\n{}\n{}",
            lines(),
            cl.logs(&work)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let task = format!("{abaqus}_{index}");
    let st = cl
        .cmd("scontrol")
        .args(["requeue", &task])
        .status()
        .expect("scontrol requeue");
    assert!(st.success(), "scontrol requeue {task}");
    // A requeued job is held back (BeginTime, about 2 min); let it start again now, until the
    // requeued incarnation has called Abaqus. Not within the requeue's own second: slurmd
    // rejects a credential created in the second it revoked the old one ("Job credential
    // revoked"), and the job then ends with exit 1 instead of running again.
    std::thread::sleep(Duration::from_secs(3));
    let t1 = Instant::now();
    while !lines().contains("phantom-000 restart=1") {
        let _ = cl
            .cmd("scontrol")
            .args(["update", &format!("jobid={task}"), "StartTime=now"])
            .output();
        assert!(
            t1.elapsed() < Duration::from_secs(90),
            "the requeued {task} did not start again:\n{}\n{}",
            lines(),
            cl.logs(&work)
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    cl.wait(&all, Duration::from_secs(240));
    eprintln!(
        "slurm: abaqus array of 2 (one requeued, one failing datacheck): {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    let text = lines();
    let calls = |s: &str| -> Vec<String> {
        text.lines()
            .filter_map(|l| l.strip_prefix(&format!("{s} ")).map(String::from))
            .collect()
    };
    let logs = cl.logs(&work);
    // Requeued: datacheck, analysis, then (restart 1) recover from the restart files, and
    // the metrics from the results.
    let c0 = calls("phantom-000");
    assert_eq!(c0.len(), 4, "{c0:?}\n{logs}");
    assert!(
        c0[0].starts_with("restart=0 job=tavr_datacheck input=tavr.inp datacheck cpus=1 scratch="),
        "{c0:?}"
    );
    assert!(
        c0[1].starts_with("restart=0 job=tavr input=tavr.inp cpus=1 scratch="),
        "{c0:?}"
    );
    assert!(
        c0[2].starts_with("restart=1 job=tavr recover cpus=1 scratch="),
        "{c0:?}"
    );
    assert!(
        c0[..3].iter().all(|c| c.ends_with(" interactive")),
        "{c0:?}"
    );
    assert!(
        c0[3].starts_with("restart=1 python ")
            && c0[3].ends_with("/abaqus/extract_odb.py tavr.odb deck.json tavr_metrics.json"),
        "{c0:?}"
    );
    let metrics = work.join("abaqus/phantom-000/tavr_metrics.json");
    assert!(metrics.is_file(), "no metrics\n{logs}");
    // A deck the datacheck refuses never reaches the analysis.
    let c1 = calls("phantom-001");
    assert_eq!(c1.len(), 1, "{c1:?}");
    assert!(c1[0].contains(" datacheck "), "{c1:?}");
    assert!(
        logs.contains("abaqus: phantom-001: datacheck failed"),
        "{logs}"
    );
    let states = cl.task_states(&abaqus);
    let pos = |s: &str| {
        jobs["studies"]
            .as_array()
            .expect("studies")
            .iter()
            .position(|x| x == s)
            .expect("study") as u32
    };
    assert_eq!(
        states.get(&pos("phantom-000")).map(String::as_str),
        Some("COMPLETED"),
        "{states:?}\n{logs}"
    );
    assert_eq!(
        states.get(&pos("phantom-001")).map(String::as_str),
        Some("FAILED"),
        "{states:?}"
    );
    let sta = std::fs::read_to_string(work.join("abaqus/phantom-000/tavr.sta")).expect("sta");
    assert!(sta.contains("COMPLETED SUCCESSFULLY"), "{sta}");
    assert!(
        logs.contains("abaqus: phantom-000: requeued (restart 1)"),
        "{logs}"
    );

    // Submitted again, phantom-001's deck now passing: the finished analysis of phantom-000
    // is not redone; phantom-001's analysis is cancelled (scancel) mid-way ...
    std::fs::write(&fail, "").expect("write");
    std::fs::write(&slow, "phantom-001\n").expect("write");
    let analyses = |s: &str| {
        std::fs::read_to_string(&log)
            .unwrap_or_default()
            .lines()
            .filter(|l| l.starts_with(&format!("{s} restart=0 job=tavr input=")))
            .count()
    };
    let second = submit();
    let t2 = Instant::now();
    while analyses("phantom-001") == 0 {
        assert!(
            t2.elapsed() < Duration::from_secs(180),
            "phantom-001's analysis did not start:\n{}\n{}",
            lines(),
            cl.logs(&work)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let task = format!("{}_{}", step_id(&second, "abaqus_0"), pos("phantom-001"));
    let st = cl.cmd("scancel").arg(&task).status().expect("scancel");
    assert!(st.success(), "scancel {task}");
    cl.wait(&ids(&second), Duration::from_secs(180));
    // ... and the next submission recovers it from its restart files (a new job, restart 0:
    // the cancelled one is no longer in squeue).
    std::fs::write(&slow, "").expect("write");
    let third = submit();
    cl.wait(&ids(&third), Duration::from_secs(180));
    let text = lines();
    let c0: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("phantom-000 "))
        .collect();
    assert_eq!(
        c0.len(),
        4,
        "phantom-000's analysis or metrics ran again: {c0:?}"
    );
    let c1: Vec<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("phantom-001 "))
        .collect();
    assert_eq!(c1.len(), 5, "{c1:?}");
    assert!(c1[4].contains(" python "), "{c1:?}");
    assert!(
        c1[1].contains(" datacheck ") && c1[2].contains(" input=tavr.inp cpus=1 "),
        "{c1:?}"
    );
    assert!(
        c1[3].starts_with("restart=0 job=tavr recover cpus=1 scratch="),
        "{c1:?}"
    );
    let logs = cl.logs(&work);
    assert!(
        logs.contains("abaqus: phantom-000 already done with this deck"),
        "{logs}"
    );
    assert!(logs.contains("is over unfinished, recovering"), "{logs}");
    let states = cl.task_states(&step_id(&third, "abaqus_0"));
    assert!(
        states.values().all(|s| s == "COMPLETED"),
        "{states:?}\n{logs}"
    );
    let sta = std::fs::read_to_string(work.join("abaqus/phantom-001/tavr.sta")).expect("sta");
    assert!(sta.contains("COMPLETED SUCCESSFULLY"), "{sta}");
}

#[test]
#[ignore = "real_slurm: needs root and scripts/setup.sh's Slurm packages; scripts/test.sh runs it under CI=true or PIPELINE_SLURM_TESTS=1 (or: cargo test --release --workspace --test e2e -- --ignored real_slurm)"]
fn real_slurm_abaqus_array_runs_every_deck_variant() {
    let cl = cluster("real_slurm_abaqus_array_runs_every_deck_variant");
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("cohort");
    // One phantom study with a 2-depth grid (COHORT.md, "Study variants"), all stages run
    // locally first: the Abaqus array then has one task per variant deck.
    let cohort = crate::util::phantom_cohort(&out, 1, 5, &dir.path().join("model"));
    let text = std::fs::read_to_string(&cohort).expect("cohort");
    std::fs::write(
        &cohort,
        text.replacen(
            "stages:\n",
            "stages:\n  deck: { variants: { depth_below_annulus_mm: [3, 5] } }\n",
            1,
        ),
    )
    .expect("write");
    let cohort_s = cohort.to_str().expect("utf8");
    let (code, _, err) = run(&["run", cohort_s, "-q", "--no-report"]);
    assert_eq!(code, 0, "{err}");
    let work = out.join("work");
    let log = dir.path().join("abaqus-args.log");
    let (fail, slow) = (dir.path().join("fail.txt"), dir.path().join("slow.txt"));
    std::fs::write(&fail, "").expect("write");
    std::fs::write(&slow, "").expect("write");
    let exe = fake_abaqus(dir.path(), &log, &fail, &slow);
    let profile = dir.path().join("abaqus.yaml");
    std::fs::write(
        &profile,
        format!(
            "partition: debug\ngroups:\n  gpu: {{ gpus: 0, cpus: 1, time: \"00:10:00\" }}\n  cpu: {{ cpus: 1, time: \"00:10:00\" }}\n\
             report: {{ cpus: 1, time: \"00:05:00\" }}\n\
             abaqus: {{ command: {}, licenses: abaqus, cpus: 1, time: \"00:10:00\" }}\n",
            exe.display()
        ),
    )
    .expect("write profile");
    let (code, o, err) = cl.pipeline(&[
        "submit",
        cohort_s,
        "--profile",
        profile.to_str().expect("utf8"),
        "--with-abaqus",
        "--json",
    ]);
    assert_eq!(code, 0, "submit failed:\n{o}\n{err}");
    let jobs: serde_json::Value = serde_json::from_str(&o).expect("jobs json");
    assert_eq!(
        jobs["decks"],
        serde_json::json!(["phantom-000/d3", "phantom-000/d5"])
    );
    let t0 = Instant::now();
    cl.wait(&ids(&jobs), Duration::from_secs(240));
    eprintln!(
        "slurm: abaqus array of 2 deck variants: {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let logs = cl.logs(&work);
    // Each variant's deck: datacheck, the analysis, then its metrics, in its own folder beside
    // the study's.
    for v in ["d3", "d5"] {
        let name = format!("phantom-000@{v}");
        let calls: Vec<&str> = text
            .lines()
            .filter_map(|l| l.strip_prefix(&format!("{name} ")))
            .collect();
        assert_eq!(calls.len(), 3, "{name}: {calls:?}\n{logs}");
        assert!(calls[2].contains(" python "), "{calls:?}");
        assert!(calls[0].contains(" datacheck "), "{calls:?}");
        assert!(
            calls[1].starts_with("restart=0 job=tavr input=tavr.inp "),
            "{calls:?}"
        );
        let run_dir = work.join("abaqus").join(&name);
        assert_eq!(
            std::fs::read(run_dir.join("tavr.inp")).expect("copied deck"),
            std::fs::read(work.join(format!("studies/phantom-000/deck/{v}/tavr.inp")))
                .expect("variant deck"),
            "{name}: not the variant's deck"
        );
        let sta = std::fs::read_to_string(run_dir.join("tavr.sta")).expect("sta");
        assert!(sta.contains("COMPLETED SUCCESSFULLY"), "{name}: {sta}");
        assert!(
            logs.contains(&format!("abaqus: phantom-000/{v} done")),
            "{logs}"
        );
    }
    let states = cl.states(&step_id(&jobs, "abaqus_0"));
    assert_eq!(states, ["COMPLETED", "COMPLETED"], "{logs}");
}
