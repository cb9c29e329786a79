//! `pipeline submit`: writes a submission under `runs/<id>/slurm/` and, unless dry-run, makes
//! the `sbatch` calls, recording each job id in `jobs.json` before the next call.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

use super::JOBS_FORMAT;
use super::directives::{
    Step, StepPaths, dependency_options, job_name, resource_directives, submission_steps,
};
use super::layout::{Chunk, DEFAULT_MAX_JOB_COUNT, stage_groups};
use super::layout::{
    DEFAULT_TARGET_TASK_MINUTES, FALLBACK_STUDY_S, Group, default_studies_per_task,
};
use super::parse::{JobId, parse_sbatch};
use super::profile::Profile;
use super::profile::{abaqus_tokens, time_limit_s};
use super::script::{AbaqusRun, ScriptEnv, abaqus_script, report_script, submit_sh, task_script};
use crate::cohort::Cohort;
use crate::plan::{Action, Plan};
use crate::report::{OutputMode, RunRecord};
use crate::stages::Registry;
use crate::store::Store;

/// What to submit.
#[derive(Clone, Debug, Default)]
pub struct SubmitOptions {
    /// The profile (default profile when none was given).
    pub profile: Profile,
    /// Write everything, call nothing.
    pub dry_run: bool,
    /// Add the Abaqus array.
    pub with_abaqus: bool,
    /// `--studies-per-task` (overrides the profile's `studies_per_task`).
    pub studies_per_task: Option<usize>,
}

/// `runs/<id>/slurm/jobs.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobsFile {
    /// [`JOBS_FORMAT`].
    pub record_format: u32,
    /// Cohort name.
    pub cohort: String,
    /// `runs/<id>`'s id.
    pub run_id: String,
    /// Nothing was submitted.
    pub dry_run: bool,
    /// Stage groups, in order.
    pub groups: Vec<GroupRecord>,
    /// Studies in the arrays (index order; also `studies.txt`).
    pub studies: Vec<String>,
    /// The Abaqus array's decks (task index order; also `decks.txt`): `<study>` for the
    /// study's deck, `<study>/<variant>` for a deck variant. Empty without `--with-abaqus`
    /// (and in submissions written before variants: then one per study of `studies`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub decks: Vec<String>,
    /// Studies per array task of the stage groups (1 in files written before packing).
    #[serde(default = "one")]
    pub studies_per_task: usize,
    /// How `studies_per_task` was chosen.
    #[serde(default)]
    pub packing: String,
    /// The sbatch calls, in order.
    pub steps: Vec<StepRecord>,
}

fn one() -> usize {
    1
}

/// One stage group.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GroupRecord {
    /// `gpu` / `cpu`.
    pub name: String,
    /// Its stages.
    pub stages: Vec<String>,
}

/// One sbatch call and its job id.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StepRecord {
    /// `gpu_0`, `cpu_0`, `abaqus_0`, `report`.
    pub name: String,
    /// `gpu`, `cpu`, `abaqus`, `report`.
    pub kind: String,
    /// Study slice of an array.
    pub chunk: Option<Chunk>,
    /// `--array` value.
    pub array: Option<String>,
    /// `--dependency` on earlier steps, by name: `aftercorr:gpu_0`.
    pub after: Vec<String>,
    /// Job id once submitted.
    pub job_id: Option<JobId>,
}

/// A written (and maybe submitted) submission.
#[derive(Debug)]
pub struct Submission {
    /// `runs/<id>`.
    pub run_dir: PathBuf,
    /// `jobs.json` content.
    pub jobs: JobsFile,
}

/// Why a submission failed.
#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    #[error("failed to write `{path}`")]
    Write {
        path: PathBuf,
        #[source]
        err: std::io::Error,
    },
    #[error(
        "failed to run `sbatch` (hint: is Slurm installed and SLURM_CONF set? `--dry-run` writes the scripts only)"
    )]
    Spawn(#[source] std::io::Error),
    #[error(
        "sbatch for `{step}` failed ({status}); cancelled the {cancelled} job(s) submitted before it\n--- stderr:\n{stderr}---"
    )]
    Sbatch {
        step: String,
        status: String,
        stderr: String,
        cancelled: usize,
    },
    #[error("sbatch for `{step}`: {err}")]
    Parse {
        step: String,
        #[source]
        err: super::parse::ParseError,
    },
}

/// Studies that get array tasks: any job that is not fresh (with `--with-abaqus`, all).
pub fn studies_to_submit(cohort: &Cohort, plan: &Plan, with_abaqus: bool) -> Vec<String> {
    cohort
        .studies
        .iter()
        .map(|s| s.info.id.clone())
        .filter(|id| {
            with_abaqus
                || plan.jobs.iter().any(|j| {
                    &j.study == id
                        && matches!(j.action, Action::Run { .. } | Action::Blocked { .. })
                })
        })
        .collect()
}

/// The metric extraction the Abaqus array runs after each analysis (`abaqus python`), written
/// to `runs/<id>/slurm/abaqus/` so that a cluster needs nothing of this repository but the
/// submission.
pub const ABAQUS_TOOLS: [(&str, &str); 2] = [
    (
        "extract_odb.py",
        include_str!("../../../../workflows/abaqus/extract_odb.py"),
    ),
    (
        "tavr_metrics.py",
        include_str!("../../../../workflows/abaqus/tavr_metrics.py"),
    ),
];

/// The Abaqus array's decks: for each submitted study (its index into `studies`), its deck
/// jobs in plan order, each with its variant (`None`: `studies/<id>/deck/`); a study whose plan
/// has no deck job still gets one task, which says it has no deck.
pub fn abaqus_decks(plan: &Plan, studies: &[String]) -> Vec<(usize, String, Option<String>)> {
    let mut out = Vec::new();
    for (i, id) in studies.iter().enumerate() {
        let decks: Vec<Option<String>> = plan
            .jobs
            .iter()
            .filter(|j| &j.study == id && j.stage == DECK)
            .map(|j| j.variant.clone())
            .collect();
        if decks.is_empty() {
            out.push((i, id.clone(), None));
        }
        out.extend(decks.into_iter().map(|v| (i, id.clone(), v)));
    }
    out
}

/// The stage whose `tavr.inp` the Abaqus array runs.
const DECK: &str = "deck";

/// Writes the submission and (unless `dry_run`) submits it.
pub fn submit(
    cohort: &Cohort,
    registry: &Registry,
    store: &Store,
    plan: &Plan,
    opts: &SubmitOptions,
) -> Result<Submission, SubmitError> {
    let profile = &opts.profile;
    let groups = stage_groups(registry);
    let studies = studies_to_submit(cohort, plan, opts.with_abaqus);
    let (per_task, packing) = packing(store, &groups, studies.len(), profile, opts);
    warn_time_limits(&groups, profile, per_task, &packing);

    let record = RunRecord::create(store, OutputMode::Quiet).map_err(|err| SubmitError::Write {
        path: store.runs_dir(),
        err,
    })?;
    let run_dir = crate::cohort::absolute(&record.dir);
    let slurm_dir = run_dir.join("slurm");
    record.write_plan(plan).map_err(|err| SubmitError::Write {
        path: run_dir.join("plan.json"),
        err,
    })?;
    let (studies_file, decks, decks_file) =
        write_lists(&slurm_dir, &studies, plan, opts.with_abaqus)?;

    let pipeline = profile
        .pipeline
        .clone()
        .or_else(|| std::env::current_exe().ok())
        .unwrap_or_else(|| PathBuf::from("pipeline"));
    let cohort_file = crate::cohort::absolute(&cohort.file);
    let work_dir = crate::cohort::absolute(&cohort.work_dir);
    let env = ScriptEnv {
        pipeline: &pipeline,
        cohort: &cohort_file,
        work_dir: &work_dir,
        run_dir: &run_dir,
        studies: &studies_file,
        modules: &profile.modules,
        setup: &profile.setup,
    };
    write_scripts(&slurm_dir, &env, cohort, &groups, profile, &decks_file)?;

    let deck_studies: Vec<usize> = decks.iter().map(|d| d.0).collect();
    let steps = submission_steps(
        &groups,
        studies.len(),
        per_task,
        profile,
        &StepPaths {
            slurm_dir: &slurm_dir,
        },
        opts.with_abaqus.then_some(deck_studies.as_slice()),
    );
    let conf = std::env::var("SLURM_CONF")
        .map(|c| format!("Submitted with SLURM_CONF={c}."))
        .unwrap_or_default();
    write_file(
        &slurm_dir.join("submit.sh"),
        &submit_sh(&steps, &conf),
        true,
    )?;
    let tasks: usize = steps.iter().filter_map(|s| s.chunk.map(|c| c.count)).sum();
    if tasks > DEFAULT_MAX_JOB_COUNT {
        eprintln!(
            "warning: {tasks} array tasks exceed Slurm's default MaxJobCount ({DEFAULT_MAX_JOB_COUNT}); the cluster may refuse some (hint: submit part of the cohort, or ask for a larger limit)"
        );
    }

    let mut jobs = JobsFile {
        record_format: JOBS_FORMAT,
        cohort: cohort.name.clone(),
        run_id: record.id.clone(),
        dry_run: opts.dry_run,
        groups: groups
            .iter()
            .map(|g| GroupRecord {
                name: g.name.into(),
                stages: g.stages.iter().map(|s| s.to_string()).collect(),
            })
            .collect(),
        studies,
        decks: decks
            .iter()
            .map(|(_, study, v)| crate::plan::job_name(study, v.as_deref()))
            .collect(),
        studies_per_task: per_task,
        packing: packing.note,
        steps: steps.iter().map(|s| step_record(s, &steps)).collect(),
    };
    let jobs_path = slurm_dir.join("jobs.json");
    let save = |jobs: &JobsFile| {
        write_file(
            &jobs_path,
            &serde_json::to_string_pretty(jobs).unwrap_or_default(),
            false,
        )
    };
    save(&jobs)?;
    if opts.dry_run {
        return Ok(Submission { run_dir, jobs });
    }
    sbatch_steps(&steps, &mut jobs, &work_dir, &save)?;
    Ok(Submission { run_dir, jobs })
}

/// Writes `text` to `path` atomically, executable when `exec`.
fn write_file(path: &Path, text: &str, exec: bool) -> Result<(), SubmitError> {
    let err = |err| SubmitError::Write {
        path: path.to_owned(),
        err,
    };
    crate::store::write_atomic(path, text.as_bytes()).map_err(err)?;
    if exec {
        use std::os::unix::fs::PermissionsExt as _;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).map_err(err)?;
    }
    Ok(())
}

/// Writes `studies.txt` (the studies submitted, one a line) and `decks.txt` (the Abaqus
/// array's decks, `<study>[ <variant>]` a line; empty without `with_abaqus`); returns both
/// paths and the decks.
#[allow(clippy::type_complexity)]
fn write_lists(
    slurm_dir: &Path,
    studies: &[String],
    plan: &Plan,
    with_abaqus: bool,
) -> Result<(PathBuf, Vec<(usize, String, Option<String>)>, PathBuf), SubmitError> {
    let studies_file = slurm_dir.join("studies.txt");
    let mut list = studies.join("\n");
    if !list.is_empty() {
        list.push('\n');
    }
    write_file(&studies_file, &list, false)?;
    let decks = if with_abaqus {
        abaqus_decks(plan, studies)
    } else {
        Vec::new()
    };
    let decks_file = slurm_dir.join("decks.txt");
    let lines: String = decks
        .iter()
        .map(|(_, study, v)| match v {
            Some(v) => format!("{study} {v}\n"),
            None => format!("{study}\n"),
        })
        .collect();
    write_file(&decks_file, &lines, false)?;
    Ok((studies_file, decks, decks_file))
}

/// Writes each stage group's task script, the report script, the Abaqus tools and the Abaqus
/// array script (written even when Abaqus is not submitted, to be run later).
fn write_scripts(
    slurm_dir: &Path,
    env: &ScriptEnv<'_>,
    cohort: &Cohort,
    groups: &[Group],
    profile: &Profile,
    decks_file: &Path,
) -> Result<(), SubmitError> {
    for g in groups {
        let d = resource_directives(
            &job_name(&cohort.name, g.name),
            &profile.group(g.name),
            profile,
            None,
            None,
        );
        write_file(
            &slurm_dir.join(format!("{}.sbatch", g.name)),
            &task_script(env, g.name, &g.stages, &d),
            true,
        )?;
    }
    let d = resource_directives(
        &job_name(&cohort.name, "report"),
        &profile.report,
        profile,
        None,
        None,
    );
    write_file(
        &slurm_dir.join("report.sbatch"),
        &report_script(env, &d),
        true,
    )?;
    // Written even when Abaqus is not submitted (or not installed here), to be run later.
    let tools = slurm_dir.join("abaqus");
    std::fs::create_dir_all(&tools).map_err(|e| SubmitError::Write {
        path: tools.clone(),
        err: e,
    })?;
    for (name, text) in ABAQUS_TOOLS {
        write_file(&tools.join(name), text, false)?;
    }
    let ab = &profile.abaqus;
    let cpus = ab.resources.cpus.unwrap_or(4);
    let d = resource_directives(
        &job_name(&cohort.name, "abaqus"),
        &ab.resources,
        profile,
        ab.license_option(cpus).as_deref(),
        Some(ab.requeue.unwrap_or(true)),
    );
    write_file(
        &slurm_dir.join("abaqus.sbatch"),
        &abaqus_script(
            env,
            &d,
            &AbaqusRun {
                module: ab.module.as_deref(),
                command: &ab.command,
                cpus,
                tokens: abaqus_tokens(cpus),
                scratch: ab.scratch.as_deref(),
                decks: decks_file,
                tools: &tools,
            },
        ),
        true,
    )?;
    Ok(())
}

/// Makes the `sbatch` calls in order, recording each job id in `jobs` (saved after each);
/// on a failed call cancels the jobs submitted before it.
fn sbatch_steps(
    steps: &[Step],
    jobs: &mut JobsFile,
    work_dir: &Path,
    save: &dyn Fn(&JobsFile) -> Result<(), SubmitError>,
) -> Result<(), SubmitError> {
    let mut ids: Vec<String> = Vec::new();
    for (i, step) in steps.iter().enumerate() {
        let mut cmd = Command::new("sbatch");
        cmd.arg("--parsable")
            .args(&step.options)
            .args(dependency_options(step, &ids))
            .arg(&step.script)
            .args(&step.script_args);
        cmd.current_dir(work_dir);
        let out = cmd.output().map_err(SubmitError::Spawn)?;
        let stdout = String::from_utf8_lossy(&out.stdout);
        let parsed = if out.status.success() {
            parse_sbatch(&stdout).map_err(|err| SubmitError::Parse {
                step: step.name.clone(),
                err,
            })
        } else {
            Err(SubmitError::Sbatch {
                step: step.name.clone(),
                status: out.status.to_string(),
                stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
                cancelled: 0,
            })
        };
        match parsed {
            Ok(id) => {
                jobs.steps[i].job_id = Some(id);
                ids.push(id.to_string());
                save(jobs)?;
            }
            Err(e) => {
                // No half submissions: what went in before this call is cancelled.
                if !ids.is_empty() {
                    let _ = Command::new("scancel").args(&ids).status();
                }
                return Err(match e {
                    SubmitError::Sbatch {
                        step,
                        status,
                        stderr,
                        ..
                    } => SubmitError::Sbatch {
                        step,
                        status,
                        stderr,
                        cancelled: ids.len(),
                    },
                    other => other,
                });
            }
        }
    }
    Ok(())
}

/// How many studies one array task runs, and why.
#[derive(Clone, Debug)]
pub struct Packing {
    /// Estimated seconds per study of the slowest group.
    pub study_s: f64,
    /// Human-readable reason (recorded in `jobs.json` as `packing`).
    pub note: String,
}

/// `--studies-per-task`, else the profile's `studies_per_task`, else
/// [`default_studies_per_task`] from the profile's `target_task_minutes` and the estimated
/// time per study ([`study_seconds`], else [`FALLBACK_STUDY_S`]).
fn packing(
    store: &Store,
    groups: &[Group],
    n: usize,
    profile: &Profile,
    opts: &SubmitOptions,
) -> (usize, Packing) {
    let (study_s, source) = match study_seconds(store, groups) {
        Some(s) => (s, "the median of this work dir's earlier runs"),
        None => (
            FALLBACK_STUDY_S,
            "no earlier run to time: the fallback estimate",
        ),
    };
    let given = |per: usize, by: &str| {
        (
            per,
            Packing {
                study_s,
                note: format!("{per} studies per task ({by})"),
            },
        )
    };
    if let Some(per) = opts.studies_per_task.filter(|&p| p > 0) {
        return given(per, "--studies-per-task");
    }
    if let Some(per) = profile.studies_per_task {
        return given(per, "the profile's studies_per_task");
    }
    let target_min = profile
        .target_task_minutes
        .unwrap_or(DEFAULT_TARGET_TASK_MINUTES);
    let per = default_studies_per_task(n, target_min * 60.0, study_s);
    (
        per,
        Packing {
            study_s,
            note: format!(
                "{per} studies per task: a {target_min} min target task length at {study_s:.0} s per study ({source}), at most the {n} studies"
            ),
        },
    )
}

/// Warns when a group's `time` limit is shorter than its packed task is expected to take.
fn warn_time_limits(groups: &[Group], profile: &Profile, per_task: usize, packing: &Packing) {
    for g in groups {
        let Some(limit) = profile.group(g.name).time.as_deref().and_then(time_limit_s) else {
            continue;
        };
        let expected = per_task as f64 * packing.study_s;
        if expected > limit as f64 {
            eprintln!(
                "warning: the {} group's tasks of {per_task} studies are expected to take ≈ {:.0} min, over its time limit of {:.0} min (hint: --studies-per-task, or a longer `time`)",
                g.name,
                expected / 60.0,
                limit as f64 / 60.0
            );
        }
    }
}

/// Estimated seconds per study of the slowest stage group, from the stage times recorded in
/// this work dir — by `pipeline run` (`runs/*/summary.json`) and by Slurm tasks
/// (`runs/*/slurm/times-*.json`, the same shape) —, the newest time of each study × stage:
/// per group the median over studies of the sum of its stages' times, then the largest
/// group. `None` when nothing timed any stage.
pub fn study_seconds(store: &Store, groups: &[Group]) -> Option<f64> {
    let mut runs: Vec<PathBuf> = std::fs::read_dir(store.runs_dir())
        .ok()?
        .flatten()
        .map(|e| e.path())
        .collect();
    runs.sort();
    let mut files: Vec<PathBuf> = Vec::new();
    for run in runs {
        files.push(run.join("summary.json"));
        let mut times: Vec<PathBuf> = std::fs::read_dir(run.join("slurm"))
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("times-") && n.ends_with(".json"))
            })
            .collect();
        times.sort();
        files.extend(times);
    }
    let mut times: std::collections::BTreeMap<(String, String), f64> = Default::default();
    for file in files {
        let Ok(text) = std::fs::read_to_string(&file) else {
            continue;
        };
        let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
            continue;
        };
        for study in v["studies"].as_array().into_iter().flatten() {
            let Some(id) = study["id"].as_str() else {
                continue;
            };
            for st in study["stages"].as_array().into_iter().flatten() {
                if let (Some(stage), Some(d)) = (st["stage"].as_str(), st["duration_s"].as_f64()) {
                    times.insert((id.to_string(), stage.to_string()), d);
                }
            }
        }
    }
    let mut worst: Option<f64> = None;
    for g in groups {
        let mut per_study: std::collections::BTreeMap<&str, f64> = Default::default();
        for ((study, stage), d) in &times {
            if g.stages.contains(&stage.as_str()) {
                *per_study.entry(study.as_str()).or_default() += d;
            }
        }
        let mut v: Vec<f64> = per_study.into_values().collect();
        if v.is_empty() {
            continue;
        }
        v.sort_by(f64::total_cmp);
        let median = v[v.len() / 2];
        worst = Some(worst.map_or(median, |w: f64| w.max(median)));
    }
    worst
}

fn step_record(s: &Step, all: &[Step]) -> StepRecord {
    StepRecord {
        name: s.name.clone(),
        kind: s.kind.clone(),
        chunk: s.chunk,
        array: s
            .options
            .iter()
            .find_map(|o| o.strip_prefix("--array="))
            .map(str::to_string),
        after: s
            .after
            .iter()
            .map(|(k, i)| {
                format!(
                    "{}:{}",
                    serde_json::to_value(k)
                        .ok()
                        .and_then(|v| v.as_str().map(String::from))
                        .unwrap_or_default(),
                    all[*i].name
                )
            })
            .collect(),
        job_id: None,
    }
}

/// The newest real (not dry-run) submission of a work dir: `runs/<id>/slurm/jobs.json`.
pub fn latest_submission(store: &Store) -> Option<(PathBuf, JobsFile)> {
    let mut found: Vec<(std::time::SystemTime, PathBuf, JobsFile)> =
        std::fs::read_dir(store.runs_dir())
            .ok()?
            .flatten()
            .filter_map(|e| {
                let path = e.path().join("slurm/jobs.json");
                let mtime = std::fs::metadata(&path).and_then(|m| m.modified()).ok()?;
                let jobs: JobsFile =
                    serde_json::from_str(&std::fs::read_to_string(&path).ok()?).ok()?;
                (!jobs.dry_run && (1..=JOBS_FORMAT).contains(&jobs.record_format)).then_some((
                    mtime,
                    e.path(),
                    jobs,
                ))
            })
            .collect();
    found.sort_by(|a, b| (a.0, &a.1).cmp(&(b.0, &b.1)));
    found.pop().map(|(_, d, j)| (d, j))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::testing;

    #[test]
    fn study_time_is_the_median_of_the_slowest_group_and_newest_times_win() {
        let dir = tempfile::tempdir().expect("tmp");
        let store = Store::new(dir.path());
        let groups = stage_groups(testing::registry());
        assert_eq!(study_seconds(&store, &groups), None);
        let write = |run: &str, studies: serde_json::Value| {
            let d = store.runs_dir().join(run);
            std::fs::create_dir_all(&d).expect("mkdir");
            std::fs::write(
                d.join("summary.json"),
                serde_json::json!({ "studies": studies }).to_string(),
            )
            .expect("write");
        };
        let st =
            |stage: &str, d: f64| serde_json::json!({"stage": stage, "key": "k", "duration_s": d});
        // gpu = a + b, cpu = c.
        write(
            "20260101T000000Z-1",
            serde_json::json!([
                {"id": "s1", "stages": [st("a", 1.0), st("b", 2.0), st("c", 100.0)]},
                {"id": "s2", "stages": [st("a", 1.0), st("b", 4.0), st("c", 7.0)]},
                {"id": "s3", "stages": [st("a", 1.0), st("b", 9.0), st("c", 8.0)]},
            ]),
        );
        // gpu medians 5, cpu median 8: the slowest group decides.
        assert_eq!(study_seconds(&store, &groups), Some(8.0));
        // A newer run retimes s1's and s2's c; stages without a time (cached) keep theirs.
        write(
            "20260102T000000Z-1",
            serde_json::json!([
                {"id": "s1", "stages": [st("c", 20.0)]},
                {"id": "s2", "stages": [st("c", 30.0), {"stage": "a", "key": "k"}]},
            ]),
        );
        assert_eq!(study_seconds(&store, &groups), Some(20.0));
        // A Slurm task's times (runs/<id>/slurm/times-*.json) count as well.
        let d = store.runs_dir().join("20260103T000000Z-1/slurm");
        std::fs::create_dir_all(&d).expect("mkdir");
        std::fs::write(
            d.join("times-cpu-0.json"),
            serde_json::json!({"studies": [{"id": "s3", "stages": [st("c", 50.0)]}]}).to_string(),
        )
        .expect("write");
        assert_eq!(study_seconds(&store, &groups), Some(30.0));
    }
}
