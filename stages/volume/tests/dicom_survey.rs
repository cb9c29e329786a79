//! Series listing (`dicom::survey`), cardiac-phase selection (`ReadOptions::phase`) and the
//! series writer (`dicom::write`), on small trees written by that writer.

use tavr_volume::dicom::phase::PhaseSource;
use tavr_volume::dicom::survey::survey;
use tavr_volume::dicom::write::{SeriesTags, write_series};
use tavr_volume::{Affine, ReadOptions, read_header, read_volume};

const N: [usize; 3] = [12, 10, 6];

fn volume(seed: f32) -> Vec<f32> {
    (0..N[0] * N[1] * N[2])
        .map(|i| ((i as f32 * 7.3 + seed).sin() * 600.0).round())
        .collect()
}

/// Axial, 0.8 × 0.8 mm pixels, 1.5 mm slices, RAS affine as read_series gives for LPS
/// "standard" axial slices (columns to the left, rows to posterior).
fn affine() -> Affine {
    Affine::from_rows([
        [-0.8, 0.0, 0.0, 100.0],
        [0.0, -0.8, 0.0, 120.0],
        [0.0, 0.0, 1.5, -40.0],
    ])
}

fn tags(patient: &str, study: &str, uid: &str, number: i64, desc: &str) -> SeriesTags {
    SeriesTags {
        series_description: desc.to_owned(),
        ..SeriesTags::new(patient, study, uid, number)
    }
}

#[test]
fn writer_round_trips_and_phase_selects_a_series() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("p1");
    let data = volume(0.0);
    for (k, phase) in [0.0, 40.0, 70.0, 80.0].iter().enumerate() {
        let t = SeriesTags {
            phase_percent: Some(*phase),
            ..tags(
                "P1",
                "1.2.3",
                &format!("1.2.3.{}", 10 + k),
                10 + k as i64,
                "CTA",
            )
        };
        write_series(
            &dir.join(format!("s{k}")),
            N,
            &volume(k as f32),
            &affine(),
            &t,
        )
        .expect("write");
    }
    // One series whose phase is only in its description.
    write_series(
        &dir.join("desc"),
        N,
        &data,
        &affine(),
        &tags("P1", "1.2.3", "1.2.3.20", 20, "Cardiac 75%"),
    )
    .expect("write");
    let opts = |phase: Option<f64>, series: Option<&str>| ReadOptions {
        phase,
        series: series.map(str::to_owned),
        ..ReadOptions::default()
    };
    let v = read_volume(&dir, &opts(Some(40.0), None)).expect("phase 40");
    let d = v.info.dicom.as_ref().expect("dicom");
    assert_eq!(d.series_number, Some(11));
    assert_eq!(v.dims, N);
    assert_eq!(v.data, volume(1.0));
    assert!(v.affine.max_abs_diff(&affine()) < 1e-9, "{:?}", v.affine);
    let v = read_volume(&dir, &opts(Some(75.0), None)).expect("phase 75 from the description");
    assert_eq!(
        v.info.dicom.as_ref().expect("dicom").series_number,
        Some(20)
    );
    assert_eq!(v.data, data);
    // Within 0.5 points; 50 % is absent and the error lists the phases.
    let (_, _, info) = read_header(&dir, &opts(Some(79.6), None)).expect("79.6 ≈ 80");
    assert_eq!(info.dicom.expect("dicom").series_number, Some(13));
    let e = read_volume(&dir, &opts(Some(50.0), None)).expect_err("no 50 %");
    assert_eq!(e.kind(), "dicom_phase_not_found");
    let m = e.to_string();
    assert!(m.contains("phase 40 %") && m.contains("phase 75 %"), "{m}");
    // `series:` and `phase:` together must agree.
    assert!(read_volume(&dir, &opts(Some(0.0), Some("10"))).is_ok());
    assert_eq!(
        read_volume(&dir, &opts(Some(0.0), Some("11")))
            .expect_err("series 11 is at 40 %")
            .kind(),
        "dicom_series_not_found"
    );
    // Without either: several series.
    assert_eq!(
        read_volume(&dir, &ReadOptions::default())
            .expect_err("several")
            .kind(),
        "dicom_several_series"
    );
    // `phase:` on a file is refused.
    let nii = tmp.path().join("a.nii");
    tavr_volume::write_nifti_f32(&nii, N, &data, &affine()).expect("nifti");
    assert_eq!(
        read_volume(&nii, &opts(Some(75.0), None))
            .expect_err("file")
            .kind(),
        "phase_for_file"
    );
}

#[test]
fn survey_lists_series_facts_and_problems() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path();
    let data = volume(0.0);
    // Patient A: a scout, a CTA with phase in the standard tag, one in ImageComments.
    let scout = SeriesTags {
        image_type: vec!["ORIGINAL".into(), "PRIMARY".into(), "LOCALIZER".into()],
        ..tags("A", "1.5", "1.5.1", 1, "Topogram")
    };
    write_series(
        &root.join("A/scout"),
        [N[0], N[1], 2],
        &data[..N[0] * N[1] * 2],
        &affine(),
        &scout,
    )
    .expect("scout");
    let cta = SeriesTags {
        phase_percent: Some(75.0),
        contrast_agent: Some("Iomeron 400".into()),
        slice_thickness_mm: Some(1.5),
        ..tags("A", "1.5", "1.5.2", 2, "CTA TAVI")
    };
    write_series(&root.join("A/cta"), N, &data, &affine(), &cta).expect("cta");
    let comments = SeriesTags {
        image_comments: Some("Phase 40 %".into()),
        ..tags("A", "1.5", "1.5.3", 3, "CTA")
    };
    write_series(&root.join("A/cta40"), N, &data, &affine(), &comments).expect("cta40");
    // Patient B: a tilted stack (k column sheared by 20° along y) and a non-CT series.
    let mut tilted = affine();
    tilted.0[1][2] = 1.5 * 20f64.to_radians().tan();
    write_series(
        &root.join("B/tilt"),
        N,
        &data,
        &tilted,
        &tags("B", "1.6", "1.6.1", 5, "tilted"),
    )
    .expect("tilted");
    let sr = SeriesTags {
        modality: "MR".into(),
        ..tags("B", "1.6", "1.6.2", 6, "mr")
    };
    write_series(&root.join("B/mr"), N, &data, &affine(), &sr).expect("mr");
    // A stray file in patient B's folder.
    std::fs::write(root.join("B/notes.txt"), b"not dicom").expect("stray");

    let s = survey(root, &ReadOptions::default()).expect("survey");
    let by_uid = |u: &str| {
        s.series
            .iter()
            .find(|x| x.series_instance_uid == u)
            .unwrap_or_else(|| panic!("series {u}"))
    };
    assert_eq!(s.series.len(), 5);
    assert_eq!(s.unreadable.len(), 1);
    assert!(s.unreadable[0].path.ends_with("B/notes.txt"));

    let a = by_uid("1.5.2");
    assert_eq!(
        (a.patient_id.as_str(), a.patient_name.as_str()),
        ("A", "A^TEST")
    );
    assert_eq!(a.study_instance_uid, "1.5");
    assert_eq!(a.study_date, "20260101");
    assert_eq!(a.series_number, Some(2));
    assert_eq!(a.slices, 6);
    assert_eq!((a.rows, a.columns), (Some(10), Some(12)));
    assert_eq!(a.pixel_spacing_mm, Some([0.8, 0.8]));
    assert!((a.slice_step_mm.expect("step") - 1.5).abs() < 1e-9);
    assert_eq!(a.slice_thickness_mm, Some(1.5));
    assert_eq!(a.orientation.as_deref(), Some("LPS"));
    assert_eq!(a.plane.as_deref(), Some("axial"));
    assert_eq!(a.tilt_deg, Some(0.0));
    assert_eq!(a.contrast_agent, "Iomeron 400");
    let p = a.phase.expect("phase");
    assert_eq!(
        (p.percent, p.source),
        (75.0, PhaseSource::NominalPercentage)
    );
    assert_eq!(a.transfer_syntaxes, vec!["1.2.840.10008.1.2.1".to_owned()]);
    assert!(a.readable(), "{:?}", a.problems);
    assert!(a.dir.ends_with("A/cta"));

    let c = by_uid("1.5.3");
    let p = c.phase.expect("phase");
    assert_eq!((p.percent, p.source), (40.0, PhaseSource::ImageComments));

    let scout = by_uid("1.5.1");
    assert!(scout.is_localizer() && scout.readable());

    let t = by_uid("1.6.1");
    assert!(
        (t.tilt_deg.expect("tilt") - 20.0).abs() < 1e-3,
        "{:?}",
        t.tilt_deg
    );
    assert!(
        t.problems.iter().any(|p| p.contains("gantry tilt")),
        "{:?}",
        t.problems
    );
    // The stray file is in B/, not in B/tilt: only a folder holding it is refused.
    assert!(!t.problems.iter().any(|p| p.contains("unreadable")));
    let mr = by_uid("1.6.2");
    assert!(mr.problems.iter().any(|p| p.contains("not CT")));
    // Reading agrees with the survey: A/cta reads; B/ refuses because of the stray file.
    assert!(read_volume(&a.dir, &ReadOptions::default()).is_ok());
    assert_eq!(
        read_volume(root.join("B"), &ReadOptions::default())
            .expect_err("stray")
            .kind(),
        "dicom_not_part10"
    );
}
