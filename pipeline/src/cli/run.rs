//! `pipeline run cohort.yaml`: lock, plan, explain, execute, record, summarize.

use std::path::PathBuf;

use anyhow::Context as _;

use crate::cohort;
use crate::errors::ExpectedError;
use crate::exec::{self, ExecEvent, ExecOptions, Status};
use crate::exit_codes::PipelineExitCode;
use crate::plan::{self, Action, Plan, PlanOptions};
use crate::report::{self, Console, OutputMode, RunEvent, RunRecord, Summary};
use crate::stages::Registry;
use crate::store::Store;
use crate::store::digest::DigestCache;
use crate::store::lock::WorkDirLock;

#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunArgs {
    /// The cohort file.
    pub cohort: PathBuf,
    /// CPU slots (default: `resources.jobs`, else the number of CPUs).
    #[arg(short, long)]
    pub jobs: Option<usize>,
    /// Run only these stages and the stages they need (comma-separated or repeated).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Re-run these stages and everything downstream of them, even if fresh.
    #[arg(long, value_delimiter = ',')]
    pub force: Vec<String>,
    /// Print, before running, why each job runs or not.
    #[arg(long)]
    pub explain: bool,
    /// Machine output: JSON lines on stdout (events, then the summary).
    #[arg(long, conflicts_with = "quiet")]
    pub json: bool,
    /// No progress bar and no per-study lines; failures and the closing line only.
    #[arg(short, long)]
    pub quiet: bool,
    /// Stop starting jobs after the first failure.
    #[arg(long)]
    pub fail_fast: bool,
    /// Do not write the QC report (`runs/<id>/report.html`, which `runs/latest` then points
    /// to) at the end of the run; `pipeline report` writes it later.
    #[arg(long)]
    pub no_report: bool,
}

/// What a run produced (for tests and callers that want more than the exit code).
#[derive(Debug)]
pub struct RunReport {
    /// Exit code (also in the summary).
    pub exit_code: u8,
    /// The plan that ran.
    pub plan: Plan,
    /// `summary.json`'s content.
    pub summary: Summary,
    /// `runs/<id>`.
    pub run_dir: PathBuf,
}

pub fn run(args: &RunArgs, registry: &'static Registry) -> anyhow::Result<u8> {
    execute(args, registry).map(|r| r.exit_code)
}

/// Runs a cohort with the given registry.
pub fn execute(args: &RunArgs, registry: &'static Registry) -> anyhow::Result<RunReport> {
    let mode = if args.json {
        OutputMode::Json
    } else if args.quiet {
        OutputMode::Quiet
    } else {
        OutputMode::Human
    };
    let cohort = cohort::load(&args.cohort, registry).map_err(ExpectedError::from)?;
    let store = Store::new(&cohort.work_dir);
    let _lock = WorkDirLock::acquire(&cohort.work_dir).map_err(ExpectedError::from)?;

    let digests = DigestCache::open(store.digest_cache_path());
    let opts = PlanOptions {
        only: args.only.clone(),
        force: args.force.clone(),
    };
    let plan =
        plan::plan(&cohort, registry, &store, &digests, &opts).map_err(ExpectedError::from)?;
    digests.save();
    for note in &plan.notes {
        // A note is not an error: stderr keeps `--json` stdout machine-readable.
        eprintln!("note: {note}");
    }
    if args.explain {
        let text = plan.explain();
        if mode == OutputMode::Json {
            eprint!("{text}");
        } else {
            print!("{text}");
        }
    }
    // Interrupted attempts were reported by the plan; nothing reads them, so drop them now.
    store
        .clean_tmp()
        .with_context(|| format!("failed to clean `{}`", store.tmp_root().display()))?;

    let mut record = RunRecord::create(&store, mode).context("failed to create the run record")?;
    record
        .write_plan(&plan)
        .context("failed to write plan.json")?;
    let run_id = record.id.clone();
    record.event(&RunEvent::RunStarted {
        cohort: &cohort.name,
        run_id: &run_id,
        jobs: plan.jobs.len(),
        to_run: plan.to_run(),
    });
    for j in &plan.jobs {
        record.event(&RunEvent::JobPlanned {
            study: &j.study,
            stage: j.stage,
            variant: j.variant.as_deref(),
            key: j.key.as_ref(),
            decision: j.action.to_string(),
        });
    }

    let exec_opts = ExecOptions {
        jobs: args
            .jobs
            .or(cohort.resources.jobs)
            .unwrap_or_else(default_jobs),
        gpus: cohort.resources.gpus,
        fail_fast: args.fail_fast,
    };
    let mut console = Console::new(mode, &plan);
    let outcomes = exec::execute(&plan, registry, &store, &exec_opts, &mut |ev| {
        console.on_event(&ev);
        match ev {
            ExecEvent::Started { job, .. } => record.event(&RunEvent::JobStarted {
                study: &job.study,
                stage: job.stage,
                variant: job.variant.as_deref(),
                key: job.key.as_ref(),
            }),
            ExecEvent::Finished { job, outcome, .. } => record.event(&RunEvent::JobFinished {
                study: &job.study,
                stage: job.stage,
                variant: job.variant.as_deref(),
                outcome,
            }),
        }
    });

    update_study_links(&store, &plan, &outcomes)?;

    let failed = outcomes
        .iter()
        .zip(&plan.jobs)
        .any(|(o, j)| match &o.status {
            Status::Failed { .. } => true,
            Status::Skipped { .. } => !matches!(j.action, Action::NotSelected),
            Status::Done { .. } => false,
        });
    let exit_code = if failed {
        PipelineExitCode::PARTIAL
    } else {
        PipelineExitCode::OK
    };
    let summary = report::summarize(&cohort, &plan, &outcomes, &record, exit_code);
    record.event(&RunEvent::RunFinished {
        exit_code,
        jobs: &summary.jobs,
    });
    let run_dir = record.dir.clone();
    let summary_path = record
        .finish(&summary)
        .context("failed to write summary.json")?;
    console.finish(&summary, &summary_path);
    if mode == OutputMode::Json {
        println!("{}", serde_json::to_string(&summary).unwrap_or_default());
    }
    // The QC report of this run, in its own run directory: `runs/latest/report.html` is then
    // always the latest run's (a run with `--no-report` has none). A report that cannot be
    // written does not undo the run: it is said on stderr and the run's exit code stands.
    if !args.no_report {
        match super::report::write(&cohort, registry, &run_dir.join("report.html"), false) {
            Ok(done) => {
                let line = format!(
                    "report: {} ({} studies, {} flagged, {} images)",
                    done.html.display(),
                    done.studies,
                    done.flagged,
                    done.images
                );
                if mode == OutputMode::Human {
                    println!("{line}");
                    super::report::print_cycles(&done);
                }
            }
            Err(e) => eprintln!("warning: the QC report was not written: {e:#}"),
        }
    }
    Ok(RunReport {
        exit_code,
        plan,
        summary,
        run_dir,
    })
}

/// Keeps `studies/<id>/<stage>` true: done jobs link to their entry, anything else has no
/// link (an old one would show outputs that no longer match the cohort).
fn update_study_links(
    store: &Store,
    plan: &Plan,
    outcomes: &[exec::Outcome],
) -> anyhow::Result<()> {
    for (job, o) in plan.jobs.iter().zip(outcomes) {
        let name = job.name();
        let linked = match (&o.status, &job.key) {
            (Status::Done { .. }, Some(key)) => store.link_study(&job.study, &name, key),
            _ => store.unlink_study(&job.study, &name),
        };
        linked.with_context(|| format!("failed to update the link of {}/{name}", job.study))?;
    }
    exec::prune_variant_links(store, plan)
        .context("failed to remove the links of variants the cohort no longer asks for")?;
    Ok(())
}

fn default_jobs() -> usize {
    std::thread::available_parallelism()
        .map(usize::from)
        .unwrap_or(1)
}
