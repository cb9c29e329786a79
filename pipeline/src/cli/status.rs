//! `pipeline status cohort.yaml`: what is done, what would run and why. Read-only.

use std::path::PathBuf;

use crate::cohort;
use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;
use crate::plan::{self, Action, PlanOptions, Reason};
use crate::stages::Registry;
use crate::store::Store;
use crate::store::digest::DigestCache;

#[derive(Debug, Clone, clap::Args)]
pub struct StatusArgs {
    /// The cohort file.
    pub cohort: PathBuf,
    /// Print the plan as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &StatusArgs, registry: &'static Registry) -> anyhow::Result<u8> {
    let cohort = cohort::load(&args.cohort, registry).map_err(ExpectedError::from)?;
    let store = Store::new(&cohort.work_dir);
    // Status takes no lock and writes nothing: the digest cache is used but not saved.
    let digests = DigestCache::open(store.digest_cache_path());
    let plan = plan::plan(&cohort, registry, &store, &digests, &PlanOptions::default())
        .map_err(ExpectedError::from)?;
    // The newest Slurm submission of this work dir, if any (`squeue`/`scontrol`).
    let slurm = crate::exec::slurm::view::view(&store);
    if args.json {
        let mut v = serde_json::to_value(&plan)?;
        if let (Some(s), serde_json::Value::Object(m)) = (&slurm, &mut v) {
            m.insert("slurm".into(), serde_json::to_value(s)?);
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(PipelineExitCode::OK);
    }
    for note in &plan.notes {
        println!("note: {note}");
    }
    // Columns: the stages this cohort plans (unconfigured ones are left out, see the notes).
    let stages: Vec<String> = plan.columns(registry);
    let width = cohort
        .studies
        .iter()
        .map(|s| s.info.id.len())
        .max()
        .unwrap_or(5)
        .max(5);
    let mut done = 0;
    let header: Vec<String> = stages
        .iter()
        .map(|s| format!("{s:<w$}", w = s.len().max(7)))
        .collect();
    println!("{:<width$}  {}", "study", header.join("  ").trim_end());
    for study in &cohort.studies {
        let cells: Vec<String> = stages
            .iter()
            .map(|name| {
                let Some(j) = plan
                    .jobs
                    .iter()
                    .find(|j| j.study == study.info.id && j.name() == *name)
                else {
                    return format!("{:<w$}", "-", w = name.len().max(7));
                };
                let cell = match &j.action {
                    Action::Fresh => {
                        done += 1;
                        "done"
                    }
                    Action::Run {
                        reason: Reason::PreviousFailed { .. },
                    }
                    | Action::Blocked { .. } => "FAILED",
                    _ => "pending",
                };
                format!("{cell:<w$}", w = name.len().max(7))
            })
            .collect();
        println!("{:<width$}  {}", study.info.id, cells.join("  ").trim_end());
    }
    let pending: Vec<_> = plan
        .jobs
        .iter()
        .filter(|j| !matches!(j.action, Action::Fresh))
        .collect();
    if pending.is_empty() {
        println!("\n{done}/{} jobs done", plan.jobs.len());
    } else {
        println!("\n{done}/{} jobs done; to run next:", plan.jobs.len());
    }
    for j in pending {
        println!("  {}/{}: {}", j.study, j.name(), j.action);
    }
    if let Ok(target) = std::fs::read_link(store.runs_dir().join("latest")) {
        println!(
            "last run: {}",
            store.runs_dir().join(target).join("summary.json").display()
        );
    }
    if let Some(v) = &slurm {
        print!("{}", crate::exec::slurm::view::render(v, &plan));
    }
    Ok(PipelineExitCode::OK)
}
