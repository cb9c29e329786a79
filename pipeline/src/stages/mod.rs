//! Stage registration: the contract between the orchestrator and one unit of per-study work.
//!
//! A stage is a zero-sized type implementing [`Stage`]: it declares its id, version, upstream
//! stages, which shared inputs it reads (source CT, template bundle, model weights), a typed
//! params struct, a resource class and `run`. It never decides *whether* it runs (the planner
//! and the store do) or *where* (the executor does), and it writes only into the directory it
//! is given.
//!
//! Adding a stage is one file in this folder plus one line in [`registry`]:
//!
//! ```ignore
//! // pipeline/src/stages/qc.rs (abridged)
//! pub struct Qc;
//! impl Stage for Qc {
//!     type Params = tavr_qc::QcParams;         // #[derive(Serialize, Deserialize, Default)]
//!     const ID: &'static str = "qc";           // #[serde(default, deny_unknown_fields)]
//!     const VERSION: u32 = tavr_qc::VERSION;   // the stage crate's contract (its stage.rs)
//!     const UPSTREAM: &'static [&'static str] = &["heart"];
//!     const READS: Reads = Reads { ct: true, bundle: true, ..Reads::NONE };
//!     fn run(ctx: &JobContext<'_, Self::Params>, out_dir: &Path) -> Result<(), StageError> {
//!         let heart = ctx.upstream("heart")?.join(tavr_infer::HEART_VTU);
//!         // … read the mesh, the bundle and the CT, then
//!         tavr_qc::qc_stage(&mesh, &bundle.mesh, &bundle.landmark_indices, Some(&ct),
//!                           ctx.params, out_dir)
//!             .map_err(StageError::invalid_input)?;
//!         Ok(())
//!     }
//! }
//! // and in `registry()`: `erase::<qc::Qc>(),`
//! ```

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

mod ca_mesh;
mod ca_segment;
mod crop;
mod deck;
mod export;
mod fea_check;
pub(crate) mod heart;
mod load;
mod qc;

pub(crate) use deck::provenance as deck_provenance;

/// The product registry: every real stage, in any order (the graph is derived from
/// [`Stage::UPSTREAM`]). Test doubles never go here.
pub fn registry() -> &'static Registry {
    static REGISTRY: std::sync::OnceLock<Registry> = std::sync::OnceLock::new();
    REGISTRY.get_or_init(product_registry)
}

fn product_registry() -> Registry {
    let stages = vec![
        erase::<load::Load>(),
        erase::<crop::Crop>(),
        erase::<heart::Heart>(),
        erase::<ca_segment::CaSegment>(),
        erase::<ca_mesh::CaMesh>(),
        erase::<export::Export>(),
        erase::<qc::Qc>(),
        erase::<deck::Deck>(),
        erase::<fea_check::FeaCheck>(),
        // New stages: one line each, e.g. `erase::<qc::Qc>(),`.
    ];
    // The list above is static data; `product_registry_is_valid` checks it in CI.
    #[allow(clippy::expect_used)]
    Registry::new(stages).expect("the product stage graph is valid")
}

/// Which executor slot a job occupies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResourceClass {
    /// One of the `--jobs` CPU slots.
    Cpu,
    /// One of the GPU slots (`resources.gpus`, default 1).
    Gpu,
}

/// How the local executor runs a stage's jobs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Isolation {
    /// On a worker thread of the `pipeline run` process; panics are caught per job.
    Thread,
    /// In a child `pipeline exec-job` process, so a segfault or abort (TetGen) costs one job.
    Process,
}

/// Shared inputs a stage reads besides its upstream stages. Each one that is `true` puts the
/// input's content digest into the job's cache key.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Reads {
    /// The study's source CT (`studies[].ct`) and its frame.
    pub ct: bool,
    /// The cohort's template bundle directory (`template:`).
    pub bundle: bool,
    /// The cohort's model weights (`model:`).
    pub weights: bool,
    /// The cohort's name (`cohort:`), written into outputs (the deck's provenance comments);
    /// it then enters the stage's cache keys.
    pub cohort: bool,
}

impl Reads {
    /// Reads nothing but its upstream outputs.
    pub const NONE: Reads = Reads {
        ct: false,
        bundle: false,
        weights: false,
        cohort: false,
    };
}

/// One step of the per-study pipeline.
pub trait Stage: Send + Sync + 'static {
    /// Typed parameters from the cohort's `stages.<id>` options merged with the study's
    /// `stages.<id>` overrides. Use `#[serde(default, deny_unknown_fields)]`: every subset of
    /// fields must deserialize, and a typo must be an error.
    type Params: Serialize + DeserializeOwned + Default + fmt::Debug + Send + Sync;

    /// Stable id used in cohort files, store keys, `studies/<id>/<stage>` and logs.
    const ID: &'static str;
    /// Bump whenever `run` can produce different output for the same inputs: every job of the
    /// stage (and everything downstream) then re-runs.
    const VERSION: u32;
    /// Stage ids whose outputs `run` reads (through [`JobContext::upstream`]).
    const UPSTREAM: &'static [&'static str];
    /// Shared inputs read.
    const READS: Reads;
    /// Executor slot.
    const RESOURCES: ResourceClass = ResourceClass::Cpu;
    /// Thread or child process.
    const ISOLATION: Isolation = Isolation::Thread;

    /// Applies per-study fields of the cohort entry (ROI centre, Ca threshold, …) to the
    /// params. Runs at plan time, so whatever it sets is part of the cache key.
    fn apply_study(_params: &mut Self::Params, _study: &StudyInfo) {}

    /// Whether the stage takes a `variants:` grid in its options (COHORT.md, "Study
    /// variants"): one job per variant, each with its own params and cache key, published as
    /// `studies/<id>/<stage>/<variant>`. Only a stage no other stage reads can take one.
    const VARIANTS: bool = false;

    /// The variants of `grid` with their options: `options` (the study's merged options,
    /// without `variants`) with each variant's values applied. Called only when
    /// [`Stage::VARIANTS`] is set; errors name the axis and value.
    fn variants(_options: &serde_json::Value, _grid: &VariantGrid) -> Result<Vec<Variant>, String> {
        Err(format!("stage `{}` takes no `variants`", Self::ID))
    }

    /// Runs one job, writing only into `out_dir` (which exists and is empty).
    fn run(ctx: &JobContext<'_, Self::Params>, out_dir: &Path) -> Result<(), StageError>;
}

/// A `variants:` grid as written: axis → its values, each the scalar's text as written in the
/// cohort file (`+1` stays `+1`; YAML would read it as the number 1).
pub type VariantGrid = BTreeMap<String, Vec<String>>;

/// One variant of a stage's grid.
#[derive(Clone, Debug, PartialEq)]
pub struct Variant {
    /// Its name, a directory name (`d3-auto`): the job's output is
    /// `studies/<id>/<stage>/<name>`.
    pub name: String,
    /// The stage's options for it (bound to params by the planner like any options).
    pub options: serde_json::Value,
}

/// What a stage may know about its study. Serializable: it crosses into `exec-job`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StudyInfo {
    /// Validated study id (a directory name).
    pub id: String,
    /// Source CT, absolute.
    pub ct: PathBuf,
    /// ROI centre in RAS millimetres, if the cohort gives one.
    pub roi_centre: Option<[f64; 3]>,
    /// Calcium HU threshold override.
    pub ca_hu_threshold: Option<f64>,
    /// Frame index for 4D CTs.
    pub frame: Option<usize>,
    /// Which DICOM series of a `ct:` directory (SeriesInstanceUID or SeriesNumber).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub series: Option<String>,
    /// Which cardiac phase (percent of the R-R interval) among the CT series of a `ct:`
    /// directory (`tavr_volume::ReadOptions::phase`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase: Option<f64>,
}

impl StudyInfo {
    /// How every stage opens this study's CT: its frame and, for a DICOM directory, its
    /// series (tavr_volume reads a directory as a DICOM series).
    pub fn read_options(&self) -> tavr_volume::ReadOptions {
        tavr_volume::ReadOptions {
            series: self.series.clone(),
            phase: self.phase,
            ..tavr_volume::ReadOptions::frame(self.frame)
        }
    }
}

/// Everything one job may read. Upstream directories are read-only by contract.
#[derive(Debug)]
pub struct JobContext<'a, P> {
    /// The study.
    pub study: &'a StudyInfo,
    /// Bound, canonical params.
    pub params: &'a P,
    /// Template bundle directory, when the stage reads it.
    pub bundle: Option<&'a Path>,
    /// Model weights path, when the stage reads it.
    pub weights: Option<&'a Path>,
    /// Cohort name, when the stage reads it ([`Reads::cohort`]).
    pub cohort: Option<&'a str>,
    upstream: &'a BTreeMap<String, PathBuf>,
    source_blake3: Option<&'a str>,
}

impl<P> JobContext<'_, P> {
    /// The published output directory of upstream stage `stage`.
    pub fn upstream(&self, stage: &str) -> Result<&Path, StageError> {
        self.upstream
            .get(stage)
            .map(PathBuf::as_path)
            .ok_or_else(|| {
                StageError::internal(format!(
                    "stage `{stage}` is not a declared upstream of this job"
                ))
            })
    }

    /// Checks that the CT bytes the stage actually read (`read_blake3`) are the ones the job's
    /// cache key was computed from; a CT replaced after planning must not be published under
    /// the old key.
    pub fn check_source(&self, read_blake3: &str) -> Result<(), StageError> {
        match self.source_blake3 {
            Some(planned) if planned != read_blake3 => Err(StageError::new(
                StageErrorKind::External,
                format!(
                    "CT `{}` changed after planning (hint: re-run; if it keeps failing, delete the work dir's cache/digests.json)",
                    self.study.ct.display()
                ),
            )),
            _ => Ok(()),
        }
    }

    /// The template bundle, or an error naming the cohort field.
    pub fn require_bundle(&self) -> Result<&Path, StageError> {
        self.bundle
            .ok_or_else(|| StageError::internal("no template bundle was bound to this job"))
    }

    /// The model weights, or an error naming the cohort field.
    pub fn require_weights(&self) -> Result<&Path, StageError> {
        self.weights
            .ok_or_else(|| StageError::internal("no model weights were bound to this job"))
    }
}

/// Why a job failed, as the summary and exit codes see it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageErrorKind {
    /// Bad data for this study (corrupt CT, mesh gate failed). Not retried.
    InvalidInput,
    /// A numerical step failed (no convergence, degenerate geometry).
    Numerical,
    /// An external tool or the filesystem failed.
    External,
    /// The stage panicked or its process crashed.
    Crashed,
    /// A bug in the orchestrator or the stage wiring.
    Internal,
}

/// A failed job: a kind plus the full error chain as text (it crosses process boundaries).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[error("{message}")]
pub struct StageError {
    /// Classification.
    pub kind: StageErrorKind,
    /// Lowercase message with the whole source chain, e.g. "failed to read `ct.nii.gz`: …".
    pub message: String,
}

impl StageError {
    /// An error with a kind and a message.
    pub fn new(kind: StageErrorKind, message: impl Into<String>) -> Self {
        StageError {
            kind,
            message: message.into(),
        }
    }

    /// Wraps any error as bad input, keeping its source chain in the text.
    pub fn invalid_input(err: impl std::error::Error) -> Self {
        Self::new(StageErrorKind::InvalidInput, chain(&err))
    }

    /// Wraps any error as a numerical failure.
    pub fn numerical(err: impl std::error::Error) -> Self {
        Self::new(StageErrorKind::Numerical, chain(&err))
    }

    /// Wraps any error as an external/IO failure.
    pub fn external(err: impl std::error::Error) -> Self {
        Self::new(StageErrorKind::External, chain(&err))
    }

    /// Wraps an error that classifies itself (the stage crates' `class()`).
    pub fn classified(class: tavr_mesh::ErrorClass, err: impl std::error::Error) -> Self {
        use tavr_mesh::ErrorClass as C;
        let kind = match class {
            C::Input => StageErrorKind::InvalidInput,
            C::Numerical => StageErrorKind::Numerical,
            C::External => StageErrorKind::External,
            C::Internal => StageErrorKind::Internal,
        };
        Self::new(kind, chain(&err))
    }

    /// An orchestrator bug.
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StageErrorKind::Internal, message)
    }

    /// Prefixes the message with context, e.g. the path being read.
    pub fn context(mut self, what: impl fmt::Display) -> Self {
        self.message = format!("{what}: {}", self.message);
        self
    }
}

/// `err: source: source …`, the way `{:#}` prints an anyhow chain.
pub fn chain(err: &dyn std::error::Error) -> String {
    let mut out = err.to_string();
    let mut cur = err.source();
    while let Some(src) = cur {
        let s = src.to_string();
        if !out.ends_with(&s) {
            out.push_str(": ");
            out.push_str(&s);
        }
        cur = src.source();
    }
    out
}

/// A serializable description of one job: what the executor hands to a worker thread or to
/// `pipeline exec-job` in a child process (and, later, to a Slurm array task).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobSpec {
    /// Stage id.
    pub stage: String,
    /// The study.
    pub study: StudyInfo,
    /// Canonical params (JSON of `Stage::Params`).
    pub params: serde_json::Value,
    /// Upstream stage id → published output directory.
    pub upstream: BTreeMap<String, PathBuf>,
    /// Template bundle, if the stage reads it.
    pub bundle: Option<PathBuf>,
    /// Model weights, if the stage reads it.
    pub weights: Option<PathBuf>,
    /// Cohort name, if the stage reads it.
    #[serde(default)]
    pub cohort: Option<String>,
    /// BLAKE3 of the source CT the key was planned with, if the stage reads it.
    pub source_blake3: Option<String>,
}

/// The object-safe view of a [`Stage`] the orchestrator works with.
pub trait ErasedStage: Send + Sync {
    /// [`Stage::ID`].
    fn id(&self) -> &'static str;
    /// [`Stage::VERSION`].
    fn version(&self) -> u32;
    /// [`Stage::UPSTREAM`].
    fn upstream(&self) -> &'static [&'static str];
    /// [`Stage::READS`].
    fn reads(&self) -> Reads;
    /// [`Stage::RESOURCES`].
    fn resources(&self) -> ResourceClass;
    /// [`Stage::ISOLATION`].
    fn isolation(&self) -> Isolation;
    /// Field names of the params struct (for cohort-file errors).
    fn param_fields(&self) -> &'static [&'static str];
    /// [`Stage::VARIANTS`].
    fn takes_variants(&self) -> bool;
    /// [`Stage::variants`].
    fn variants(
        &self,
        options: &serde_json::Value,
        grid: &VariantGrid,
    ) -> Result<Vec<Variant>, String>;
    /// Deserializes `value` (a possibly partial object) as params, applies the study and
    /// returns the canonical JSON of the result.
    fn bind(
        &self,
        value: &serde_json::Value,
        study: Option<&StudyInfo>,
    ) -> Result<serde_json::Value, String>;
    /// Runs a job described by `spec` into `out_dir`.
    fn run(&self, spec: &JobSpec, out_dir: &Path) -> Result<(), StageError>;
}

struct Erased<S>(std::marker::PhantomData<fn() -> S>);

/// Type-erases a stage for [`Registry::new`].
pub fn erase<S: Stage>() -> Box<dyn ErasedStage> {
    Box::new(Erased::<S>(std::marker::PhantomData))
}

impl<S: Stage> ErasedStage for Erased<S> {
    fn id(&self) -> &'static str {
        S::ID
    }
    fn version(&self) -> u32 {
        S::VERSION
    }
    fn upstream(&self) -> &'static [&'static str] {
        S::UPSTREAM
    }
    fn reads(&self) -> Reads {
        S::READS
    }
    fn resources(&self) -> ResourceClass {
        S::RESOURCES
    }
    fn isolation(&self) -> Isolation {
        S::ISOLATION
    }
    fn param_fields(&self) -> &'static [&'static str] {
        fields::struct_fields::<S::Params>()
    }
    fn takes_variants(&self) -> bool {
        S::VARIANTS
    }
    fn variants(
        &self,
        options: &serde_json::Value,
        grid: &VariantGrid,
    ) -> Result<Vec<Variant>, String> {
        if !S::VARIANTS {
            return Err(format!("stage `{}` takes no `variants`", S::ID));
        }
        S::variants(options, grid)
    }
    fn bind(
        &self,
        value: &serde_json::Value,
        study: Option<&StudyInfo>,
    ) -> Result<serde_json::Value, String> {
        let mut params: S::Params =
            serde_json::from_value(value.clone()).map_err(|e| e.to_string())?;
        if let Some(study) = study {
            S::apply_study(&mut params, study);
        }
        serde_json::to_value(&params).map_err(|e| e.to_string())
    }
    fn run(&self, spec: &JobSpec, out_dir: &Path) -> Result<(), StageError> {
        let params: S::Params = serde_json::from_value(spec.params.clone()).map_err(|e| {
            StageError::internal(format!("params of stage `{}` do not bind: {e}", S::ID))
        })?;
        let ctx = JobContext {
            study: &spec.study,
            params: &params,
            bundle: spec.bundle.as_deref(),
            weights: spec.weights.as_deref(),
            cohort: spec.cohort.as_deref(),
            upstream: &spec.upstream,
            source_blake3: spec.source_blake3.as_deref(),
        };
        S::run(&ctx, out_dir)
    }
}

/// Errors in a stage list (caught by a unit test for the product registry).
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum RegistryError {
    #[error("stage `{0}` is registered twice")]
    Duplicate(&'static str),
    #[error("stage `{stage}` lists unknown upstream stage `{upstream}`")]
    UnknownUpstream {
        stage: &'static str,
        upstream: &'static str,
    },
    #[error("the stage graph has a cycle through {0:?}")]
    Cycle(Vec<&'static str>),
    #[error("stage id `{0}` is not a valid directory name")]
    BadId(&'static str),
}

/// The validated stage graph, in topological order.
pub struct Registry {
    stages: Vec<Box<dyn ErasedStage>>,
}

impl Registry {
    /// Checks ids and edges and sorts the stages topologically (stable: ties keep list order).
    pub fn new(stages: Vec<Box<dyn ErasedStage>>) -> Result<Registry, RegistryError> {
        let mut seen = std::collections::BTreeSet::new();
        for s in &stages {
            let id = s.id();
            let ok = !id.is_empty()
                && id
                    .bytes()
                    .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
            if !ok {
                return Err(RegistryError::BadId(id));
            }
            if !seen.insert(id) {
                return Err(RegistryError::Duplicate(id));
            }
        }
        for s in &stages {
            for &up in s.upstream() {
                if !seen.contains(up) {
                    return Err(RegistryError::UnknownUpstream {
                        stage: s.id(),
                        upstream: up,
                    });
                }
            }
        }
        // Kahn's algorithm; whatever is left over lies on or behind a cycle.
        let mut pending = stages;
        let mut sorted: Vec<Box<dyn ErasedStage>> = Vec::with_capacity(pending.len());
        while !pending.is_empty() {
            let pos = pending.iter().position(|s| {
                s.upstream()
                    .iter()
                    .all(|up| sorted.iter().any(|d| d.id() == *up))
            });
            match pos {
                Some(i) => sorted.push(pending.remove(i)),
                None => {
                    return Err(RegistryError::Cycle(
                        pending.iter().map(|s| s.id()).collect(),
                    ));
                }
            }
        }
        Ok(Registry { stages: sorted })
    }

    /// Stages in topological order.
    pub fn stages(&self) -> impl Iterator<Item = &dyn ErasedStage> {
        self.stages.iter().map(|s| s.as_ref())
    }

    /// Looks a stage up by id.
    pub fn get(&self, id: &str) -> Option<&dyn ErasedStage> {
        self.stages().find(|s| s.id() == id)
    }

    /// All stage ids, in topological order.
    pub fn ids(&self) -> Vec<&'static str> {
        self.stages().map(|s| s.id()).collect()
    }

    /// `ids` plus everything they transitively depend on.
    pub fn with_upstream(&self, ids: &[String]) -> std::collections::BTreeSet<&'static str> {
        let mut out = std::collections::BTreeSet::new();
        let mut todo: Vec<&str> = ids.iter().map(String::as_str).collect();
        while let Some(id) = todo.pop() {
            if let Some(s) = self.get(id)
                && out.insert(s.id())
            {
                todo.extend(s.upstream().iter().copied());
            }
        }
        out
    }

    /// `ids` plus everything that transitively depends on them.
    pub fn with_downstream(&self, ids: &[String]) -> std::collections::BTreeSet<&'static str> {
        let mut out: std::collections::BTreeSet<&'static str> = ids
            .iter()
            .filter_map(|id| self.get(id))
            .map(|s| s.id())
            .collect();
        for s in self.stages() {
            if s.upstream().iter().any(|up| out.contains(up)) {
                out.insert(s.id());
            }
        }
        out
    }
}

/// Extracts a derived struct's field names by asking it to deserialize from a recorder.
mod fields {
    use serde::de::{self, Deserialize, Deserializer, Visitor};

    struct Recorder<'a>(&'a mut &'static [&'static str]);

    #[derive(Debug)]
    struct Stop;
    impl std::fmt::Display for Stop {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("stop")
        }
    }
    impl std::error::Error for Stop {}
    impl de::Error for Stop {
        fn custom<T: std::fmt::Display>(_: T) -> Self {
            Stop
        }
    }

    impl<'de> Deserializer<'de> for Recorder<'_> {
        type Error = Stop;
        fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Stop> {
            Err(Stop)
        }
        fn deserialize_struct<V: Visitor<'de>>(
            self,
            _: &'static str,
            fields: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, Stop> {
            *self.0 = fields;
            Err(Stop)
        }
        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
            option unit unit_struct newtype_struct seq tuple tuple_struct map enum identifier
            ignored_any
        }
    }

    pub(super) fn struct_fields<'de, T: Deserialize<'de>>() -> &'static [&'static str] {
        let mut fields: &'static [&'static str] = &[];
        let _ = T::deserialize(Recorder(&mut fields));
        fields
    }
}

/// Maps a tavr-volume error to a stage error, keeping "bad data" apart from "I/O", and makes
/// sure the message names the CT (the summary must say which file failed).
fn volume_error(e: tavr_volume::VolumeError, what: &str, ct: &Path) -> StageError {
    let err = if e.is_invalid_input() {
        StageError::invalid_input(e)
    } else {
        StageError::external(e)
    };
    let shown = ct.display().to_string();
    if err.message.contains(&shown) {
        err
    } else {
        err.context(format!("failed to {what} CT `{shown}`"))
    }
}

/// Header-level check of a study's source CT for `pipeline validate` (no voxel data is read;
/// a DICOM directory is scanned and its geometry checked).
pub fn check_ct(study: &StudyInfo) -> Result<(), String> {
    tavr_volume::read_header(&study.ct, &study.read_options())
        .map(|_| ())
        .map_err(|e| chain(&e))
}

/// Params for stages that take none.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NoParams {}

#[cfg(test)]
pub(crate) mod testing;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn product_registry_is_valid() {
        let ids =
            Registry::new(vec![erase::<load::Load>(), erase::<crop::Crop>()]).map(|r| r.ids());
        assert_eq!(ids, Ok(vec!["load", "crop"]));
        assert_eq!(
            registry().ids(),
            vec![
                "load",
                "crop",
                "heart",
                "ca_segment",
                "ca_mesh",
                "export",
                "qc",
                "deck",
                "fea_check"
            ]
        );
    }

    #[test]
    fn registry_rejects_cycles_duplicates_and_unknown_upstreams() {
        use testing::{A, B, CycleX, CycleY, Orphan};
        assert!(matches!(
            Registry::new(vec![erase::<A>(), erase::<A>()]),
            Err(RegistryError::Duplicate("a"))
        ));
        assert!(matches!(
            Registry::new(vec![erase::<Orphan>()]),
            Err(RegistryError::UnknownUpstream {
                stage: "orphan",
                upstream: "nope"
            })
        ));
        assert!(matches!(
            Registry::new(vec![erase::<CycleX>(), erase::<CycleY>()]),
            Err(RegistryError::Cycle(_))
        ));
        // Order of registration does not matter.
        let r = Registry::new(vec![erase::<B>(), erase::<A>()]).map(|r| r.ids());
        assert_eq!(r, Ok(vec!["a", "b"]));
    }

    #[test]
    fn param_fields_are_recorded() {
        assert_eq!(
            erase::<crop::Crop>().param_fields(),
            &[
                "size",
                "spacing_mm",
                "fill_hu",
                "window",
                "centre",
                "auto_centre",
                "contrast",
                "normalise"
            ]
        );
        assert!(erase::<load::Load>().param_fields().is_empty());
    }

    #[test]
    fn closures_follow_edges() {
        let r = testing::registry();
        assert_eq!(
            r.with_upstream(&["c".into()])
                .into_iter()
                .collect::<Vec<_>>(),
            vec!["a", "b", "c"]
        );
        assert_eq!(
            r.with_downstream(&["b".into()])
                .into_iter()
                .collect::<Vec<_>>(),
            vec!["b", "c"]
        );
    }

    #[test]
    fn chain_joins_sources() {
        let io = std::io::Error::other("disk on fire");
        let e = StageError::external(io).context("failed to write `x`");
        assert_eq!(e.message, "failed to write `x`: disk on fire");
    }
}
