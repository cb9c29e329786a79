//! `stages.deck.variants` (COHORT.md, "Study variants"): a 3-depth grid gives 3 decks per study
//! (`studies/<id>/deck/d3|d5|d7/tavr.inp`), each passing the strict keyword check and the
//! meshio read-back; cached and resumed like every job; a changed grid keeps what it still
//! lists, and without the grid the plain deck is the default variant's store entry. A dry-run
//! `submit --with-abaqus` writes one Abaqus task per variant deck.

use std::collections::HashMap;
use std::path::Path;

use super::util::{json, phantom_cohort, run};

/// The `--explain` line of job `name` (`phantom-000/deck/d5`).
fn explained<'a>(out: &'a str, name: &str) -> &'a str {
    out.lines()
        .find(|l| l.split_whitespace().next() == Some(name))
        .unwrap_or_else(|| panic!("no `{name}` in --explain:\n{out}"))
}

/// meshio's node and cell counts of an Abaqus deck, or `None` without meshio (as the deck
/// crate's tests: the venv of the dev machines, else `python3`).
fn meshio_counts(path: &Path) -> Option<(usize, HashMap<String, usize>)> {
    let script = "import sys, json, collections, meshio\nm = meshio.read(sys.argv[1], file_format='abaqus')\nc = collections.Counter()\nfor b in m.cells: c[b.type] += len(b.data)\nprint(json.dumps([int(m.points.shape[0]), c]))\n";
    for py in ["/var/tmp/venv/bin/python", "python3"] {
        let Ok(out) = std::process::Command::new(py)
            .arg("-c")
            .arg(script)
            .arg(path)
            .output()
        else {
            continue;
        };
        if out.status.success() {
            return Some(serde_json::from_slice(&out.stdout).expect("meshio json"));
        }
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("No module named"),
            "meshio failed on {}: {err}",
            path.display()
        );
    }
    eprintln!("SKIP meshio check: meshio not importable (python3 -m pip install meshio numpy)");
    None
}

/// The deck passes `tavr_deck::keywords::check` for Abaqus/Explicit, and tavr-mesh's reader
/// and meshio read the same nodes and solid elements (without the crimper's SFM3D4R block,
/// which neither knows: stages/deck/README.md).
fn check_deck(deck_dir: &Path) {
    let text = std::fs::read_to_string(deck_dir.join("tavr.inp")).expect("tavr.inp");
    if let Err(v) = tavr_deck::keywords::check(&text, tavr_deck::keywords::Product::Explicit) {
        let v: Vec<String> = v.iter().map(ToString::to_string).collect();
        panic!("{}: keyword check:\n{}", deck_dir.display(), v.join("\n"));
    }
    let (solids, n_crimper) = tavr_deck::text::without_surface_elements(&text);
    assert!(n_crimper > 0);
    let ours = tavr_mesh::inp::parse_inp(&solids).expect("our reader").mesh;
    let tmp = tempfile::tempdir().expect("tmp");
    let path = tmp.path().join("tavr_solids.inp");
    std::fs::write(&path, solids.as_bytes()).expect("write");
    if let Some((n, cells)) = meshio_counts(&path) {
        assert_eq!(n, ours.nodes.len(), "{}: meshio points", deck_dir.display());
        assert_eq!(
            cells.values().sum::<usize>(),
            ours.elements.len(),
            "{}: meshio cells",
            deck_dir.display()
        );
    }
}

#[test]
fn a_depth_grid_gives_checked_decks_per_study_cached_and_submitted() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("cohort");
    let cohort = phantom_cohort(&out, 2, 11, &dir.path().join("model"));
    let base = std::fs::read_to_string(&cohort).expect("cohort");
    let with_grid = |grid: &str| {
        let text = base.replacen(
            "stages:\n",
            &format!("stages:\n  deck: {{ variants: {grid} }}\n"),
            1,
        );
        std::fs::write(&cohort, text).expect("write");
    };
    let c = cohort.to_str().expect("utf8");
    let work = out.join("work");
    let studies = ["phantom-000", "phantom-001"];

    with_grid("{ depth_below_annulus_mm: [3, 5, 7] }");
    let (code, _, err) = run(&["run", c, "-q", "--only", "deck", "--no-report"]);
    assert_eq!(code, 0, "{err}");
    let mut keys = HashMap::new();
    for s in studies {
        let deck = work.join(format!("studies/{s}/deck"));
        assert!(
            !deck.join("tavr.inp").exists(),
            "{s}: a plain deck beside the variants"
        );
        for d in [3, 5, 7] {
            let v = deck.join(format!("d{d}"));
            check_deck(&v);
            let summary = json(&v.join("deck.json"));
            assert_eq!(summary["stent_offset_mm"], f64::from(d), "{s}/d{d}");
            let params = format!("\"depth_below_annulus_mm\":{d}.0");
            assert!(
                std::fs::read_to_string(v.join("tavr.inp"))
                    .expect("tavr.inp")
                    .contains(&params),
                "{s}/d{d}: deck params"
            );
        }
        // Each variant is its own job: own key, own record, own summary entry.
        let summary = json(&work.join("runs/latest/summary.json"));
        let st = summary["studies"]
            .as_array()
            .expect("studies")
            .iter()
            .find(|x| x["id"] == s)
            .expect("study")["stages"]
            .as_array()
            .expect("stages")
            .clone();
        let decks: Vec<&serde_json::Value> = st.iter().filter(|x| x["stage"] == "deck").collect();
        assert_eq!(decks.len(), 3, "{s}");
        for (x, d) in decks.iter().zip(["d3", "d5", "d7"]) {
            assert_eq!(x["variant"], d);
            assert_eq!(x["status"], "done");
            assert_eq!(x["output"], format!("studies/{s}/deck/{d}"));
            keys.insert((s, d), x["key"].as_str().expect("key").to_string());
            assert!(work.join(format!("state/{s}/deck/{d}.json")).is_file());
        }
    }
    assert_eq!(
        keys.values()
            .collect::<std::collections::BTreeSet<_>>()
            .len(),
        6,
        "distinct keys"
    );

    // Resumed like every job: a second run finds every variant fresh.
    let (code, o, err) = run(&["run", c, "--only", "deck", "--explain", "--no-report"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        explained(&o, "phantom-001/deck/d7").ends_with("fresh"),
        "{o}"
    );
    assert!(!o.contains("run:"), "{o}");

    // `submit --with-abaqus` (dry run): one Abaqus task per variant deck.
    let (code, o, err) = run(&["submit", c, "--dry-run", "--with-abaqus", "--json"]);
    assert_eq!(code, 0, "{err}");
    let jobs: serde_json::Value = serde_json::from_str(&o).expect("jobs json");
    let decks: Vec<&str> = jobs["decks"]
        .as_array()
        .expect("decks")
        .iter()
        .map(|d| d.as_str().expect("deck"))
        .collect();
    assert_eq!(
        decks,
        [
            "phantom-000/d3",
            "phantom-000/d5",
            "phantom-000/d7",
            "phantom-001/d3",
            "phantom-001/d5",
            "phantom-001/d7"
        ]
    );
    let step = jobs["steps"]
        .as_array()
        .expect("steps")
        .iter()
        .find(|s| s["name"] == "abaqus_0")
        .expect("abaqus_0");
    assert_eq!(step["array"], "0-5");
    let slurm = work.join(format!(
        "runs/{}/slurm",
        jobs["run_id"].as_str().expect("run id")
    ));
    let list = std::fs::read_to_string(slurm.join("decks.txt")).expect("decks.txt");
    assert_eq!(list.lines().nth(4), Some("phantom-001 d5"), "{list}");
    let script = std::fs::read_to_string(slurm.join("abaqus.sbatch")).expect("abaqus.sbatch");
    assert!(script.contains("decks.txt"), "{script}");

    // A changed grid: what it still lists is fresh (`d5-auto` is `d5`'s params), the new size
    // step runs, the links of values it no longer lists go. One size up from the family's
    // largest size fails that variant's job alone, naming the sizes (with this seed,
    // phantom-001's annulus gets the 34 mm size; phantom-000's a smaller one).
    with_grid("{ depth_below_annulus_mm: [5], device_size: [auto, +1] }");
    let (code, o, err) = run(&["run", c, "--only", "deck", "--explain", "--no-report"]);
    assert!(code == 0 || code == 100, "{err}");
    assert!(
        explained(&o, "phantom-000/deck/d5-auto").ends_with("fresh"),
        "{o}"
    );
    assert!(
        explained(&o, "phantom-000/deck/d5-p1").contains("run: missing"),
        "{o}"
    );
    let sizes = tavr_deck::devices::family(tavr_deck::devices::DEFAULT_FAMILY)
        .expect("family")
        .sizes;
    let mut stepped = 0;
    for s in studies {
        let deck = work.join(format!("studies/{s}/deck"));
        for gone in ["d3", "d5", "d7"] {
            assert!(!deck.join(gone).exists(), "{s}/{gone} still linked");
        }
        let auto = json(&deck.join("d5-auto/deck.json"));
        let mm = auto["device"]["size_mm"].as_f64().expect("size");
        let at = sizes
            .iter()
            .position(|x| x.size_mm == mm)
            .expect("library size");
        if at + 1 == sizes.len() {
            assert!(
                !deck.join("d5-p1").exists(),
                "{s}: a deck above the largest size"
            );
            assert!(
                err.contains(&format!(
                    "{s}  deck/d5-p1: invalid parameter `device`: +1 size(s) from the {mm} mm size"
                )) && err.contains("has no such size (it has: 23 mm, 26 mm, 29 mm, 34 mm)"),
                "{err}"
            );
            continue;
        }
        let up = json(&deck.join("d5-p1/deck.json"));
        assert_eq!(up["device"]["chosen_by"], "annulus_step");
        assert_eq!(
            up["device"]["size_mm"],
            sizes[at + 1].size_mm,
            "{s}: one size up"
        );
        check_deck(&deck.join("d5-p1"));
        stepped += 1;
    }
    assert!(stepped > 0, "no study had a size above its annulus's");

    // Without the grid the plain deck (default depth 5 mm, size from the annulus) is the
    // `d5` variant's store entry: fresh, and linked at `studies/<id>/deck/` again.
    std::fs::write(&cohort, &base).expect("write");
    let (code, o, err) = run(&["run", c, "--only", "deck", "--explain", "--no-report"]);
    assert_eq!(code, 0, "{err}");
    assert!(explained(&o, "phantom-000/deck").ends_with("fresh"), "{o}");
    let summary = json(&work.join("runs/latest/summary.json"));
    for s in summary["studies"].as_array().expect("studies") {
        let id = s["id"].as_str().expect("id");
        let plain = s["stages"]
            .as_array()
            .expect("stages")
            .iter()
            .find(|x| x["stage"] == "deck")
            .expect("deck");
        assert!(plain.get("variant").is_none());
        let d5 = keys
            .iter()
            .find(|((st, d), _)| *st == id && *d == "d5")
            .expect("d5")
            .1;
        assert_eq!(plain["key"].as_str(), Some(d5.as_str()), "{id}");
        let deck = work.join(format!("studies/{id}/deck"));
        assert!(
            std::fs::symlink_metadata(&deck)
                .expect("link")
                .file_type()
                .is_symlink()
        );
        assert!(deck.join("tavr.inp").is_file());
    }
}

#[test]
fn a_bad_grid_is_a_cohort_error_naming_the_field() {
    let dir = tempfile::tempdir().expect("tmp");
    let ct = dir.path().join("ct.nii.gz");
    std::fs::write(&ct, b"").expect("write");
    let cohort = dir.path().join("cohort.yaml");
    for (grid, want) in [
        ("{ depth: [3] }", "unknown axis `depth`"),
        ("{ device_size: [auto, big] }", "`device_size` value `big`"),
        ("{ device_size: [27] }", "no 27 mm size"),
        ("{ depth_below_annulus_mm: [5, 5.0] }", "`d5` twice"),
    ] {
        std::fs::write(
            &cohort,
            format!(
                "cohort: v\nwork_dir: work\nstages:\n  deck: {{ variants: {grid} }}\nstudies:\n  - {{ id: s1, ct: ct.nii.gz }}\n"
            ),
        )
        .expect("write");
        let (code, _, err) = run(&["validate", cohort.to_str().expect("utf8")]);
        assert_eq!(code, 96, "{grid}: {err}");
        assert!(
            err.contains(want) && err.contains("cohort.yaml:4:"),
            "{grid}: {err}"
        );
    }
}
