//! The array-task worker (`pipeline exec-task`): runs one stage group's jobs of the task's
//! studies (`--index I --count K`: lines `I .. I+K` of `studies.txt`) against the shared
//! store, one study after the other, each cached, resumed and isolated as in `pipeline run`.
//!
//! Per study, in list order:
//! 1. Take its lease ([`super::lease`]); a study whose lease a live task still holds after
//!    the wait is left to that task. Drop temp dirs its earlier attempts left.
//! 2. Re-plan that study alone (same keys as `pipeline run`). Jobs of other groups are not
//!    run here: when its upstream in an earlier group is not done, the study is not run.
//! 3. Nothing to do → done at once (requeues and re-submissions are free; a killed task's
//!    re-submission runs only what is not in the store). Otherwise run the group's jobs with
//!    the local executor (CPU slots = `SLURM_CPUS_PER_TASK`), which publishes atomically
//!    exactly as `pipeline run` does; a failed job is recorded in
//!    `state/<study>/<stage>.json` and the next study runs all the same.
//! 4. Release the lease, print `<study>/<group>: done | FAILED …`.
//!
//! After each study the task (re)writes the times of the stages it ran so far to
//! `runs/<id>/slurm/times-<group>-<index>.json` (a run summary's shape), from which the next
//! submission estimates the time per study for its default packing.
//!
//! One study at a time keeps a task's memory that of one study and its length `K` × the time
//! per study, which is what the default packing assumes (`layout::default_studies_per_task`).
//!
//! Exit code: 0 when at least one study has the group done — so the next group's task for
//! these studies (`aftercorr`) still runs for them —; else 100 (a job failed or its upstream
//! is missing), 97 (every lease held by a live task) or 96 (no study of the task is in the
//! cohort any more).

use std::path::Path;
use std::time::Duration;

use crate::cohort;
use crate::errors::ExpectedError;
use crate::exec::{self, ExecEvent, ExecOptions, Status};
use crate::exit_codes::PipelineExitCode;
use crate::plan::{self, Action, PlanOptions};
use crate::stages::Registry;
use crate::store::Store;
use crate::store::digest::DigestCache;

use super::layout::stage_groups;
use super::lease::Lease;

/// One task.
#[derive(Clone, Debug)]
pub struct Task<'a> {
    /// The cohort file.
    pub cohort: &'a Path,
    /// `runs/<id>/slurm/studies.txt`.
    pub studies: &'a Path,
    /// `gpu` / `cpu`.
    pub group: &'a str,
    /// Line index into `studies` of the first study.
    pub index: usize,
    /// Number of studies (lines `index .. index + count`; fewer at the end of the list).
    pub count: usize,
}

/// How one study of a task ended.
#[derive(Clone, Debug, PartialEq, Eq)]
enum Verdict {
    Done,
    Failed(String),
    LeaseHeld,
    Gone,
}

/// Runs the task; returns the exit code.
pub fn run_task(task: &Task<'_>, registry: &'static Registry) -> anyhow::Result<u8> {
    let invalid = |m: String| anyhow::Error::from(ExpectedError::Invalid(m));
    let cohort = cohort::load(task.cohort, registry).map_err(ExpectedError::from)?;
    let list = std::fs::read_to_string(task.studies)
        .map_err(|e| invalid(format!("cannot read `{}`: {e}", task.studies.display())))?;
    let ids: Vec<String> = list
        .lines()
        .skip(task.index)
        .take(task.count.max(1))
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .collect();
    if ids.is_empty() {
        return Err(invalid(format!(
            "`{}` has no study at index {}",
            task.studies.display(),
            task.index
        )));
    }
    let groups = stage_groups(registry);
    let Some(group) = groups.iter().find(|g| g.name == task.group) else {
        return Err(invalid(format!(
            "no stage group `{}` (have: {})",
            task.group,
            groups.iter().map(|g| g.name).collect::<Vec<_>>().join(", ")
        )));
    };
    let gname = group.name;
    let store = Store::new(&cohort.work_dir);
    let wait = std::env::var("PIPELINE_LEASE_WAIT_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    let mut verdicts: Vec<(String, Verdict)> = Vec::new();
    let mut timed: Vec<serde_json::Value> = Vec::new();
    for id in &ids {
        let mut one = cohort.clone();
        one.studies.retain(|s| &s.info.id == id);
        let verdict = if one.studies.is_empty() {
            eprintln!(
                "{id}/{gname}: study is no longer in `{}` (hint: submit again)",
                task.cohort.display()
            );
            Verdict::Gone
        } else {
            match Lease::acquire(&cohort.work_dir, id, Duration::from_secs(wait)) {
                Ok(lease) => {
                    let mut times = Vec::new();
                    let v = run_study(&one, registry, &store, group, &mut times);
                    drop(lease);
                    if !times.is_empty() {
                        timed.push(serde_json::json!({ "id": id, "stages": times }));
                        save_times(task, gname, &timed);
                    }
                    // Planning errors too stay with their study.
                    v.unwrap_or_else(|e| Verdict::Failed(format!("{e:#}")))
                }
                Err(e) => {
                    eprintln!("{id}/{gname}: {e}");
                    Verdict::LeaseHeld
                }
            }
        };
        match &verdict {
            Verdict::Done => println!("{id}/{gname}: done"),
            Verdict::Failed(why) => println!("{id}/{gname}: FAILED: {why}"),
            Verdict::LeaseHeld => println!("{id}/{gname}: left to the task holding its lease"),
            Verdict::Gone => println!("{id}/{gname}: not in the cohort"),
        }
        verdicts.push((id.clone(), verdict));
    }

    let done = verdicts.iter().filter(|(_, v)| *v == Verdict::Done).count();
    if verdicts.len() > 1 {
        println!(
            "task: {done} of {} studies have the {gname} group done",
            verdicts.len()
        );
    }
    let any = |f: &dyn Fn(&Verdict) -> bool| verdicts.iter().any(|(_, v)| f(v));
    Ok(if done > 0 {
        PipelineExitCode::OK
    } else if any(&|v| matches!(v, Verdict::Failed(_))) {
        PipelineExitCode::PARTIAL
    } else if any(&|v| *v == Verdict::LeaseHeld) {
        PipelineExitCode::STORE_LOCKED
    } else {
        PipelineExitCode::CONFIG_INVALID
    })
}

/// Plans and runs the group for the cohort's one study (whose lease the caller holds).
fn run_study(
    cohort: &cohort::Cohort,
    registry: &'static Registry,
    store: &Store,
    group: &super::layout::Group,
    times: &mut Vec<serde_json::Value>,
) -> anyhow::Result<Verdict> {
    let digests = DigestCache::open(store.digest_cache_path());
    let mut plan = plan::plan(cohort, registry, store, &digests, &PlanOptions::default())
        .map_err(ExpectedError::from)?;
    digests.save();
    let in_group = |stage: &str| group.stages.contains(&stage);
    let todo = |a: &Action| matches!(a, Action::Run { .. } | Action::Blocked { .. });
    let gname = group.name;
    // An earlier group's job that is not done: this study's group jobs cannot run.
    let missing: Vec<String> = plan
        .jobs
        .iter()
        .filter(|j| !in_group(j.stage) && todo(&j.action))
        .filter(|j| {
            plan.jobs
                .iter()
                .any(|d| in_group(d.stage) && d.deps.iter().any(|&i| plan.jobs[i].stage == j.stage))
        })
        .map(|j| format!("{} ({})", j.stage, j.action))
        .collect();
    if !missing.is_empty() {
        return Ok(Verdict::Failed(format!(
            "upstream not done: {}",
            missing.join(", ")
        )));
    }
    for j in plan
        .jobs
        .iter_mut()
        .filter(|j| !in_group(j.stage) && !matches!(j.action, Action::Fresh))
    {
        j.action = Action::NotSelected;
    }
    // Leftovers of this study's earlier attempts (we hold its lease, so nobody else is
    // writing them); the plan already reported them as interrupted.
    for j in plan.jobs.iter().filter(|j| in_group(j.stage)) {
        if let Some(key) = &j.key {
            remove_leftovers(store, &key.0);
        }
    }
    repair_records(store, &plan, &in_group);
    if !plan.jobs.iter().any(|j| todo(&j.action)) {
        for j in plan.jobs.iter().filter(|j| in_group(j.stage)) {
            if let Some(key) = &j.key {
                let _ = store.link_study(&j.study, &j.name(), key);
            }
        }
        let _ = exec::prune_variant_links(store, &plan);
        println!(
            "{}/{gname}: all {} jobs already done",
            cohort.studies[0].info.id,
            group.stages.len()
        );
        return Ok(Verdict::Done);
    }
    for j in plan.jobs.iter().filter(|j| todo(&j.action)) {
        println!("{}/{gname}: {} {}", j.study, j.name(), j.action);
    }
    let cpus = std::env::var("SLURM_CPUS_PER_TASK")
        .ok()
        .and_then(|c| c.parse().ok());
    let opts = ExecOptions {
        jobs: cpus.or(cohort.resources.jobs).unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(usize::from)
                .unwrap_or(1)
        }),
        gpus: cohort.resources.gpus,
        fail_fast: false,
    };
    let outcomes = exec::execute(&plan, registry, store, &opts, &mut |ev| match ev {
        ExecEvent::Started { job, .. } => {
            println!("{}/{gname}: {} started", job.study, job.name())
        }
        ExecEvent::Finished { job, outcome, .. } if in_group(job.stage) => match &outcome.status {
            Status::Done { cached: false } => println!(
                "{}/{gname}: {} done in {:.2} s",
                job.study,
                job.name(),
                outcome.duration_s.unwrap_or(0.0)
            ),
            Status::Failed { error } => {
                println!(
                    "{}/{gname}: {} FAILED: {}",
                    job.study,
                    job.name(),
                    error.message
                )
            }
            Status::Skipped { reason } => {
                println!("{}/{gname}: {} skipped: {reason}", job.study, job.name())
            }
            Status::Done { cached: true } => {}
        },
        ExecEvent::Finished { .. } => {}
    });
    let mut failed: Vec<String> = Vec::new();
    for (j, o) in plan
        .jobs
        .iter()
        .zip(&outcomes)
        .filter(|(j, _)| in_group(j.stage))
    {
        match (&o.status, &j.key) {
            (Status::Done { cached }, Some(key)) => {
                let _ = store.link_study(&j.study, &j.name(), key);
                if let (false, Some(d)) = (cached, o.duration_s) {
                    times.push(serde_json::json!({ "stage": j.stage, "duration_s": d }));
                }
            }
            // Not selected (e.g. a stage the cohort does not configure) is not a failure.
            (Status::Skipped { .. }, _) if matches!(j.action, Action::NotSelected) => {}
            (status, _) => {
                failed.push(match status {
                    Status::Failed { error } => format!("{}: {}", j.name(), error.message),
                    Status::Skipped { reason } => format!("{}: skipped: {reason}", j.name()),
                    Status::Done { .. } => format!("{}: no cache key", j.name()),
                });
                let _ = store.unlink_study(&j.study, &j.name());
            }
        }
    }
    let _ = exec::prune_variant_links(store, &plan);
    Ok(if failed.is_empty() {
        Verdict::Done
    } else {
        Verdict::Failed(failed.join("; "))
    })
}

/// The stage times of this task so far, for the next submission's default packing
/// (`submit::study_seconds`), in the shape of a run's `summary.json`; rewritten after each
/// study, so a task killed later still leaves them.
fn save_times(task: &Task<'_>, group: &str, timed: &[serde_json::Value]) {
    let Some(dir) = task.studies.parent() else {
        return;
    };
    let path = dir.join(format!("times-{group}-{}.json", task.index));
    let body = serde_json::json!({ "studies": timed }).to_string();
    if let Err(e) = crate::store::write_atomic(&path, body.as_bytes()) {
        eprintln!("warning: cannot write `{}`: {e}", path.display());
    }
}

/// What a task killed between publishing a job and writing its records leaves behind, for
/// the study whose lease the caller holds: temp files of interrupted atomic writes in
/// `state/<study>/` and `studies/<study>/` are removed, and a published (fresh) job of the
/// group whose last-key record is missing gets it, as `pipeline run` would have written it.
fn repair_records(store: &Store, plan: &plan::Plan, in_group: &dyn Fn(&str) -> bool) {
    let Some(study) = plan.jobs.first().map(|j| j.study.clone()) else {
        return;
    };
    for dir in [
        store.last_key_path(&study, "x"),
        store.study_link(&study, "x"),
    ]
    .iter()
    .filter_map(|p| p.parent().map(Path::to_path_buf))
    {
        for e in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            if e.file_name()
                .to_string_lossy()
                .starts_with(crate::store::TEMP_PREFIX)
            {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    for j in plan
        .jobs
        .iter()
        .filter(|j| in_group(j.stage) && matches!(j.action, Action::Fresh))
    {
        if let Some(parts) = &j.parts
            && !store.last_key_path(&j.study, &j.name()).exists()
        {
            let _ = store.record_last_key(&j.study, &j.name(), parts, None);
        }
    }
}

fn remove_leftovers(store: &Store, key: &str) {
    let prefix = format!("{key}.");
    let Ok(rd) = std::fs::read_dir(store.tmp_root()) else {
        return;
    };
    for e in rd.flatten() {
        if e.file_name().to_string_lossy().starts_with(&prefix) {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}
