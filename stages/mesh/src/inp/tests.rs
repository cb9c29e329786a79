//! Tests of the reader and the writer (the formatter's are in `tokens`).

use std::collections::HashSet;

use super::read::{PAR_LINES, id_token};
use super::tokens::{fill_tokens, plain_ids, trim_trailing_empty};
use super::write::compare_meshes;
use super::*;
use crate::element::{Element, ElementKind};
use crate::mesh::{ComponentKind, Mesh};

fn sample_mesh() -> Mesh {
    let mut m = Mesh::new();
    for z in 0..3 {
        for (x, y) in [(0., 0.), (1., 0.), (1., 1.), (0., 1.)] {
            m.add_node([x + 0.1234567890123456, y - 1e-7, z as f64 * 1.5e-3]);
        }
    }
    let a = m.add_component("AORTA", ComponentKind::Thin);
    let lv = m.add_component("LV_myo", ComponentKind::Bulk);
    m.add_element(a, Element::hex([0, 1, 2, 3, 4, 5, 6, 7]));
    m.add_element(lv, Element::tet([4, 5, 6, 8]));
    m.add_element(a, Element::wedge([4, 5, 6, 8, 9, 10]));
    m.add_element(lv, Element::new(ElementKind::Pyramid5, &[4, 5, 6, 7, 11]));
    // Non-contiguous ids must survive.
    m.node_ids = m.node_ids.iter().map(|i| i * 10 + 3).collect();
    m.element_ids = vec![7, 100, 999_999_999, 42];
    m.element_sets.insert("ROOT_1".into(), vec![3, 0]);
    m.node_sets.insert("BASE".into(), (0..12).collect());
    m
}

fn parse_err(text: &str) -> (usize, String, ParseProblem) {
    match parse_inp(text) {
        Err(InpError::Parse {
            line,
            keyword,
            problem,
        }) => (line, keyword, problem),
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn round_trip_keeps_ids_coordinates_components_sets() {
    let m = sample_mesh();
    let text = to_inp_string(&m, Some("round trip")).expect("write");
    let deck = parse_inp(&text).expect("read");
    assert_eq!(deck.heading, vec!["round trip".to_string()]);
    compare_meshes(&m, &deck.mesh).expect("same mesh");
    assert_eq!(deck.mesh.components, m.components);
    assert!(text.lines().all(|l| l.len() <= MAX_LINE && l.is_ascii()));
}

#[test]
fn sets_wrap_at_16_entries() {
    let mut m = sample_mesh();
    let mut big = Mesh::new();
    for i in 0..40 {
        big.add_node([i as f64, 0.0, 0.0]);
    }
    m.nodes = big.nodes;
    m.node_ids = big.node_ids;
    m.node_sets.insert("BASE".into(), (0..40).collect());
    let text = to_inp_string(&m, None).expect("write");
    let nset: Vec<&str> = text
        .lines()
        .skip_while(|l| !l.starts_with("*NSET"))
        .skip(1)
        .collect();
    assert_eq!(nset.len(), 3);
    assert_eq!(nset[0].split(',').count(), 16);
    assert_eq!(nset[2].split(',').count(), 8);
}

#[test]
fn node_lines_use_20_character_numbers() {
    let m = sample_mesh();
    let text = to_inp_string(&m, None).expect("write");
    let node_lines: Vec<&str> = text
        .lines()
        .skip_while(|l| *l != "*NODE")
        .skip(1)
        .take_while(|l| !l.starts_with('*'))
        .collect();
    assert_eq!(node_lines.len(), m.nodes.len());
    for l in node_lines {
        let fields: Vec<&str> = l.split(',').collect();
        assert_eq!(fields.len(), 4, "{l}");
        assert!(
            fields[1..]
                .iter()
                .all(|f| f.len() <= crate::inp_text::MAX_NUMBER),
            "{l}"
        );
    }
    // Out of range for the format: rejected before writing.
    let mut m = sample_mesh();
    m.nodes[1][2] = 1e31;
    assert!(matches!(
        to_inp_string(&m, None),
        Err(InpError::NonFinite { node_id: 23, .. })
    ));
}

#[test]
fn name_validation() {
    assert!(validate_name("AORTA").is_ok());
    assert!(validate_name("lv_myo_2").is_ok());
    assert_eq!(
        validate_name("lv-myo"),
        Err(NameProblem::BadChar { ch: '-' })
    );
    assert_eq!(validate_name(""), Err(NameProblem::Empty));
    assert_eq!(validate_name("1LV"), Err(NameProblem::BadStart));
    assert_eq!(validate_name("_LV"), Err(NameProblem::BadStart));
    assert_eq!(
        validate_name("LV,INPUT=x"),
        Err(NameProblem::BadChar { ch: ',' })
    );
    assert_eq!(
        validate_name("LV\n*INCLUDE"),
        Err(NameProblem::BadChar { ch: '\n' })
    );
    assert_eq!(
        validate_name("LV<a>"),
        Err(NameProblem::BadChar { ch: '<' })
    );
    assert_eq!(validate_name("LV X"), Err(NameProblem::BadChar { ch: ' ' }));
    assert_eq!(validate_name("Aé"), Err(NameProblem::BadChar { ch: 'é' }));
    assert_eq!(validate_name(&"A".repeat(80)), Ok(()));
    assert_eq!(
        validate_name(&"A".repeat(81)),
        Err(NameProblem::TooLong { len: 81 })
    );
}

#[test]
fn writer_rejects_bad_names_and_collisions() {
    let mut m = sample_mesh();
    m.node_sets.insert("bad name".into(), vec![0]);
    assert!(matches!(
        to_inp_string(&m, None),
        Err(InpError::InvalidName {
            what: "node set",
            problem: NameProblem::BadChar { ch: ' ' },
            ..
        })
    ));
    let mut m = sample_mesh();
    m.node_sets.insert("aorta".into(), vec![0]);
    assert!(matches!(
        to_inp_string(&m, None),
        Err(InpError::DuplicateName {
            what: "node set",
            other_what: "component",
            ..
        })
    ));
}

#[test]
fn writer_rejects_bad_ids_coordinates_heading() {
    let mut m = sample_mesh();
    m.node_ids[0] = 0;
    assert!(matches!(
        to_inp_string(&m, None),
        Err(InpError::IdOutOfRange {
            what: "node",
            id: 0
        })
    ));
    let mut m = sample_mesh();
    m.element_ids[1] = 7;
    assert!(matches!(
        to_inp_string(&m, None),
        Err(InpError::DuplicateId {
            what: "element",
            id: 7
        })
    ));
    let mut m = sample_mesh();
    m.element_ids[1] = 1_000_000_000;
    assert!(matches!(
        to_inp_string(&m, None),
        Err(InpError::IdOutOfRange { .. })
    ));
    let mut m = sample_mesh();
    m.nodes[2][1] = f64::NAN;
    assert!(matches!(
        to_inp_string(&m, None),
        Err(InpError::NonFinite { node_id: 33, .. })
    ));
    let m = sample_mesh();
    assert!(matches!(
        to_inp_string(&m, Some("*INCLUDE, INPUT=x")),
        Err(InpError::BadHeading { .. })
    ));
    assert!(matches!(
        to_inp_string(&m, Some("é")),
        Err(InpError::BadHeading { .. })
    ));
}

#[test]
fn reader_accepts_abaqus_variants() {
    let text = "\
*Heading
 a template
** comment
*Node, nset=ALLN
1, 0., 0., 0.
2, 1.0D0, 0, 0
3, 0, 1e0, 0
4, 0, 0, 1.
5, 1, 1, 1
*Element, type=C3D4R, elset=Tets
10, 1, 2, 3,
 4
11, 2, 3, 4, 5
*Elset, elset=E1, generate
10, 11, 1
*Elset, elset=E2
E1, Tets,
*Nset, nset=N1
1, 2,
3
*Material, name=STEEL
*Elastic
210000., 0.3
*Solid Section, elset=Tets, material=STEEL
*Step
*Static
*End Step
";
    // C3D4R does not exist, so use a known variant.
    let text = text.replace("C3D4R", "C3D4H");
    let deck = parse_inp(&text).expect("parse");
    let m = &deck.mesh;
    assert_eq!(m.nodes.len(), 5);
    assert_eq!(m.nodes[1], [1.0, 0.0, 0.0]);
    assert_eq!(m.elements.len(), 2);
    assert_eq!(m.elements[0].nodes(), &[0, 1, 2, 3]);
    assert_eq!(m.components[0].name, "Tets");
    assert_eq!(m.element_sets["E1"], vec![0, 1]);
    assert_eq!(m.element_sets["E2"], vec![0, 1]);
    assert_eq!(m.node_sets["N1"], vec![0, 1, 2]);
    assert_eq!(m.node_sets["ALLN"].len(), 5);
    assert_eq!(deck.heading, vec![" a template".to_string()]);
    let kws: Vec<&str> = deck.blocks.iter().map(|b| b.keyword.as_str()).collect();
    assert_eq!(
        kws,
        [
            "HEADING",
            "NODE",
            "ELEMENT",
            "ELSET",
            "ELSET",
            "NSET",
            "MATERIAL",
            "ELASTIC",
            "SOLIDSECTION",
            "STEP",
            "STATIC",
            "ENDSTEP"
        ]
    );
    let node_block = &deck.blocks[1];
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(&lines[node_block.data_lines.clone()], &lines[4..9]);
    assert_eq!(deck.blocks[8].param("material"), Some("STEEL"));
}

#[test]
fn malformed_inputs_name_line_and_keyword() {
    let head = "*NODE\n1, 0, 0, 0\n2, 1, 0, 0\n3, 0, 1, 0\n4, 0, 0, 1\n";
    type Check = fn(&ParseProblem) -> bool;
    let cases: Vec<(String, usize, &str, Check)> = vec![
        (
            format!("{head}5, 0, x, 0\n"),
            6,
            "NODE",
            |p| matches!(p, ParseProblem::BadNumber { token } if token == "x"),
        ),
        (format!("{head}5, 0, nan, 0\n"), 6, "NODE", |p| {
            matches!(p, ParseProblem::BadNumber { .. })
        }),
        (format!("{head}5, 0, 0\n"), 6, "NODE", |p| {
            matches!(p, ParseProblem::CoordinateCount { node: 5, found: 2 })
        }),
        (format!("{head}0, 0, 0, 0\n"), 6, "NODE", |p| {
            matches!(p, ParseProblem::BadId { .. })
        }),
        (format!("{head}3, 0, 0, 0\n"), 6, "NODE", |p| {
            matches!(
                p,
                ParseProblem::DuplicateNode {
                    id: 3,
                    first_line: 4
                }
            )
        }),
        (
            format!("{head}*ELEMENT, TYPE=C3D4\n1, 1, 2, 3\n"),
            7,
            "ELEMENT",
            |p| {
                matches!(
                    p,
                    ParseProblem::NodeCount {
                        element: 1,
                        expected: 4,
                        found: 3,
                        ..
                    }
                )
            },
        ),
        (
            format!("{head}*ELEMENT, TYPE=C3D4\n1, 1, 2, 3, 9\n"),
            7,
            "ELEMENT",
            |p| {
                matches!(
                    p,
                    ParseProblem::UnknownNode {
                        element: 1,
                        node: 9
                    }
                )
            },
        ),
        (
            format!("{head}*ELEMENT, TYPE=C3D4\n1, 1, 2, 3, 4\n1, 1, 2, 4, 3\n"),
            8,
            "ELEMENT",
            |p| {
                matches!(
                    p,
                    ParseProblem::DuplicateElement {
                        id: 1,
                        first_line: 7
                    }
                )
            },
        ),
        (
            format!("{head}*ELEMENT, TYPE=C3D10\n1, 1, 2, 3, 4\n"),
            6,
            "ELEMENT",
            |p| matches!(p, ParseProblem::UnknownElementType { name } if name == "C3D10"),
        ),
        (
            format!("{head}*ELEMENT\n1, 1, 2, 3, 4\n"),
            6,
            "ELEMENT",
            |p| matches!(p, ParseProblem::MissingParameter { parameter: "TYPE" }),
        ),
        (
            format!("{head}*ELEMENT, TYPE=C3D4\n1, 1, 2,\n"),
            7,
            "ELEMENT",
            |p| matches!(p, ParseProblem::Unterminated { element: 1 }),
        ),
        (
            format!("{head}*INCLUDE, INPUT=/etc/passwd\n"),
            6,
            "INCLUDE",
            |p| matches!(p, ParseProblem::Forbidden { .. }),
        ),
        (
            "*HEADING\nx\n*PARAMETER\nA=1\n".to_string(),
            3,
            "PARAMETER",
            |p| matches!(p, ParseProblem::Forbidden { .. }),
        ),
        (format!("*PART, NAME=P\n{head}"), 1, "PART", |p| {
            matches!(p, ParseProblem::Forbidden { .. })
        }),
        (
            format!("{head}*Instance, name=I, part=P\n"),
            6,
            "INSTANCE",
            |p| matches!(p, ParseProblem::Forbidden { .. }),
        ),
        (format!("1, 2, 3\n{head}"), 1, "", |p| {
            matches!(p, ParseProblem::DataBeforeKeyword)
        }),
        (format!("{head}*NSET, NSET=A\n1, 7\n"), 7, "NSET", |p| {
            matches!(
                p,
                ParseProblem::UnknownSetMember {
                    id: 7,
                    what: "node",
                    ..
                }
            )
        }),
        (
            format!("{head}*NSET, NSET=A, GENERATE\n1, 999999999, 1\n"),
            7,
            "NSET",
            |p| matches!(p, ParseProblem::UnknownSetMember { id: 5, .. }),
        ),
        (
            format!("{head}*NSET, NSET=A, GENERATE\n4, 1\n"),
            7,
            "NSET",
            |p| matches!(p, ParseProblem::BadGenerate { .. }),
        ),
        (format!("{head}*ELSET, ELSET=A\nNOPE\n"), 7, "ELSET", |p| {
            matches!(p, ParseProblem::UnknownSet { .. })
        }),
        (format!("{head}*ELSET\n1\n"), 6, "ELSET", |p| {
            matches!(p, ParseProblem::MissingParameter { parameter: "ELSET" })
        }),
        (format!("{head}*ELSET, ELSET=1A\n"), 6, "ELSET", |p| {
            matches!(p, ParseProblem::BadName { .. })
        }),
        (format!("{head}5, 0, 0, 0 é\n"), 6, "NODE", |p| {
            matches!(p, ParseProblem::NonAscii)
        }),
    ];
    for (text, line, keyword, check) in cases {
        let (l, k, p) = parse_err(&text);
        assert_eq!((l, k.as_str()), (line, keyword), "{text}\n→ {p}");
        assert!(check(&p), "{text}\n→ unexpected {p:?}");
        // The message carries the line and keyword.
        let msg = InpError::Parse {
            line: l,
            keyword: k,
            problem: p,
        }
        .to_string();
        assert!(msg.starts_with(&format!("line {line} (")), "{msg}");
    }
}

#[test]
fn plain_id_lines_read_as_the_tokeniser_reads_them() {
    let general = |raw: &str| -> Option<Vec<u64>> {
        let mut toks = Vec::new();
        fill_tokens(raw.trim(), &mut toks);
        trim_trailing_empty(&mut toks);
        toks.iter().map(|t| id_token(t).ok()).collect()
    };
    for raw in [
        "1, 2, 3, 4",
        "  7,8,9  ",
        "\t12 ,\t13",
        "999999999, 1",
        "5",
        "1, 2, 3, 4, 5, 6, 7, 8, 9",
        "1000000000, 2",
        "0, 1",
        "01, 2",
        "+1, 2",
        "1, , 2",
        "1, 2,",
        ",1",
        "1 2, 3",
        "1, 2, 3, 4, 5, 6, 7, 8, 9, 10",
        "** 1, 2",
        "",
        "   ",
        "1, 2x",
        "1, é",
    ] {
        match plain_ids(raw) {
            Some((ids, n)) => assert_eq!(Some(ids[..n].to_vec()), general(raw), "{raw:?}"),
            // Refused lines go to the general path; only these plain forms must be taken.
            None => assert!(
                !(raw.contains(',')
                    && raw.split(',').all(|t| {
                        let t = t.trim();
                        !t.is_empty()
                            && t.len() <= 9
                            && t.bytes().all(|b| b.is_ascii_digit())
                            && t.parse::<u64>().is_ok_and(|v| v > 0)
                    })
                    && raw.split(',').count() <= 9),
                "{raw:?} should take the fast path"
            ),
        }
    }
}

#[test]
fn parallel_blocks_report_the_first_error_in_file_order() {
    // Blocks longer than PAR_LINES are parsed in parallel; errors must still be the first
    // by line, and duplicates are found against all earlier lines.
    let n = 3 * PAR_LINES;
    let mut text = String::from("*NODE\n");
    for i in 1..=n {
        text.push_str(&format!("{i}, {i}.5, 0, 0\n"));
    }
    text.push_str("*ELEMENT, TYPE=C3D4, ELSET=T\n");
    for i in 1..=n - 3 {
        text.push_str(&format!("{i}, {}, {}, {}, {}\n", i, i + 1, i + 2, i + 3));
    }
    let lines: Vec<String> = text.lines().map(str::to_string).collect();
    let with = |edits: &[(usize, &str)]| {
        let mut l = lines.clone();
        for (k, v) in edits {
            l[*k] = v.to_string();
        }
        l.join("\n") + "\n"
    };
    let deck = parse_inp(&text).expect("clean");
    assert_eq!(
        (deck.mesh.nodes.len(), deck.mesh.elements.len()),
        (n, n - 3)
    );
    assert_eq!(deck.mesh.nodes[n - 1], [n as f64 + 0.5, 0.0, 0.0]);
    let (l, k, p) = parse_err(&with(&[(9000, "9000, 1, x, 0"), (10_000, "5, 0, 0, 0")]));
    assert_eq!((l, k.as_str()), (9001, "NODE"));
    assert!(matches!(p, ParseProblem::BadNumber { .. }));
    let (l, _, p) = parse_err(&with(&[(10_000, "5, 0, 0, 0"), (11_000, "7, 0, 0")]));
    assert_eq!(l, 10_001);
    assert!(matches!(
        p,
        ParseProblem::DuplicateNode {
            id: 5,
            first_line: 6
        }
    ));
    let e0 = n + 2; // index of the first element line
    let (l, k, p) = parse_err(&with(&[
        (e0 + 5000, "5001, 1, 2, 3, 99999"),
        (e0 + 6000, "1, 1, 2, 3, 4"),
    ]));
    assert_eq!((l, k.as_str()), (e0 + 5001, "ELEMENT"));
    assert!(matches!(
        p,
        ParseProblem::UnknownNode {
            element: 5001,
            node: 99999
        }
    ));
    let (l, _, p) = parse_err(&with(&[
        (e0 + 6000, "1, 1, 2, 3, 4"),
        (e0 + 7000, "7001, 1, 2, 3, \u{e9}"),
    ]));
    assert_eq!(l, e0 + 6001);
    assert!(
        matches!(p, ParseProblem::DuplicateElement { id: 1, first_line }  if first_line == e0 + 1)
    );
    // A component comment inside the node block still sets the kind.
    let deck =
        parse_inp(&text.replacen("*NODE\n", "*NODE\n** component T thin\n", 1)).expect("comment");
    assert_eq!(deck.mesh.components[0].kind, ComponentKind::Thin);
}

#[test]
fn file_round_trip_and_read_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("mesh.inp");
    let m = sample_mesh();
    write_inp(&m, &path, "file").expect("write");
    let back = read_inp(&path).expect("read");
    compare_meshes(&m, &back).expect("same");
    assert!(matches!(
        read_inp(&dir.path().join("missing.inp")),
        Err(InpError::Read { .. })
    ));
    std::fs::write(&path, b"*NODE\n1, 0, 0, 0\n2, \xff, 0, 0\n").expect("write raw");
    assert!(matches!(
        read_inp(&path),
        Err(InpError::Parse {
            line: 3,
            problem: ParseProblem::NonAscii,
            ..
        })
    ));
}

mod fuzz {
    use super::*;
    use proptest::prelude::*;

    fn name() -> impl Strategy<Value = String> {
        "[A-Za-z][A-Za-z0-9_]{0,79}"
    }

    fn coord() -> impl Strategy<Value = f64> {
        prop_oneof![
            -1000.0f64..1000.0,
            // Up to the writer's bound |x| <= 1e30.
            (any::<bool>(), 1.0f64..10.0, -300i32..30).prop_map(|(neg, m, e)| {
                let v = m * 10f64.powi(e);
                if neg { -v } else { v }
            }),
            Just(0.0),
            Just(-0.0),
        ]
    }

    /// Random meshes with unique random ids, 1–3 components, random sets.
    fn random_mesh() -> impl Strategy<Value = Mesh> {
        (
            prop::collection::vec(prop::array::uniform3(coord()), 8..40),
            prop::collection::hash_set(1u64..=MAX_ID, 40..41),
            prop::collection::vec(name(), 1..4),
            prop::collection::vec(
                (
                    0usize..4,
                    any::<u8>(),
                    prop::collection::vec(any::<prop::sample::Index>(), 8),
                ),
                1..30,
            ),
            prop::collection::hash_set(1u64..=MAX_ID, 30..31),
            prop::collection::vec(
                (
                    name(),
                    prop::collection::vec(any::<prop::sample::Index>(), 0..40),
                ),
                0..3,
            ),
            prop::collection::vec(
                (
                    name(),
                    prop::collection::vec(any::<prop::sample::Index>(), 0..40),
                ),
                0..3,
            ),
        )
            .prop_map(|(nodes, nids, comps, elems, eids, esets, nsets)| {
                let mut m = Mesh::new();
                let nids: Vec<u64> = nids.into_iter().collect();
                let eids: Vec<u64> = eids.into_iter().collect();
                for (i, x) in nodes.iter().enumerate() {
                    m.add_node(*x);
                    m.node_ids[i] = nids[i];
                }
                let mut used = HashSet::new();
                let mut uniq = |n: String| used.insert(n.to_ascii_uppercase()).then_some(n);
                for (k, c) in comps.into_iter().enumerate() {
                    if let Some(c) = uniq(c) {
                        let kind = if k % 2 == 0 {
                            ComponentKind::Thin
                        } else {
                            ComponentKind::Bulk
                        };
                        m.add_component(&c, kind);
                    }
                }
                let nn = m.nodes.len();
                for (i, (k, comp, idx)) in elems.into_iter().enumerate() {
                    let kind = ElementKind::ALL[k];
                    let conn: Vec<u32> = idx[..kind.n_nodes()]
                        .iter()
                        .map(|x| x.index(nn) as u32)
                        .collect();
                    let c = comp as usize % m.components.len();
                    m.add_element(c as u16, Element::new(kind, &conn));
                    m.element_ids[i] = eids[i];
                }
                let ne = m.elements.len();
                for (n, idx) in esets {
                    if let Some(n) = uniq(n) {
                        m.element_sets
                            .insert(n, idx.iter().map(|x| x.index(ne) as u32).collect());
                    }
                }
                for (n, idx) in nsets {
                    if let Some(n) = uniq(n) {
                        m.node_sets
                            .insert(n, idx.iter().map(|x| x.index(nn) as u32).collect());
                    }
                }
                m
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, .. ProptestConfig::default() })]

        /// Round trip: random meshes and names → deck → strict parser → equal mesh.
        #[test]
        fn random_meshes_round_trip(m in random_mesh()) {
            let text = to_inp_string(&m, Some("proptest")).map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert!(text.lines().all(|l| l.len() <= MAX_LINE && l.is_ascii()));
            prop_assert!(text.lines().filter(|l| !l.starts_with('*')).all(|l| l.split(',').count() <= 16));
            let back = parse_inp(&text).map_err(|e| TestCaseError::fail(e.to_string()))?;
            compare_meshes(&m, &back.mesh).map_err(TestCaseError::fail)?;
            for (i, &id) in m.node_ids.iter().enumerate() {
                let j = back.mesh.node_ids.iter().position(|&x| x == id).expect("id");
                for k in 0..3 {
                    let (a, b) = (m.nodes[i][k], back.mesh.nodes[j][k]);
                    // tokens.rs: exact for 0.1 <= |x| < 1e15, else >= 13 digits.
                    if (0.1..1e15).contains(&a.abs()) {
                        prop_assert!(a.to_bits() == b.to_bits(), "{a:e} -> {b:e}");
                    }
                    prop_assert!((a - b).abs() <= crate::inp_text::MAX_REL_ERROR * a.abs(), "{a:e} -> {b:e}");
                }
            }
        }
    }

    fn base_text() -> String {
        to_inp_string(&sample_mesh(), Some("fuzz")).expect("write")
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 512, .. ProptestConfig::default() })]

        #[test]
        fn tokenizer_equals_split_and_trim(s in "[ \t\r\x0b\x0c,a-z0-9.é]{0,40}") {
            let mut toks = Vec::new();
            fill_tokens(&s, &mut toks);
            let want: Vec<&str> = s.split(',').map(str::trim).collect();
            prop_assert_eq!(toks, want);
        }

        #[test]
        fn random_text_never_panics(s in "(\\*|,|[0-9]|\\.|e|-|\n| |[A-Z=]){0,400}") {
            let _ = parse_inp(&s);
        }

        #[test]
        fn mutated_deck_never_panics(
            edits in proptest::collection::vec((any::<prop::sample::Index>(), 0u8..5, "[*,0-9A-Za-z=.\n -]{0,6}"), 1..8)
        ) {
            let mut t: Vec<char> = base_text().chars().collect();
            for (idx, op, s) in edits {
                let at = idx.index(t.len().max(1)).min(t.len());
                match op {
                    0 => { t.insert(at, ','); }
                    1 => { if at < t.len() { t.remove(at); } }
                    2 => { for (k, c) in s.chars().enumerate() { t.insert((at + k).min(t.len()), c); } }
                    3 => { t.insert(at, '\n'); }
                    _ => { if at < t.len() { t[at] = '9'; } }
                }
            }
            let s: String = t.into_iter().collect();
            if let Ok(deck) = parse_inp(&s) {
                prop_assert!(deck.mesh.check().is_ok());
            }
        }
    }
}
