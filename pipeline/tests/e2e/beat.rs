//! A 10-phase DICOM phantom patient (issue 26, 4D output): `pipeline phantom --format dicom
//! --phases 10` → `pipeline cohort import --phases all` → `pipeline run --only qc` (load, crop,
//! heart with the shipped model on the coarse bundle, qc) and its report: 10 heart meshes with
//! identical connectivity, a ParaView series read by `check_pvd.py` beside this file, and the
//! annulus diameter over the cycle within 1 mm of the phantom's truth.
//!
//! `vtkXMLCollectionReader`, the `.pvd` reader, is ParaView's (VTKExtensions), not VTK's: VTK
//! 9.1's Python bindings (Debian's python3-vtk9, which scripts/setup.sh installs) have none, so
//! the script reads the collection's XML and each dataset with VTK's
//! `vtkXMLUnstructuredGridReader`, and uses ParaView's own `vtkPVDReader` where ParaView's
//! Python modules are installed instead (Debian's python3-paraview, which replaces
//! python3-vtk9). Both were run on this test's output when it was written.

use std::path::Path;

use crate::util::{json, run};

/// Study 0 of seed 2: a 25 mm annulus (a 0.75 mm swing over the cycle) and a valve closed at
/// phase 0 (`closure` 0.64), so the leaflets visibly open in systole.
const SEED: &str = "2";
const STUDY: &str = "phantom-000";
const PHASES: usize = 10;

/// `/usr/bin/python3 check_pvd.py PVD` as JSON, or `None` where neither VTK's nor ParaView's
/// Python modules are installed outside CI (scripts/setup.sh installs python3-vtk9).
fn vtk_read(pvd: &Path) -> Option<serde_json::Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/e2e/check_pvd.py");
    let out = std::process::Command::new("/usr/bin/python3")
        .arg(&script)
        .arg(pvd)
        .output()
        .ok()?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let missing = err.contains("No module named 'vtk'");
        assert!(
            missing && std::env::var("CI").as_deref() != Ok("true"),
            "check_pvd.py on {}: {err}",
            pvd.display()
        );
        eprintln!("SKIP VTK reader check: no python3-vtk9 (apt-get install python3-vtk9)");
        return None;
    }
    Some(serde_json::from_slice(&out.stdout).expect("check_pvd.py json"))
}

#[test]
fn a_ten_phase_phantom_patient_gives_a_paraview_cycle_and_its_annulus() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let bundle = root.join("fea_templates/default-coarse");
    let out = tmp.path().join("phantom");
    let phases = PHASES.to_string();
    let (code, _, err) = run(&[
        "phantom",
        "--out",
        out.to_str().expect("utf8"),
        "--count",
        "1",
        "--seed",
        SEED,
        "--format",
        "dicom",
        "--phases",
        &phases,
    ]);
    assert_eq!(code, 0, "{err}");
    let cohort = tmp.path().join("cycle.yaml");
    let (code, _, err) = run(&[
        "cohort",
        "import",
        out.join(STUDY).join("dicom").to_str().expect("utf8"),
        "--out",
        cohort.to_str().expect("utf8"),
        "--phases",
        "all",
        "--template",
        bundle.to_str().expect("utf8"),
    ]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(&cohort).expect("cohort");
    let percents: Vec<String> = (0..PHASES)
        .map(|k| tavr_volume::dicom::phase::format_percent(k as f64 * 100.0 / PHASES as f64))
        .collect();
    for p in &percents {
        assert!(
            text.contains(&format!("  - id: {STUDY}-p{p}\n    patient: \"{STUDY}\"\n")),
            "{text}"
        );
    }

    let (code, stdout, err) = run(&["run", cohort.to_str().expect("utf8"), "--only", "qc", "-q"]);
    assert_eq!(code, 0, "{stdout}\n{err}");
    let pvd = tmp
        .path()
        .join("work/runs/latest/report_files/cycle")
        .join(STUDY)
        .join(format!("{STUDY}.pvd"));
    assert!(pvd.is_file(), "{stdout}\n{err}");
    // `pipeline report` writes the same page again and names the series.
    let (code, stdout, err) = run(&["report", cohort.to_str().expect("utf8")]);
    assert_eq!(code, 0, "{stdout}\n{err}");
    assert!(
        stdout
            .lines()
            .any(|l| l.starts_with(&format!("cardiac cycle of {STUDY}: "))
                && l.ends_with(&format!(
                    "runs/latest/report_files/cycle/{STUDY}/{STUDY}.pvd"
                ))),
        "{stdout}\n{err}"
    );

    // 10 heart meshes, the template's connectivity in each.
    let studies = tmp.path().join("work/studies");
    let meshes: Vec<tavr_mesh::Mesh> = percents
        .iter()
        .map(|p| {
            tavr_mesh::vtu::read_vtu(&studies.join(format!("{STUDY}-p{p}/heart/heart.vtu")))
                .expect("heart.vtu")
        })
        .collect();
    let template = tavr_template::bundle::Bundle::load(&bundle).expect("bundle");
    for m in &meshes {
        assert_eq!(m.elements, template.mesh.elements);
        assert_eq!(m.nodes.len(), template.mesh.nodes.len());
    }

    // The series, as VTK reads it: one dataset per phase at its percent, every one with the
    // template's points and cells and a 3-component displacement, zero at the first phase.
    let page =
        std::fs::read_to_string(tmp.path().join("work/runs/latest/report.html")).expect("page");
    assert!(
        page.contains(&format!("href=\"report_files/cycle/{STUDY}/{STUDY}.pvd\"")),
        "the page links the series"
    );
    assert!(page.contains(&format!("src=\"report_files/cycle/{STUDY}/annulus.svg\"")));
    if let Some(v) = vtk_read(&pvd) {
        eprintln!("{}: {}", v["reader"], v["datasets"]);
        let sets = v["datasets"].as_array().expect("datasets");
        assert_eq!(sets.len(), PHASES, "{v}");
        for (k, (s, m)) in sets.iter().zip(&meshes).enumerate() {
            assert_eq!(
                s["timestep"].as_f64(),
                Some(k as f64 * 100.0 / PHASES as f64),
                "{s}"
            );
            assert_eq!(s["points"].as_u64(), Some(m.nodes.len() as u64), "{s}");
            assert_eq!(s["cells"].as_u64(), Some(m.elements.len() as u64), "{s}");
            assert_eq!(s["components"], 3, "{s}");
            let max = meshes[0]
                .nodes
                .iter()
                .zip(&m.nodes)
                .map(|(a, b)| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt())
                .fold(0f64, f64::max);
            let got = s["max_displacement"].as_f64().expect("max");
            assert!((got - max).abs() < 1e-6, "phase {k}: VTK {got} vs {max}");
        }
    }

    // The annulus over the cycle: qc's diameter (circumcircle of the predicted hinges) against
    // the truth's (the same circle on the phantom's truth mesh of that phase).
    let mut rows = Vec::new();
    for p in &percents {
        let qc = json(&studies.join(format!("{STUDY}-p{p}/qc/qc.json")));
        let truth = json(
            &out.join(STUDY)
                .join(format!("truth/phases/p{p}/phase.json")),
        );
        let got = qc["annulus"]["diameter_mm"].as_f64().expect("qc diameter");
        let want = truth["hinge_circumcircle_mm"].as_f64().expect("truth");
        rows.push((p.clone(), got, want));
    }
    for (p, got, want) in &rows {
        eprintln!(
            "phase {p:>3} %: qc {got:.2} mm, truth {want:.2} mm, error {:+.2} mm",
            got - want
        );
    }
    for (p, got, want) in &rows {
        assert!(
            (got - want).abs() < 1.0,
            "phase {p} %: annulus {got:.2} mm, truth {want:.2} mm"
        );
    }
}
