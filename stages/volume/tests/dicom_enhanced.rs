//! Enhanced multi-frame CT (one file, per-frame functional groups): the fixture of
//! tests/fixtures/dicom-enhanced/make_enhanced.py (pydicom; its golden checked against
//! dcm2niix there) reads to the golden volume and to the same volume as its classic series.

use std::path::{Path, PathBuf};

use dicom_core::value::{C, DataSetSequence};
use dicom_core::{DataElement, VR};
use dicom_dictionary_std::tags;
use dicom_object::{InMemDicomObject, open_file};
use tavr_volume::dicom::{list_series, survey::survey};
use tavr_volume::{ReadError, ReadOptions, Volume, read_volume};

mod common;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dicom-enhanced")
}

fn read(dir: &Path, opts: ReadOptions) -> Result<Volume, ReadError> {
    read_volume(
        dir,
        &ReadOptions {
            digest: true,
            ..opts
        },
    )
}

#[test]
fn enhanced_ct_matches_the_golden_and_its_classic_series() {
    let g: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture().join("golden.json")).expect("golden"))
            .expect("json");
    let v = read(&fixture().join("enhanced"), ReadOptions::default()).expect("enhanced reads");
    common::assert_matches_golden(&v, &g, 1e-9);
    for p in g["voxels"].as_array().expect("voxels") {
        let ijk: Vec<usize> = (0..3).map(|a| p[a].as_u64().expect("i") as usize).collect();
        assert_eq!(
            f64::from(v.data[v.index(ijk[0], ijk[1], ijk[2])]),
            p[3].as_f64().expect("value"),
            "voxel {ijk:?}"
        );
    }
    let d = v.info.dicom.as_ref().expect("dicom info");
    assert_eq!(d.slices, 9);
    assert!((d.slice_step_mm - 1.25).abs() < 1e-9);

    // The same frames as nine single-frame files: the same volume.
    let c = read(&fixture().join("classic"), ReadOptions::default()).expect("classic reads");
    assert_eq!(c.dims, v.dims);
    assert_eq!(c.data, v.data);
    assert_eq!(c.affine, v.affine);

    // The frames' phase (per-frame CardiacSynchronizationSequence) selects the series.
    let at = read(
        &fixture().join("enhanced"),
        ReadOptions {
            phase: Some(75.0),
            ..ReadOptions::default()
        },
    )
    .expect("phase 75");
    assert_eq!(at.data, v.data);
    let err = read(
        &fixture().join("enhanced"),
        ReadOptions {
            phase: Some(40.0),
            ..ReadOptions::default()
        },
    )
    .expect_err("no phase 40");
    assert!(err.to_string().contains("phase 75 %"), "{err}");

    // Listing and surveying count frames as slices.
    let list = list_series(&fixture().join("enhanced"), &ReadOptions::default()).expect("list");
    assert_eq!(list.len(), 1);
    assert_eq!(list[0].slices, 9);
    assert_eq!(list[0].files.len(), 1);
    let s = survey(&fixture().join("enhanced"), &ReadOptions::default()).expect("survey");
    assert_eq!(s.series.len(), 1);
    let e = &s.series[0];
    assert!(e.problems.is_empty(), "{:?}", e.problems);
    assert_eq!(e.slices, 9);
    assert_eq!(e.phase.map(|p| p.percent), Some(75.0));
    assert_eq!(e.slice_step_mm, Some(1.25));
}

/// Writes the fixture's enhanced file after `edit` into a fresh folder; returns the folder.
fn edited(dir: &Path, edit: impl FnOnce(&mut dicom_object::DefaultDicomObject)) -> PathBuf {
    let mut obj = open_file(fixture().join("enhanced/ct.dcm")).expect("fixture");
    edit(&mut obj);
    std::fs::create_dir_all(dir).expect("mkdir");
    obj.write_to_file(dir.join("ct.dcm")).expect("write");
    dir.to_owned()
}

fn per_frame(obj: &dicom_object::DefaultDicomObject) -> Vec<InMemDicomObject> {
    obj.element(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE)
        .expect("per-frame")
        .items()
        .expect("items")
        .to_vec()
}

#[test]
fn malformed_enhanced_ct_is_refused_naming_what_is_wrong() {
    let tmp = tempfile::tempdir().expect("tmp");
    let check = |name: &str, dir: PathBuf, tag: &str, says: &str| {
        let e = read(&dir, ReadOptions::default()).expect_err(name);
        let m = e.to_string();
        assert!(m.contains("ct.dcm"), "{name}: names the file: {m}");
        assert!(m.contains(tag), "{name}: names {tag}: {m}");
        assert!(m.contains(says), "{name}: says {says:?}: {m}");
    };
    // One per-frame item fewer than NumberOfFrames.
    let dir = edited(&tmp.path().join("short"), |o| {
        let mut items = per_frame(o);
        items.pop();
        o.put(DataElement::new(
            tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
            VR::SQ,
            DataSetSequence::from(items),
        ));
    });
    check(
        "short",
        dir,
        "PerFrameFunctionalGroupsSequence (5200,9230)",
        "8 item(s), but NumberOfFrames (0028,0008) is 9",
    );
    // A frame without its position.
    let dir = edited(&tmp.path().join("nopos"), |o| {
        let mut items = per_frame(o);
        items[3].remove_element(tags::PLANE_POSITION_SEQUENCE);
        o.put(DataElement::new(
            tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
            VR::SQ,
            DataSetSequence::from(items),
        ));
    });
    check(
        "no position",
        dir,
        "PlanePositionSequence (0020,9113) > ImagePositionPatient (0020,0032)",
        "missing from frame 4's functional groups",
    );
    // Two frames at one position: a duplicate, as for two files.
    let dir = edited(&tmp.path().join("dup"), |o| {
        let mut items = per_frame(o);
        items[1] = items[0].clone();
        o.put(DataElement::new(
            tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
            VR::SQ,
            DataSetSequence::from(items),
        ));
    });
    let e = read(&dir, ReadOptions::default()).expect_err("duplicate");
    assert!(matches!(e, ReadError::DicomDuplicatePosition { .. }), "{e}");
    // Pixel data for fewer frames than declared.
    let dir = edited(&tmp.path().join("pixels"), |o| {
        let px = o
            .element(tags::PIXEL_DATA)
            .expect("pixels")
            .to_bytes()
            .expect("bytes")
            .to_vec();
        let keep = px.len() / 9 * 8;
        o.put(DataElement::new(
            tags::PIXEL_DATA,
            VR::OW,
            dicom_core::PrimitiveValue::U8(C::from_vec(px[..keep].to_vec())),
        ));
    });
    check("pixels", dir, "PixelData (7FE0,0010)", "× frames needs");
}
