//! `pipeline submit cohort.yaml [--profile P] [--dry-run] [--with-abaqus]`, and the hidden
//! array-task worker `pipeline exec-task` it schedules.

use std::path::PathBuf;

use crate::cohort;
use crate::errors::ExpectedError;
use crate::exec::slurm::SLURM_SUBMIT_FAILED;
use crate::exec::slurm::profile::Profile;
use crate::exec::slurm::submit::{self, SubmitError, SubmitOptions};
use crate::exec::slurm::task::{Task, run_task};
use crate::exit_codes::PipelineExitCode;
use crate::plan::{self, PlanOptions};
use crate::stages::Registry;
use crate::store::Store;
use crate::store::digest::DigestCache;
use crate::store::lock::WorkDirLock;

#[derive(Debug, Clone, clap::Args)]
pub struct SubmitArgs {
    /// The cohort file.
    pub cohort: PathBuf,
    /// Slurm profile (`workflows/slurm/<name>.yaml`); default: Slurm's defaults. Unless the
    /// profile sets `groups.gpu.gpus`, the GPU group asks for a GPU only where `sinfo` shows
    /// one and the cohort's heart backend uses it (and says why not otherwise).
    #[arg(long)]
    pub profile: Option<PathBuf>,
    /// Studies per array task (every stage group packs the same way); default: as many as
    /// fit the profile's `target_task_minutes` (20) at the estimated time per study.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub studies_per_task: Option<u64>,
    /// Write the scripts and `submit.sh` under runs/<id>/slurm/ but submit nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Add an Abaqus array (one analysis per study, after its deck).
    #[arg(long)]
    pub with_abaqus: bool,
    /// Override the profile's throttle (`--array=…%N`).
    #[arg(long)]
    pub throttle: Option<usize>,
    /// Print `jobs.json` instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &SubmitArgs, registry: &'static Registry) -> anyhow::Result<u8> {
    let mut profile = match &args.profile {
        Some(p) => Profile::load(p).map_err(|e| ExpectedError::Invalid(e.to_string()))?,
        None => Profile::default(),
    };
    if args.throttle.is_some() {
        profile.throttle = args.throttle.filter(|&n| n > 0);
    }
    let cohort = cohort::load(&args.cohort, registry).map_err(ExpectedError::from)?;
    let store = Store::new(&cohort.work_dir);
    // Held while planning and writing the submission only: the tasks run later, under
    // per-study leases.
    let lock = WorkDirLock::acquire(&cohort.work_dir).map_err(ExpectedError::from)?;
    let digests = DigestCache::open(store.digest_cache_path());
    let plan = plan::plan(&cohort, registry, &store, &digests, &PlanOptions::default())
        .map_err(ExpectedError::from)?;
    digests.save();
    let groups = crate::exec::slurm::layout::stage_groups(registry);
    if let Some(g) = groups.iter().find(|g| g.name == "gpu")
        && profile.groups.get("gpu").and_then(|r| r.gpus).is_none()
    {
        choose_gpus(&mut profile, &cohort, &g.stages.join(", "));
    }
    let opts = SubmitOptions {
        profile,
        dry_run: args.dry_run,
        with_abaqus: args.with_abaqus,
        studies_per_task: args.studies_per_task.and_then(|n| usize::try_from(n).ok()),
    };
    let result = submit::submit(&cohort, registry, &store, &plan, &opts);
    drop(lock);
    let sub = match result {
        Ok(s) => s,
        Err(
            e @ (SubmitError::Sbatch { .. } | SubmitError::Spawn(_) | SubmitError::Parse { .. }),
        ) => {
            eprintln!("error: {e}");
            return Ok(SLURM_SUBMIT_FAILED);
        }
        Err(e) => return Err(e.into()),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&sub.jobs)?);
        return Ok(PipelineExitCode::OK);
    }
    let jobs = &sub.jobs;
    let slurm = sub.run_dir.join("slurm");
    if jobs.steps.is_empty() {
        println!(
            "nothing to submit: every job of the {} studies is done",
            cohort.studies.len()
        );
        return Ok(PipelineExitCode::OK);
    }
    println!("packing: {}", jobs.packing);
    println!(
        "{} {} of {} studies; groups: {}",
        if jobs.dry_run {
            "dry run:"
        } else {
            "submitted"
        },
        jobs.studies.len(),
        cohort.studies.len(),
        jobs.groups
            .iter()
            .map(|g| format!("{} ({})", g.name, g.stages.join(", ")))
            .collect::<Vec<_>>()
            .join(", ")
    );
    for s in &jobs.steps {
        let id = s.job_id.map_or_else(|| "-".to_string(), |i| i.to_string());
        let what = match s.chunk {
            Some(c) if c.per_task > 1 => format!(
                "studies {}..{}, {}/task",
                c.offset,
                c.offset + c.n_studies(),
                c.per_task
            ),
            Some(c) => format!("studies {}..{}", c.offset, c.offset + c.n_studies()),
            None => "report".into(),
        };
        let after = if s.after.len() > 3 {
            format!("afterany: {} jobs", s.after.len())
        } else {
            s.after.join(",")
        };
        println!(
            "  {:<10} {:>8}  --array={:<14} {:<22} {}",
            s.name,
            id,
            s.array.as_deref().unwrap_or("-"),
            what,
            after
        );
    }
    println!("scripts and logs: {}", slurm.display());
    if jobs.dry_run {
        println!(
            "submit by hand with: bash {}",
            slurm.join("submit.sh").display()
        );
    } else {
        println!("follow with: pipeline status {}", args.cohort.display());
    }
    Ok(PipelineExitCode::OK)
}

/// Sets the gpu group's `gpus` (and maybe `partition`) from the cluster's GRES and the
/// cohort's heart backend ([`crate::exec::slurm::gres`]), saying what it decided on stderr.
fn choose_gpus(profile: &mut Profile, cohort: &cohort::Cohort, stages: &str) {
    use crate::exec::slurm::gres;
    let backend_of = |v: Option<&serde_json::Value>| {
        v.and_then(|h| h.get("backend"))
            .and_then(|b| b.as_str())
            .map(str::to_string)
    };
    let cohort_backend = backend_of(cohort.stages.get("heart"));
    let uses_gpu = cohort_backend.as_deref() == Some("wgpu")
        || cohort
            .studies
            .iter()
            .any(|s| backend_of(s.overrides.get("heart")).as_deref() == Some("wgpu"));
    let built = tavr_infer::BackendKind::Wgpu.is_built();
    let sinfo = gres::query_sinfo();
    let partition = profile
        .groups
        .get("gpu")
        .and_then(|r| r.partition.clone())
        .or_else(|| profile.partition.clone());
    let d = gres::decide(
        sinfo.as_deref().map_err(String::as_str),
        partition.as_deref(),
        uses_gpu,
        built,
        stages,
    );
    eprintln!("note: {}", d.note);
    let g = profile.groups.entry("gpu".into()).or_default();
    g.gpus = Some(d.gpus);
    if d.partition.is_some() {
        g.partition = d.partition;
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct ExecTaskArgs {
    /// The cohort file.
    #[arg(long)]
    pub cohort: PathBuf,
    /// The submission's `studies.txt`.
    #[arg(long)]
    pub studies: PathBuf,
    /// Stage group (`gpu`, `cpu`).
    #[arg(long)]
    pub group: String,
    /// Index into `studies.txt` of the task's first study (chunk offset +
    /// SLURM_ARRAY_TASK_ID × count).
    #[arg(long)]
    pub index: usize,
    /// Studies of the task: `index .. index + count` (fewer at the end of the list).
    #[arg(long, default_value_t = 1)]
    pub count: usize,
}

pub fn exec_task(args: &ExecTaskArgs, registry: &'static Registry) -> anyhow::Result<u8> {
    run_task(
        &Task {
            cohort: &args.cohort,
            studies: &args.studies,
            group: &args.group,
            index: args.index,
            count: args.count,
        },
        registry,
    )
}
