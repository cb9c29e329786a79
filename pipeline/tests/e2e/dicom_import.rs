//! `pipeline dicom ls` and `pipeline cohort import` on a DICOM tree of two patients (one with a
//! scout, a calcium score and six CTA phases, one with a scout and a CTA), written by
//! `tavr_volume::dicom::write`; the imported cohorts validate and `run --only load` reads the
//! chosen series.

use std::path::Path;

use tavr_volume::Affine;
use tavr_volume::dicom::write::{SeriesTags, write_series};

use crate::util::{json, run};

const N: [usize; 3] = [12, 10, 6];

fn data() -> Vec<f32> {
    (0..N[0] * N[1] * N[2])
        .map(|i| ((i as f32 * 3.1).sin() * 500.0).round())
        .collect()
}

fn affine(step: f64) -> Affine {
    Affine::from_rows([
        [-0.7, 0.0, 0.0, 90.0],
        [0.0, -0.7, 0.0, 110.0],
        [0.0, 0.0, step, -30.0],
    ])
}

fn series(dir: &Path, t: SeriesTags, slices: usize, step: f64) {
    let d = data();
    write_series(
        dir,
        [N[0], N[1], slices],
        &d[..N[0] * N[1] * slices],
        &affine(step),
        &t,
    )
    .expect("write series");
}

fn tags(patient: &str, uid: &str, number: i64, desc: &str) -> SeriesTags {
    let study = if patient == "P001" { "1.9.1" } else { "1.9.2" };
    SeriesTags {
        series_description: desc.to_owned(),
        study_description: "Cardiac^TAVI".to_owned(),
        ..SeriesTags::new(patient, study, uid, number)
    }
}

/// The tree: `P001/` (scout, calcium score at 75 %, CTA phases 0/20/40/70/80 % in the
/// standard tag and 75 % in the description only, all six phases in one folder) and
/// `B2/` (PatientID `B 002/x`: scout, CTA with a ContrastBolusAgent and no phase).
fn tree(root: &Path) {
    let scout = |p: &str, uid: &str| SeriesTags {
        image_type: vec!["ORIGINAL".into(), "PRIMARY".into(), "LOCALIZER".into()],
        ..tags(p, uid, 1, "Topogram 0.6 T20f")
    };
    series(&root.join("P001/scout"), scout("P001", "1.9.1.1"), 2, 1.0);
    let ca = SeriesTags {
        phase_percent: Some(75.0),
        slice_thickness_mm: Some(3.0),
        ..tags("P001", "1.9.1.2", 2, "CaScore 3.0 Qr36")
    };
    series(&root.join("P001/cascore"), ca, 6, 3.0);
    for (k, p) in [0.0, 20.0, 40.0, 70.0, 80.0].iter().enumerate() {
        let t = SeriesTags {
            phase_percent: Some(*p),
            slice_thickness_mm: Some(0.75),
            ..tags(
                "P001",
                &format!("1.9.1.{}", 10 + k),
                10 + k as i64,
                "CTA 0.75 Bv36",
            )
        };
        series(&root.join("P001/cta"), t, 6, 0.75);
    }
    let t = SeriesTags {
        slice_thickness_mm: Some(0.75),
        ..tags("P001", "1.9.1.15", 15, "CTA 0.75 Bv36 75%")
    };
    series(&root.join("P001/cta"), t, 6, 0.75);
    series(&root.join("B2/scout"), scout("B 002/x", "1.9.2.1"), 2, 1.0);
    let t = SeriesTags {
        contrast_agent: Some("Omnipaque 350".into()),
        ..tags("B 002/x", "1.9.2.3", 3, "Thorax 1.0")
    };
    series(&root.join("B2/thorax"), t, 6, 1.0);
}

/// `pipeline cohort import DIR --out OUT EXTRA…`: (exit code, the file's text, stderr).
fn import(dir: &str, out: &Path, extra: &[&str]) -> (i32, String, String) {
    let mut args = vec![
        "cohort",
        "import",
        dir,
        "--out",
        out.to_str().expect("utf8"),
    ];
    args.extend_from_slice(extra);
    let (code, _, err) = run(&args);
    (code, std::fs::read_to_string(out).unwrap_or_default(), err)
}

fn studies(cohort: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(cohort).expect("cohort");
    let v: serde_json::Value = serde_yaml_ng::from_str(&text).expect("yaml");
    v["studies"].as_array().expect("studies").clone()
}

#[test]
fn dicom_ls_and_cohort_import_choose_the_cta() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path().join("dicom");
    tree(&root);
    let dir = root.to_str().expect("utf8");

    // ---- dicom ls ----
    let (code, out, err) = run(&["dicom", "ls", dir, "--json"]);
    assert_eq!(code, 0, "{err}");
    let ls: serde_json::Value = serde_json::from_str(&out).expect("json");
    let all = ls["series"].as_array().expect("series");
    assert_eq!(all.len(), 10, "{out}");
    assert_eq!(ls["unreadable"], serde_json::json!([]));
    let find = |uid: &str| {
        all.iter()
            .find(|s| s["series_instance_uid"] == uid)
            .unwrap_or_else(|| panic!("{uid} in {out}"))
            .clone()
    };
    let s = find("1.9.1.15");
    assert_eq!(s["patient_id"], "P001");
    assert_eq!(s["patient_name"], "P001^TEST");
    assert_eq!(s["study_instance_uid"], "1.9.1");
    assert_eq!(s["study_description"], "Cardiac^TAVI");
    assert_eq!(s["study_date"], "20260101");
    assert_eq!(s["series_number"], 15);
    assert_eq!(s["series_description"], "CTA 0.75 Bv36 75%");
    assert_eq!(s["phase"]["percent"], 75.0);
    assert_eq!(s["phase"]["source"], "series_description");
    assert_eq!(s["slices"], 6);
    assert_eq!(s["pixel_spacing_mm"], serde_json::json!([0.7, 0.7]));
    assert_eq!(s["slice_step_mm"], 0.75);
    assert_eq!(s["orientation"], "LPS");
    assert_eq!(s["plane"], "axial");
    assert_eq!(s["tilt_deg"], 0.0);
    assert_eq!(s["modality"], "CT");
    assert_eq!(
        s["transfer_syntaxes"],
        serde_json::json!(["1.2.840.10008.1.2.1"])
    );
    assert_eq!(s["readable"], true);
    assert_eq!(s["problems"], serde_json::json!([]));
    assert_eq!(find("1.9.1.12")["phase"]["source"], "nominal_percentage");
    assert_eq!(find("1.9.1.1")["image_type"][2], "LOCALIZER");
    assert_eq!(find("1.9.2.3")["contrast_agent"], "Omnipaque 350");
    let (code, table, err) = run(&["dicom", "ls", dir]);
    assert_eq!(code, 0, "{err}");
    assert!(table.starts_with("PATIENT"), "{table}");
    let row = table
        .lines()
        .find(|l| l.contains("CTA 0.75 Bv36 75%"))
        .expect("row");
    for cell in [
        "P001 (P001^TEST)",
        "20260101",
        "75 %",
        "0.7×0.7",
        "0.75",
        "LPS axial",
        "explicit LE",
        "CT",
        "ok",
    ] {
        assert!(row.contains(cell), "{cell:?} in {row:?}");
    }
    assert!(table.contains("10 series (10 readable CT)"), "{table}");

    // ---- cohort import, best phase ----
    let best = tmp.path().join("best.yaml");
    let (code, text, err) = import(dir, &best, &[]);
    assert_eq!(code, 0, "{err}");
    let st = studies(&best);
    assert_eq!(st.len(), 2, "{text}");
    assert_eq!(st[0]["id"], "B_002_x", "{text}");
    assert_eq!(st[0]["series"], "1.9.2.3");
    assert_eq!(st[0]["ct"], "dicom/B2/thorax");
    assert!(st[0].get("phase").is_none());
    assert_eq!(st[1]["id"], "P001");
    assert_eq!(st[1]["series"], "1.9.1.15", "{text}");
    assert_eq!(st[1]["ct"], "dicom/P001/cta");
    assert_eq!(st[1]["phase"], 75);
    for line in [
        "# P001: chosen series 15 \"CTA 0.75 Bv36 75%\" (1.9.1.15): best of 7 candidates",
        "# skipped: series 1 \"Topogram 0.6 T20f\" (1.9.1.1): a localizer (ImageType LOCALIZER)",
        "# skipped: series 2 \"CaScore 3.0 Qr36\" (1.9.1.2): lost to the chosen series on contrast evidence",
        "# skipped: series 13 \"CTA 0.75 Bv36\" (1.9.1.13): lost to the chosen series on phase nearer 75 %",
        "# B_002_x: chosen series 3 \"Thorax 1.0\" (1.9.2.3): the only candidate",
    ] {
        assert!(text.contains(line), "{line:?} in\n{text}");
    }
    let (code, _, err) = run(&["validate", best.to_str().expect("utf8")]);
    assert_eq!(code, 0, "{err}\n{text}");

    // ---- one study per phase ----
    let phases = tmp.path().join("phases.yaml");
    let (code, text, err) = import(dir, &phases, &["--phases", "all"]);
    assert_eq!(code, 0, "{err}");
    let ids: Vec<String> = studies(&phases)
        .iter()
        .map(|s| s["id"].as_str().expect("id").to_owned())
        .collect();
    assert_eq!(
        ids,
        [
            "B_002_x", "P001-p0", "P001-p20", "P001-p40", "P001-p70", "P001-p75", "P001-p80"
        ],
        "{text}"
    );
    // Each phase names its patient (the report's cardiac cycle); the study without phases
    // names none.
    let patients: Vec<Option<String>> = studies(&phases)
        .iter()
        .map(|s| s["patient"].as_str().map(str::to_owned))
        .collect();
    let mut want = vec![Some("P001".to_owned()); 6];
    want.insert(0, None);
    assert_eq!(patients, want, "{text}");
    assert!(
        text.contains("series 2 \"CaScore 3.0 Qr36\" (1.9.1.2): less contrast evidence"),
        "{text}"
    );
    let (code, _, err) = run(&["validate", phases.to_str().expect("utf8")]);
    assert_eq!(code, 0, "{err}\n{text}");
    // `run` reads each phase's series (load only: the slabs are 6 slices of noise).
    let (code, out, err) = run(&[
        "run",
        phases.to_str().expect("utf8"),
        "--only",
        "load",
        "-q",
        "--no-report",
    ]);
    assert_eq!(code, 0, "{out}\n{err}");
    let vol = json(&tmp.path().join("work/studies/P001-p40/load/volume.json"));
    assert_eq!(vol["dicom"]["series_number"], 12);
    let vol = json(&tmp.path().join("work/studies/P001-p75/load/volume.json"));
    assert_eq!(vol["dicom"]["series_number"], 15);

    // ---- one given phase; a study choosing by `phase:` alone ----
    let p40 = tmp.path().join("p40.yaml");
    let (code, text, err) = import(dir, &p40, &["--phases", "40", "--ids", "index"]);
    assert_eq!(code, 0, "{err}");
    let st = studies(&p40);
    assert_eq!(st.len(), 1, "{text}");
    assert_eq!(
        (st[0]["id"].as_str(), st[0]["series"].as_str()),
        (Some("p002"), Some("1.9.1.12"))
    );
    assert!(
        text.contains("# patient #2: 8 series") && !text.contains("# patient P001"),
        "--ids index writes no PatientID in the comments:\n{text}"
    );
    assert!(text.contains("no study: no series qualifies"), "{text}");
    // The same folder, chosen by `phase:` only.
    let by_phase = tmp.path().join("by_phase.yaml");
    std::fs::write(
        &by_phase,
        "cohort: ph\nwork_dir: work2\nstudies:\n  - { id: a, ct: dicom/P001/cta, phase: 80 }\n  - { id: b, ct: dicom/P001/cta, phase: 50 }\n",
    )
    .expect("write");
    let (code, _, err) = run(&["validate", by_phase.to_str().expect("utf8")]);
    assert_ne!(code, 0);
    assert!(
        err.contains("no CT series at phase 50 %") && err.contains("phase 80 %"),
        "{err}"
    );
    // Refuses to overwrite.
    let (code, _, err) = import(dir, &best, &[]);
    assert_eq!(code, 96, "{err}");
}
