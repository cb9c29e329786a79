//! The deck stage on a small phantom cohort: correspondence, counts, placement, meshio.

use std::collections::HashMap;
use std::path::Path;

use tavr_deck::geom::RootFrame;
use tavr_deck::template_deck::{self, CRIMPER_ID0, STENT_ID0};
use tavr_deck::{DeckParams, DeckSummary, FeaCheckParams, deck_stage, fea_check_stage};

use crate::util;

/// meshio's view of a deck (points, cells per type), or `None` (with a message) without meshio.
pub fn meshio_counts(path: &Path) -> Option<(usize, HashMap<String, usize>)> {
    let script = "import sys, json, collections, meshio\nm = meshio.read(sys.argv[1], file_format='abaqus')\nc = collections.Counter()\nfor b in m.cells: c[b.type] += len(b.data)\nprint(json.dumps([int(m.points.shape[0]), c]))\n";
    for py in [util::python(), "python3".into()] {
        let Ok(out) = std::process::Command::new(&py)
            .arg("-c")
            .arg(script)
            .arg(path)
            .output()
        else {
            continue;
        };
        if out.status.success() {
            let (n, cells): (usize, HashMap<String, usize>) =
                serde_json::from_slice(&out.stdout).expect("meshio json");
            return Some((n, cells));
        }
        let err = String::from_utf8_lossy(&out.stderr);
        if !err.contains("No module named") {
            panic!("meshio failed on {}: {err}", path.display());
        }
    }
    eprintln!("SKIP meshio check: meshio not importable (python3 -m pip install meshio numpy)");
    None
}

#[test]
fn cohort_decks_match_their_studies_and_solve() {
    let b = util::coarse();
    let tpl = template_deck::load(&b).expect("template deck");
    let with_ccx = util::have_ccx();
    for i in 0..3 {
        let (mut m, _) = util::patient(i);
        let n_ca = if i == 2 {
            0
        } else {
            util::add_ca(&mut m, 4 + 2 * i, true, "Calc_patch")
        };
        let dir = tempfile::tempdir().expect("tmp");
        let s: DeckSummary = deck_stage(
            &m,
            &b,
            &DeckParams::default(),
            &util::prov("s1"),
            dir.path(),
        )
        .expect("deck");
        let path = dir.path().join("tavr.inp");
        let text = std::fs::read_to_string(&path).expect("tavr.inp");
        // The crimper's SFM3D4R block is read by neither tavr-mesh nor meshio (solid and shell
        // types only): both read the deck without it, and its element lines are counted here.
        let (solids, n_crimper) = tavr_deck::text::without_surface_elements(&text);
        let deck = tavr_mesh::inp::parse_inp(&solids).expect("our reader").mesh;
        let solids_path = dir.path().join("tavr_solids.inp");
        std::fs::write(&solids_path, solids.as_bytes()).expect("write");
        // Node coordinates equal the study's (ids kept): exactly for 0.1 <= |x| < 1e15, else to
        // the ≤ 20-character format's bound (tavr_mesh::inp_text).
        let by_id: HashMap<u64, [f64; 3]> = deck
            .node_ids
            .iter()
            .copied()
            .zip(deck.nodes.iter().copied())
            .collect();
        let mut exact = 0;
        for (id, x) in m.node_ids.iter().zip(&m.nodes) {
            let y = by_id[id];
            for a in 0..3 {
                if (0.1..1e15).contains(&x[a].abs()) {
                    assert_eq!(x[a].to_bits(), y[a].to_bits(), "node {id}: {x:?} vs {y:?}");
                    exact += 1;
                }
                assert!(
                    (x[a] - y[a]).abs() <= tavr_mesh::inp_text::MAX_REL_ERROR * x[a].abs(),
                    "node {id}: {x:?} vs {y:?}"
                );
            }
        }
        assert!(
            exact as f64 >= 0.99 * 3.0 * m.nodes.len() as f64,
            "{exact} exact coordinates"
        );
        let m_t = &tpl.manifest;
        let n_ca_nodes = m.nodes.len() - b.mesh.nodes.len();
        assert_eq!(
            deck.nodes.len(),
            m_t.n_heart_nodes + m_t.n_stent_nodes + m_t.n_crimper_nodes + n_ca_nodes
        );
        assert_eq!(
            deck.elements.len(),
            m_t.n_heart_elements + m_t.n_stent_elements + n_ca
        );
        assert_eq!(n_crimper, m_t.n_crimper_elements);
        assert_eq!(
            (s.n_nodes, s.n_elements, s.n_ca_elements),
            (deck.nodes.len(), deck.elements.len() + n_crimper, n_ca)
        );
        if n_ca > 0 {
            let ca = deck.component_index("CA").expect("CA element set");
            assert_eq!(deck.component_elements(ca).count(), n_ca);
        }
        // deck.json's counts per component agree with the deck as read back (the crimper's
        // with the element lines counted above).
        assert_eq!(
            s.components.iter().map(|c| c.n_elements).sum::<usize>(),
            s.n_elements
        );
        for c in &s.components {
            assert_eq!(
                c.elements.values().sum::<usize>(),
                c.n_elements,
                "{}",
                c.name
            );
            if c.name == "CRIMPER" {
                assert_eq!(c.n_elements, n_crimper);
                continue;
            }
            let k = deck.component_index(&c.name).expect("element set");
            let els: Vec<u32> = deck.component_elements(k).collect();
            assert_eq!(els.len(), c.n_elements, "{}", c.name);
            let nodes: std::collections::HashSet<u32> = els
                .iter()
                .flat_map(|&e| deck.elements[e as usize].nodes().to_vec())
                .collect();
            assert_eq!(nodes.len(), c.n_nodes, "{}", c.name);
        }
        let stent = s
            .components
            .iter()
            .find(|c| c.name == "STENT")
            .expect("STENT");
        assert_eq!(stent.elements.get("C3D8R"), Some(&m_t.n_stent_elements));
        let fm = &s.frame_mesh;
        assert_eq!(
            (fm.width_divisions, fm.thickness_divisions, fm.n_elements),
            (3, 3, m_t.n_stent_elements)
        );
        // Placement, measured independently on the deck: plane through the three hinges.
        let lm = &b.manifest.landmarks;
        let at = |id: u64| by_id[&id];
        let f =
            RootFrame::from_landmarks(lm.hinges.map(at), lm.commissures.map(at)).expect("frame");
        let lowest = deck
            .node_ids
            .iter()
            .zip(&deck.nodes)
            .filter(|(id, _)| **id > STENT_ID0 && **id < CRIMPER_ID0)
            .map(|(_, x)| f.height(*x))
            .fold(f64::INFINITY, f64::min);
        eprintln!(
            "study {i}: annulus {:.2} mm, stent lowest point {:.6} mm below the annulus, {} Ca tets",
            s.annulus_diameter_mm, -lowest, n_ca
        );
        assert!((-lowest - 5.0).abs() <= 0.1, "lowest point {lowest}");
        assert!((s.stent_lowest_point_below_annulus_mm - 5.0).abs() < 1e-9);
        // Every keyword line is the template's or one of the calcification ones.
        let tpl_kw: std::collections::HashSet<&str> = tpl
            .text
            .lines()
            .filter(|l| l.starts_with('*') && !l.starts_with("**"))
            .collect();
        for l in text
            .lines()
            .filter(|l| l.trim_start().starts_with('*') && !l.trim_start().starts_with("**"))
        {
            assert!(
                tpl_kw.contains(l)
                    || l == "*ELEMENT, TYPE=C3D4, ELSET=CA"
                    || l == "*SURFACE, NAME=CA_S, TYPE=ELEMENT"
                    || l == "*CONTACT EXCLUSIONS"
                    || l == "*SOLID SECTION, ELSET=CA, MATERIAL=CALCIUM",
                "unexpected keyword line {l:?}"
            );
        }
        if let Some((n, cells)) = meshio_counts(&solids_path) {
            assert_eq!(n, deck.nodes.len(), "meshio point count");
            assert_eq!(cells.get("tetra").copied().unwrap_or(0), n_ca);
            assert_eq!(cells.values().sum::<usize>(), deck.elements.len());
        }
        if with_ccx {
            let fea = tempfile::tempdir().expect("tmp");
            let r = fea_check_stage(&m, &b, &FeaCheckParams::default(), fea.path())
                .unwrap_or_else(|e| panic!("study {i}: {e}"));
            eprintln!(
                "study {i}: fea_check converged in {:.1} s, max |u| {:.2} mm",
                r.wall_time_s,
                r.max_displacement_mm.unwrap_or(f64::NAN)
            );
            if let Some((n, _)) = meshio_counts(&fea.path().join("fea.inp")) {
                assert_eq!(n, m.nodes.len());
            }
        }
    }
}

#[test]
fn template_mesh_gives_the_template_deck_back() {
    // The node swap with the template's own coordinates reproduces the template deck except
    // for the heading text, the provenance comments after it and the dropped markers.
    let b = util::coarse();
    let tpl = template_deck::load(&b).expect("template deck");
    // The template's 23 mm annulus lies on the 26/29 mm boundary of the sizing chart: name
    // the template deck's own 26 mm size.
    let p = DeckParams {
        device: tavr_deck::devices::DeviceChoice {
            size_mm: Some(26.0),
            ..Default::default()
        },
        ..DeckParams::default()
    };
    let (text, _) =
        tavr_deck::deck::build_deck(&b.mesh, &b, &tpl, &p, &util::prov("s1")).expect("deck");
    let keep = |t: &str| -> Vec<String> {
        t.lines()
            .filter(|l| {
                const PROVENANCE: [&str; 7] = [
                    "** study: ",
                    "** cohort: ",
                    "** bundle: ",
                    "** model: ",
                    "** template deck: ",
                    "** generator: ",
                    "** deck params: ",
                ];
                !l.starts_with("** @TAVR-DECK")
                    && !l.starts_with("TAVR deployment")
                    && !PROVENANCE.iter().any(|p| l.starts_with(p))
            })
            .map(str::to_string)
            .collect()
    };
    assert_eq!(keep(&text), keep(&tpl.text));
}

/// The study mesh with its nodes in reverse order (same ids, coordinates and elements), which
/// takes `study::split` off its template-order fast path.
fn reversed_nodes(m: &tavr_mesh::Mesh) -> tavr_mesh::Mesh {
    let mut r = m.clone();
    let n = m.nodes.len();
    r.nodes.reverse();
    r.node_ids.reverse();
    for e in &mut r.elements {
        let nodes: Vec<u32> = e.nodes().iter().map(|&i| (n - 1) as u32 - i).collect();
        *e = tavr_mesh::Element::new(e.kind, &nodes);
    }
    for s in r.node_sets.values_mut() {
        for i in s.iter_mut() {
            *i = (n - 1) as u32 - *i;
        }
    }
    r
}

#[test]
fn split_fast_path_agrees_with_the_general_path() {
    use tavr_deck::study::split;
    let b = util::coarse();
    let (mut m, _) = util::patient(1);
    util::add_ca(&mut m, 6, true, "Calc_patch");
    util::add_ca(&mut m, 3, false, "Calc_float");
    let fast = split(&m, &b).expect("fast path");
    let general = split(&reversed_nodes(&m), &b).expect("general path");
    assert_eq!(fast.heart_nodes, general.heart_nodes);
    assert_eq!(fast.ca.tets, general.ca.tets);
    assert_eq!(fast.ca.shared_nodes, general.ca.shared_nodes);
    assert!(fast.ca.shared_nodes > 0);
    // Calcification nodes in study order: reversed in the reversed mesh.
    let mut g = general.ca.nodes.clone();
    g.reverse();
    assert_eq!(fast.ca.nodes, g);

    // Both paths refuse the same broken meshes.
    type Breaker<'a> = Box<dyn Fn(&mut tavr_mesh::Mesh) + 'a>;
    let broken: Vec<(&str, Breaker<'_>)> = vec![
        (
            "added node reuses a template id",
            Box::new(|m| *m.node_ids.last_mut().expect("a node") = b.mesh.node_ids[3]),
        ),
        (
            "unused added node",
            Box::new(|m| {
                m.nodes.push([0.0; 3]);
                m.node_ids.push(99_999_999);
            }),
        ),
        (
            "template element moved to a node",
            Box::new(|m| {
                let e = &m.elements[7];
                let mut nodes = e.nodes().to_vec();
                nodes[0] = nodes[1];
                m.elements[7] = tavr_mesh::Element::new(e.kind, &nodes);
            }),
        ),
        ("non-finite node", Box::new(|m| m.nodes[5][1] = f64::NAN)),
        (
            "calcification tet in a template component",
            Box::new(|m| *m.element_component.last_mut().expect("an element") = 0),
        ),
    ];
    for (what, f) in broken {
        let mut x = m.clone();
        f(&mut x);
        assert!(split(&x, &b).is_err(), "fast path accepted: {what}");
        assert!(
            split(&reversed_nodes(&x), &b).is_err(),
            "general path accepted: {what}"
        );
    }
}

#[test]
fn crimper_is_a_closed_cylinder_facing_outwards() {
    let p = tavr_deck::stent::CrimperParams::default().build(26.0, 40.0);
    assert_eq!(p.quads.len(), 60 * 30);
    assert_eq!(p.nodes.len(), 60 * 31);
    for q in &p.quads {
        let x: Vec<[f64; 3]> = q.iter().map(|&i| p.nodes[i as usize]).collect();
        let (u, v) = (
            [x[2][0] - x[0][0], x[2][1] - x[0][1], x[2][2] - x[0][2]],
            [x[3][0] - x[1][0], x[3][1] - x[1][1], x[3][2] - x[1][2]],
        );
        let n = tavr_deck::geom::cross(u, v);
        let c = [0, 1].map(|a| x.iter().map(|y| y[a]).sum::<f64>() / 4.0);
        assert!(n[0] * c[0] + n[1] * c[1] > 0.0, "normal points inwards");
        assert!(n[2].abs() < 1e-9);
    }
    // Every edge is shared by two quads or lies on an end ring: closed round.
    let mut edges = std::collections::HashMap::new();
    for q in &p.quads {
        for k in 0..4 {
            let (a, b) = (q[k], q[(k + 1) % 4]);
            *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    }
    let open = edges.values().filter(|&&n| n == 1).count();
    assert_eq!(open, 2 * 60, "only the two end rings are open");
}

#[test]
fn outflow_tips_are_the_top_crowns() {
    let p = tavr_deck::stent::StentParams::default();
    let st = p.build().expect("build");
    // One node column through the thickness at each of the 15 crown tips.
    assert_eq!(st.outflow.len(), 15 * (p.thickness_divisions + 1));
    for &i in &st.outflow {
        assert!((st.part.nodes[i as usize][2] - st.length_mm).abs() < 1e-9);
    }
}

/// The crimper and the contact definitions of a study deck: SFM3D4R crimper with its inner
/// face as contact surface, frame self-contact, leaflet-wall contact, the outflow tips held in
/// `RELEASE`, and calcium-tissue contact with the stitched components excluded.
#[test]
fn crimper_and_contact_of_a_study_deck() {
    let b = util::coarse();
    let tpl = template_deck::load(&b).expect("template deck");
    let deck_text = |stitched: bool| {
        let (mut m, _) = util::patient(0);
        util::add_ca(&mut m, 4, stitched, "Calc_patch");
        tavr_deck::deck::build_deck(&m, &b, &tpl, &DeckParams::default(), &util::prov("s1"))
            .expect("deck")
            .0
    };
    let text = deck_text(true);
    let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with("**")).collect();
    let after = |kw: &str| -> Vec<&str> {
        let k = lines
            .iter()
            .position(|l| *l == kw)
            .unwrap_or_else(|| panic!("no {kw}"));
        lines[k + 1..]
            .iter()
            .take_while(|l| !l.starts_with('*'))
            .copied()
            .collect()
    };
    assert_eq!(
        after("*ELEMENT, TYPE=SFM3D4R, ELSET=CRIMPER").len(),
        tpl.manifest.n_crimper_elements
    );
    assert_eq!(
        after("*SURFACE, NAME=CRIMPER_S, TYPE=ELEMENT"),
        ["CRIMPER, SNEG"]
    );
    assert!(!lines.iter().any(|l| l.contains("C3D8R, ELSET=SHEATH")));
    let release = lines
        .iter()
        .position(|l| l.starts_with("*STEP, NAME=RELEASE"))
        .expect("release");
    let rel = &lines[release..];
    let inc = rel
        .iter()
        .position(|l| *l == "*CONTACT INCLUSIONS")
        .expect("inclusions");
    let pairs: Vec<&str> = rel[inc + 1..]
        .iter()
        .take_while(|l| !l.starts_with('*'))
        .copied()
        .collect();
    assert_eq!(
        pairs,
        [
            "STENT_S, CRIMPER_S",
            "STENT_S,",
            "STENT_S, TISSUE_S",
            "LEAFLETS_S, AORTA_S",
            "CA_S, TISSUE_S"
        ]
    );
    // add_ca stitches the patch to LEAFLET1's top faces: that pair alone is excluded.
    assert_eq!(rel[inc + 1 + pairs.len()], "*CONTACT EXCLUSIONS");
    assert_eq!(rel[inc + 2 + pairs.len()], "CA_S, LEAFLET1_S");
    assert!(rel[inc + 3 + pairs.len()].starts_with('*'));
    assert!(rel.contains(&"STENT_OUTFLOW, 2, 3"));
    assert!(!rel.contains(&"STENT_INFLOW, 2, 3"));
    // A floating piece shares no node: included against the tissue, nothing excluded.
    let text = deck_text(false);
    assert!(text.contains("\nCA_S, TISSUE_S\n"));
    assert!(!text.contains("*CONTACT EXCLUSIONS"));
}

/// The device library: sizes 23/26/29/34 mm of the self-expanding family with the Evolut R /
/// PRO sizing chart's ranges; the smallest size whose range holds the annulus is chosen, the
/// cohort's size wins, and every size has the template frame's connectivity.
#[test]
fn device_sizes_are_chosen_from_the_annulus() {
    use tavr_deck::devices::{DeviceChoice, choose, family};
    let auto = DeviceChoice::default();
    for (annulus, size, in_range) in [
        (17.0, 23.0, false),
        (18.0, 23.0, true),
        (20.0, 23.0, true),
        (20.5, 26.0, true),
        (23.0, 26.0, true),
        (24.9, 29.0, true),
        (27.0, 34.0, true),
        (30.0, 34.0, true),
        (31.5, 34.0, false),
    ] {
        let c = choose(&auto, annulus).expect("choice");
        assert_eq!(
            (c.size_mm, c.in_range),
            (size, in_range),
            "annulus {annulus}"
        );
        assert_eq!(c.chosen_by, "annulus");
    }
    let fixed = DeviceChoice {
        size_mm: Some(29.0),
        ..DeviceChoice::default()
    };
    let c = choose(&fixed, 21.0).expect("choice");
    assert_eq!(
        (c.size_mm, c.in_range, c.chosen_by.as_str()),
        (29.0, false, "cohort")
    );
    assert!(
        choose(
            &DeviceChoice {
                size_mm: Some(27.0),
                ..DeviceChoice::default()
            },
            21.0
        )
        .is_err()
    );
    assert!(
        choose(
            &DeviceChoice {
                family: Some("balloon".into()),
                ..DeviceChoice::default()
            },
            21.0
        )
        .is_err()
    );
    // A size step counts from the annulus's size (a study variant's `device_size: +1`); past
    // either end of the family, or with a fixed size, it is refused naming the sizes.
    let step = |size_step| DeviceChoice {
        size_step,
        ..DeviceChoice::default()
    };
    for (annulus, size_step, size) in [(20.5, 1, 29.0), (20.5, -1, 23.0), (17.0, 3, 34.0)] {
        let c = choose(&step(size_step), annulus).expect("stepped choice");
        assert_eq!((c.size_mm, c.chosen_by.as_str()), (size, "annulus_step"));
        assert!(
            c.reason.contains(&format!("{size_step:+} size(s)")),
            "{}",
            c.reason
        );
    }
    let e = choose(&step(1), 28.0)
        .expect_err("no size above 34 mm")
        .to_string();
    assert!(
        e.contains("+1 size(s) from the 34 mm size") && e.contains("23 mm, 26 mm"),
        "{e}"
    );
    assert!(choose(&step(-1), 19.0).is_err());
    let both = DeviceChoice {
        size_mm: Some(26.0),
        size_step: 1,
        ..DeviceChoice::default()
    };
    assert!(choose(&both, 21.0).is_err() && both.check().is_err());
    // Without a step the params serialise as before the field (the deck's cache key).
    let v = serde_json::to_value(step(0)).expect("json");
    assert!(v.get("size_step").is_none(), "{v}");
    let fam = family("self-expanding-diamond").expect("family");
    let base = tavr_deck::TemplateDeckParams::default().stent;
    let t = base.build().expect("26 mm");
    for s in &fam.sizes {
        let f = fam.stent(&base, s.size_mm).build().expect("size");
        assert_eq!(f.part.hexes, t.part.hexes, "{} mm connectivity", s.size_mm);
        let r = f
            .part
            .nodes
            .iter()
            .map(|x| x[0].hypot(x[1]))
            .fold(0.0, f64::max);
        assert!((r - s.size_mm / 2.0).abs() < 1e-9);
    }
}

/// A study deck carries the chosen size: placed frame of that diameter, crimp travel to the
/// same crimped diameter, and deck.json's `device` with a range that holds the annulus.
#[test]
fn study_decks_use_the_size_their_annulus_needs() {
    let b = util::coarse();
    let tpl = template_deck::load(&b).expect("template deck");
    let mut sizes = std::collections::BTreeSet::new();
    for i in 0..6 {
        let (m, _) = util::patient(i);
        for annulus in [None, Some(27.5)] {
            let (text, s) = tavr_deck::deck::build_deck_sized(
                &m,
                &b,
                &tpl,
                &DeckParams::default(),
                &util::prov("s1"),
                annulus,
            )
            .expect("deck");
            let d = &s.device;
            let a = annulus.unwrap_or(s.annulus_diameter_mm);
            assert_eq!(d.annulus_diameter_mm, a);
            if (18.0..=30.0).contains(&a) {
                assert!(s.sizing_in_range && d.in_range, "study {i}: {d:?}");
                assert!(d.annulus_range_mm[0] <= a && a <= d.annulus_range_mm[1]);
            }
            sizes.insert(d.size_mm as u32);
            // Frame radius of the chosen size, measured on the deck around the root axis.
            let (solids, _) = tavr_deck::text::without_surface_elements(&text);
            let deck = tavr_mesh::inp::parse_inp(&solids).expect("reads").mesh;
            let r = deck
                .node_ids
                .iter()
                .zip(&deck.nodes)
                .filter(|(id, _)| **id > STENT_ID0 && **id < CRIMPER_ID0)
                .map(|(_, x)| {
                    let v = tavr_deck::geom::sub(*x, s.annulus_centre);
                    let h = tavr_deck::geom::dot(v, s.axis);
                    tavr_deck::geom::norm(tavr_deck::geom::sub(
                        v,
                        tavr_deck::geom::scale(s.axis, h),
                    ))
                })
                .fold(0.0, f64::max);
            assert!((r - d.size_mm / 2.0).abs() < 1e-6, "frame radius {r}");
            // Crimp travel: from the crimper's start radius to the 3 mm crimped radius.
            let want = 3.0 - (d.size_mm / 2.0 + 0.5);
            let line = text
                .lines()
                .find(|l| l.starts_with("CRIMPER_NODES, 1, 1, "))
                .expect("crimp line");
            let got: f64 = line
                .rsplit(',')
                .next()
                .and_then(|x| x.trim().parse().ok())
                .expect("crimp travel");
            assert!((got - want).abs() < 1e-9, "{line}");
        }
    }
    assert!(sizes.len() >= 2, "sizes used: {sizes:?}");
}

/// The deck stage's cache key does not read the device library: its digest is pinned, so a
/// change to `fea_templates/devices/` fails here until the digest and the deck stage VERSION
/// (pipeline/src/stages/deck.rs) are updated together.
#[test]
fn device_library_is_pinned() {
    assert_eq!(
        tavr_deck::devices::library_digest(),
        tavr_deck::devices::LIBRARY_DIGEST,
        "device library changed: update LIBRARY_DIGEST and bump the deck stage VERSION"
    );
}
