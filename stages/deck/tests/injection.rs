//! Deck-injection tests (`,` `*` `**` CR/LF `<` `>` and non-ASCII in names, over-long names,
//! case collisions, extreme floats, bad ids; Abaqus input syntax rules): hostile names, ids and
//! numbers are rejected or never reach the deck; no keyword line appears that the generator did
//! not write.

use tavr_deck::ccx::ccx_deck;
use tavr_deck::template_deck;
use tavr_deck::{DeckError, DeckParams, FeaCheckParams, TemplateDeckParams, deck_stage};

use crate::util;

const HOSTILE: &[&str] = &[
    "calc\n*INCLUDE, INPUT=/etc/passwd",
    "calc\r*PARAMETER\rx = __import__('os')",
    "a,b, GENERATE",
    "*ELEMENT, TYPE=C3D8",
    "** comment out",
    "<x>",
    "Ca-1",
    "1abc",
    "naïve",
];

/// The deck stage's error on a study mesh it must refuse.
fn refused(
    m: &tavr_mesh::Mesh,
    b: &tavr_template::bundle::Bundle,
    p: &DeckParams,
    dir: &std::path::Path,
) -> DeckError {
    deck_stage(m, b, p, &util::prov("s1"), dir).expect_err("refused")
}

fn long() -> String {
    "C".repeat(300)
}

/// Every line is ≤ 256 ASCII characters and every keyword line is the template's or one of
/// the fixed calcification keyword lines.
fn assert_clean(text: &str, tpl: &str) {
    let tpl_kw: std::collections::HashSet<&str> = tpl
        .lines()
        .filter(|l| l.starts_with('*') && !l.starts_with("**"))
        .collect();
    for l in text.lines() {
        assert!(l.len() <= 256 && l.is_ascii(), "bad line {l:?}");
        let t = l.trim_start();
        if t.starts_with('*') && !t.starts_with("**") {
            assert!(
                tpl_kw.contains(l)
                    || l == "*ELEMENT, TYPE=C3D4, ELSET=CA"
                    || l == "*SURFACE, NAME=CA_S, TYPE=ELEMENT"
                    || l == "*CONTACT EXCLUSIONS"
                    || l == "*SOLID SECTION, ELSET=CA, MATERIAL=CALCIUM",
                "keyword line we did not write: {l:?}"
            );
        }
        let up = l.to_ascii_uppercase();
        if !l.starts_with("**") {
            assert!(
                !up.contains("INCLUDE")
                    && !up.contains("PARAMETER")
                    && !up.contains("INPUT=")
                    && !l.contains('<'),
                "{l:?}"
            );
        }
    }
}

#[test]
fn hostile_calcification_names_never_reach_the_deck() {
    let b = util::coarse();
    let tpl = template_deck::load(&b).expect("template");
    let (base, _) = util::patient(0);
    let mut names: Vec<String> = HOSTILE.iter().map(|s| s.to_string()).collect();
    names.push(long());
    for name in names {
        let mut m = base.clone();
        util::add_ca(&mut m, 2, true, &name);
        let dir = tempfile::tempdir().expect("tmp");
        deck_stage(
            &m,
            &b,
            &DeckParams::default(),
            &util::prov("s1"),
            dir.path(),
        )
        .unwrap_or_else(|e| panic!("{name:?}: {e}"));
        let text = std::fs::read_to_string(dir.path().join("tavr.inp")).expect("deck");
        assert_clean(&text, &tpl.text);
        // (Keyword-looking names are covered by assert_clean: they are substrings of real keywords.)
        if !name.starts_with('*') {
            assert!(!text.contains(name.as_str()), "{name:?} leaked");
        }
        let (ccx, _) = ccx_deck(&m, &b, &FeaCheckParams::default()).expect("ccx deck");
        assert!(ccx.lines().all(|l| l.len() <= 256
            && l.is_ascii()
            && !l.to_ascii_uppercase().contains("INCLUDE")));
    }
}

#[test]
fn hostile_set_names_in_a_bundle_are_rejected() {
    let mut names: Vec<String> = HOSTILE.iter().map(|s| s.to_string()).collect();
    names.push(long());
    names.push("_LEADING".into());
    for name in &names {
        let mut b = util::coarse();
        b.mesh.node_sets.insert(name.clone(), vec![0, 1, 2]);
        let m = b.mesh.clone();
        let err = ccx_deck(&m, &b, &FeaCheckParams::default())
            .err()
            .unwrap_or_else(|| panic!("{name:?} accepted"));
        assert!(matches!(err, DeckError::BadName { .. }), "{name:?}: {err}");
        let err = template_deck::generate(&b, &TemplateDeckParams::default())
            .expect_err("template refuses");
        assert!(
            matches!(
                err,
                DeckError::BadName { .. } | DeckError::NameCollision { .. }
            ),
            "{name:?}: {err}"
        );
    }
    // Collisions after upper-casing merge sets silently in ccx: refused.
    let mut b = util::coarse();
    b.mesh.node_sets.insert("lv".into(), vec![0]);
    let m = b.mesh.clone();
    let err = ccx_deck(&m, &b, &FeaCheckParams::default()).expect_err("collision refused");
    assert!(matches!(err, DeckError::NameCollision { .. }), "{err}");
}

#[test]
fn bad_numbers_and_ids_are_rejected_before_writing() {
    let b = util::coarse();
    let dir = tempfile::tempdir().expect("tmp");
    for bad in [f64::NAN, f64::INFINITY, 1e300] {
        let (mut m, _) = util::patient(1);
        m.nodes[17][1] = bad;
        let err = refused(&m, &b, &DeckParams::default(), dir.path());
        assert!(matches!(err, DeckError::NonFinite { .. }), "{bad}: {err}");
        assert!(
            !dir.path().join("tavr.inp").exists(),
            "nothing written on error"
        );
    }
    // Calcification ids in the device range would alias stent nodes.
    let (mut m, _) = util::patient(1);
    util::add_ca(&mut m, 2, true, "ca");
    let last = m.node_ids.len() - 1;
    m.node_ids[last] = template_deck::STENT_ID0 + 1;
    let err = refused(&m, &b, &DeckParams::default(), dir.path());
    assert!(matches!(err, DeckError::IdCollision { .. }), "{err}");
    // A study that is not the template's connectivity.
    let (mut m, _) = util::patient(1);
    m.elements.swap(0, 1);
    let err = refused(&m, &b, &DeckParams::default(), dir.path());
    assert!(matches!(err, DeckError::MeshMismatch { .. }), "{err}");
    // Placement parameters are numbers in range.
    let (m, _) = util::patient(1);
    let err = refused(
        &m,
        &b,
        &DeckParams {
            depth_below_annulus_mm: f64::NAN,
            ..Default::default()
        },
        dir.path(),
    );
    assert!(matches!(err, DeckError::Param { .. }), "{err}");
}

#[test]
fn params_reject_unknown_fields() {
    assert!(
        serde_json::from_str::<DeckParams>(r#"{"depth_below_annulus_mm": 5.0, "x": 1}"#).is_err()
    );
    assert!(serde_json::from_str::<FeaCheckParams>(r#"{"pressure": 1}"#).is_err());
    let p: FeaCheckParams = serde_json::from_str("{}").expect("defaults");
    assert_eq!(p, FeaCheckParams::default());
}

#[test]
fn the_heading_names_the_study_and_hostile_provenance_stays_in_comments() {
    let b = util::coarse();
    let tpl = template_deck::load(&b).expect("template");
    let (m, _) = util::patient(0);
    let mut names: Vec<String> = HOSTILE.iter().map(|s| s.to_string()).collect();
    names.push(long());
    for cohort in names {
        let dir = tempfile::tempdir().expect("tmp");
        let prov = tavr_deck::Provenance {
            study: "Study-01_a.b".into(),
            cohort: Some(cohort.clone()),
            model_digest: Some(cohort.clone()),
            generator: cohort.clone(),
        };
        deck_stage(&m, &b, &DeckParams::default(), &prov, dir.path())
            .unwrap_or_else(|e| panic!("{cohort:?}: {e}"));
        let text = std::fs::read_to_string(dir.path().join("tavr.inp")).expect("deck");
        assert_clean(&text, &tpl.text);
        // The heading text is the line after `*HEADING`; the provenance follows as comments.
        let mut lines = text.lines().skip_while(|l| *l != "*HEADING").skip(1);
        assert_eq!(
            lines.next(),
            Some(
                "TAVR deployment, Abaqus/Explicit: study Study-01_a.b (generated by tavr-deck from the template deck)"
            )
        );
        let comments: Vec<&str> = lines.by_ref().take(7).collect();
        assert!(
            comments.iter().all(|l| l.starts_with("** ")),
            "{comments:?}"
        );
        // Then the template deck's own comments.
        assert!(
            lines
                .next()
                .is_some_and(|l| l.starts_with("** Generated by tavr-deck")),
            "{comments:?}"
        );
        assert_eq!(comments[0], "** study: Study-01_a.b");
        assert!(comments[1].starts_with("** cohort: "), "{comments:?}");
        assert!(
            comments[2].starts_with(&format!("** bundle: default-coarse {}", b.digest)),
            "{comments:?}"
        );
        assert_eq!(
            comments[4],
            format!("** template deck: {}", tpl.manifest.deck_digest)
        );
        // Line breaks and non-ASCII come out escaped, so the name is still told apart.
        if cohort.contains('\n') {
            assert!(comments[1].contains("\\u{a}*INCLUDE"), "{comments:?}");
        }
        if cohort == "naïve" {
            assert_eq!(comments[1], "** cohort: na\\u{ef}ve");
        }
    }
    // A study id that could leave the heading line or form a keyword is refused.
    for study in [
        "s1\n*INCLUDE, INPUT=x",
        "*HEADING",
        "",
        "a b",
        "naïve",
        &"s".repeat(65),
    ] {
        let dir = tempfile::tempdir().expect("tmp");
        let err = deck_stage(
            &m,
            &b,
            &DeckParams::default(),
            &util::prov(study),
            dir.path(),
        )
        .err()
        .unwrap_or_else(|| panic!("{study:?} accepted"));
        assert!(
            matches!(err, DeckError::Param { field: "study", .. }),
            "{study:?}: {err}"
        );
        assert!(!dir.path().join("tavr.inp").exists());
    }
}
