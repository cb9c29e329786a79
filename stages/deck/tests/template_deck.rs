//! The template decks committed under `fea_templates/<bundle>/tavr/` are exactly what the
//! generator writes for the committed bundles (as stages/template/tests/shipped_bundles.rs does
//! for the bundles themselves), and they pass the deck rules and read back.

use tavr_deck::TemplateDeckParams;
use tavr_deck::template_deck::{self, DECK_FILE, DIR, MANIFEST_FILE};
use tavr_template::bundle::Bundle;

use crate::util;

fn check(name: &str) {
    let b = Bundle::load(&util::bundle_dir(name)).expect("bundle");
    let (text, manifest) =
        template_deck::generate(&b, &TemplateDeckParams::default()).expect("generate");
    let dir = util::bundle_dir(name).join(DIR);
    let hint = format!("hint: run `pipeline template deck fea_templates/{name}`");
    let committed = std::fs::read(dir.join(DECK_FILE)).expect("committed template deck");
    assert!(
        committed == text.as_bytes(),
        "fea_templates/{name}/{DIR}/{DECK_FILE} differs from a fresh generation ({hint})"
    );
    let json = serde_json::to_string_pretty(&manifest).expect("json") + "\n";
    let committed = std::fs::read(dir.join(MANIFEST_FILE)).expect("committed manifest");
    assert!(
        committed == json.as_bytes(),
        "fea_templates/{name}/{DIR}/{MANIFEST_FILE} differs ({hint})"
    );
    let tpl = template_deck::load(&b).expect("load");
    assert_eq!(tpl.manifest, manifest);
    assert!(template_deck::is_current(&b, &TemplateDeckParams::default()).expect("check"));
}

#[test]
fn coarse_template_deck_is_reproducible() {
    check("default-coarse");
}

#[test]
fn fine_template_deck_is_reproducible() {
    check("default");
}

#[test]
fn edited_template_deck_is_refused() {
    let src = util::bundle_dir("default-coarse");
    let tmp = tempfile::tempdir().expect("tmp");
    for f in ["bundle.yaml", "template.inp"] {
        std::fs::copy(src.join(f), tmp.path().join(f)).expect("copy");
    }
    std::fs::create_dir(tmp.path().join(DIR)).expect("mkdir");
    for f in [DECK_FILE, MANIFEST_FILE] {
        std::fs::copy(src.join(DIR).join(f), tmp.path().join(DIR).join(f)).expect("copy");
    }
    let b = Bundle::load(tmp.path()).expect("bundle");
    template_deck::load(&b).expect("unchanged copy loads");
    let p = tmp.path().join(DIR).join(DECK_FILE);
    let mut text = std::fs::read_to_string(&p).expect("read");
    text.push_str("*INCLUDE, INPUT=/etc/passwd\n");
    std::fs::write(&p, text).expect("write");
    let err = template_deck::load(&b)
        .err()
        .expect("edited deck refused")
        .to_string();
    assert!(err.contains("digest"), "{err}");
}

/// The outputs a batch study needs, in both steps: energies (ALLKE, ALLIE, ALLAE, ALLWK,
/// ETOTAL, DMASS), the frame's state variables, general-contact stresses, the contact force on
/// the annulus and LVOT regions, restart frames; and those regions are where they should be.
#[test]
fn template_deck_requests_the_batch_outputs() {
    let b = util::coarse();
    let tpl = template_deck::load(&b).expect("template deck");
    let lines: Vec<&str> = tpl.text.lines().filter(|l| !l.starts_with("**")).collect();
    let steps: Vec<usize> = (0..lines.len())
        .filter(|&k| lines[k].starts_with("*STEP"))
        .collect();
    assert_eq!(steps.len(), 2);
    for (i, &s) in steps.iter().enumerate() {
        let end = steps.get(i + 1).copied().unwrap_or(lines.len());
        let step = &lines[s..end];
        let next = |kw: &str| {
            let k = step
                .iter()
                .position(|l| *l == kw)
                .unwrap_or_else(|| panic!("step {i}: no {kw}"));
            step[k + 1]
        };
        assert_eq!(
            next("*ENERGY OUTPUT"),
            "ALLKE, ALLIE, ALLAE, ALLWK, ETOTAL, DMASS"
        );
        assert_eq!(next("*ELEMENT OUTPUT, ELSET=STENT"), "SDV,");
        assert_eq!(next("*CONTACT OUTPUT, GENERAL CONTACT"), "CSTRESS, CFORCE");
        for s in ["ANNULUS_S", "LVOT_S"] {
            assert_eq!(
                next(&format!("*CONTACT OUTPUT, GENERAL CONTACT, SURFACE={s}")),
                "CFN, CFS"
            );
        }
        assert!(
            step.iter()
                .any(|l| l.starts_with("*RESTART, WRITE, NUMBER INTERVAL="))
        );
        assert!(!step.iter().any(|l| l.contains("VARIABLE=PRESELECT")));
    }
    // The regions, measured on the template mesh: heights above the annulus plane.
    let split = tavr_deck::study::Split {
        heart_nodes: b.mesh.nodes.clone(),
        ca: Default::default(),
    };
    let frame = tavr_deck::study::root_frame(&split, &b).expect("frame");
    let set = |name: &str| -> Vec<u64> {
        let k = lines
            .iter()
            .position(|l| *l == format!("*ELSET, ELSET={name}"))
            .expect("set");
        lines[k + 1..]
            .iter()
            .take_while(|l| !l.starts_with('*'))
            .flat_map(|l| l.split(',').filter_map(|x| x.trim().parse::<u64>().ok()))
            .collect()
    };
    let index: std::collections::HashMap<u64, usize> = b
        .mesh
        .element_ids
        .iter()
        .enumerate()
        .map(|(k, &id)| (id, k))
        .collect();
    for (name, lo, hi, comps) in [
        (
            "ANNULUS",
            -3.0,
            3.0,
            &["AORTA", "LEAFLET1", "LEAFLET2", "LEAFLET3"][..],
        ),
        ("LVOT", -10.0, 0.0, &["LV"][..]),
    ] {
        let ids = set(name);
        assert!(ids.len() > 20, "{name}: {} elements", ids.len());
        for id in ids {
            let k = index[&id];
            let e = &b.mesh.elements[k];
            let n = e.nodes();
            let mut c = [0.0; 3];
            for &i in n {
                for (ca, xa) in c.iter_mut().zip(b.mesh.nodes[i as usize]) {
                    *ca += xa / n.len() as f64;
                }
            }
            let h = frame.height(c);
            assert!((lo..=hi).contains(&h), "{name} element {id} at {h} mm");
            let comp = &b.mesh.components[b.mesh.element_component[k] as usize].name;
            assert!(
                comps.contains(&comp.as_str()),
                "{name} element {id} in {comp}"
            );
        }
    }
}
