//! The cohort quality-control report: what a reviewer opens first.
//!
//! [`write_report`] takes what the orchestrator knows about each study × stage (done with its
//! output directory, failed with the error, skipped, pending) and writes one HTML page:
//!
//! - a sortable cohort table, one row per study: status, time per stage, Chamfer distance to
//!   the ground truth when the study has one, min scaled Jacobian, inverted elements,
//!   calcification volume, annulus diameter, the `fea_check` verdict;
//! - plots as SVG images (per-study quality metrics, time per stage, annulus diameters, and
//!   the Abaqus analyses' metrics when there are any);
//! - a section per study with its export pictures, its flags (failed gates and failed stages
//!   in red, warnings in amber) and each stage's status, time and error.
//!
//! Images go into `<name>_files/` beside the page (store pictures are hard-linked when the
//! file system allows, so a big cohort costs no copies), or into the page itself as data URIs
//! with [`ReportOptions::embed`]. A small script in the page sorts the table and, once the page
//! has loaded, counts images that failed to load: a banner names them, and `<body>` carries
//! `data-images` / `data-broken-images` for automated checks.
//!
//! The outputs read, per stage directory (the layout documented in `pipeline/COHORT.md`):
//! `heart/heart.vtu` (Chamfer distance), `heart/heart.json` (warnings), `export/export.json`
//! and its PNGs, `qc/qc.json`, `ca_mesh/ca_mesh.json`, `deck/deck.json`,
//! `fea_check/summary.json`, and the Abaqus metrics `<work_dir>/abaqus/<study>/**/tavr_metrics.json`
//! ([`abaqus`]). They are read as loose JSON (a missing or renamed field shows as
//! "—" instead of failing the report; NaN statistics are stored as `null`).

pub mod abaqus;
pub mod chamfer;
pub mod cycle;
mod facts;
mod html;
mod plots;

use std::path::{Path, PathBuf};

pub use facts::{Flag, Level, StudyFacts, StudyStatus};

/// What the orchestrator knows about the cohort.
#[derive(Debug, Clone)]
pub struct CohortInput {
    /// Cohort name.
    pub cohort: String,
    /// When the report was made (UTC, RFC 3339).
    pub generated: String,
    /// The run the report belongs to (`runs/<id>`), shown in the header.
    pub run: Option<String>,
    /// The work directory (shown, and used for relative paths in the page).
    pub work_dir: PathBuf,
    /// Stage ids in pipeline order (the table's time columns).
    pub stages: Vec<String>,
    /// Planner notes (e.g. stages left out because the cohort has no `model:`).
    pub notes: Vec<String>,
    /// Studies in cohort order.
    pub studies: Vec<StudyInput>,
}

/// One study.
#[derive(Debug, Clone)]
pub struct StudyInput {
    /// Study id.
    pub id: String,
    /// Source CT.
    pub ct: PathBuf,
    /// Ground-truth mesh (`.vtu` with named components), if the study has one.
    pub truth: Option<PathBuf>,
    /// The patient whose cardiac phase this study is (cohort `patient:`), and the phase
    /// (percent of the R-R interval, cohort `phase:`): studies of one patient at two or more
    /// phases make a cardiac cycle ([`cycle`]).
    pub patient: Option<String>,
    pub phase: Option<f64>,
    /// One entry per planned stage, in pipeline order.
    pub stages: Vec<StageInput>,
}

impl StudyInput {
    /// The output directory of `stage` when it is done.
    pub fn done_dir(&self, stage: &str) -> Option<&Path> {
        self.stages
            .iter()
            .find(|st| st.stage == stage)
            .and_then(|st| match &st.state {
                StageState::Done { dir } => Some(dir.as_path()),
                _ => None,
            })
    }
}

/// One study × stage.
#[derive(Debug, Clone)]
pub struct StageInput {
    /// Stage id.
    pub stage: String,
    /// Where it stands.
    pub state: StageState,
    /// Wall time of the attempt that made the current state, if recorded.
    pub duration_s: Option<f64>,
}

/// Where a study × stage stands.
#[derive(Debug, Clone, PartialEq)]
pub enum StageState {
    /// Done; its outputs are in `dir`.
    Done { dir: PathBuf },
    /// The last attempt failed (or the job cannot run).
    Failed { error: String },
    /// Not run because an upstream stage failed.
    Skipped { reason: String },
    /// Not run yet.
    Pending { reason: String },
}

/// Report options.
#[derive(Debug, Clone, Default)]
pub struct ReportOptions {
    /// Put every image into the page as a data URI (one file to mail) instead of beside it.
    pub embed: bool,
    /// Sampling of the Chamfer distance.
    pub chamfer: chamfer::ChamferOptions,
}

/// What [`write_report`] wrote.
#[derive(Debug, Clone)]
pub struct ReportOutcome {
    /// The page.
    pub html: PathBuf,
    /// The image folder beside it (`None` with `embed`).
    pub files_dir: Option<PathBuf>,
    /// Studies, and those the table flags (a red ✖ or an amber ⚠: `StudyFacts::is_flagged`).
    pub studies: usize,
    pub flagged: usize,
    /// `<img>` elements in the page.
    pub images: usize,
    /// Per patient with several phases ([`cycle`]): the patient, its ParaView series
    /// (`.pvd`) when written, and why not or which phases it leaves out.
    pub cycles: Vec<(String, Option<PathBuf>, Vec<String>)>,
}

/// Errors of the report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("failed to write `{path}`")]
    Write {
        path: PathBuf,
        #[source]
        err: std::io::Error,
    },
    #[error("failed to read `{path}`")]
    Read {
        path: PathBuf,
        #[source]
        err: std::io::Error,
    },
    #[error("failed to write `{path}`")]
    WriteMesh {
        path: PathBuf,
        #[source]
        err: tavr_mesh::vtu::VtuError,
    },
    #[error("failed to draw plot `{name}`: {message}")]
    Plot { name: String, message: String },
}

/// Where the page's images go, and how the page refers to them.
pub(crate) struct Assets {
    /// `Some((dir, dir name as the page refers to it))` unless embedding.
    beside: Option<(PathBuf, String)>,
    pub(crate) images: usize,
}

impl Assets {
    /// Places bytes (a plot) under `rel` and returns the `src` for the page.
    pub(crate) fn put_bytes(
        &mut self,
        rel: &str,
        bytes: &[u8],
        mime: &str,
    ) -> Result<String, ReportError> {
        self.images += 1;
        match &self.beside {
            None => Ok(data_uri(bytes, mime)),
            Some((dir, name)) => {
                let path = dir.join(rel);
                write_file(&path, bytes)?;
                Ok(format!("{name}/{rel}"))
            }
        }
    }

    /// Places a file (a store picture) under `rel` and returns the `src` for the page.
    pub(crate) fn put_file(
        &mut self,
        rel: &str,
        src: &Path,
        mime: &str,
    ) -> Result<String, ReportError> {
        match &self.beside {
            None => {
                let bytes = std::fs::read(src).map_err(|err| ReportError::Read {
                    path: src.to_path_buf(),
                    err,
                })?;
                self.put_bytes(rel, &bytes, mime)
            }
            Some((dir, name)) => {
                self.images += 1;
                let path = dir.join(rel);
                mkdir_parent(&path)?;
                // Store files are immutable once published, so a hard link is a safe copy.
                if std::fs::hard_link(src, &path).is_err() {
                    std::fs::copy(src, &path).map_err(|err| ReportError::Write {
                        path: path.clone(),
                        err,
                    })?;
                }
                Ok(format!("{name}/{rel}"))
            }
        }
    }
}

fn data_uri(bytes: &[u8], mime: &str) -> String {
    use base64::Engine as _;
    format!(
        "data:{mime};base64,{}",
        base64::engine::general_purpose::STANDARD.encode(bytes)
    )
}

fn mkdir_parent(path: &Path) -> Result<(), ReportError> {
    if let Some(p) = path.parent() {
        std::fs::create_dir_all(p).map_err(|err| ReportError::Write {
            path: p.to_path_buf(),
            err,
        })?;
    }
    Ok(())
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ReportError> {
    mkdir_parent(path)?;
    tavr_mesh::fsutil::atomic_write(path, bytes).map_err(|err| ReportError::Write {
        path: path.to_path_buf(),
        err,
    })
}

/// Writes the report page `out_html` (and, unless embedding, `<stem>_files/` beside it).
/// The page is written last and atomically; an earlier `<stem>_files/` is replaced.
pub fn write_report(
    input: &CohortInput,
    out_html: &Path,
    opts: &ReportOptions,
) -> Result<ReportOutcome, ReportError> {
    let facts: Vec<StudyFacts> = {
        use rayon::prelude::*;
        input
            .studies
            .par_iter()
            .map(|s| {
                let mut f = facts::collect(s, &opts.chamfer);
                let mut warnings = Vec::new();
                f.abaqus = abaqus::read_jobs(&input.work_dir, &s.id, &mut warnings);
                f.flags.extend(warnings.into_iter().map(|text| Flag {
                    level: Level::Warning,
                    text,
                }));
                f.flags.sort_by_key(|g| g.level);
                f
            })
            .collect()
    };
    let stem = out_html
        .file_stem()
        .map_or_else(|| "report".into(), |s| s.to_string_lossy().into_owned());
    let beside = (!opts.embed).then(|| {
        let name = format!("{stem}_files");
        (out_html.with_file_name(&name), name)
    });
    if let Some((dir, _)) = &beside
        && dir.exists()
    {
        std::fs::remove_dir_all(dir).map_err(|err| ReportError::Write {
            path: dir.clone(),
            err,
        })?;
    }
    let files_dir = beside.as_ref().map(|(d, _)| d.clone());
    let mut assets = Assets { beside, images: 0 };
    let plots = plots::cohort_plots(input, &facts, &mut assets)?;
    let cycles = cycle::patient_cycles(input, &mut assets)?;
    let page = html::page(input, &facts, &plots, &cycles, &mut assets, opts.embed)?;
    write_file(out_html, page.as_bytes())?;
    Ok(ReportOutcome {
        html: out_html.to_path_buf(),
        files_dir,
        studies: facts.len(),
        flagged: facts.iter().filter(|f| f.is_flagged()).count(),
        images: assets.images,
        cycles: cycles
            .into_iter()
            .map(|c| (c.patient, c.pvd.map(|p| p.1), c.problems))
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn json(dir: &Path, file: &str, v: serde_json::Value) {
        std::fs::create_dir_all(dir).expect("mkdir");
        std::fs::write(dir.join(file), serde_json::to_vec(&v).expect("json")).expect("write");
    }

    /// Two studies: one clean with a picture, one whose QC found inverted elements and whose
    /// fea_check failed, with a hostile error text.
    fn cohort(root: &Path) -> CohortInput {
        let good = root.join("good");
        json(
            &good.join("qc"),
            "qc.json",
            serde_json::json!({ "passed": true, "failures": [], "warnings": [],
            "quality": { "all": { "min_scaled_jacobian": 0.41, "mean_scaled_jacobian": 0.9, "n_nonpositive": 0, "max_skew": 0.5 } },
            "annulus": { "diameter_mm": 23.1 } }),
        );
        json(
            &good.join("export"),
            "export.json",
            serde_json::json!({ "pictures": [["axial", "axial.png"]], "mesh": "mesh.vtu" }),
        );
        image::RgbImage::from_pixel(40, 40, image::Rgb([90, 90, 90]))
            .save(good.join("export/axial.png"))
            .expect("png");
        let bad = root.join("bad");
        json(
            &bad.join("qc"),
            "qc.json",
            serde_json::json!({ "passed": false,
            "failures": ["2 element(s) with scaled Jacobian ≤ 0 or degenerate"], "warnings": [],
            "quality": { "all": { "min_scaled_jacobian": -0.3, "mean_scaled_jacobian": 0.7, "n_nonpositive": 2, "max_skew": null } },
            "annulus": { "diameter_mm": 27.9 } }),
        );
        let done = |d: &Path, s: &str| StageInput {
            stage: s.into(),
            state: StageState::Done { dir: d.join(s) },
            duration_s: Some(0.25),
        };
        CohortInput {
            cohort: "unit".into(),
            generated: "2026-01-01T00:00:00Z".into(),
            run: Some("20260101T000000Z-1".into()),
            work_dir: root.to_path_buf(),
            stages: vec!["qc".into(), "export".into(), "fea_check".into()],
            notes: vec![],
            studies: vec![
                StudyInput {
                    id: "good".into(),
                    ct: root.join("good.nii.gz"),
                    truth: None,
                    patient: None,
                    phase: None,
                    stages: vec![done(&good, "qc"), done(&good, "export")],
                },
                StudyInput {
                    id: "bad".into(),
                    ct: root.join("bad.nii.gz"),
                    truth: None,
                    patient: None,
                    phase: None,
                    stages: vec![
                        done(&bad, "qc"),
                        StageInput {
                            stage: "fea_check".into(),
                            state: StageState::Failed {
                                error: "<script>alert(1)</script> ccx exit code 201".into(),
                            },
                            duration_s: Some(3.0),
                        },
                    ],
                },
            ],
        }
    }

    #[test]
    fn flagged_counts_every_study_the_table_marks_and_the_header_names_the_run() {
        let d = tempfile::tempdir().expect("tmp");
        let input = cohort(d.path());
        // The good study gets a QC warning only: an amber ⚠ in its row, so it is flagged too.
        json(
            &d.path().join("good/qc"),
            "qc.json",
            serde_json::json!({ "passed": true, "failures": [], "warnings": ["LEAFLET1 thickness changed by 60 %"],
            "quality": { "all": { "min_scaled_jacobian": 0.41, "mean_scaled_jacobian": 0.9, "n_nonpositive": 0, "max_skew": 0.5 } },
            "annulus": { "diameter_mm": 23.1 } }),
        );
        let out = d.path().join("run/report.html");
        let r = write_report(&input, &out, &ReportOptions::default()).expect("report");
        let html = std::fs::read_to_string(&out).expect("read");
        assert_eq!((r.studies, r.flagged), (2, 2), "{html}");
        assert!(
            html.contains(r#"<span class="warning">1 ⚠</span>"#),
            "{html}"
        );
        assert!(html.contains("2 flagged</span> (1 ✖, 1 ⚠ only)"), "{html}");
        assert!(
            html.contains(r#"run <code class="run">20260101T000000Z-1</code>"#),
            "{html}"
        );
    }

    #[test]
    fn page_flags_inverted_elements_and_failed_fea_check_in_red() {
        let d = tempfile::tempdir().expect("tmp");
        let input = cohort(d.path());
        let out = d.path().join("run/report.html");
        let r = write_report(&input, &out, &ReportOptions::default()).expect("report");
        assert_eq!((r.studies, r.flagged), (2, 1));
        let html = std::fs::read_to_string(&out).expect("read");
        // The bad study's section and table row are red, with the reasons spelled out.
        assert!(
            html.contains(r#"<section class="study failed flagged" id="study-bad">"#),
            "{html}"
        );
        assert!(html.contains(r#"<tr class="failed flagged">"#));
        assert!(html.contains(
            r#"<li class="error">QC gate failed: 2 element(s) with scaled Jacobian ≤ 0"#
        ));
        assert!(
            html.contains(r#"<td class="bad" data-v="2">2</td>"#),
            "inverted count cell is red"
        );
        assert!(
            html.contains(r#"<td class="bad" data-v="0">FAILED</td>"#),
            "fea_check cell is red"
        );
        assert!(html.contains(r#"<section class="study done" id="study-good">"#));
        // Error text is escaped, never markup.
        assert!(!html.contains("<script>alert"), "unescaped error text");
        assert!(html.contains("&lt;script&gt;alert(1)"));
        // Images beside the page: 4 histograms (no Chamfer one without truth), the timing plot
        // and the one picture.
        assert_eq!(r.images, 6);
        let files = d.path().join("run/report_files");
        assert!(files.join("good/axial.png").is_file());
        for p in [
            "min_jacobian",
            "mean_jacobian",
            "max_skew",
            "annulus",
            "timing",
        ] {
            assert!(files.join(format!("plots/{p}.svg")).is_file(), "{p}");
            assert!(
                html.contains(&format!("src=\"report_files/plots/{p}.svg\"")),
                "{p}"
            );
        }
        assert!(html.contains(r#"src="report_files/good/axial.png""#));
        // Embedded: one file, every image a data URI.
        let one = d.path().join("one.html");
        write_report(
            &input,
            &one,
            &ReportOptions {
                embed: true,
                ..Default::default()
            },
        )
        .expect("report");
        let html = std::fs::read_to_string(&one).expect("read");
        assert!(!d.path().join("one_files").exists());
        assert_eq!(
            html.matches("src=\"data:image/").count(),
            6,
            "5 plots + 1 picture"
        );
    }

    #[test]
    fn abaqus_metrics_are_listed_plotted_and_a_dynamic_run_is_flagged() {
        let d = tempfile::tempdir().expect("tmp");
        let input = cohort(d.path());
        json(
            &d.path().join("abaqus/good"),
            abaqus::METRICS_JSON,
            serde_json::json!({ "format": 1, "ke_ie_ratio_max": 0.32, "ke_ie_ratio_final": 0.01,
            "frame_radial_force_n": 38.25, "paravalvular_gap_area_mm2": 4.5 }),
        );
        let out = d.path().join("run/report.html");
        let r = write_report(&input, &out, &ReportOptions::default()).expect("report");
        let html = std::fs::read_to_string(&out).expect("read");
        assert_eq!(
            r.flagged, 2,
            "the good study is flagged for its kinetic energy"
        );
        assert!(html.contains("kinetic energy reached 32 % of the internal energy"));
        assert!(html.contains("<td>38.250</td>"), "{html}");
        let files = d.path().join("run/report_files/plots");
        for p in [
            "ke_ie_ratio_max",
            "ke_ie_ratio_final",
            "frame_radial_force_n",
            "paravalvular_gap_area_mm2",
        ] {
            assert!(files.join(format!("{p}.svg")).is_file(), "{p}");
        }
        assert!(!files.join("max_contact_pressure_lvot_mpa.svg").exists());
    }
}
