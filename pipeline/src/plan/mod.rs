//! The planner: studies × stages as a job DAG, each job with its cache key and the reason it
//! runs (or not).
//!
//! Jobs are ordered study-major, stages in topological order, so a job's upstream jobs always
//! come before it. Planning reads only the cohort, source digests (stat-cached), `job.json`
//! of candidate entries and `state/` records: it never reads stage outputs.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::cohort::{Cohort, IsolationChoice};
use crate::stages::{Isolation, JobSpec, Registry, ResourceClass};
use crate::store::digest::DigestCache;
use crate::store::{Lookup, Store};

// The cache keys live in their own module below plan and store, which both use them; the
// `plan::key` path is kept.
pub use crate::key;

use key::{CacheKey, KEY_FORMAT, KeyChange, KeyParts, SourceKey};

/// What the user asked the planner for.
#[derive(Clone, Debug, Default)]
pub struct PlanOptions {
    /// Plan only these stages and what they need (empty: all).
    pub only: Vec<String>,
    /// Re-run these stages (and their downstream) even if fresh.
    pub force: Vec<String>,
}

/// A planned job.
#[derive(Clone, Debug, Serialize)]
pub struct Job {
    /// Index of the study in the cohort.
    #[serde(skip)]
    pub study_index: usize,
    /// Study id.
    pub study: String,
    /// Stage id.
    pub stage: &'static str,
    /// The variant of the stage's `variants` grid this job builds (COHORT.md, "Study
    /// variants"); `None` for the stage's one job.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub variant: Option<String>,
    /// Cache key, when it could be computed.
    pub key: Option<CacheKey>,
    /// Its parts.
    #[serde(skip)]
    pub parts: Option<KeyParts>,
    /// Indices (into [`Plan::jobs`]) of the upstream jobs.
    #[serde(skip)]
    pub deps: Vec<usize>,
    /// Slot class.
    pub resources: ResourceClass,
    /// Thread or process.
    pub isolation: Isolation,
    /// What to do.
    pub action: Action,
    /// What a worker needs, for jobs that run.
    #[serde(skip)]
    pub spec: Option<JobSpec>,
}

impl Job {
    /// The job's name within its study: the stage id, or `<stage>/<variant>` (`deck/d3-auto`).
    /// Its `studies/<id>/<name>` link and `state/<id>/<name>.json` record are keyed by it.
    pub fn name(&self) -> String {
        job_name(self.stage, self.variant.as_deref())
    }
}

/// `stage`, or `stage/variant`: [`Job::name`].
pub fn job_name(stage: &str, variant: Option<&str>) -> String {
    match variant {
        Some(v) => format!("{stage}/{v}"),
        None => stage.to_string(),
    }
}

/// The decision for one job.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "action", rename_all = "snake_case")]
pub enum Action {
    /// Published entry for this key exists.
    Fresh,
    /// Must run.
    Run {
        /// Why.
        reason: Reason,
    },
    /// Outside `--only`, and not built.
    NotSelected,
    /// Cannot run: an input is unusable (e.g. the CT cannot be read).
    Blocked {
        /// Error text naming the input.
        error: String,
    },
}

/// Why a job runs.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum Reason {
    /// No record of this study × stage: never built.
    Missing,
    /// `--force` names this stage.
    Forced,
    /// `--force` names an upstream stage.
    UpstreamForced { stage: String },
    /// The key differs from the last recorded one in these parts.
    KeyChanged { changes: Vec<KeyChange> },
    /// The last attempt with this very key failed.
    PreviousFailed { error: String },
    /// An attempt was interrupted (temp directory left behind).
    Interrupted,
    /// The entry exists but is unusable.
    RecordCorrupt { detail: String },
    /// The key was built before but its entry is gone (e.g. `pipeline clean`).
    OutputRemoved,
}

impl fmt::Display for Reason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Reason::Missing => f.write_str("missing: never built"),
            Reason::Forced => f.write_str("forced (--force)"),
            Reason::UpstreamForced { stage } => write!(f, "upstream `{stage}` forced"),
            Reason::KeyChanged { changes } => {
                let parts: Vec<String> = changes.iter().map(ToString::to_string).collect();
                write!(f, "key changed: {}", parts.join(", "))
            }
            Reason::PreviousFailed { error } => write!(f, "previous attempt failed: {error}"),
            Reason::Interrupted => f.write_str("previous attempt was interrupted"),
            Reason::RecordCorrupt { detail } => write!(f, "store entry unusable: {detail}"),
            Reason::OutputRemoved => f.write_str("missing: store entry was removed"),
        }
    }
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Action::Fresh => f.write_str("fresh"),
            Action::Run { reason } => write!(f, "run: {reason}"),
            Action::NotSelected => f.write_str("not selected (--only or not configured)"),
            Action::Blocked { error } => write!(f, "blocked: {error}"),
        }
    }
}

/// The job DAG of one run.
#[derive(Clone, Debug, Serialize)]
pub struct Plan {
    /// Jobs, study-major, stages topological.
    pub jobs: Vec<Job>,
    /// Notes for the user about what the plan leaves out and why (printed by `run`/`status`).
    pub notes: Vec<String>,
}

/// A planning error that is the cohort's fault (exit code `CONFIG_INVALID`).
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("unknown stage `{0}` (known: {1})")]
    UnknownStage(String, String),
    #[error("stage `{stage}` reads the {what}, but the cohort has no `{field}:`")]
    MissingShared {
        stage: &'static str,
        what: &'static str,
        field: &'static str,
    },
    #[error("failed to read the {what} `{path}`")]
    Shared {
        what: &'static str,
        path: PathBuf,
        #[source]
        err: std::io::Error,
    },
    #[error("study `{study}`, stage `{stage}`: params do not bind: {message}")]
    Params {
        study: String,
        stage: &'static str,
        message: String,
    },
}

/// Builds the plan.
pub fn plan(
    cohort: &Cohort,
    registry: &Registry,
    store: &Store,
    digests: &DigestCache,
    opts: &PlanOptions,
) -> Result<Plan, PlanError> {
    let known = || registry.ids().join(", ");
    for id in opts.only.iter().chain(&opts.force) {
        if registry.get(id).is_none() {
            return Err(PlanError::UnknownStage(id.clone(), known()));
        }
    }
    let mut selected = if opts.only.is_empty() {
        registry.ids().into_iter().collect()
    } else {
        registry.with_upstream(&opts.only)
    };
    // Without `--only`, stages whose shared input the cohort does not name at all (no `model:`
    // before trained weights exist, no `template:`) are left out together with everything
    // downstream of them: they get no jobs, and a note says so. Asking for them by name with
    // `--only` is still an error (`MissingShared`).
    let mut notes = Vec::new();
    let mut left_out = std::collections::BTreeSet::new();
    if opts.only.is_empty() {
        let unconfigured: Vec<String> = registry
            .stages()
            .filter(|s| {
                (s.reads().weights && cohort.model.is_none())
                    || (s.reads().bundle && cohort.template.is_none())
            })
            .map(|s| s.id().to_string())
            .collect();
        if !unconfigured.is_empty() {
            left_out = registry.with_downstream(&unconfigured);
            selected.retain(|id| !left_out.contains(id));
            let mut missing = Vec::new();
            if cohort.model.is_none() && registry.stages().any(|s| s.reads().weights) {
                missing.push("`model:`");
            }
            if cohort.template.is_none() && registry.stages().any(|s| s.reads().bundle) {
                missing.push("`template:`");
            }
            notes.push(format!(
                "not planned: {} (the cohort has no {}; hint: add it to run them)",
                left_out.iter().copied().collect::<Vec<_>>().join(", "),
                missing.join(" or ")
            ));
        }
    }
    let forced = registry.with_downstream(&opts.force);

    // Shared inputs, digested once and only if a selected stage reads them.
    let needs = |f: fn(&crate::stages::Reads) -> bool| {
        registry
            .stages()
            .find(|s| selected.contains(s.id()) && f(&s.reads()))
    };
    let shared = |stage: Option<&dyn crate::stages::ErasedStage>,
                  path: &Option<PathBuf>,
                  what,
                  field,
                  keep: &dyn Fn(&Path) -> bool| {
        let Some(stage) = stage else { return Ok(None) };
        let path = path.as_ref().ok_or(PlanError::MissingShared {
            stage: stage.id(),
            what,
            field,
        })?;
        digests
            .path_filtered(path, keep)
            .map(|d| Some((path.clone(), d)))
            .map_err(|err| PlanError::Shared {
                what,
                path: path.clone(),
                err,
            })
    };
    let bundle = shared(
        needs(|r| r.bundle),
        &cohort.template,
        "template bundle",
        "template",
        &bundle_file_is_read,
    )?;
    let weights = shared(
        needs(|r| r.weights),
        &cohort.model,
        "model weights",
        "model",
        &model_file_is_read,
    )?;

    let ctx = PlanContext {
        cohort,
        store,
        digests,
        selected: &selected,
        forced: &forced,
        force: &opts.force,
        bundle: bundle.as_ref(),
        weights: weights.as_ref(),
        force_process: cohort.resources.isolation == IsolationChoice::Process,
    };
    let mut jobs: Vec<Job> = Vec::new();
    for (si, study) in cohort.studies.iter().enumerate() {
        let mut source: Option<Result<SourceKey, String>> = None;
        let mut by_stage: BTreeMap<&'static str, usize> = BTreeMap::new();
        for stage in registry.stages() {
            let id = stage.id();
            // Not part of this cohort's pipeline at all (see `notes`): no job, nothing to report.
            if left_out.contains(id) {
                continue;
            }
            let deps: Vec<usize> = stage
                .upstream()
                .iter()
                .filter_map(|u| by_stage.get(u).copied())
                .collect();
            by_stage.insert(id, jobs.len());
            for (variant, params) in bound_params(cohort, registry, study, stage)? {
                let job = ctx.job(si, study, stage, variant, params, &deps, &mut source, &jobs);
                jobs.push(job);
            }
        }
    }
    Ok(Plan { jobs, notes })
}

/// What every job of a plan is planned against.
struct PlanContext<'a> {
    cohort: &'a Cohort,
    store: &'a Store,
    digests: &'a DigestCache,
    selected: &'a std::collections::BTreeSet<&'static str>,
    forced: &'a std::collections::BTreeSet<&'static str>,
    force: &'a [String],
    bundle: Option<&'a (PathBuf, String)>,
    weights: Option<&'a (PathBuf, String)>,
    force_process: bool,
}

/// The canonical params of a study × stage's jobs: one job, or with a `variants` grid one per
/// variant (with its name), in the grid's order.
fn bound_params(
    cohort: &Cohort,
    registry: &Registry,
    study: &crate::cohort::Study,
    stage: &dyn crate::stages::ErasedStage,
) -> Result<Vec<(Option<String>, serde_json::Value)>, PlanError> {
    let id = stage.id();
    let err = |message: String| PlanError::Params {
        study: study.info.id.clone(),
        stage: id,
        message,
    };
    let options = cohort.options_for(study, id);
    let options: Vec<(Option<String>, serde_json::Value)> = match cohort.variants_for(study, id) {
        None => vec![(None, options)],
        Some(grid) => {
            if let Some(down) = registry.stages().find(|s| s.upstream().contains(&id)) {
                return Err(err(format!(
                    "`variants`: stage `{}` reads this stage's output, so it cannot have variants",
                    down.id()
                )));
            }
            stage
                .variants(&options, &grid)
                .map_err(&err)?
                .into_iter()
                .map(|v| (Some(v.name), v.options))
                .collect()
        }
    };
    options
        .into_iter()
        .map(|(variant, o)| {
            let params = stage
                .bind(&o, Some(&study.info))
                .map_err(|m| match &variant {
                    Some(v) => err(format!("variant `{v}`: {m}")),
                    None => err(m),
                })?;
            Ok((variant, key::canonical(&params)))
        })
        .collect()
}

impl PlanContext<'_> {
    /// Plans one job: its key from its params, source, shared inputs and upstream keys, and
    /// what to do about it.
    #[allow(clippy::too_many_arguments)]
    fn job(
        &self,
        si: usize,
        study: &crate::cohort::Study,
        stage: &dyn crate::stages::ErasedStage,
        variant: Option<String>,
        params: serde_json::Value,
        deps: &[usize],
        source: &mut Option<Result<SourceKey, String>>,
        jobs: &[Job],
    ) -> Job {
        let id = stage.id();
        let mut job = Job {
            study_index: si,
            study: study.info.id.clone(),
            stage: id,
            variant,
            key: None,
            parts: None,
            deps: deps.to_vec(),
            resources: stage.resources(),
            isolation: if self.force_process {
                Isolation::Process
            } else {
                stage.isolation()
            },
            action: Action::NotSelected,
            spec: None,
        };
        let selected = self.selected.contains(id);
        let src = if stage.reads().ct {
            let s = source.get_or_insert_with(|| {
                self.digests
                    .ct(&study.info.ct, &study.info.read_options())
                    .map(|blake3| SourceKey {
                        blake3,
                        frame: study.info.frame,
                    })
                    .map_err(|e| format!("cannot read CT `{}`: {e}", study.info.ct.display()))
            });
            match s {
                Ok(s) => Some(s.clone()),
                Err(e) => {
                    if selected {
                        job.action = Action::Blocked { error: e.clone() };
                    }
                    return job;
                }
            }
        } else {
            None
        };
        // The last upstream job without a key is the one named.
        if let Some(&d) = deps.iter().rev().find(|&&d| jobs[d].key.is_none()) {
            if selected {
                job.action = Action::Blocked {
                    error: format!("upstream `{}` cannot run", jobs[d].stage),
                };
            }
            return job;
        }
        let upstream: BTreeMap<String, CacheKey> = deps
            .iter()
            .filter_map(|&d| jobs[d].key.clone().map(|k| (jobs[d].stage.to_string(), k)))
            .collect();
        let reads = stage.reads();
        let parts = KeyParts {
            key_format: KEY_FORMAT,
            stage: id.to_string(),
            stage_version: stage.version(),
            study: study.info.id.clone(),
            params: key::without_file_paths(&params),
            source: src,
            bundle: self.bundle.filter(|_| reads.bundle).map(|b| b.1.clone()),
            weights: self.weights.filter(|_| reads.weights).map(|w| w.1.clone()),
            cohort: reads.cohort.then(|| self.cohort.name.clone()),
            upstream,
        };
        let key = parts.key();
        job.action = self.action(&job, &parts, &key, jobs);
        if matches!(job.action, Action::Run { .. }) {
            job.spec = Some(JobSpec {
                stage: id.to_string(),
                study: study.info.clone(),
                params,
                upstream: deps
                    .iter()
                    .filter_map(|&d| {
                        jobs[d]
                            .key
                            .as_ref()
                            .map(|k| (jobs[d].stage.to_string(), self.store.out_dir(k)))
                    })
                    .collect(),
                bundle: self.bundle.filter(|_| reads.bundle).map(|b| b.0.clone()),
                weights: self.weights.filter(|_| reads.weights).map(|w| w.0.clone()),
                cohort: parts.cohort.clone(),
                source_blake3: parts.source.as_ref().map(|s| s.blake3.clone()),
            });
        }
        job.key = Some(key);
        job.parts = Some(parts);
        job
    }

    /// Fresh, or why the job runs (`--only`, `--force`, the store and the last record).
    fn action(&self, job: &Job, parts: &KeyParts, key: &CacheKey, jobs: &[Job]) -> Action {
        let id = job.stage;
        let upstream_forced = job
            .deps
            .iter()
            .map(|&d| &jobs[d])
            .find(|j| self.forced.contains(j.stage))
            .map(|j| j.stage);
        let lookup = self.store.lookup(key);
        if !self.selected.contains(id) {
            if matches!(lookup, Lookup::Done(_)) {
                Action::Fresh
            } else {
                Action::NotSelected
            }
        } else if self.force.iter().any(|f| f == id) {
            Action::Run {
                reason: Reason::Forced,
            }
        } else if let Some(up) = upstream_forced {
            Action::Run {
                reason: Reason::UpstreamForced {
                    stage: up.to_string(),
                },
            }
        } else {
            match lookup {
                Lookup::Done(_) => Action::Fresh,
                Lookup::Corrupt(detail) => Action::Run {
                    reason: Reason::RecordCorrupt { detail },
                },
                Lookup::Absent => Action::Run {
                    reason: why_absent(self.store, &job.study, &job.name(), parts, key),
                },
            }
        }
    }
}

/// Whether a file of the template bundle (path relative to it) enters its digest: all but the
/// bundle's own `model/` folder, which is digested as the model weights when a stage reads
/// them (a new model must not re-key the stages that read only the template).
fn bundle_file_is_read(rel: &Path) -> bool {
    !rel.starts_with(crate::cohort::BUNDLE_MODEL_DIR)
}

/// Whether a file of a model folder (path relative to it) enters the weights digest: the files
/// the heart stage loads (`tavr_infer::ModelFiles::from_dir`, `input_spec`, the locator atlas).
/// MODEL.md, loss curves, `train.json`, logs and earlier runs' records beside them do not.
fn model_file_is_read(rel: &Path) -> bool {
    use tavr_infer::model::{CONFIG_JSON, INPUT_JSON, WEIGHTS_BPK, WEIGHTS_PT};
    const READ: [&str; 5] = [
        CONFIG_JSON,
        WEIGHTS_BPK,
        WEIGHTS_PT,
        INPUT_JSON,
        tavr_volume::locator::ATLAS_FILE,
    ];
    rel.to_str().is_some_and(|r| READ.contains(&r))
}

fn why_absent(store: &Store, study: &str, stage: &str, parts: &KeyParts, key: &CacheKey) -> Reason {
    if store.has_leftover(key) {
        return Reason::Interrupted;
    }
    match store.last_key(study, stage) {
        None => Reason::Missing,
        Some(last) if &last.parts.key() == key => match last.error {
            Some(error) => Reason::PreviousFailed { error },
            None => Reason::OutputRemoved,
        },
        Some(last) => Reason::KeyChanged {
            changes: parts.diff(&last.parts),
        },
    }
}

impl Plan {
    /// Jobs that will run.
    pub fn to_run(&self) -> usize {
        self.jobs
            .iter()
            .filter(|j| matches!(j.action, Action::Run { .. }))
            .count()
    }

    /// The job names the plan has, stage by stage in `registry` order, each stage's variants
    /// in plan order: the columns of `status` and of the report (without variants, the ids of
    /// the planned stages).
    pub fn columns(&self, registry: &Registry) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for id in registry.ids() {
            for j in self.jobs.iter().filter(|j| j.stage == id) {
                let name = j.name();
                if !out.contains(&name) {
                    out.push(name);
                }
            }
        }
        out
    }

    /// The human `--explain` text: one line per job.
    pub fn explain(&self) -> String {
        let width = self
            .jobs
            .iter()
            .map(|j| j.study.len() + j.name().len() + 1)
            .max()
            .unwrap_or(0);
        let mut out = String::new();
        for j in &self.jobs {
            let name = format!("{}/{}", j.study, j.name());
            let mut line = j.action.to_string();
            // Say when a changed upstream is itself re-running in this plan.
            if let Action::Run {
                reason: Reason::KeyChanged { changes },
            } = &j.action
            {
                let rerun: Vec<&str> = changes
                    .iter()
                    .filter_map(|c| match c {
                        KeyChange::Upstream { stage } => Some(stage.as_str()),
                        _ => None,
                    })
                    .filter(|s| {
                        self.jobs.iter().any(|u| {
                            u.study == j.study
                                && u.stage == *s
                                && matches!(u.action, Action::Run { .. })
                        })
                    })
                    .collect();
                if !rerun.is_empty() {
                    line.push_str(&format!(" (upstream re-runs: {})", rerun.join(", ")));
                }
            }
            out.push_str(&format!("{name:<width$}  {line}\n"));
        }
        out
    }
}

#[cfg(test)]
mod tests;
