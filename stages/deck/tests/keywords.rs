//! The strict keyword check (issue 25's acceptance): every keyword and parameter of each
//! generated `tavr.inp` is one the Abaqus Keywords Reference documents for Abaqus/Explicit,
//! and the data lines of `*ELASTIC`, `*DENSITY`, `*DEPVAR`, `*USER MATERIAL`, `*INITIAL
//! CONDITIONS` and `*SURFACE SECTION` have the documented counts and order
//! (`tavr_deck::keywords`, whose doc comments cite each layout). The same checker accepts the
//! keyword structure of the Confluent Medical `shape-set.inp` (an Abaqus/Standard Nitinol
//! deck written by Abaqus/CAE), recorded as facts in `fixtures/confluent-shape-set-keywords.txt`.

use tavr_deck::keywords::{Product, check, fields};
use tavr_deck::template_deck;
use tavr_deck::{DeckParams, deck_stage};

use crate::util;

/// A deck with the Confluent file's keyword lines and data lines of its field counts (values
/// are placeholders of the kind each layout expects: a node set and a temperature for
/// `*INITIAL CONDITIONS`, an integer for `*DEPVAR`, reals elsewhere).
fn confluent_structure() -> (String, usize) {
    let facts = include_str!("fixtures/confluent-shape-set-keywords.txt");
    let mut deck = String::new();
    let mut n = 0;
    for l in facts.lines() {
        if l.starts_with('#') || l.trim() == "..." || l.trim().is_empty() {
            continue;
        }
        let (kw, counts) = l.split_once('|').expect("`keyword | counts` line");
        deck.push_str(kw.trim());
        deck.push('\n');
        n += 1;
        let up = kw.to_ascii_uppercase();
        for c in counts.split_whitespace() {
            let c: usize = c.parse().expect("field count");
            let line = if up.starts_with("*INITIAL CONDITIONS") {
                "NALL, 22.".to_string()
            } else if up.starts_with("*DEPVAR") {
                "31,".to_string()
            } else {
                vec!["1."; c].join(", ")
            };
            assert_eq!(fields(&line).len(), c, "{line}");
            deck.push_str(&line);
            deck.push('\n');
        }
    }
    (deck, n)
}

#[test]
fn checker_accepts_the_confluent_keyword_structure() {
    let (deck, n) = confluent_structure();
    let r = check(&deck, Product::Standard).unwrap_or_else(|v| {
        panic!(
            "Confluent structure refused:\n{}",
            v.iter()
                .map(|v| v.to_string())
                .collect::<Vec<_>>()
                .join("\n")
        )
    });
    assert_eq!(r.keywords.len(), n);
    // An Abaqus/Standard deck (*STATIC, *MODEL CHANGE, *SURFACE SMOOTHING, INC=): refused as
    // an Explicit deck, which shows the product columns are read.
    let v = check(&deck, Product::Explicit).expect_err("Standard-only keywords");
    assert!(v.iter().any(|v| v.what.contains("*STATIC")), "{v:?}");
}

/// The Nitinol block: `*MATERIAL, NAME=ABQ_SUPER_ELASTIC…`, `*DENSITY`, `*DEPVAR` (24, the
/// superelastic-only state variables), `*USER MATERIAL, CONSTANTS=15` (E_A … σ_tL^E on the first
/// line, T0 … ε_V^L and NA on the second), and the frame at 37 °C by `*INITIAL CONDITIONS,
/// TYPE=TEMPERATURE` (Dassault Systèmes, "UMAT for Superelasticity and Plasticity of Shape
/// Memory Alloys"; Abaqus Keywords Reference, *DEPVAR, *USER MATERIAL, *INITIAL CONDITIONS).
fn assert_nitinol(text: &str) {
    let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with("**")).collect();
    let at = lines
        .iter()
        .position(|l| l.starts_with("*MATERIAL, NAME=ABQ_SUPER_ELASTIC"))
        .expect("superelastic user material");
    assert_eq!(
        &lines[at + 1..at + 4],
        &["*DENSITY", "6.450000000e-9,", "*DEPVAR"]
    );
    assert_eq!(lines[at + 4], "24,");
    assert_eq!(lines[at + 5], "*USER MATERIAL, CONSTANTS=15");
    let c1 = fields(lines[at + 6]);
    let c2 = fields(lines[at + 7]);
    assert_eq!((c1.len(), c2.len()), (8, 7));
    let v = |s: &str| s.parse::<f64>().expect("number");
    // E_A, nu_A, E_M, nu_M, eps_L first; T0 first on the second line, NA = 0 last.
    assert_eq!(
        (v(c1[0]), v(c1[2]), v(c1[4]), v(c2[0]), v(c2[6])),
        (51700.0, 47800.0, 0.063, 22.0, 0.0)
    );
    assert!(lines[at + 8].starts_with('*'), "no third constants line");
    assert!(!lines.iter().any(|l| l.starts_with("*SUPERELASTIC")));
    let ic = lines
        .iter()
        .position(|l| *l == "*INITIAL CONDITIONS, TYPE=TEMPERATURE")
        .expect("initial temperature");
    let f = fields(lines[ic + 1]);
    assert_eq!((f[0], v(f[1])), ("STENT_NODES", 37.0));
    assert!(
        ic < lines
            .iter()
            .position(|l| l.starts_with("*STEP"))
            .expect("step"),
        "initial conditions are model data"
    );
}

fn assert_explicit(what: &str, text: &str) {
    if let Err(v) = check(text, Product::Explicit) {
        panic!(
            "{what} breaks the keyword reference:\n{}",
            v.iter()
                .take(20)
                .map(|v| v.to_string())
                .collect::<Vec<_>>()
                .join("\n")
        );
    }
}

#[test]
fn template_decks_pass_the_strict_keyword_check() {
    for name in ["default-coarse", "default"] {
        let b = tavr_template::bundle::Bundle::load(&util::bundle_dir(name)).expect("bundle");
        let tpl = template_deck::load(&b).expect("template deck");
        assert_explicit(name, &tpl.text);
        assert_nitinol(&tpl.text);
    }
}

#[test]
fn study_decks_pass_the_strict_keyword_check() {
    let b = util::coarse();
    for (i, n_ca) in [(0, 6), (1, 0)] {
        let (mut m, _) = util::patient(i);
        if n_ca > 0 {
            util::add_ca(&mut m, n_ca, true, "Calc_patch");
        }
        let dir = tempfile::tempdir().expect("tmp");
        deck_stage(
            &m,
            &b,
            &DeckParams::default(),
            &util::prov("s1"),
            dir.path(),
        )
        .expect("deck");
        let text = std::fs::read_to_string(dir.path().join("tavr.inp")).expect("tavr.inp");
        assert_explicit(&format!("study {i}"), &text);
        assert_nitinol(&text);
    }
}

#[test]
fn refuses_what_the_reference_does_not_document() {
    let ok = "*HEADING\nt\n*MATERIAL, NAME=M\n*DEPVAR\n24,\n*USER MATERIAL, CONSTANTS=9\n1., 2., 3., 4., 5., 6., 7., 8.\n9.\n";
    check(ok, Product::Explicit).expect("valid");
    for (bad, why) in [
        ("*HEADING\n*SUPERELASTICITY\n", "unknown keyword"),
        ("*STEP\n*STATIC\n", "Standard-only keyword in Explicit"),
        ("*STEP, INC=100\n", "Standard-only parameter"),
        ("*ELASTIC, FOO=1\n1., 0.3\n", "unknown parameter"),
        (
            "*ELASTIC\n51700., 0.3, 47800., 0.3\n",
            "superelastic list under *ELASTIC",
        ),
        ("*DEPVAR\n24.5\n", "non-integer DEPVAR"),
        (
            "*USER MATERIAL, CONSTANTS=15\n1., 2., 3.\n",
            "too few constants",
        ),
        (
            "*USER MATERIAL, CONSTANTS=9\n1., 2., 3., 4., 5.\n6., 7., 8., 9.\n",
            "not 8 per line",
        ),
        (
            "*INITIAL CONDITIONS, TYPE=TEMPERATURE\nSET\n",
            "no temperature",
        ),
        (
            "*SURFACE SECTION, ELSET=E\n1.\n",
            "data line on a surface section",
        ),
        ("*MATERIAL\n", "required parameter"),
        ("*ELEMENT, TYPE=C3D20\n", "element type"),
        (
            "*SOLID SECTION, ELSET=E, MATERIAL=M, CONTROLS=1X\n,\n",
            "bad label",
        ),
    ] {
        assert!(check(bad, Product::Explicit).is_err(), "accepted: {why}");
    }
    check("*STEP, INC=100\n*STATIC\n", Product::Standard).expect("Standard");
}
