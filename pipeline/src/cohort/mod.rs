//! `cohort.yaml` → [`Cohort`]: the only YAML-aware code in the workspace (see COHORT.md).
//!
//! Responsibilities: the schema (unknown fields are errors that name the line), resolving
//! relative paths against the cohort file, validating study ids, and checking stage options
//! against the stage registry's params structs while the YAML positions are still known.

use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{DeserializeSeed, Error as _, MapAccess, Visitor};
use serde::{Deserialize, Deserializer};

use crate::stages::{Registry, StudyInfo, VariantGrid};
use tavr_train::labels::Truth;

/// A loaded, validated cohort. Every path is absolute.
#[derive(Clone, Debug)]
pub struct Cohort {
    /// The cohort file itself.
    pub file: PathBuf,
    /// `cohort:` name.
    pub name: String,
    /// Root of the store, study links and run records.
    pub work_dir: PathBuf,
    /// Template bundle directory.
    pub template: Option<PathBuf>,
    /// Model weights (file or directory).
    pub model: Option<PathBuf>,
    /// Stage id → options (already checked against the stage's params struct).
    pub stages: BTreeMap<String, serde_json::Value>,
    /// Executor resources.
    pub resources: Resources,
    /// Studies in file order.
    pub studies: Vec<Study>,
}

/// One study entry.
#[derive(Clone, Debug)]
pub struct Study {
    /// What stages see.
    pub info: StudyInfo,
    /// Stage id → per-study option overrides (merged over the cohort's).
    pub overrides: BTreeMap<String, serde_json::Value>,
    /// Ground truth (a mesh with the template's connectivity, or label maps): training data for
    /// `pipeline train`; a truth mesh also gives the report's Chamfer distance and `pipeline
    /// eval`'s metrics. In no cache key.
    pub truth: Option<tavr_train::labels::Truth>,
    /// The patient this study is one cardiac phase of (`patient:`; `pipeline cohort import
    /// --phases all` writes it): the report joins a patient's phases into a cardiac cycle.
    /// In no cache key.
    pub patient: Option<String>,
}

/// `resources:`.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Resources {
    /// CPU slots (`--jobs` overrides). Default: available parallelism.
    pub jobs: Option<usize>,
    /// GPU slots for gpu-class stages.
    pub gpus: usize,
    /// `process` runs every job in a child `pipeline exec-job`; `auto` lets each stage choose.
    pub isolation: IsolationChoice,
}

impl Default for Resources {
    fn default() -> Self {
        Resources {
            jobs: None,
            gpus: 1,
            isolation: IsolationChoice::Auto,
        }
    }
}

/// `resources.isolation`.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum IsolationChoice {
    /// Each stage's declared isolation.
    Auto,
    /// Every job in a child process.
    Process,
}

/// A cohort-file problem, with the file and (when known) the line.
#[derive(Debug, thiserror::Error)]
pub enum CohortError {
    #[error("failed to read cohort file `{path}`")]
    Read {
        path: PathBuf,
        #[source]
        err: std::io::Error,
    },
    #[error("{path}:{line}:{column}: {message}")]
    Syntax {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCohort {
    cohort: String,
    work_dir: PathBuf,
    #[serde(default)]
    template: Option<PathBuf>,
    #[serde(default)]
    model: Option<PathBuf>,
    #[serde(default, deserialize_with = "de_stage_options")]
    stages: BTreeMap<String, serde_json::Value>,
    #[serde(default)]
    resources: Resources,
    studies: Vec<RawStudy>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStudy {
    id: String,
    ct: PathBuf,
    #[serde(default)]
    roi_centre: Option<[f64; 3]>,
    #[serde(default)]
    ca_hu_threshold: Option<f64>,
    #[serde(default)]
    frame: Option<usize>,
    /// DICOM series of a `ct:` directory: a SeriesInstanceUID (text) or a SeriesNumber.
    #[serde(default)]
    series: Option<SeriesChoice>,
    /// Cardiac phase (percent of the R-R interval) choosing among the CT series of a `ct:`
    /// directory (COHORT.md, "DICOM series").
    #[serde(default)]
    phase: Option<f64>,
    /// The patient whose cardiac phase this study is (COHORT.md).
    #[serde(default)]
    patient: Option<String>,
    #[serde(default)]
    truth: Option<RawTruth>,
    #[serde(default, deserialize_with = "de_stage_options")]
    stages: BTreeMap<String, serde_json::Value>,
}

/// `truth:` as written: a path (a truth mesh), or a map with one of `mesh: PATH`, `labels: PATH`
/// with `map: {COMPONENT: VALUE, …}` (and optionally `ignore: [VALUE, …]`), or
/// `masks: {COMPONENT: PATH, …}` (COHORT.md, "Ground truth").
#[derive(Debug, PartialEq)]
enum RawTruth {
    Mesh(PathBuf),
    Labels {
        labels: PathBuf,
        map: BTreeMap<String, i64>,
        ignore: Vec<i64>,
    },
    Masks(BTreeMap<String, PathBuf>),
}

impl<'de> Deserialize<'de> for RawTruth {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<RawTruth, D::Error> {
        d.deserialize_any(TruthVisitor)
    }
}

struct TruthVisitor;

const TRUTH_FIELDS: &str = "`mesh`, `labels`, `map`, `ignore`, `masks`";

impl<'de> Visitor<'de> for TruthVisitor {
    type Value = RawTruth;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(
            "a truth mesh path, or a map with `mesh`, `labels` (with `map`) or `masks` (COHORT.md)",
        )
    }
    fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<RawTruth, E> {
        Ok(RawTruth::Mesh(PathBuf::from(v)))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<RawTruth, A::Error> {
        let (mut mesh, mut labels, mut map, mut ignore, mut masks) = (None, None, None, None, None);
        while let Some(key) = m.next_key::<String>()? {
            let twice = || A::Error::custom(format!("`truth.{key}` is given twice"));
            match key.as_str() {
                "mesh" if mesh.is_some() => return Err(twice()),
                "mesh" => mesh = Some(m.next_value::<PathBuf>()?),
                "labels" if labels.is_some() => return Err(twice()),
                "labels" => labels = Some(m.next_value::<PathBuf>()?),
                "map" if map.is_some() => return Err(twice()),
                "map" => map = Some(m.next_value::<BTreeMap<String, i64>>()?),
                "ignore" if ignore.is_some() => return Err(twice()),
                "ignore" => ignore = Some(m.next_value::<Vec<i64>>()?),
                "masks" if masks.is_some() => return Err(twice()),
                "masks" => masks = Some(m.next_value::<BTreeMap<String, PathBuf>>()?),
                other => {
                    return Err(A::Error::custom(format!(
                        "truth: unknown field `{other}`, expected one of {TRUTH_FIELDS}"
                    )));
                }
            }
        }
        let kinds = [mesh.is_some(), labels.is_some(), masks.is_some()];
        if kinds.iter().filter(|k| **k).count() != 1 {
            return Err(A::Error::custom(
                "`truth` takes exactly one of `mesh: FILE.vtu`, `labels: FILE.nii.gz` (with `map`) \
                 or `masks: {COMPONENT: FILE.nii.gz, …}`",
            ));
        }
        if labels.is_none() && (map.is_some() || ignore.is_some()) {
            return Err(A::Error::custom(
                "`truth.map` and `truth.ignore` belong to a multi-label map (`truth.labels`)",
            ));
        }
        if let Some(p) = mesh {
            return Ok(RawTruth::Mesh(p));
        }
        if let Some(masks) = masks {
            if masks.is_empty() {
                return Err(A::Error::custom(
                    "`truth.masks` is empty (hint: one NIfTI mask per template component, e.g. \
                     `{LV: lv.nii.gz, AORTA: aorta.nii.gz, LEAFLET1: l1.nii.gz, …}`)",
                ));
            }
            return Ok(RawTruth::Masks(masks));
        }
        let labels = labels.expect("one kind");
        let Some(map) = map.filter(|m| !m.is_empty()) else {
            return Err(A::Error::custom(
                "`truth.labels` needs a non-empty `map` giving each template component's label \
                 value, e.g. `map: {LV: 1, AORTA: 2, LEAFLET1: 3, LEAFLET2: 4, LEAFLET3: 5}`",
            ));
        };
        Ok(RawTruth::Labels {
            labels,
            map,
            ignore: ignore.unwrap_or_default(),
        })
    }
}

/// `series:` as written: YAML reads `series: 3` as a number and a UID as text.
#[derive(Deserialize)]
#[serde(untagged)]
enum SeriesChoice {
    Number(u64),
    Text(String),
}

thread_local! {
    /// The registry that `de_stage_options` checks against, set only inside [`parse`].
    /// (serde's derive cannot pass state to a field deserializer.)
    static SCHEMA: RefCell<Option<&'static Registry>> = const { RefCell::new(None) };
}

/// Loads and validates a cohort file against `registry`.
pub fn load(path: &Path, registry: &'static Registry) -> Result<Cohort, CohortError> {
    let text = std::fs::read_to_string(path).map_err(|err| CohortError::Read {
        path: path.to_owned(),
        err,
    })?;
    let file = absolute(path);
    parse(&text, &file, registry)
}

/// Parses cohort text as if it were the file `file` (absolute).
pub fn parse(text: &str, file: &Path, registry: &'static Registry) -> Result<Cohort, CohortError> {
    struct Guard;
    impl Drop for Guard {
        fn drop(&mut self) {
            SCHEMA.with(|s| *s.borrow_mut() = None);
        }
    }
    SCHEMA.with(|s| *s.borrow_mut() = Some(registry));
    let _guard = Guard;
    let raw: RawCohort = serde_yaml_ng::from_str(text).map_err(|e| syntax_error(file, text, &e))?;
    resolve(raw, file, registry)
}

fn resolve(raw: RawCohort, file: &Path, registry: &Registry) -> Result<Cohort, CohortError> {
    let invalid = |message: String| CohortError::Invalid {
        path: file.to_owned(),
        message,
    };
    let base = file.parent().unwrap_or(Path::new("/"));
    let at = |p: &Path| -> PathBuf { normalize(&base.join(p)) };
    if raw.cohort.trim().is_empty() {
        return Err(invalid("`cohort` must not be empty".into()));
    }
    if raw.studies.is_empty() {
        return Err(invalid(
            "`studies` is empty (hint: list at least one `{ id, ct }`)".into(),
        ));
    }
    if raw.resources.gpus == 0
        && registry
            .stages()
            .any(|s| s.resources() == crate::stages::ResourceClass::Gpu)
    {
        return Err(invalid(
            "`resources.gpus` is 0 but gpu-class stages are registered".into(),
        ));
    }
    if raw.resources.jobs == Some(0) {
        return Err(invalid("`resources.jobs` must be at least 1".into()));
    }
    let mut ids = BTreeSet::new();
    let mut studies = Vec::with_capacity(raw.studies.len());
    for (i, s) in raw.studies.into_iter().enumerate() {
        validate_study_id(&s.id).map_err(|why| {
            invalid(format!(
                "studies[{i}]: study id `{}` {why}",
                s.id.escape_debug()
            ))
        })?;
        if !ids.insert(s.id.clone()) {
            return Err(invalid(format!(
                "studies[{i}]: study id `{}` is used twice",
                s.id
            )));
        }
        if let Some(c) = s.roi_centre
            && c.iter().any(|v| !v.is_finite())
        {
            return Err(invalid(format!(
                "studies[{i}] ({}): `roi_centre` must be finite",
                s.id
            )));
        }
        if let Some(t) = s.ca_hu_threshold
            && !t.is_finite()
        {
            return Err(invalid(format!(
                "studies[{i}] ({}): `ca_hu_threshold` must be finite",
                s.id
            )));
        }
        let series = match s.series {
            None => None,
            Some(SeriesChoice::Number(n)) => Some(n.to_string()),
            Some(SeriesChoice::Text(t)) if t.trim().is_empty() => {
                return Err(invalid(format!(
                    "studies[{i}] ({}): `series` must not be empty (hint: a SeriesInstanceUID or a SeriesNumber)",
                    s.id
                )));
            }
            Some(SeriesChoice::Text(t)) => Some(t.trim().to_owned()),
        };
        if let Some(p) = s.phase
            && !tavr_volume::dicom::phase::plausible(p)
        {
            return Err(invalid(format!(
                "studies[{i}] ({}): `phase` is {p}, but a cardiac phase is a percentage of the R-R interval from 0 to 100",
                s.id
            )));
        }
        if s.phase.is_some() && is_nifti_name(&s.ct) {
            return Err(invalid(format!(
                "studies[{i}] ({}): `phase` chooses among the DICOM series of a `ct:` directory, but `{}` is a NIfTI file (hint: remove `phase:`)",
                s.id,
                s.ct.display()
            )));
        }
        if let Some(p) = &s.patient
            && let Err(e) = validate_study_id(p)
        {
            return Err(invalid(format!(
                "studies[{i}] ({}): `patient` {p:?}: {e} (it names the patient's folder of the report's cardiac cycle, so it follows the rules of a study id)",
                s.id
            )));
        }
        studies.push(Study {
            patient: s.patient,
            info: StudyInfo {
                id: s.id,
                ct: at(&s.ct),
                roi_centre: s.roi_centre,
                ca_hu_threshold: s.ca_hu_threshold,
                frame: s.frame,
                series,
                phase: s.phase,
            },
            overrides: s.stages,
            truth: s.truth.map(|t| match t {
                RawTruth::Mesh(p) => Truth::Mesh(at(&p)),
                RawTruth::Labels {
                    labels,
                    map,
                    ignore,
                } => Truth::Labels {
                    path: at(&labels),
                    map,
                    ignore,
                },
                RawTruth::Masks(m) => {
                    Truth::Masks(m.into_iter().map(|(c, p)| (c, at(&p))).collect())
                }
            }),
        });
    }
    let template = raw.template.as_deref().map(at);
    // The shipped default: the model the bundle names, or its own `model/` folder, serves when
    // the cohort names no model.
    let model = match (raw.model.as_deref(), template.as_deref()) {
        (Some(m), _) => Some(at(m)),
        (None, Some(t)) => bundle_model(t).map_err(invalid)?,
        (None, None) => None,
    };
    let mut stages = raw.stages;
    if let Some(m) = model.as_deref().filter(|m| m.is_dir()) {
        model_stage_defaults(m, &mut stages).map_err(invalid)?;
    }
    Ok(Cohort {
        file: file.to_owned(),
        name: raw.cohort,
        work_dir: at(&raw.work_dir),
        template,
        model,
        stages,
        resources: raw.resources,
        studies,
    })
}

/// Whether a `ct:` path names a NIfTI file by its extension (`.nii`, `.nii.gz`).
fn is_nifti_name(p: &Path) -> bool {
    let name = p
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    name.ends_with(".nii") || name.ends_with(".nii.gz")
}

/// A template bundle's folder of default weights (`fea_templates/default-coarse/model/`), used
/// when a cohort names the bundle but no `model:`.
pub const BUNDLE_MODEL_DIR: &str = "model";

/// The model a bundle brings for cohorts that name none: the folder its manifest's `model:`
/// names (relative to the bundle; `fea_templates/default` names `../default-coarse/model`),
/// else its own `model/` folder when that holds `weights.bpk`. A bundle folder without a
/// readable manifest brings none here (the stages that read it report it).
fn bundle_model(bundle: &Path) -> Result<Option<PathBuf>, String> {
    let own = || {
        Some(bundle.join(BUNDLE_MODEL_DIR))
            .filter(|m| m.join(tavr_infer::model::WEIGHTS_BPK).is_file())
    };
    if !bundle.join(tavr_template::bundle::MANIFEST).is_file() {
        return Ok(own());
    }
    let manifest =
        tavr_template::bundle::Manifest::read(bundle).map_err(|e| format!("`template`: {e}"))?;
    match manifest.model_dir(bundle) {
        Some(m) if m.is_dir() => Ok(Some(m)),
        Some(m) => Err(format!(
            "`template`: `{}` field `model`: `{}` is not a folder",
            bundle.join(tavr_template::bundle::MANIFEST).display(),
            m.display()
        )),
        None => Ok(own()),
    }
}

/// A model trained on its own crop grid (`input.json`, written by `pipeline train`) sets the
/// crop stage's `size` and `spacing_mm` unless the cohort sets them: a 64³ model at 2.5 mm then
/// runs without the user knowing its grid. Per-study overrides still win (and the heart stage
/// rejects a crop that does not match the model). Its `locator.nii.gz` (blood-pool atlas,
/// written by `pipeline train`) becomes the crop's `auto_centre.atlas` the same way, its
/// intensity normalisation the crop's `normalise`, and its `recentre_passes` the heart stage's.
fn model_stage_defaults(
    model: &Path,
    stages: &mut BTreeMap<String, serde_json::Value>,
) -> Result<(), String> {
    let files = tavr_infer::ModelFiles::from_dir(model)
        .map_err(|e| format!("model `{}`: {e}", model.display()))?;
    let Some(spec) = files
        .input_spec()
        .map_err(|e| format!("model `{}`: {e}", model.display()))?
    else {
        return Ok(());
    };
    // A model trained on crops placed around the heart is run with re-centring passes.
    if let Some(n) = spec.recentre_passes {
        let heart = stages
            .entry("heart".into())
            .or_insert_with(|| serde_json::json!({}));
        if let Some(map) = heart.as_object_mut() {
            map.entry("recentre_passes").or_insert(n.into());
        }
    }
    let crop = stages
        .entry("crop".into())
        .or_insert_with(|| serde_json::json!({}));
    if let Some(map) = crop.as_object_mut() {
        map.entry("size").or_insert(spec.size.into());
        map.entry("spacing_mm").or_insert(spec.spacing_mm.into());
        // A model trained on intensity-normalised crops is run on them (tavr_volume::intensity).
        if spec.normalise.enabled && !map.contains_key("normalise") {
            map.insert(
                "normalise".into(),
                serde_json::to_value(spec.normalise).map_err(|e| e.to_string())?,
            );
        }
        // The model's blood-pool atlas centres the automatic crop (tavr_volume::locator);
        // cache keys see its digest.
        let atlas = model.join(tavr_volume::locator::ATLAS_FILE);
        if atlas.exists() {
            let auto = map
                .entry("auto_centre")
                .or_insert_with(|| serde_json::json!({}));
            if let Some(auto) = auto.as_object_mut()
                && !auto.contains_key("atlas")
            {
                let r = tavr_volume::locator::AtlasRef::of(&atlas)
                    .map_err(|e| format!("model `{}`: {e}", model.display()))?;
                auto.insert(
                    "atlas".into(),
                    serde_json::to_value(r).map_err(|e| e.to_string())?,
                );
            }
        }
    }
    Ok(())
}

/// Study ids become directory names and appear in decks: keep them boring.
pub fn validate_study_id(id: &str) -> Result<(), &'static str> {
    if id.is_empty() {
        return Err("is empty");
    }
    if id.len() > 64 {
        return Err("is longer than 64 characters");
    }
    if id == "." || id == ".." || id.contains("..") {
        return Err("must not contain `..`");
    }
    if id.contains('/') || id.contains('\\') {
        return Err("must not contain path separators");
    }
    if id.starts_with('.') || id.starts_with('-') {
        return Err("must not start with `.` or `-`");
    }
    if !id
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'))
    {
        return Err("must be ASCII letters, digits, `-`, `_` or `.`");
    }
    Ok(())
}

impl Cohort {
    /// Cohort options for `stage` merged with the study's overrides (shallow, per field),
    /// without the stage's `variants` grid ([`Cohort::variants_for`]).
    pub fn options_for(&self, study: &Study, stage: &str) -> serde_json::Value {
        let mut merged = self.merged_options(study, stage);
        merged.remove(VARIANTS);
        serde_json::Value::Object(merged)
    }

    /// The `variants` grid of `stage` for `study`: the study's own, else the cohort's (a
    /// study's `variants` replaces the cohort's whole grid); `None` without one.
    pub fn variants_for(&self, study: &Study, stage: &str) -> Option<VariantGrid> {
        let grid = self.merged_options(study, stage).remove(VARIANTS)?;
        serde_json::from_value(grid).ok()
    }

    fn merged_options(
        &self,
        study: &Study,
        stage: &str,
    ) -> serde_json::Map<String, serde_json::Value> {
        let mut merged = match self.stages.get(stage) {
            Some(serde_json::Value::Object(m)) => m.clone(),
            _ => serde_json::Map::new(),
        };
        if let Some(serde_json::Value::Object(o)) = study.overrides.get(stage) {
            for (k, v) in o {
                merged.insert(k.clone(), v.clone());
            }
        }
        merged
    }
}

fn de_stage_options<'de, D: Deserializer<'de>>(
    d: D,
) -> Result<BTreeMap<String, serde_json::Value>, D::Error> {
    d.deserialize_map(StagesVisitor)
}

struct StagesVisitor;

impl<'de> Visitor<'de> for StagesVisitor {
    type Value = BTreeMap<String, serde_json::Value>;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a map of stage id to options")
    }
    fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
        Ok(BTreeMap::new())
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut out = BTreeMap::new();
        while let Some(stage) = map.next_key::<String>()? {
            let registry = SCHEMA.with(|s| *s.borrow());
            let Some(registry) = registry else {
                return Err(A::Error::custom(
                    "internal: no stage registry while parsing",
                ));
            };
            let Some(erased) = registry.get(&stage) else {
                let known = registry.ids().join(", ");
                return Err(A::Error::custom(format!(
                    "unknown stage `{stage}`, expected one of {known}"
                )));
            };
            let options = map.next_value_seed(OptionsSeed { stage: erased })?;
            if out.insert(stage.clone(), options).is_some() {
                return Err(A::Error::custom(format!("stage `{stage}` is given twice")));
            }
        }
        Ok(out)
    }
}

/// Deserializes one stage's options, checking each field as soon as it is read so that the
/// YAML position still points at it.
struct OptionsSeed<'r> {
    stage: &'r dyn crate::stages::ErasedStage,
}

impl<'de> DeserializeSeed<'de> for OptionsSeed<'_> {
    type Value = serde_json::Value;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for OptionsSeed<'_> {
    type Value = serde_json::Value;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "options of stage `{}`", self.stage.id())
    }
    fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
        Ok(serde_json::Value::Object(serde_json::Map::new()))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let fields = self.stage.param_fields();
        let mut out = serde_json::Map::new();
        while let Some(key) = map.next_key::<String>()? {
            if key == VARIANTS && self.stage.takes_variants() {
                let grid: BTreeMap<String, Vec<RawScalar>> = map.next_value()?;
                let grid: VariantGrid = grid
                    .into_iter()
                    .map(|(axis, v)| (axis, v.into_iter().map(|s| s.0).collect()))
                    .collect();
                // Checked now, while the YAML position points at it; the planner expands it
                // again over the study's merged options.
                self.stage
                    .variants(&serde_json::Value::Object(out.clone()), &grid)
                    .map_err(|e| A::Error::custom(format!("stage `{}` {e}", self.stage.id())))?;
                let grid = serde_json::to_value(&grid).map_err(A::Error::custom)?;
                out.insert(key, grid);
                continue;
            }
            if !fields.contains(&key.as_str()) {
                if !self.stage.takes_variants() {
                    return Err(A::Error::unknown_field(&key, fields));
                }
                // The list serde would print, with `variants`, which is not a params field.
                let mut all: Vec<String> = fields.iter().map(|f| format!("`{f}`")).collect();
                all.push(format!("`{VARIANTS}`"));
                return Err(A::Error::custom(format!(
                    "unknown field `{key}`, expected one of {}",
                    all.join(", ")
                )));
            }
            let value: serde_json::Value = map.next_value()?;
            let mut one = serde_json::Map::new();
            one.insert(key.clone(), value.clone());
            self.stage
                .bind(&serde_json::Value::Object(one), None)
                .map_err(|e| {
                    A::Error::custom(format!("stage `{}` option `{key}`: {e}", self.stage.id()))
                })?;
            out.insert(key, value);
        }
        Ok(serde_json::Value::Object(out))
    }
}

/// The stage option holding a variant grid (`stages.deck.variants`).
pub const VARIANTS: &str = "variants";

/// A scalar as written: YAML reads a plain `+1` as the number 1, but a variant grid's
/// `device_size: +1` is a step, so its values are taken as their text (`deserialize_str`
/// yields a plain scalar's text whatever type it resolves to).
struct RawScalar(String);

impl<'de> Deserialize<'de> for RawScalar {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<RawScalar, D::Error> {
        struct Text;
        impl Visitor<'_> for Text {
            type Value = RawScalar;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a number or a word")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<RawScalar, E> {
                Ok(RawScalar(v.to_owned()))
            }
        }
        d.deserialize_str(Text)
    }
}

/// Turns a serde_yaml_ng error into one that names the line of the offending key: for
/// unknown fields the library reports the start of the enclosing mapping, so look forward
/// from there for the key itself.
fn syntax_error(file: &Path, text: &str, err: &serde_yaml_ng::Error) -> CohortError {
    let message = err.to_string();
    let (mut line, mut column) = err
        .location()
        .map(|l| (l.line(), l.column()))
        .unwrap_or((0, 0));
    if let Some(field) = message
        .split("unknown field `")
        .nth(1)
        .and_then(|s| s.split('`').next())
    {
        let found = text
            .lines()
            .enumerate()
            .skip(line.saturating_sub(1))
            .find_map(|(i, l)| {
                let t = l.trim_start().trim_start_matches("- ").trim_start();
                let t = t.trim_start_matches('{').trim_start();
                (t.starts_with(field) && t[field.len()..].trim_start().starts_with(':'))
                    .then(|| (i + 1, l.len() - l.trim_start().len() + 1))
                    .or_else(|| {
                        let needle = format!("{field}:");
                        l.find(&format!(" {needle}"))
                            .or_else(|| l.find(&format!("{{{needle}")))
                            .map(|c| (i + 1, c + 2))
                    })
            });
        if let Some((l, c)) = found {
            line = l;
            column = c;
        }
    }
    // Drop the library's own " at line N column M" suffix; we print our own prefix.
    let message = match message.find(" at line ") {
        Some(i) => message[..i].to_string(),
        None => message,
    };
    CohortError::Syntax {
        path: file.to_owned(),
        line,
        column,
        message,
    }
}

/// `path` made absolute against the current directory, without touching the filesystem.
pub fn absolute(path: &Path) -> PathBuf {
    let p = if path.is_absolute() {
        path.to_owned()
    } else {
        std::env::current_dir()
            .map(|d| d.join(path))
            .unwrap_or_else(|_| path.to_owned())
    };
    normalize(&p)
}

/// Removes `.` and resolves `..` lexically (the cohort author's intent, not symlinks').
fn normalize(path: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
            }
            other => out.push(other.as_os_str()),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::testing;

    fn parse_str(text: &str) -> Result<Cohort, CohortError> {
        parse(text, Path::new("/data/c/cohort.yaml"), testing::registry())
    }

    const GOOD: &str = "\
cohort: demo
work_dir: ../work
template: bundles/default
stages:
  b: { scale: 2 }
resources: { jobs: 3, gpus: 1 }
studies:
  - id: s001
    ct: ct/s001.nii.gz
    roi_centre: [1.0, 2, 3.5]
    truth: s001/truth/mesh.vtu
  - { id: s002, ct: /abs/s002.nii, frame: 2, ca_hu_threshold: 600, stages: { b: { scale: 5 } } }
";

    #[test]
    fn phase_is_a_percentage_of_a_dicom_directory() {
        let text = |ct: &str, phase: &str| {
            format!("cohort: d\nwork_dir: w\nstudies:\n  - {{ id: a, ct: {ct}, phase: {phase} }}\n")
        };
        let c = parse_str(&text("dicom/a", "72.5")).expect("phase");
        assert_eq!(c.studies[0].info.phase, Some(72.5));
        let opts = c.studies[0].info.read_options();
        assert_eq!((opts.phase, opts.series.as_deref()), (Some(72.5), None));
        let e = parse_str(&text("dicom/a", "140")).expect_err("over 100");
        assert!(e.to_string().contains("`phase` is 140"), "{e}");
        let e = parse_str(&text("a.nii.gz", "75")).expect_err("nifti");
        assert!(e.to_string().contains("is a NIfTI file"), "{e}");
    }

    #[test]
    fn patient_names_a_cycle_and_follows_the_study_id_rules() {
        let text = |patient: &str| {
            format!(
                "cohort: d\nwork_dir: w\nstudies:\n  - {{ id: a-p10, ct: dicom/a, phase: 10, patient: {patient} }}\n  - {{ id: b, ct: b.nii }}\n"
            )
        };
        let c = parse_str(&text("a")).expect("patient");
        assert_eq!(c.studies[0].patient.as_deref(), Some("a"));
        assert_eq!(c.studies[1].patient, None);
        let e = parse_str(&text("\"../x\"")).expect_err("a path");
        assert!(e.to_string().contains("`patient` \"../x\""), "{e}");
    }

    #[test]
    fn series_is_a_number_or_a_uid() {
        let text = |series: &str| {
            format!(
                "cohort: d\nwork_dir: w\nstudies:\n  - {{ id: a, ct: dicom/a, series: {series} }}\n  - {{ id: b, ct: b.nii }}\n"
            )
        };
        let c = parse_str(&text("3")).expect("number");
        assert_eq!(c.studies[0].info.series.as_deref(), Some("3"));
        assert_eq!(c.studies[1].info.series, None);
        let c = parse_str(&text("1.2.840.113619.2.55.3")).expect("uid");
        assert_eq!(
            c.studies[0].info.series.as_deref(),
            Some("1.2.840.113619.2.55.3")
        );
        let e = parse_str(&text("\"  \"")).expect_err("empty");
        assert!(e.to_string().contains("`series` must not be empty"), "{e}");
    }

    #[test]
    fn parse_resolves_paths_and_overrides() {
        let c = parse_str(GOOD).expect("valid");
        assert_eq!(c.name, "demo");
        assert_eq!(c.work_dir, Path::new("/data/work"));
        assert_eq!(
            c.template.as_deref(),
            Some(Path::new("/data/c/bundles/default"))
        );
        assert_eq!(c.studies[0].info.ct, Path::new("/data/c/ct/s001.nii.gz"));
        assert_eq!(c.studies[0].info.roi_centre, Some([1.0, 2.0, 3.5]));
        assert_eq!(c.studies[1].info.ct, Path::new("/abs/s002.nii"));
        assert_eq!(c.studies[1].info.frame, Some(2));
        assert_eq!(
            c.studies[0].truth,
            Some(Truth::Mesh("/data/c/s001/truth/mesh.vtu".into()))
        );
        assert_eq!(c.studies[1].truth, None);
        assert_eq!(c.resources.jobs, Some(3));
        assert_eq!(
            c.options_for(&c.studies[0], "b"),
            serde_json::json!({"scale": 2})
        );
        assert_eq!(
            c.options_for(&c.studies[1], "b"),
            serde_json::json!({"scale": 5})
        );
        assert_eq!(c.options_for(&c.studies[1], "a"), serde_json::json!({}));
    }

    #[test]
    fn a_bundles_model_folder_is_the_default_and_sets_the_crop_grid() {
        let dir = tempfile::tempdir().expect("tmp");
        let bundle = dir.path().join("bundle");
        let model = bundle.join(BUNDLE_MODEL_DIR);
        std::fs::create_dir_all(&model).expect("mkdir");
        std::fs::write(model.join("weights.bpk"), b"not read here").expect("write");
        std::fs::write(
            model.join("input.json"),
            br#"{"size": 64, "spacing_mm": 2.5}"#,
        )
        .expect("write");
        let file = dir.path().join("cohort.yaml");
        let studies = "studies:\n  - { id: s1, ct: s1.nii.gz }\n";
        let c = parse(
            &format!("cohort: x\nwork_dir: w\ntemplate: bundle\n{studies}"),
            &file,
            testing::registry(),
        )
        .expect("valid");
        assert_eq!(c.model.as_deref(), Some(model.as_path()));
        assert_eq!(
            c.stages["crop"],
            serde_json::json!({"size": 64, "spacing_mm": 2.5})
        );

        // The cohort's own crop settings win (the test registry has no `crop` stage, so the
        // merge is checked on the map), and so does its own model.
        let mut stages = BTreeMap::from([("crop".to_string(), serde_json::json!({"size": 96}))]);
        model_stage_defaults(&model, &mut stages).expect("defaults");
        assert_eq!(
            stages["crop"],
            serde_json::json!({"size": 96, "spacing_mm": 2.5})
        );
        let c = parse(
            &format!("cohort: x\nwork_dir: w\ntemplate: bundle\nmodel: elsewhere\n{studies}"),
            &file,
            testing::registry(),
        )
        .expect("valid");
        assert_eq!(
            c.model.as_deref(),
            Some(dir.path().join("elsewhere").as_path())
        );
        assert!(
            !c.stages.contains_key("crop"),
            "an explicit model that is not a folder sets nothing"
        );

        // A model trained on intensity-normalised crops has its crops normalised the same way.
        let spec =
            br#"{"size": 64, "spacing_mm": 2.5, "normalise": {"enabled": true, "blood_hu": 380}}"#;
        std::fs::write(model.join("input.json"), spec).expect("write");
        let mut stages = BTreeMap::new();
        model_stage_defaults(&model, &mut stages).expect("defaults");
        assert_eq!(stages["crop"]["normalise"]["enabled"], true);
        assert_eq!(stages["crop"]["normalise"]["blood_hu"], 380.0);
        // One trained on crops placed around the heart is re-centred, unless the cohort says
        // otherwise.
        std::fs::write(
            model.join("input.json"),
            br#"{"size": 64, "spacing_mm": 2.5, "recentre_passes": 1}"#,
        )
        .expect("write");
        let mut stages = BTreeMap::new();
        model_stage_defaults(&model, &mut stages).expect("defaults");
        assert_eq!(stages["heart"]["recentre_passes"], 1);
        assert!(
            !stages["crop"]
                .as_object()
                .expect("crop")
                .contains_key("normalise")
        );
        let mut stages = BTreeMap::from([(
            "heart".to_string(),
            serde_json::json!({"recentre_passes": 0}),
        )]);
        model_stage_defaults(&model, &mut stages).expect("defaults");
        assert_eq!(stages["heart"]["recentre_passes"], 0);
        std::fs::write(
            model.join("input.json"),
            br#"{"size": 64, "spacing_mm": 2.5}"#,
        )
        .expect("write");

        // A model with a locator atlas centres the automatic crop with it (keyed by digest),
        // unless the cohort names an atlas itself.
        std::fs::write(model.join(tavr_volume::locator::ATLAS_FILE), b"atlas bytes")
            .expect("write");
        let c = parse(
            &format!("cohort: x\nwork_dir: w\ntemplate: bundle\n{studies}"),
            &file,
            testing::registry(),
        )
        .expect("valid");
        let atlas = &c.stages["crop"]["auto_centre"]["atlas"];
        assert_eq!(
            atlas["path"],
            serde_json::json!(model.join(tavr_volume::locator::ATLAS_FILE))
        );
        assert_eq!(
            atlas["blake3"],
            serde_json::json!(blake3::hash(b"atlas bytes").to_hex().to_string())
        );
        let mut stages = BTreeMap::from([(
            "crop".to_string(),
            serde_json::json!({"auto_centre": {"atlas": {"path": "mine", "blake3": "x"}}}),
        )]);
        model_stage_defaults(&model, &mut stages).expect("defaults");
        assert_eq!(stages["crop"]["auto_centre"]["atlas"]["path"], "mine");
        std::fs::remove_file(model.join(tavr_volume::locator::ATLAS_FILE)).expect("rm");

        // A bundle without weights: no model.
        std::fs::remove_file(model.join("weights.bpk")).expect("rm");
        let c = parse(
            &format!("cohort: x\nwork_dir: w\ntemplate: bundle\n{studies}"),
            &file,
            testing::registry(),
        )
        .expect("valid");
        assert_eq!(c.model, None);
    }

    #[test]
    fn a_bundle_manifest_names_the_model_folder_relatively() {
        let dir = tempfile::tempdir().expect("tmp");
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fea_templates/default");
        let manifest = std::fs::read_to_string(shipped.join(tavr_template::bundle::MANIFEST))
            .expect("shipped manifest");
        let base: String = manifest
            .lines()
            .filter(|l| !l.starts_with("model:"))
            .map(|l| format!("{l}\n"))
            .collect();
        let bundle = dir.path().join("bundles/fine");
        let model = dir.path().join("bundles/coarse/model");
        std::fs::create_dir_all(&bundle).expect("mkdir");
        std::fs::create_dir_all(&model).expect("mkdir");
        std::fs::write(
            model.join("input.json"),
            br#"{"size": 64, "spacing_mm": 2.5}"#,
        )
        .expect("write");
        std::fs::write(
            model.join("config.json"),
            br#"{"n_in":1,"n_out":3,"base":8}"#,
        )
        .expect("write");
        std::fs::write(model.join("weights.bpk"), b"not read here").expect("write");
        let file = dir.path().join("cohort.yaml");
        let text = "cohort: x\nwork_dir: w\ntemplate: bundles/fine\nstudies:\n  - { id: s1, ct: s1.nii.gz }\n";
        let with_model = |line: &str| {
            std::fs::write(
                bundle.join(tavr_template::bundle::MANIFEST),
                format!("{base}{line}"),
            )
            .expect("write manifest");
            parse(text, &file, testing::registry())
        };
        let c = with_model("model: ../coarse/model\n").expect("valid");
        assert_eq!(c.model.as_deref(), Some(model.as_path()));
        assert_eq!(
            c.stages["crop"],
            serde_json::json!({"size": 64, "spacing_mm": 2.5})
        );
        // No `model:` and no own `model/`: no model (heart and after are left out, with a note).
        assert_eq!(with_model("").expect("valid").model, None);
        // A folder that is not there, or an absolute path, is the bundle's error, named.
        for (line, needle) in [
            ("model: ../nowhere/model\n", "is not a folder"),
            (
                "model: /abs/model\n",
                "must be a folder relative to the bundle",
            ),
        ] {
            match with_model(line) {
                Err(CohortError::Invalid { message, .. }) => {
                    assert!(message.contains("field `model`"), "{message}");
                    assert!(message.contains(needle), "{message}");
                }
                other => panic!("{line}: expected an error, got {other:?}"),
            }
        }
        // The cohort's own `model:` wins over the bundle's.
        std::fs::write(
            bundle.join(tavr_template::bundle::MANIFEST),
            format!("{base}model: ../coarse/model\n"),
        )
        .expect("write manifest");
        let c = parse(
            &text.replace("studies:", "model: mine.bpk\nstudies:"),
            &file,
            testing::registry(),
        )
        .expect("valid");
        assert_eq!(
            c.model.as_deref(),
            Some(dir.path().join("mine.bpk").as_path())
        );
    }

    fn syntax(text: &str) -> (usize, String) {
        match parse_str(text) {
            Err(CohortError::Syntax { line, message, .. }) => (line, message),
            other => panic!("expected a syntax error, got {other:?}"),
        }
    }

    #[test]
    fn unknown_fields_name_their_line() {
        let (line, msg) = syntax("cohort: x\nwork_dir: w\nwokr: 1\nstudies: []\n");
        assert_eq!(line, 3, "{msg}");
        assert!(msg.contains("unknown field `wokr`"), "{msg}");

        let (line, msg) = syntax(
            "cohort: x\nwork_dir: w\nstudies:\n  - id: a\n    ct: a.nii\n    roi_center: [1, 2, 3]\n",
        );
        assert_eq!(line, 6, "{msg}");
        assert!(msg.contains("roi_center"), "{msg}");

        let (line, msg) = syntax(
            "cohort: x\nwork_dir: w\nstages:\n  b:\n    scale: 2\n    scael: 3\nstudies: []\n",
        );
        assert_eq!(line, 6, "{msg}");
        assert!(msg.contains("unknown field `scael`"), "{msg}");

        let (_, msg) = syntax("cohort: x\nwork_dir: w\nstages:\n  bee: {}\nstudies: []\n");
        assert!(msg.contains("unknown stage `bee`"), "{msg}");

        let (line, msg) =
            syntax("cohort: x\nwork_dir: w\nstages:\n  b:\n    scale: [1]\nstudies: []\n");
        assert!(msg.contains("option `scale`"), "{msg}");
        assert!(line >= 4, "{line}");
    }

    #[test]
    fn study_ids_are_validated() {
        for bad in ["", "..", "a/b", "a\\b", "x..y", ".hidden", "-x", "é", "a b"] {
            assert!(validate_study_id(bad).is_err(), "{bad:?}");
        }
        for good in ["s001", "A-1_b.2"] {
            assert!(validate_study_id(good).is_ok(), "{good:?}");
        }
        let dup = "cohort: x\nwork_dir: w\nstudies:\n  - { id: a, ct: a.nii }\n  - { id: a, ct: b.nii }\n";
        assert!(
            matches!(parse_str(dup), Err(CohortError::Invalid { message, .. }) if message.contains("used twice"))
        );
        let sep = "cohort: x\nwork_dir: w\nstudies:\n  - { id: ../x, ct: a.nii }\n";
        assert!(matches!(parse_str(sep), Err(CohortError::Invalid { .. })));
    }

    #[test]
    fn example_cohort_parses_with_the_product_registry() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../workflows/demo/cohort.yaml");
        let c =
            load(&file, crate::stages::registry()).expect("workflows/demo/cohort.yaml is valid");
        assert_eq!(c.studies.len(), 3);
        assert!(c.work_dir.ends_with("target/demo-work"));
        assert_eq!(
            c.studies[2].overrides["ca_segment"],
            serde_json::json!({"hu_lower": 650})
        );
        // The fine bundle brings the shipped model and with it the model's crop grid.
        assert!(
            c.model
                .as_deref()
                .is_some_and(|m| m.ends_with("fea_templates/default-coarse/model")),
            "{:?}",
            c.model
        );
        assert_eq!(c.stages["crop"]["size"], 64);
        for study in &c.studies {
            for stage in crate::stages::registry().stages() {
                stage
                    .bind(&c.options_for(study, stage.id()), Some(&study.info))
                    .expect("binds");
            }
        }
    }

    #[test]
    fn deck_variants_keep_their_text_and_a_study_replaces_the_grid() {
        let text = "cohort: v\nwork_dir: w\nstages:\n  deck:\n    depth_below_annulus_mm: 4\n    variants: { depth_below_annulus_mm: [3, 5.5], device_size: [auto, +1, '-1', 29] }\n\
                    studies:\n  - { id: a, ct: a.nii.gz }\n  - { id: b, ct: b.nii.gz, stages: { deck: { variants: { device_size: [auto] } } } }\n";
        let c =
            parse(text, Path::new("/c/cohort.yaml"), crate::stages::registry()).expect("parses");
        // YAML reads a plain `+1` as the number 1; the grid keeps the text as written.
        let grid = c.variants_for(&c.studies[0], "deck").expect("grid");
        assert_eq!(grid["device_size"], ["auto", "+1", "-1", "29"]);
        assert_eq!(grid["depth_below_annulus_mm"], ["3", "5.5"]);
        let b = c.variants_for(&c.studies[1], "deck").expect("grid");
        assert_eq!(b.len(), 1, "{b:?}");
        // The options the stage binds have no `variants`.
        assert_eq!(
            c.options_for(&c.studies[0], "deck"),
            serde_json::json!({"depth_below_annulus_mm": 4})
        );
        assert!(c.variants_for(&c.studies[0], "qc").is_none());
        // A stage without variants refuses the field; a bad value names its line.
        let err = |t: &str| match parse(t, Path::new("/c/cohort.yaml"), crate::stages::registry()) {
            Err(CohortError::Syntax { line, message, .. }) => (line, message),
            other => panic!("{other:?}"),
        };
        let (line, m) = err(
            "cohort: v\nwork_dir: w\nstages:\n  qc:\n    variants: { x: [1] }\nstudies: [{ id: a, ct: a.nii.gz }]\n",
        );
        assert_eq!(line, 5, "{m}");
        assert!(m.contains("unknown field `variants`"), "{m}");
        let (line, m) = err(
            "cohort: v\nwork_dir: w\nstages:\n  deck:\n    variants: { device_size: [+0] }\nstudies: [{ id: a, ct: a.nii.gz }]\n",
        );
        assert_eq!(line, 5, "{m}");
        assert!(m.contains("stage `deck` `device_size` value `+0`"), "{m}");
        // A misspelt field of a stage with variants lists `variants` among the fields.
        let (line, m) = err(
            "cohort: v\nwork_dir: w\nstages:\n  deck:\n    varints: { device_size: [auto] }\nstudies: [{ id: a, ct: a.nii.gz }]\n",
        );
        assert_eq!(line, 5, "{m}");
        assert!(
            m.contains("unknown field `varints`, expected one of `depth_below_annulus_mm`, `device`, `variants`"),
            "{m}"
        );
    }

    #[test]
    fn truth_is_a_mesh_a_label_map_or_masks() {
        let text = |truth: &str| {
            format!(
                "cohort: d\nwork_dir: w\nstudies:\n  - id: a\n    ct: a.nii\n    truth: {truth}\n"
            )
        };
        let c = parse_str(&text("{ mesh: t/mesh.vtu }")).expect("mesh");
        assert_eq!(
            c.studies[0].truth,
            Some(Truth::Mesh("/data/c/t/mesh.vtu".into()))
        );
        let c = parse_str(&text(
            "{ labels: seg/a.nii.gz, map: { LV: 1, AORTA: 2, LEAFLET1: 3 }, ignore: [7] }",
        ))
        .expect("labels");
        let Some(Truth::Labels { path, map, ignore }) = &c.studies[0].truth else {
            panic!("{:?}", c.studies[0].truth)
        };
        assert_eq!(path, Path::new("/data/c/seg/a.nii.gz"));
        assert_eq!(map["AORTA"], 2);
        assert_eq!(ignore, &[7]);
        let c =
            parse_str(&text("{ masks: { LV: m/lv.nii.gz, AORTA: /abs/ao.nii } }")).expect("masks");
        let Some(Truth::Masks(m)) = &c.studies[0].truth else {
            panic!("{:?}", c.studies[0].truth)
        };
        assert_eq!(m["LV"], Path::new("/data/c/m/lv.nii.gz"));
        assert_eq!(m["AORTA"], Path::new("/abs/ao.nii"));
        for (bad, want) in [
            ("{ label: a.nii }", "unknown field `label`"),
            ("{ labels: a.nii }", "needs a non-empty `map`"),
            ("{ labels: a.nii, map: {} }", "needs a non-empty `map`"),
            (
                "{ labels: a.nii, map: { LV: 1 }, masks: { LV: b.nii } }",
                "exactly one of",
            ),
            (
                "{ masks: { LV: b.nii }, map: { LV: 1 } }",
                "belong to a multi-label map",
            ),
            ("{ masks: {} }", "`truth.masks` is empty"),
            ("{ labels: a.nii, map: { LV: one } }", "invalid"),
        ] {
            let e = parse_str(&text(bad)).expect_err(bad);
            let msg = e.to_string();
            assert!(msg.contains(want), "{bad}: {msg}");
            assert!(msg.contains("cohort.yaml:6:"), "{bad}: no line in {msg}");
        }
    }

    #[test]
    fn empty_studies_are_rejected() {
        assert!(matches!(
            parse_str("cohort: x\nwork_dir: w\nstudies: []\n"),
            Err(CohortError::Invalid { .. })
        ));
    }
}
