//! The public real cardiac CTA (TotalSegmentator test data, Apache-2.0; the fixture's NOTICE)
//! through `pipeline run` on the shipped defaults, no centre given. Whatever the shipped model
//! makes of it, the pipeline must be honest: every stage up to `qc` runs, and either `qc` passes
//! with a plausible annulus and a deck is written, or `qc` refuses with its reasons and no deck
//! (nor `fea_check`) exists. (Today it refuses: MODEL.md, "Realistic and randomised phantoms".)

use super::util::{json, run};

#[test]
fn the_real_cta_is_meshed_and_decked_or_refused_with_reasons() {
    let dir = tempfile::tempdir().expect("tmp");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let ct = root.join("stages/volume/tests/fixtures/real-cta/ct.nii.gz");
    let bundle = root.join("fea_templates/default-coarse");
    let cohort = dir.path().join("cohort.yaml");
    std::fs::write(
        &cohort,
        format!(
            "cohort: real\nwork_dir: work\ntemplate: {}\nstudies:\n  - id: real-cta\n    ct: {}\n",
            bundle.display(),
            ct.display()
        ),
    )
    .expect("write cohort");
    let (code, _, err) = run(&["run", cohort.to_str().expect("utf8"), "-q", "--no-report"]);
    let study = dir.path().join("work/studies/real-cta");
    for stage in [
        "load",
        "crop",
        "heart",
        "ca_segment",
        "ca_mesh",
        "export",
        "qc",
    ] {
        assert!(study.join(stage).exists(), "{stage} did not run: {err}");
    }
    // The shipped model asks for one re-centring pass, and the heart stage made it.
    let heart = json(&study.join("heart/heart.json"));
    assert_eq!(heart["params"]["recentre_passes"], 1, "{heart}");
    let qc = json(&study.join("qc/qc.json"));
    let diameter = qc["annulus"]["diameter_mm"].as_f64().unwrap_or(f64::NAN);
    if qc["passed"] == true {
        assert_eq!(code, 0, "{err}");
        assert!(
            (18.0..=32.0).contains(&diameter),
            "passed with a {diameter} mm annulus"
        );
        assert!(
            study.join("deck/tavr.inp").is_file(),
            "qc passed but no deck"
        );
    } else {
        assert_eq!(code, 100, "a refused study is a partial run: {err}");
        let failures = qc["failures"].as_array().expect("failures");
        assert!(!failures.is_empty(), "refused without a reason: {qc}");
        assert!(!study.join("deck").exists(), "a deck from a refused mesh");
        assert!(
            !study.join("fea_check").exists(),
            "fea_check on a refused mesh"
        );
        let summary = json(&dir.path().join("work/runs/latest/summary.json"));
        let text = summary.to_string();
        assert!(
            text.contains("QC gates"),
            "the summary does not say why: {text}"
        );
    }
}
