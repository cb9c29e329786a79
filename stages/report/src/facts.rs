//! Per-study facts: the figures of the cohort table and the flags, read from the stage outputs.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::chamfer::{self, ChamferOptions};
use crate::{StageState, StudyInput};

/// How bad a flag is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// A failed gate or stage: the study is not usable as it is (red).
    Error,
    /// Usable, but look at it (amber).
    Warning,
    /// For information.
    Info,
}

/// One line of a study's flags.
#[derive(Debug, Clone, PartialEq)]
pub struct Flag {
    pub level: Level,
    pub text: String,
}

/// Overall state of a study.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StudyStatus {
    /// Every planned stage done.
    Done,
    /// Some stage failed (its downstream is skipped).
    Failed,
    /// Nothing failed, but some stage has not run yet.
    Pending,
}

impl StudyStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            StudyStatus::Done => "done",
            StudyStatus::Failed => "failed",
            StudyStatus::Pending => "pending",
        }
    }
}

/// The `fea_check` verdict.
#[derive(Debug, Clone, PartialEq)]
pub enum Fea {
    /// Not planned or not run yet.
    None,
    Converged {
        wall_s: Option<f64>,
    },
    Failed,
}

/// What the report shows for one study.
#[derive(Debug, Clone)]
pub struct StudyFacts {
    pub id: String,
    pub ct: PathBuf,
    pub status: StudyStatus,
    /// Mean symmetric Chamfer distance to the truth (mm): `None` without truth or prediction,
    /// `Some(Err)` when it could not be computed.
    pub chamfer: Option<Result<chamfer::Chamfer, String>>,
    pub min_scaled_jacobian: Option<f64>,
    pub mean_scaled_jacobian: Option<f64>,
    pub max_skew: Option<f64>,
    /// Elements with scaled Jacobian ≤ 0 (or degenerate), heart mesh.
    pub inverted: Option<u64>,
    pub ca_volume_mm3: Option<f64>,
    pub annulus_mm: Option<f64>,
    pub fea: Fea,
    pub flags: Vec<Flag>,
    /// (view name, PNG path) from the export stage.
    pub pictures: Vec<(String, PathBuf)>,
    /// The viewer mesh (`export/mesh.vtu`).
    pub viewer_mesh: Option<PathBuf>,
    /// The Abaqus analyses' metrics, when `pipeline submit --with-abaqus` ran them
    /// ([`crate::abaqus`]).
    pub abaqus: Vec<crate::abaqus::AbaqusJob>,
    /// Per stage: id, state, time.
    pub stages: Vec<(String, StageState, Option<f64>)>,
    /// Sum of the recorded stage times.
    pub total_s: Option<f64>,
}

impl StudyFacts {
    /// Whether the table shows a flag for the study: a red ✖ (error) or an amber ⚠
    /// (warning). The page's "N flagged" and [`crate::ReportOutcome::flagged`] count these.
    pub fn is_flagged(&self) -> bool {
        self.flags
            .iter()
            .any(|g| matches!(g.level, Level::Error | Level::Warning))
    }
}

fn read_json(path: &Path) -> Result<Value, String> {
    let text = std::fs::read(path).map_err(|e| format!("cannot read `{}`: {e}", path.display()))?;
    serde_json::from_slice(&text).map_err(|e| format!("`{}` does not parse: {e}", path.display()))
}

fn f(v: &Value, ptr: &str) -> Option<f64> {
    v.pointer(ptr).and_then(Value::as_f64)
}

fn strings(v: &Value, ptr: &str) -> Vec<String> {
    v.pointer(ptr)
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|s| s.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default()
}

/// Reads everything the report shows for `s`. Never fails: unreadable outputs become flags.
pub fn collect(s: &StudyInput, opts: &ChamferOptions) -> StudyFacts {
    let mut facts = StudyFacts {
        id: s.id.clone(),
        ct: s.ct.clone(),
        status: StudyStatus::Done,
        chamfer: None,
        min_scaled_jacobian: None,
        mean_scaled_jacobian: None,
        max_skew: None,
        inverted: None,
        ca_volume_mm3: None,
        annulus_mm: None,
        fea: Fea::None,
        flags: Vec::new(),
        pictures: Vec::new(),
        viewer_mesh: None,
        abaqus: Vec::new(),
        stages: s
            .stages
            .iter()
            .map(|st| (st.stage.clone(), st.state.clone(), st.duration_s))
            .collect(),
        total_s: None,
    };
    let times: Vec<f64> = s.stages.iter().filter_map(|st| st.duration_s).collect();
    facts.total_s = (!times.is_empty()).then(|| times.iter().sum());
    let mut failed_stages = stage_states(&mut facts, s);
    let done = |stage: &str| s.done_dir(stage).map(Path::to_path_buf);

    if let Some(dir) = done("heart") {
        heart_facts(&mut facts, &dir, s, opts);
    }
    if let Some(dir) = done("qc") {
        qc_facts(&mut facts, &dir);
    }
    if let Some(dir) = done("ca_segment") {
        ca_segment_facts(&mut facts, &dir);
    }
    if let Some(dir) = done("ca_mesh") {
        ca_mesh_facts(&mut facts, &dir);
    }
    // The study's deck, or each of its variants' (`deck/<variant>` jobs).
    for st in &s.stages {
        let variant = match st.stage.as_str() {
            "deck" => None,
            id => match id.strip_prefix("deck/") {
                Some(v) => Some(v),
                None => continue,
            },
        };
        if let StageState::Done { dir } = &st.state {
            deck_facts(&mut facts, dir, variant);
        }
    }
    if let Some(dir) = done("fea_check") {
        fea_facts(&mut facts, &dir);
    }
    if let Some(dir) = done("export") {
        export_facts(&mut facts, &dir);
    }
    if facts.inverted.is_some_and(|n| n > 0)
        && !facts
            .flags
            .iter()
            .any(|g| g.text.contains("scaled Jacobian ≤ 0"))
    {
        let n = facts.inverted.unwrap_or(0);
        facts.flags.push(Flag {
            level: Level::Error,
            text: format!("{n} inverted element(s)"),
        });
    }
    facts.flags.append(&mut failed_stages);
    // Stable: within a level, root causes (gates, outputs) before the stages that failed.
    facts.flags.sort_by_key(|g| g.level);
    facts
}

/// Adds an error flag.
fn error(flags: &mut Vec<Flag>, text: String) {
    flags.push(Flag {
        level: Level::Error,
        text,
    })
}

/// Adds a warning flag.
fn warn(flags: &mut Vec<Flag>, text: String) {
    flags.push(Flag {
        level: Level::Warning,
        text,
    })
}

/// Warns of an output that cannot be read.
fn unreadable(flags: &mut Vec<Flag>, e: String) {
    warn(flags, format!("unreadable output: {e}"))
}

/// Sets the study's status (and a failed `fea_check`) from its stages' states, flags the
/// stages not run yet, and returns the failed stages' flags (listed after the gates read
/// from the outputs: a failed QC gate is why `deck` fails, so it goes first).
fn stage_states(facts: &mut StudyFacts, s: &StudyInput) -> Vec<Flag> {
    let flags = &mut facts.flags;
    let mut pending = Vec::new();
    let mut failed_stages = Vec::new();
    for st in &s.stages {
        match &st.state {
            StageState::Failed { error: e } => {
                facts.status = StudyStatus::Failed;
                if st.stage == "fea_check" {
                    facts.fea = Fea::Failed;
                }
                failed_stages.push(Flag {
                    level: Level::Error,
                    text: format!("{} failed: {e}", st.stage),
                });
            }
            StageState::Skipped { .. } => facts.status = StudyStatus::Failed,
            StageState::Pending { .. } => pending.push(st.stage.as_str()),
            StageState::Done { .. } => {}
        }
    }
    if facts.status == StudyStatus::Done && !pending.is_empty() {
        facts.status = StudyStatus::Pending;
    }
    if !pending.is_empty() {
        flags.push(Flag {
            level: Level::Info,
            text: format!("not run yet: {}", pending.join(", ")),
        });
    }
    failed_stages
}

/// What `heart` recorded: its warnings, and the Chamfer distance to the truth mesh when the
/// study has one.
fn heart_facts(facts: &mut StudyFacts, dir: &Path, s: &StudyInput, opts: &ChamferOptions) {
    let flags = &mut facts.flags;
    match read_json(&dir.join("heart.json")) {
        Ok(v) => {
            for w in strings(&v, "/warnings") {
                warn(flags, format!("heart: {w}"));
            }
        }
        Err(e) => unreadable(flags, e),
    }
    if let Some(truth) = &s.truth {
        facts.chamfer = Some(chamfer_of(&dir.join("heart.vtu"), truth, opts));
        if let Some(Err(e)) = &facts.chamfer {
            warn(flags, format!("no Chamfer distance: {e}"));
        }
    }
}

/// What `qc` recorded: the quality summary, the annulus, failed gates and warnings.
fn qc_facts(facts: &mut StudyFacts, dir: &Path) {
    let flags = &mut facts.flags;
    match read_json(&dir.join("qc.json")) {
        Ok(v) => {
            facts.min_scaled_jacobian = f(&v, "/quality/all/min_scaled_jacobian");
            facts.mean_scaled_jacobian = f(&v, "/quality/all/mean_scaled_jacobian");
            facts.max_skew = f(&v, "/quality/all/max_skew");
            facts.inverted = v
                .pointer("/quality/all/n_nonpositive")
                .and_then(Value::as_u64);
            facts.annulus_mm = f(&v, "/annulus/diameter_mm");
            for g in strings(&v, "/failures") {
                error(flags, format!("QC gate failed: {g}"));
            }
            if v.get("passed") == Some(&Value::Bool(false)) && strings(&v, "/failures").is_empty() {
                error(flags, "QC gates failed".into());
            }
            for w in strings(&v, "/warnings") {
                warn(flags, format!("QC: {w}"));
            }
        }
        Err(e) => unreadable(flags, e),
    }
}

/// What `ca_segment` recorded: its warnings (bright regions left out as too large for calcium).
fn ca_segment_facts(facts: &mut StudyFacts, dir: &Path) {
    match read_json(&dir.join("ca_segment.json")) {
        Ok(v) => {
            for w in strings(&v, "/warnings") {
                warn(&mut facts.flags, format!("ca_segment: {w}"));
            }
        }
        Err(e) => unreadable(&mut facts.flags, e),
    }
}

/// What `ca_mesh` recorded: the calcium volume, inverted or colliding tets, the pieces it left
/// out, its note.
fn ca_mesh_facts(facts: &mut StudyFacts, dir: &Path) {
    let flags = &mut facts.flags;
    match read_json(&dir.join("ca_mesh.json")) {
        Ok(v) => {
            facts.ca_volume_mm3 = f(&v, "/ca_volume_mm3");
            if let Some(n) = v
                .get("n_nonpositive_jacobian")
                .and_then(Value::as_u64)
                .filter(|&n| n > 0)
            {
                error(flags, format!("calcification mesh: {n} inverted tet(s)"));
            }
            if let Some(n) = v
                .get("n_collisions")
                .and_then(Value::as_u64)
                .filter(|&n| n > 0)
            {
                warn(
                    flags,
                    format!("calcification mesh: {n} tet(s) inside heart elements"),
                );
            }
            // Pieces `ca_mesh` could not mesh and left out (the simulation misses them).
            if let Some(d) = v
                .get("dropped_pieces")
                .and_then(Value::as_array)
                .filter(|d| !d.is_empty())
            {
                let mm3: f64 = d
                    .iter()
                    .filter_map(|p| p.get("volume_mm3").and_then(Value::as_f64))
                    .sum();
                warn(
                    flags,
                    format!(
                        "calcification: {} piece(s), {mm3:.1} mm³ in total, left out of the mesh (no meshing strategy worked; ca_mesh.json `dropped_pieces`)",
                        d.len()
                    ),
                );
            }
            if let Some(note) = v.get("note").and_then(Value::as_str) {
                flags.push(Flag {
                    level: Level::Info,
                    text: format!("ca_mesh: {note}"),
                });
            }
        }
        Err(e) => unreadable(flags, e),
    }
}

/// What `deck` (or its `variant`) recorded: an annulus outside the chosen device's sizing
/// range.
fn deck_facts(facts: &mut StudyFacts, dir: &Path, variant: Option<&str>) {
    let of = variant.map_or(String::new(), |v| format!(" (deck variant {v})"));
    let flags = &mut facts.flags;
    match read_json(&dir.join("deck.json")) {
        Ok(v) => {
            if v.get("sizing_in_range") == Some(&Value::Bool(false)) {
                let r = v
                    .get("sizing_range_mm")
                    .map(Value::to_string)
                    .unwrap_or_default();
                // deck.json names the chosen size (`device`; older records: 26 mm).
                let size = v
                    .pointer("/device/size_mm")
                    .and_then(Value::as_f64)
                    .unwrap_or(26.0);
                warn(
                    flags,
                    format!("annulus outside the {size} mm device's sizing range {r} mm{of}"),
                );
            }
        }
        Err(e) => unreadable(flags, e),
    }
}

/// What `fea_check` recorded: converged (and its wall time) or why not.
fn fea_facts(facts: &mut StudyFacts, dir: &Path) {
    let flags = &mut facts.flags;
    match read_json(&dir.join("summary.json")) {
        Ok(v) => {
            if v.get("converged") == Some(&Value::Bool(true)) {
                facts.fea = Fea::Converged {
                    wall_s: f(&v, "/wall_time_s"),
                };
            } else {
                facts.fea = Fea::Failed;
                error(
                    flags,
                    format!(
                        "fea_check did not converge: {}",
                        strings(&v, "/reasons").join("; ")
                    ),
                );
            }
        }
        Err(e) => unreadable(flags, e),
    }
}

/// What `export` recorded: its pictures and the viewer mesh.
fn export_facts(facts: &mut StudyFacts, dir: &Path) {
    let flags = &mut facts.flags;
    match read_json(&dir.join(tavr_export::EXPORT_JSON)) {
        Ok(v) => {
            for p in v
                .get("pictures")
                .and_then(Value::as_array)
                .into_iter()
                .flatten()
            {
                if let (Some(name), Some(file)) = (
                    p.get(0).and_then(Value::as_str),
                    p.get(1).and_then(Value::as_str),
                ) {
                    facts.pictures.push((name.to_string(), dir.join(file)));
                }
            }
            if let Some(m) = v.get("mesh").and_then(Value::as_str) {
                facts.viewer_mesh = Some(dir.join(m));
            }
        }
        Err(e) => unreadable(flags, e),
    }
}

fn chamfer_of(
    pred: &Path,
    truth: &Path,
    opts: &ChamferOptions,
) -> Result<chamfer::Chamfer, String> {
    let p = tavr_mesh::vtu::read_vtu(pred).map_err(|e| format!("{e}"))?;
    let t = tavr_mesh::vtu::read_vtu(truth).map_err(|e| format!("{e}"))?;
    chamfer::chamfer(&p, &t, opts).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::StageInput;

    fn write(dir: &Path, file: &str, v: Value) {
        std::fs::create_dir_all(dir).expect("mkdir");
        std::fs::write(dir.join(file), serde_json::to_vec(&v).expect("json")).expect("write");
    }

    fn done(stage: &str, root: &Path) -> StageInput {
        StageInput {
            stage: stage.into(),
            state: StageState::Done {
                dir: root.join(stage),
            },
            duration_s: Some(1.5),
        }
    }

    #[test]
    fn inverted_elements_and_a_failed_fea_check_are_red_flags() {
        let d = tempfile::tempdir().expect("tmp");
        let r = d.path();
        write(
            &r.join("qc"),
            "qc.json",
            serde_json::json!({
                "passed": false,
                "failures": ["3 element(s) with scaled Jacobian ≤ 0 or degenerate"],
                "warnings": ["LV: mean thickness change 60 %"],
                "quality": { "all": { "min_scaled_jacobian": -0.2, "mean_scaled_jacobian": 0.8, "n_nonpositive": 3, "max_skew": null } },
                "annulus": { "diameter_mm": 24.5 }
            }),
        );
        write(
            &r.join("ca_mesh"),
            "ca_mesh.json",
            serde_json::json!({
                "ca_volume_mm3": 12.5,
                "n_nonpositive_jacobian": 0,
                "dropped_pieces": [
                    { "index": 1, "volume_mm3": 2.25, "work_voxels": 53, "centroid_ras_mm": [1.0, 2.0, 3.0], "reasons": ["remeshed: 3 self-intersecting faces"] },
                    { "index": 4, "volume_mm3": 1.5, "work_voxels": 35, "centroid_ras_mm": [4.0, 5.0, 6.0], "reasons": [] }
                ]
            }),
        );
        write(
            &r.join("ca_segment"),
            "ca_segment.json",
            serde_json::json!({
                "warnings": ["a bright region of 7.8 cm³ at RAS (17, -20, 43) mm … was left out"]
            }),
        );
        let s = StudyInput {
            id: "s1".into(),
            ct: r.join("ct.nii.gz"),
            truth: None,
            patient: None,
            phase: None,
            stages: vec![
                done("qc", r),
                StageInput {
                    duration_s: None,
                    ..done("ca_segment", r)
                },
                done("ca_mesh", r),
                StageInput {
                    stage: "deck".into(),
                    state: StageState::Failed {
                        error: "mesh failed QC".into(),
                    },
                    duration_s: Some(0.1),
                },
                StageInput {
                    stage: "fea_check".into(),
                    state: StageState::Failed {
                        error: "ccx exit code 201".into(),
                    },
                    duration_s: None,
                },
            ],
        };
        let f = collect(&s, &ChamferOptions::default());
        assert_eq!(f.status, StudyStatus::Failed);
        assert_eq!(f.fea, Fea::Failed);
        assert_eq!(f.inverted, Some(3));
        assert_eq!(f.min_scaled_jacobian, Some(-0.2));
        assert_eq!(f.max_skew, None, "null (NaN) reads as missing");
        assert_eq!(f.ca_volume_mm3, Some(12.5));
        assert_eq!(f.annulus_mm, Some(24.5));
        assert_eq!(f.total_s, Some(3.1));
        let red: Vec<&str> = f
            .flags
            .iter()
            .filter(|g| g.level == Level::Error)
            .map(|g| g.text.as_str())
            .collect();
        assert!(
            red.iter()
                .any(|t| t.contains("QC gate failed: 3 element(s)")),
            "{red:?}"
        );
        assert!(
            red.iter()
                .any(|t| t.contains("fea_check failed: ccx exit code 201")),
            "{red:?}"
        );
        assert!(
            f.flags
                .iter()
                .any(|g| g.level == Level::Warning && g.text.contains("thickness"))
        );
        // Dropped calcium pieces: a warning (⚠) with their count and total volume.
        assert!(
            f.flags.iter().any(|g| g.level == Level::Warning
                && g.text.contains("2 piece(s), 3.8 mm³ in total, left out")),
            "{:?}",
            f.flags
        );
        // What ca_segment left out as too large for calcium: a warning.
        assert!(
            f.flags.iter().any(|g| g.level == Level::Warning
                && g.text.starts_with("ca_segment: a bright region of 7.8 cm³")),
            "{:?}",
            f.flags
        );
        // Red first.
        assert_eq!(f.flags[0].level, Level::Error);
    }

    #[test]
    fn each_deck_variant_outside_its_sizing_range_is_flagged() {
        let d = tempfile::tempdir().expect("tmp");
        let r = d.path();
        let deck = |in_range: bool, size: f64| {
            serde_json::json!({
                "sizing_in_range": in_range,
                "sizing_range_mm": [23.0, 26.0],
                "device": { "size_mm": size }
            })
        };
        write(&r.join("deck"), "deck.json", deck(true, 26.0));
        write(&r.join("deck/d3-p1"), "deck.json", deck(false, 29.0));
        let s = StudyInput {
            id: "s3".into(),
            ct: r.join("ct.nii.gz"),
            truth: None,
            patient: None,
            phase: None,
            stages: vec![done("deck", r), done("deck/d3-p1", r)],
        };
        let f = collect(&s, &ChamferOptions::default());
        let amber: Vec<&str> = f
            .flags
            .iter()
            .filter(|g| g.level == Level::Warning)
            .map(|g| g.text.as_str())
            .collect();
        assert_eq!(
            amber,
            ["annulus outside the 29 mm device's sizing range [23.0,26.0] mm (deck variant d3-p1)"]
        );
    }

    #[test]
    fn a_pending_study_is_not_failed_and_missing_outputs_are_warnings() {
        let d = tempfile::tempdir().expect("tmp");
        let s = StudyInput {
            id: "s2".into(),
            ct: d.path().join("ct.nii.gz"),
            truth: None,
            patient: None,
            phase: None,
            stages: vec![
                done("qc", d.path()),
                StageInput {
                    stage: "deck".into(),
                    state: StageState::Pending {
                        reason: "missing".into(),
                    },
                    duration_s: None,
                },
            ],
        };
        let f = collect(&s, &ChamferOptions::default());
        assert_eq!(f.status, StudyStatus::Pending);
        assert!(
            f.flags
                .iter()
                .any(|g| g.level == Level::Warning && g.text.contains("qc.json")),
            "{:?}",
            f.flags
        );
        assert!(f.flags.iter().all(|g| g.level != Level::Error));
    }
}
