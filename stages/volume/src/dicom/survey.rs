//! What a DICOM tree holds, one entry per series, from the headers only (no pixel data is
//! decoded): the facts people choose a series by and what [`super::read_series`] would refuse.
//! `pipeline dicom ls` prints it; `pipeline cohort import` chooses series from it.
//!
//! Unlike [`super::read_series`], which stops at the first bad file, a survey goes on: a file
//! that is not readable DICOM is listed in [`Survey::unreadable`] (and, because
//! `read_series` refuses a directory holding such a file, as a problem of every series whose
//! folder holds it); a file whose header breaks a per-file rule is a problem of its series.
//! The same walk ([`super::list_files`]), header parser and per-file rules
//! ([`super::slice_headers`]) and series geometry rules ([`super::geometry::series_geometry`])
//! as `read_series` decide the problems, so an entry without problems is a series that
//! `read_series` reads when the `ct:` directory is [`SeriesSummary::dir`] and `series:` its
//! SeriesInstanceUID (pixel-data decoding aside, which only reading checks).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dicom_dictionary_std::tags;
use dicom_object::DefaultDicomObject;
use serde::{Deserialize, Serialize};

use super::attrs::{lenient_f64, lenient_str};
use super::geometry::{self, SliceGeom};
use super::phase::{self, Phase};
use super::{SliceHeader, guarded, list_files, open_header_with};
use crate::error::ReadError;
use crate::options::ReadOptions;

/// One series of a tree.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeriesSummary {
    /// SeriesInstanceUID (0020,000E) (empty when the files have none).
    pub series_instance_uid: String,
    /// SeriesNumber (0020,0011).
    pub series_number: Option<i64>,
    /// SeriesDescription (0008,103E).
    pub series_description: String,
    /// Modality (0008,0060).
    pub modality: String,
    /// ImageType (0008,0008) values, e.g. `["ORIGINAL", "PRIMARY", "AXIAL"]` or
    /// `[…, "LOCALIZER"]` for a scout (PS3.3 C.8.2.1.1.1).
    pub image_type: Vec<String>,
    /// PatientID (0010,0020).
    pub patient_id: String,
    /// PatientName (0010,0010), as stored (`FAMILY^GIVEN`).
    pub patient_name: String,
    /// StudyInstanceUID (0020,000D).
    pub study_instance_uid: String,
    /// StudyDescription (0008,1030).
    pub study_description: String,
    /// StudyDate (0008,0020), `YYYYMMDD` as stored.
    pub study_date: String,
    /// ContrastBolusAgent (0018,0010) (empty when absent).
    pub contrast_agent: String,
    /// The cardiac phase of the series' first file, and where it was read ([`phase`]).
    pub phase: Option<Phase>,
    /// Number of files.
    pub slices: usize,
    /// Rows (0028,0010) and Columns (0028,0011) of the first readable slice.
    pub rows: Option<usize>,
    pub columns: Option<usize>,
    /// PixelSpacing (0028,0030): between rows, between columns (mm).
    pub pixel_spacing_mm: Option<[f64; 2]>,
    /// Step between slices along the normal (mm): the mean step when the geometry rules pass,
    /// else the median distinct step.
    pub slice_step_mm: Option<f64>,
    /// SliceThickness (0018,0050) (mm).
    pub slice_thickness_mm: Option<f64>,
    /// Direction each voxel axis increases towards (`"LPS"`: columns to the patient's left,
    /// rows to posterior, slices to superior) ([`geometry::StackFacts`]).
    pub orientation: Option<String>,
    /// `axial`, `coronal`, `sagittal` or `oblique`.
    pub plane: Option<String>,
    /// Tilt of the stack measured from ImagePositionPatient (degrees; 0 = not tilted).
    pub tilt_deg: Option<f64>,
    /// GantryDetectorTilt (0018,1120) as stated by the scanner (degrees).
    pub gantry_detector_tilt_deg: Option<f64>,
    /// Transfer syntax UIDs of the files, sorted.
    pub transfer_syntaxes: Vec<String>,
    /// The deepest folder holding every file of the series (the `ct:` to use).
    pub dir: PathBuf,
    /// The files, in name order.
    pub files: Vec<PathBuf>,
    /// What `read_series` would refuse (empty: it reads the series).
    pub problems: Vec<String>,
    /// Facts worth knowing that refuse nothing (e.g. files disagreeing on the phase).
    pub notes: Vec<String>,
}

impl SeriesSummary {
    /// Whether `read_series` would read it (a CT series without problems).
    pub fn readable(&self) -> bool {
        self.problems.is_empty()
    }

    /// Whether ImageType (0008,0008) marks it a localizer (scout, topogram).
    pub fn is_localizer(&self) -> bool {
        self.image_type
            .iter()
            .any(|t| t.eq_ignore_ascii_case("LOCALIZER"))
    }
}

/// A file that is not readable DICOM (not Part 10, unparsable, unknown transfer syntax).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileProblem {
    pub path: PathBuf,
    pub problem: String,
}

/// Everything [`survey`] found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Survey {
    pub dir: PathBuf,
    /// Series ordered by patient, study, SeriesNumber, SeriesInstanceUID.
    pub series: Vec<SeriesSummary>,
    pub unreadable: Vec<FileProblem>,
}

/// Identification of one file, read leniently (absent or unreadable values are empty).
struct Ident {
    uid: String,
    number: Option<i64>,
    description: String,
    modality: String,
    image_type: Vec<String>,
    patient_id: String,
    patient_name: String,
    study_uid: String,
    study_description: String,
    study_date: String,
    contrast_agent: String,
    thickness: Option<f64>,
    detector_tilt: Option<f64>,
    phase: Option<Phase>,
    ts: String,
}

fn ident(obj: &DefaultDicomObject) -> Ident {
    let s = |tag| lenient_str(obj, tag).unwrap_or_default();
    let description = s(tags::SERIES_DESCRIPTION);
    Ident {
        uid: s(tags::SERIES_INSTANCE_UID),
        number: lenient_str(obj, tags::SERIES_NUMBER).and_then(|v| v.parse().ok()),
        phase: super::read_phase(obj, &description, None),
        description,
        modality: s(tags::MODALITY),
        image_type: s(tags::IMAGE_TYPE)
            .split('\\')
            .map(|v| v.trim().to_owned())
            .filter(|v| !v.is_empty())
            .collect(),
        patient_id: s(tags::PATIENT_ID),
        patient_name: s(tags::PATIENT_NAME),
        study_uid: s(tags::STUDY_INSTANCE_UID),
        study_description: s(tags::STUDY_DESCRIPTION),
        study_date: s(tags::STUDY_DATE),
        contrast_agent: s(tags::CONTRAST_BOLUS_AGENT),
        thickness: lenient_f64(obj, tags::SLICE_THICKNESS),
        detector_tilt: lenient_f64(obj, tags::GANTRY_DETECTOR_TILT),
        ts: obj.meta().transfer_syntax().to_owned(),
    }
}

/// One file: its identification and, when the per-file rules pass, its header.
struct Scanned {
    path: PathBuf,
    ident: Ident,
    /// One per slice (frame) of the file.
    header: Result<Vec<SliceHeader>, String>,
}

/// Surveys `dir` (recursively, the walk of [`super::read_series`]). Fails only when the
/// tree cannot be walked or holds no files; every per-file or per-series problem is recorded.
pub fn survey(dir: &Path, opts: &ReadOptions) -> Result<Survey, ReadError> {
    let files = list_files(dir)?;
    let mut unreadable = Vec::new();
    let mut groups: BTreeMap<String, Vec<Scanned>> = BTreeMap::new();
    for path in files {
        let opened = guarded(&path, || open_header_with(&path, opts.max_bytes, false));
        let (obj, ts_problem) = match opened {
            Ok((obj, _, ts_problem)) => (obj, ts_problem),
            Err(e) => {
                unreadable.push(FileProblem {
                    path: path.clone(),
                    problem: e.to_string(),
                });
                continue;
            }
        };
        let ident = ident(&obj);
        let header = match ts_problem {
            Some(e) => Err(e.to_string()),
            None => guarded(&path, || super::slice_headers(&obj, &path, opts))
                .map_err(|e| e.to_string()),
        };
        let mut ident = ident;
        if ident.phase.is_none()
            && let Ok(hs) = &header
        {
            // An enhanced file's phase is its frames' (functional groups).
            ident.phase = hs[0].phase;
        }
        groups.entry(ident.uid.clone()).or_default().push(Scanned {
            path,
            ident,
            header,
        });
    }
    // Files that the per-file rules refuse: reading any series of a folder holding one
    // fails at that file (read_series scans every file of its `ct:` folder first).
    let refused: Vec<FileProblem> = groups
        .values()
        .flatten()
        .filter_map(|f| {
            f.header.as_ref().err().map(|e| FileProblem {
                path: f.path.clone(),
                problem: e.clone(),
            })
        })
        .collect();
    let mut series: Vec<SeriesSummary> = groups
        .into_values()
        .map(|files| summarise(files, opts))
        .collect();
    for s in &mut series {
        let inside: Vec<&FileProblem> = unreadable
            .iter()
            .filter(|u| u.path.starts_with(&s.dir))
            .collect();
        if let Some(u) = inside.first() {
            s.problems.push(format!(
                "{} unreadable file(s) in its folder `{}`, so reading the folder is refused: {}",
                inside.len(),
                s.dir.display(),
                u.problem
            ));
        }
        let others: Vec<&FileProblem> = refused
            .iter()
            .filter(|r| r.path.starts_with(&s.dir) && !s.files.contains(&r.path))
            .collect();
        if let Some(r) = others.first() {
            s.problems.push(format!(
                "{} file(s) of other series in its folder `{}` are refused, so reading the folder is refused: {}",
                others.len(),
                s.dir.display(),
                r.problem
            ));
        }
    }
    series.sort_by(|a, b| {
        (
            &a.patient_id,
            &a.study_instance_uid,
            a.series_number,
            &a.series_instance_uid,
        )
            .cmp(&(
                &b.patient_id,
                &b.study_instance_uid,
                b.series_number,
                &b.series_instance_uid,
            ))
    });
    Ok(Survey {
        dir: dir.to_owned(),
        series,
        unreadable,
    })
}

/// The deepest folder holding all `files`.
fn common_dir(files: &[PathBuf]) -> PathBuf {
    let mut dir = files
        .first()
        .and_then(|f| f.parent())
        .map(Path::to_path_buf)
        .unwrap_or_default();
    while !files.iter().all(|f| f.starts_with(&dir)) {
        if !dir.pop() {
            break;
        }
    }
    dir
}

fn summarise(files: Vec<Scanned>, opts: &ReadOptions) -> SeriesSummary {
    let first = &files[0].ident;
    let paths: Vec<PathBuf> = files.iter().map(|f| f.path.clone()).collect();
    let dir = common_dir(&paths);
    let mut problems = Vec::new();
    let mut notes = Vec::new();
    let mut tss: Vec<String> = files.iter().map(|f| f.ident.ts.clone()).collect();
    tss.sort();
    tss.dedup();
    if let Some(f) = files.iter().find(|f| f.ident.modality != first.modality) {
        problems.push(format!(
            "`{}` has Modality (0008,0060) {:?}, but `{}` has {:?}: one series must share it",
            f.path.display(),
            f.ident.modality,
            files[0].path.display(),
            first.modality
        ));
    }
    let phases: Vec<Option<f64>> = files
        .iter()
        .map(|f| f.ident.phase.map(|p| p.percent))
        .collect();
    if phases.iter().any(|p| *p != phases[0]) {
        notes.push(format!(
            "the files disagree on the cardiac phase ({}); the first file's is shown",
            {
                let mut v: Vec<String> = phases
                    .iter()
                    .map(|p| p.map_or("none".to_owned(), phase::format_percent))
                    .collect();
                v.sort();
                v.dedup();
                v.join(", ")
            }
        ));
    }
    if first.uid.is_empty() {
        notes.push(
            "no SeriesInstanceUID (0020,000E): these files are read as one series".to_owned(),
        );
    }
    let is_ct = first.modality == "CT";
    if !is_ct {
        problems.push(format!(
            "Modality (0008,0060) {:?}: not CT, so not a candidate for `ct:`",
            first.modality
        ));
    }
    let mut headers = Vec::new();
    let mut failed = 0;
    for f in &files {
        match &f.header {
            Ok(h) => headers.push(h),
            Err(e) => {
                failed += 1;
                if failed <= 3 {
                    problems.push(e.clone());
                }
            }
        }
    }
    if failed > 3 {
        problems.push(format!("… and {} more file(s) refused", failed - 3));
    }
    let geoms: Vec<SliceGeom> = headers
        .iter()
        .flat_map(|hs| hs.iter())
        .filter(|_| is_ct)
        .map(|h| h.geom.clone())
        .collect();
    let facts = geometry::stack_facts(&geoms);
    let mut step = facts.as_ref().and_then(|f| f.median_step_mm);
    if is_ct && failed == 0 {
        match geometry::series_geometry(&dir, &geoms, opts.slice_tolerance_mm, opts.pixdim_range_mm)
        {
            Ok(g) => {
                step = Some(g.slice_step_mm);
                notes.extend(g.warnings);
                let g0 = &geoms[0];
                let bytes = (g0.rows as u64)
                    .saturating_mul(g0.columns as u64)
                    .saturating_mul(geoms.len() as u64)
                    .saturating_mul(4);
                if bytes > opts.max_bytes {
                    problems.push(
                        ReadError::TooLarge {
                            path: dir.clone(),
                            bytes,
                            cap: opts.max_bytes,
                        }
                        .to_string(),
                    );
                }
            }
            Err(e) => problems.push(e.to_string()),
        }
    }
    let g0 = geoms.first();
    SeriesSummary {
        series_instance_uid: first.uid.clone(),
        series_number: first.number,
        series_description: first.description.clone(),
        modality: first.modality.clone(),
        image_type: first.image_type.clone(),
        patient_id: first.patient_id.clone(),
        patient_name: first.patient_name.clone(),
        study_instance_uid: first.study_uid.clone(),
        study_description: first.study_description.clone(),
        study_date: first.study_date.clone(),
        contrast_agent: first.contrast_agent.clone(),
        phase: first.phase,
        slices: if is_ct && failed == 0 {
            geoms.len()
        } else {
            files.len()
        },
        rows: g0.map(|g| g.rows),
        columns: g0.map(|g| g.columns),
        pixel_spacing_mm: g0.map(|g| g.pixel_spacing),
        slice_step_mm: step,
        slice_thickness_mm: first.thickness,
        orientation: facts.as_ref().map(|f| f.axis_codes.clone()),
        plane: facts.as_ref().map(|f| f.plane.to_owned()),
        tilt_deg: facts.as_ref().and_then(|f| f.tilt_deg),
        gantry_detector_tilt_deg: first.detector_tilt,
        transfer_syntaxes: tss,
        dir,
        files: paths,
        problems,
        notes,
    }
}

/// The name dicom-rs gives a transfer syntax UID (`"JPEG 2000 Image Compression (Lossless
/// Only)"`), or `"unknown"`.
pub fn transfer_syntax_name(uid: &str) -> String {
    use dicom_encoding::TransferSyntaxIndex;
    dicom_transfer_syntax_registry::TransferSyntaxRegistry
        .get(uid)
        .map_or_else(|| "unknown".to_owned(), |ts| ts.name().to_owned())
}
