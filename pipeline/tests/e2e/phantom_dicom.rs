//! `pipeline phantom --format dicom` (issue 26 item 7): one phantom written as NIfTI and as a
//! DICOM series from the same seed loads to the same volume and gives the same heart mesh (the
//! shipped model on the coarse bundle), and the series, its files renamed at random and split
//! across two folders, still loads to that volume.

use std::path::{Path, PathBuf};

use tavr_volume::{ReadOptions, Volume, read_volume};

use crate::util::{json, run};

/// Its study 0 is written with an oblique LPS affine (rotated axes), the hardest geometry.
const SEED: &str = "6";
const STUDY: &str = "phantom-000";

/// `pipeline phantom --count 1 --seed SEED` with the coarse bundle into `out`, with `extra`
/// options: (exit code, stderr).
fn phantom_with(out: &Path, extra: &[&str]) -> (i32, String) {
    let bundle = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fea_templates/default-coarse");
    let mut args = vec![
        "phantom",
        "--out",
        out.to_str().expect("utf8"),
        "--count",
        "1",
        "--seed",
        SEED,
        "--template",
        bundle.to_str().expect("utf8"),
    ];
    args.extend_from_slice(extra);
    let (code, _, err) = run(&args);
    (code, err)
}

/// [`phantom_with`] in `format`, which must succeed.
fn phantom(out: &Path, format: &str) {
    let (code, err) = phantom_with(out, &["--format", format]);
    assert_eq!(code, 0, "{err}");
}

fn read(ct: &Path) -> Volume {
    read_volume(ct, &ReadOptions::default())
        .unwrap_or_else(|e| panic!("read {}: {e}", ct.display()))
}

/// The largest distance (mm) between the world positions the two affines give the corners
/// of a `dims` grid.
fn corner_gap_mm(a: &tavr_volume::Affine, b: &tavr_volume::Affine, dims: [usize; 3]) -> f64 {
    let mut worst = 0f64;
    for c in 0..8 {
        let p = [0, 1, 2].map(|ax| {
            if c >> ax & 1 == 1 {
                dims[ax] as f64 - 1.0
            } else {
                0.0
            }
        });
        let (x, y) = (a.apply(p), b.apply(p));
        let d = (0..3).map(|i| (x[i] - y[i]).powi(2)).sum::<f64>().sqrt();
        worst = worst.max(d);
    }
    worst
}

fn assert_same_volume(a: &Volume, b: &Volume, what: &str) {
    assert_eq!(a.dims, b.dims, "{what}: dims");
    // Both hold whole int16 HU: equal, not close.
    assert!(a.data == b.data, "{what}: voxel values differ");
    let gap = corner_gap_mm(&a.affine, &b.affine, a.dims);
    assert!(gap < 1e-4, "{what}: affines differ by {gap} mm at a corner");
}

/// Every regular file under `dir`, sorted.
fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("read dir") {
            let p = e.expect("entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

#[test]
fn phantom_as_dicom_loads_and_meshes_like_its_nifti() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (nii, dcm) = (tmp.path().join("nifti"), tmp.path().join("dicom"));
    phantom(&nii, "nifti");
    phantom(&dcm, "dicom");

    // The cohort names the series folder; the study holds no NIfTI CT; the truth is the same.
    let cohort = std::fs::read_to_string(dcm.join("cohort.yaml")).expect("cohort");
    assert!(
        cohort.contains(&format!("    ct: {STUDY}/dicom\n")),
        "{cohort}"
    );
    let series = dcm.join(STUDY).join("dicom");
    assert!(!dcm.join(STUDY).join("ct.nii.gz").exists());
    for f in [
        "truth/mesh.vtu",
        "truth/landmarks.json",
        "truth/anatomy.json",
        "truth/ca_mask.nii.gz",
        "preview.png",
    ] {
        assert!(
            std::fs::read(nii.join(STUDY).join(f)).expect("nifti study")
                == std::fs::read(dcm.join(STUDY).join(f)).expect("dicom study"),
            "{f} differs between the formats"
        );
    }
    assert_eq!(
        json(&dcm.join(STUDY).join("truth/anatomy.json"))["orientation"],
        "oblique_lps"
    );
    let slices = files(&series);
    let vol_nii = read(&nii.join(STUDY).join("ct.nii.gz"));
    let vol_dcm = read(&series);
    assert_eq!(slices.len(), vol_nii.dims[2], "one file per slice");
    assert_same_volume(&vol_nii, &vol_dcm, "NIfTI vs DICOM");

    // The same seed writes the same bytes (the UIDs come from the seed, not the clock).
    let again = tmp.path().join("again");
    phantom(&again, "dicom");
    let again_files = files(&again.join(STUDY).join("dicom"));
    assert_eq!(again_files.len(), slices.len());
    for (a, b) in slices.iter().zip(&again_files) {
        assert_eq!(a.file_name(), b.file_name());
        assert!(
            std::fs::read(a).expect("a") == std::fs::read(b).expect("b"),
            "{} differs between two runs with seed {SEED}",
            a.display()
        );
    }

    // The image → mesh stages on both: the same load record and the same heart mesh.
    for dir in [&nii, &dcm] {
        let (code, out, err) = run(&[
            "run",
            dir.join("cohort.yaml").to_str().expect("utf8"),
            "--only",
            "heart",
            "-q",
            "--no-report",
        ]);
        assert_eq!(code, 0, "{}: {out}\n{err}", dir.display());
    }
    let study = |dir: &Path| dir.join("work/studies").join(STUDY);
    let (load_nii, load_dcm) = (
        json(&study(&nii).join("load/volume.json")),
        json(&study(&dcm).join("load/volume.json")),
    );
    assert_eq!(load_dcm["xform"], "dicom");
    assert_eq!(load_dcm["dicom"]["slices"], slices.len());
    for field in ["dims", "spacing_mm", "axis_codes", "hu"] {
        let (a, b) = (&load_nii[field], &load_dcm[field]);
        let close = match (a.as_array(), b.as_array()) {
            (Some(x), Some(y)) => x
                .iter()
                .zip(y)
                .all(|(p, q)| (p.as_f64().unwrap_or(0.0) - q.as_f64().unwrap_or(0.0)).abs() < 1e-6),
            _ => a == b,
        };
        assert!(close, "volume.json `{field}`: {a} vs {b}");
    }
    // The shipped model moves the template onto the phantom, so the meshes compared are the
    // image's work, not the template placed twice.
    let heart_json = json(&study(&dcm).join("heart/heart.json"));
    assert!(
        heart_json["displacement"]["magnitude_mm"]["mean"]
            .as_f64()
            .is_some_and(|m| m > 0.5),
        "{heart_json}"
    );
    let heart = |dir: &Path| {
        tavr_mesh::vtu::read_vtu(&study(dir).join("heart/heart.vtu")).expect("heart.vtu")
    };
    let (h_nii, h_dcm) = (heart(&nii), heart(&dcm));
    assert_eq!(h_nii.nodes.len(), h_dcm.nodes.len());
    assert_eq!(h_nii.elements, h_dcm.elements);
    let worst = h_nii
        .nodes
        .iter()
        .zip(&h_dcm.nodes)
        .map(|(a, b)| (0..3).map(|i| (a[i] - b[i]).abs()).fold(0f64, f64::max))
        .fold(0f64, f64::max);
    assert!(worst < 1e-3, "heart nodes differ by up to {worst} mm");

    // The series shuffled: random names, no extension, split across two folders (one nested).
    let shuffled = tmp.path().join("shuffled");
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut order = slices.clone();
    for i in (1..order.len()).rev() {
        order.swap(i, (next() % (i as u64 + 1)) as usize);
    }
    for (i, f) in order.iter().enumerate() {
        let sub = if i % 2 == 0 { "a" } else { "b/deeper" };
        let to = shuffled.join(sub).join(format!("{:016x}", next()));
        std::fs::create_dir_all(to.parent().expect("parent")).expect("mkdir");
        std::fs::copy(f, &to).expect("copy");
    }
    assert_same_volume(&vol_dcm, &read(&shuffled), "shuffled series");
    let moved = tmp.path().join("moved.yaml");
    std::fs::write(
        &moved,
        format!(
            "cohort: moved\nwork_dir: moved-work\nstudies:\n  - {{ id: {STUDY}, ct: shuffled }}\n"
        ),
    )
    .expect("write");
    let (code, out, err) = run(&[
        "run",
        moved.to_str().expect("utf8"),
        "--only",
        "load",
        "-q",
        "--no-report",
    ]);
    assert_eq!(code, 0, "{out}\n{err}");
    let load_moved = json(
        &tmp.path()
            .join("moved-work/studies")
            .join(STUDY)
            .join("load/volume.json"),
    );
    for field in ["dims", "affine", "hu"] {
        assert_eq!(load_moved[field], load_dcm[field], "volume.json `{field}`");
    }
    // The series digest ignores names and places.
    assert_eq!(load_moved["source"]["digest"], load_dcm["source"]["digest"]);
}

/// `--phases 4`: four series of the beating phantom in one folder at 0, 25, 50 and 75 %, the
/// cohort names the 75 % one (and its truth), and `load` reads that one; NIfTI cannot hold
/// phases.
#[test]
fn phantom_phases_write_one_series_per_phase() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (code, err) = phantom_with(&tmp.path().join("nope"), &["--phases", "4"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("`--phases 4` needs `--format dicom`"), "{err}");
    assert!(!tmp.path().join("nope").exists());

    let out = tmp.path().join("phases");
    let (code, err) = phantom_with(&out, &["--format", "dicom", "--phases", "4"]);
    assert_eq!(code, 0, "{err}");
    let series = out.join(STUDY).join("dicom");
    let (code, ls, err) = run(&["dicom", "ls", series.to_str().expect("utf8"), "--json"]);
    assert_eq!(code, 0, "{err}");
    let ls: serde_json::Value = serde_json::from_str(&ls).expect("json");
    let mut found: Vec<(i64, f64, String)> = ls["series"]
        .as_array()
        .expect("series")
        .iter()
        .map(|s| {
            assert_eq!(s["phase"]["source"], "nominal_percentage", "{s}");
            assert_eq!(s["patient_id"], STUDY);
            assert_eq!(s["readable"], true, "{s}");
            (
                s["series_number"].as_i64().expect("number"),
                s["phase"]["percent"].as_f64().expect("percent"),
                s["study_instance_uid"]
                    .as_str()
                    .expect("study uid")
                    .to_owned(),
            )
        })
        .collect();
    found.sort_by_key(|f| f.0);
    let numbers_phases: Vec<(i64, f64)> = found.iter().map(|f| (f.0, f.1)).collect();
    assert_eq!(numbers_phases, [(1, 0.0), (2, 25.0), (3, 50.0), (4, 75.0)]);
    assert!(
        found.iter().all(|f| f.2 == found[0].2),
        "one study: {found:?}"
    );
    let cohort = std::fs::read_to_string(out.join("cohort.yaml")).expect("cohort");
    assert!(
        cohort.contains(&format!("    ct: {STUDY}/dicom\n    phase: 75\n")),
        "{cohort}"
    );
    let (code, out_run, err) = run(&[
        "run",
        out.join("cohort.yaml").to_str().expect("utf8"),
        "--only",
        "load",
        "-q",
        "--no-report",
    ]);
    assert_eq!(code, 0, "{out_run}\n{err}");
    let vol = json(
        &out.join("work/studies")
            .join(STUDY)
            .join("load/volume.json"),
    );
    assert_eq!(vol["dicom"]["series_number"], 4);
    // Phase 0 holds the voxels of the single series `--format dicom` writes; the phantom beats,
    // so the 25 % phase (systole: root dilated, valve open) differs, on the same grid.
    let single = tmp.path().join("single");
    phantom(&single, "dicom");
    let one = read(&single.join(STUDY).join("dicom"));
    let at = |p: f64| {
        let opts = ReadOptions {
            phase: Some(p),
            ..ReadOptions::default()
        };
        read_volume(&series, &opts).unwrap_or_else(|e| panic!("the {p} % series: {e}"))
    };
    assert_same_volume(&one, &at(0.0), "phase 0 % vs the single series");
    let systole = at(25.0);
    assert_eq!(systole.dims, one.dims);
    assert!(
        systole.data != one.data,
        "the 25 % phase has phase 0's voxels"
    );
    // Every phase's truth, and the cohort's study names the truth of the phase it reads.
    for p in ["p0", "p25", "p50", "p75"] {
        let t = out.join(STUDY).join("truth/phases").join(p);
        for f in ["mesh.vtu", "landmarks.json", "ca_mask.nii.gz", "phase.json"] {
            assert!(t.join(f).is_file(), "{p}/{f}");
        }
    }
    assert!(
        cohort.contains(&format!("    truth: {STUDY}/truth/phases/p75/mesh.vtu\n")),
        "{cohort}"
    );
    assert!(
        std::fs::read(out.join(STUDY).join("truth/phases/p0/mesh.vtu")).expect("p0")
            == std::fs::read(single.join(STUDY).join("truth/mesh.vtu")).expect("single"),
        "phase 0's truth is the single-phase truth"
    );
}
