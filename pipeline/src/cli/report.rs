//! `pipeline report cohort.yaml`: the cohort QC report (`runs/latest/report.html`). Reads the
//! store, the study states and the run records; writes only the page and its image folder.
//!
//! Each study × stage is what `status` would say: done (its store entry), failed (the last
//! attempt's error from `state/`, or why it is blocked), skipped (an upstream stage failed) or
//! pending. Times come from the run records (`runs/*/summary.json`): the newest attempt with the
//! job's current cache key; Slurm tasks record none.

use std::collections::HashMap;
use std::path::PathBuf;

use crate::cohort;
use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;
use crate::plan::{self, Action, PlanOptions, Reason};
use crate::stages::Registry;
use crate::store::Store;
use crate::store::digest::DigestCache;

#[derive(Debug, Clone, clap::Args)]
pub struct ReportArgs {
    /// The cohort file.
    pub cohort: PathBuf,
    /// Where to write the page (default: `runs/latest/report.html` in the work dir); the
    /// images go into `<name>_files/` beside it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Put every image into the page (one self-contained file) instead of beside it.
    #[arg(long)]
    pub embed: bool,
}

/// (study, stage, key) → seconds, from every run's `summary.json` (later runs win).
fn recorded_durations(store: &Store) -> HashMap<(String, String, String), f64> {
    let mut out = HashMap::new();
    let Ok(rd) = std::fs::read_dir(store.runs_dir()) else {
        return out;
    };
    // Run ids start with the UTC start time, so name order is time order.
    let mut runs: Vec<PathBuf> = rd
        .flatten()
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .map(|e| e.path())
        .collect();
    runs.sort();
    for run in runs {
        let Ok(bytes) = std::fs::read(run.join("summary.json")) else {
            continue;
        };
        let Ok(v) = serde_json::from_slice::<serde_json::Value>(&bytes) else {
            continue;
        };
        for study in v["studies"].as_array().into_iter().flatten() {
            let Some(id) = study["id"].as_str() else {
                continue;
            };
            for st in study["stages"].as_array().into_iter().flatten() {
                if let (Some(stage), Some(key), Some(d)) = (
                    st["stage"].as_str(),
                    st["key"].as_str(),
                    st["duration_s"].as_f64(),
                ) {
                    out.insert((id.to_string(), stage.to_string(), key.to_string()), d);
                }
            }
        }
    }
    out
}

pub fn run(args: &ReportArgs, registry: &'static Registry) -> anyhow::Result<u8> {
    let cohort = cohort::load(&args.cohort, registry).map_err(ExpectedError::from)?;
    let store = Store::new(&cohort.work_dir);
    let out = match &args.out {
        Some(p) => p.clone(),
        None => {
            let latest = store.runs_dir().join("latest");
            if !latest.is_dir() {
                return Err(ExpectedError::Invalid(format!(
                    "`{}` has no finished run (hint: `pipeline run` first, or give `--out PATH`)",
                    cohort.work_dir.display()
                ))
                .into());
            }
            latest.join("report.html")
        }
    };
    let done = write(&cohort, registry, &out, args.embed)?;
    println!(
        "report: {} ({} studies, {} flagged, {} images)",
        done.html.display(),
        done.studies,
        done.flagged,
        done.images
    );
    print_cycles(&done);
    Ok(PipelineExitCode::OK)
}

/// One line per patient with several phases: its ParaView series, or why there is none
/// (stderr), and what the series leaves out.
pub fn print_cycles(done: &tavr_report::ReportOutcome) {
    for (patient, pvd, problems) in &done.cycles {
        match pvd {
            Some(p) => println!("cardiac cycle of {patient}: {}", p.display()),
            None => eprintln!("cardiac cycle of {patient}: no ParaView series"),
        }
        for pr in problems {
            eprintln!("  {patient}: {pr}");
        }
    }
}

/// Writes the report of `cohort`'s work dir to `out` (images beside it, or inside it with
/// `embed`): what `pipeline report` does, and what `pipeline run` does at its end into its own
/// run directory.
pub fn write(
    cohort: &cohort::Cohort,
    registry: &'static Registry,
    out: &std::path::Path,
    embed: bool,
) -> anyhow::Result<tavr_report::ReportOutcome> {
    let store = Store::new(&cohort.work_dir);
    // Like `status`: no lock, nothing written to the store; the digest cache is not saved.
    let digests = DigestCache::open(store.digest_cache_path());
    let plan = plan::plan(cohort, registry, &store, &digests, &PlanOptions::default())
        .map_err(ExpectedError::from)?;
    let durations = recorded_durations(&store);
    // A stage's variants are columns of their own (`deck/d3-auto`); the report's facts read
    // each variant's `deck.json` as well as the study's own.
    let stage_ids: Vec<String> = plan.columns(registry);

    // Study-major, stages topological: a job's upstream jobs have their state already.
    let mut states: Vec<Option<tavr_report::StageState>> = Vec::with_capacity(plan.jobs.len());
    for job in &plan.jobs {
        use tavr_report::StageState as S;
        let upstream_bad = job
            .deps
            .iter()
            .find(|&&d| matches!(states[d], Some(S::Failed { .. } | S::Skipped { .. })));
        let state = match &job.action {
            Action::NotSelected => None,
            Action::Fresh => job.key.as_ref().map(|k| S::Done {
                dir: store.out_dir(k),
            }),
            Action::Blocked { error } => Some(S::Failed {
                error: format!("blocked: {error}"),
            }),
            Action::Run { .. } if upstream_bad.is_some() => {
                let up = upstream_bad.map_or(String::new(), |&d| plan.jobs[d].name());
                Some(S::Skipped {
                    reason: format!("upstream `{up}` did not finish"),
                })
            }
            Action::Run {
                reason: Reason::PreviousFailed { error },
            } => Some(S::Failed {
                error: error.clone(),
            }),
            Action::Run { reason } => Some(S::Pending {
                reason: reason.to_string(),
            }),
        };
        states.push(state);
    }
    let studies = cohort
        .studies
        .iter()
        .map(|s| tavr_report::StudyInput {
            id: s.info.id.clone(),
            ct: s.info.ct.clone(),
            // The report's Chamfer distance needs a truth mesh (label-map truth is for training).
            truth: s
                .truth
                .as_ref()
                .and_then(|t| t.mesh())
                .map(|p| p.to_path_buf()),
            patient: s.patient.clone(),
            phase: s.info.phase,
            stages: plan
                .jobs
                .iter()
                .zip(&states)
                .filter(|(j, _)| j.study == s.info.id)
                .filter_map(|(j, st)| {
                    let duration_s = j.key.as_ref().and_then(|k| {
                        durations
                            .get(&(j.study.clone(), j.stage.to_string(), k.0.clone()))
                            .copied()
                    });
                    st.clone().map(|state| tavr_report::StageInput {
                        stage: j.name(),
                        state,
                        duration_s,
                    })
                })
                .collect(),
        })
        .collect();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    // The latest run (`runs/latest` → `<id>`): `pipeline run` writes its report after
    // pointing `runs/latest` at itself, so this is the run the page belongs to.
    let run = std::fs::read_link(store.runs_dir().join("latest"))
        .ok()
        .and_then(|t| t.file_name().map(|n| n.to_string_lossy().into_owned()));
    let input = tavr_report::CohortInput {
        cohort: cohort.name.clone(),
        generated: crate::report::rfc3339(now.as_secs()),
        run,
        work_dir: cohort.work_dir.clone(),
        stages: stage_ids,
        notes: plan.notes.clone(),
        studies,
    };
    let opts = tavr_report::ReportOptions {
        embed,
        ..Default::default()
    };
    Ok(tavr_report::write_report(&input, out, &opts)?)
}
