//! DICOM series input (tavr_volume::dicom): the real JPEG 2000 sample against the goldens of
//! pydicom and dcm2niix (tests/fixtures/dicom-jpeg2000/make_golden.py), transfer syntaxes,
//! the digest rule, and a malformed corpus generated from the sample.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use dicom_core::value::{C, PrimitiveValue};
use dicom_core::{DataElement, VR};
use dicom_dictionary_std::tags;
use dicom_object::{DefaultDicomObject, open_file};
use dicom_pixeldata::{ConvertOptions, ModalityLutOption, PixelDecoder};
use dicom_transfer_syntax_registry::entries;
use sha2::Digest as _;
use tavr_volume::{ReadError, ReadOptions, Volume, read_header, read_volume};

mod common;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dicom-jpeg2000")
}

fn series_dir() -> PathBuf {
    fixture().join("series")
}

fn sample_files() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(series_dir())
        .expect("fixture")
        .map(|e| e.expect("entry").path())
        .collect();
    v.sort();
    v
}

fn read(dir: &Path) -> Result<Volume, ReadError> {
    read_volume(
        dir,
        &ReadOptions {
            digest: true,
            ..ReadOptions::default()
        },
    )
}

fn jpeg2000() -> &'static Volume {
    static V: OnceLock<Volume> = OnceLock::new();
    V.get_or_init(|| read(&series_dir()).expect("the sample reads"))
}

#[test]
fn jpeg2000_sample_matches_pydicom_and_dcm2niix() {
    let g: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture().join("golden.json")).expect("golden"))
            .expect("json");
    let v = jpeg2000();
    let ints = common::assert_matches_golden(v, &g, 1e-4);
    let mut sha = sha2::Sha256::new();
    for x in &ints {
        sha.update(x.to_le_bytes());
    }
    let hex: String = sha.finalize().iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(hex, g["sha256_int16_le_fortran"].as_str().expect("sha"));
    let min = v.data.iter().copied().fold(f32::INFINITY, f32::min);
    let max = v.data.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    assert_eq!(f64::from(min), g["min"].as_f64().expect("min"));
    assert_eq!(f64::from(max), g["max"].as_f64().expect("max"));
    for p in g["voxels"].as_array().expect("voxels") {
        let ijk: Vec<usize> = (0..3)
            .map(|a| p[a].as_u64().expect("index") as usize)
            .collect();
        let want = p[3].as_f64().expect("value");
        assert_eq!(
            f64::from(v.data[v.index(ijk[0], ijk[1], ijk[2])]),
            want,
            "voxel {ijk:?}"
        );
    }
    // The record: xform, series facts, slice order k = 0 lowest along the normal.
    let d = v.info.dicom.as_ref().expect("dicom info");
    assert_eq!(v.info.xform, tavr_volume::XformSource::Dicom);
    assert_eq!(d.slices, 20);
    assert_eq!(
        d.transfer_syntaxes,
        vec!["1.2.840.10008.1.2.4.90".to_owned()]
    );
    assert!((d.slice_step_mm - 2.0).abs() < 1e-9);
    assert!(d.files[0].to_string_lossy().ends_with("16592"));
    assert_eq!(v.affine.axis_codes(), "LPS");
    // read_header agrees without decoding.
    let (hd, ha, _) = read_header(series_dir(), &ReadOptions::default()).expect("header");
    assert_eq!(hd, v.dims);
    assert_eq!(ha, v.affine);
}

// ---- helpers that write test series ----

fn strs(v: &[&str]) -> PrimitiveValue {
    PrimitiveValue::Strs(v.iter().map(|s| (*s).to_owned()).collect::<C<String>>())
}

fn put_str(obj: &mut DefaultDicomObject, tag: dicom_core::Tag, vr: VR, v: &[&str]) {
    obj.put(DataElement::new(tag, vr, strs(v)));
}

fn put_us(obj: &mut DefaultDicomObject, tag: dicom_core::Tag, v: u16) {
    obj.put(DataElement::new(
        tag,
        VR::US,
        PrimitiveValue::U16(C::from_vec(vec![v])),
    ));
}

/// The first `n` sample slices decoded once and rewritten as explicit VR little endian
/// objects (stored values unchanged), with a SeriesInstanceUID and SeriesNumber.
fn native_objects() -> &'static Vec<DefaultDicomObject> {
    static V: OnceLock<Vec<DefaultDicomObject>> = OnceLock::new();
    V.get_or_init(|| {
        sample_files()
            .iter()
            .take(6)
            .map(|f| {
                let mut obj = open_file(f).expect("sample");
                let raw: Vec<u16> = obj
                    .decode_pixel_data()
                    .expect("decode")
                    .to_vec_frame_with_options(
                        0,
                        &ConvertOptions::new().with_modality_lut(ModalityLutOption::None),
                    )
                    .expect("values");
                obj.put(DataElement::new(
                    tags::PIXEL_DATA,
                    VR::OW,
                    PrimitiveValue::U16(C::from_vec(raw)),
                ));
                put_str(
                    &mut obj,
                    tags::SERIES_INSTANCE_UID,
                    VR::UI,
                    &["1.2.826.0.1.3680043.10.1"],
                );
                put_str(&mut obj, tags::SERIES_NUMBER, VR::IS, &["3"]);
                obj.update_meta(|m| m.set_transfer_syntax(&entries::EXPLICIT_VR_LITTLE_ENDIAN));
                obj
            })
            .collect()
    })
}

/// Writes objects as `dir/slice<i>.dcm` (after `edit`) and returns the paths.
fn write_series(
    dir: &Path,
    n: usize,
    mut edit: impl FnMut(usize, &mut DefaultDicomObject),
) -> Vec<PathBuf> {
    std::fs::create_dir_all(dir).expect("mkdir");
    native_objects()
        .iter()
        .take(n)
        .enumerate()
        .map(|(i, o)| {
            let mut o = o.clone();
            edit(i, &mut o);
            let p = dir.join(format!("slice{i}.dcm"));
            o.write_to_file(&p).expect("write");
            p
        })
        .collect()
}

fn set_z(obj: &mut DefaultDicomObject, z: f64) {
    put_str(
        obj,
        tags::IMAGE_POSITION_PATIENT,
        VR::DS,
        &["-249.51171875", "-437.51171875", &format!("{z}")],
    );
}

#[test]
fn transfer_syntaxes_decode_to_the_same_voxels() {
    let tmp = tempfile::tempdir().expect("tmp");
    let want = jpeg2000();
    let (nx, ny) = (want.dims[0], want.dims[1]);
    // The 6 native slices are the 6 highest of the sample (file names sort by InstanceNumber,
    // which increases downwards here), i.e. k = 14..20 of the full volume.
    let tail = &want.data[nx * ny * 14..];
    let mut tss = vec![
        ("explicit", entries::EXPLICIT_VR_LITTLE_ENDIAN.erased()),
        ("implicit", entries::IMPLICIT_VR_LITTLE_ENDIAN.erased()),
        (
            "deflated",
            entries::DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN.erased(),
        ),
    ];
    for (name, ts) in tss.drain(..) {
        let dir = tmp.path().join(name);
        write_series(&dir, 6, |_, o| {
            o.update_meta(|m| m.set_transfer_syntax(&ts))
        });
        let v = read(&dir).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(v.dims, [nx, ny, 6], "{name}");
        assert_eq!(v.data, tail, "{name}");
        assert!(v.affine.max_abs_diff(&want.affine) > 0.0); // origin moved up by 14 slices
        let up = want.affine.apply([0.0, 0.0, 14.0]);
        assert!((v.affine.translation()[2] - up[2]).abs() < 1e-9, "{name}");
        let ts_uid = &v.info.dicom.as_ref().expect("info").transfer_syntaxes[0];
        assert_eq!(ts_uid, ts.uid(), "{name}");
    }
    // RLE lossless and JPEG lossless (process 14 SV1): the first two slices transcoded by
    // DCMTK (dcmcrle, dcmcjpeg) in make_golden.py.
    for (name, uid) in [
        ("rle", "1.2.840.10008.1.2.5"),
        ("jpeg-lossless", "1.2.840.10008.1.2.4.70"),
    ] {
        let dir = fixture().join("transcoded").join(name);
        let v = read(&dir).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(v.dims, [nx, ny, 2], "{name}");
        assert_eq!(
            v.info.dicom.as_ref().expect("info").transfer_syntaxes,
            vec![uid.to_owned()]
        );
        let k0 = ((v.affine.translation()[2] - want.affine.translation()[2]) / 2.0).round();
        let k0 = k0 as usize;
        let n = nx * ny * v.dims[2];
        assert_eq!(v.data, want.data[nx * ny * k0..nx * ny * k0 + n], "{name}");
    }
}

#[test]
fn digest_ignores_names_and_places_but_not_voxels() {
    let base = jpeg2000().info.digest.clone().expect("digest");
    let tmp = tempfile::tempdir().expect("tmp");
    // Renamed, shuffled into nested folders, with a DICOMDIR-named and a hidden file beside.
    let moved = tmp.path().join("moved");
    for (i, f) in sample_files().iter().enumerate() {
        let sub = moved.join(format!("sub{}", i % 3)).join("deeper");
        std::fs::create_dir_all(&sub).expect("mkdir");
        std::fs::copy(f, sub.join(format!("IM{:04}", 97 - i))).expect("copy");
    }
    std::fs::write(moved.join("DICOMDIR"), b"not parsed").expect("write");
    std::fs::write(moved.join(".DS_Store"), b"junk").expect("write");
    let v = read(&moved).expect("moved series");
    assert_eq!(v.info.digest.as_ref(), Some(&base));
    assert_eq!(v.data, jpeg2000().data);
    // The planner's rule: combine_blake3 of the per-file digests of series_files.
    let files = tavr_volume::dicom::series_files(&moved, &ReadOptions::default()).expect("files");
    let per_file: Vec<String> = files
        .iter()
        .map(|f| {
            blake3::hash(&std::fs::read(f).expect("read"))
                .to_hex()
                .to_string()
        })
        .collect();
    assert_eq!(tavr_volume::dicom::combine_blake3(&per_file), base.blake3);

    // One voxel changed in a native series changes the digest.
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    write_series(&a, 3, |_, _| {});
    write_series(&b, 3, |i, o| {
        if i == 1 {
            let mut raw: Vec<u16> = o
                .element(tags::PIXEL_DATA)
                .expect("pixels")
                .to_multi_int::<u16>()
                .expect("values");
            raw[1000] += 1;
            o.put(DataElement::new(
                tags::PIXEL_DATA,
                VR::OW,
                PrimitiveValue::U16(C::from_vec(raw)),
            ));
        }
    });
    let (va, vb) = (read(&a).expect("a"), read(&b).expect("b"));
    let diff = va.data.iter().zip(&vb.data).filter(|(x, y)| x != y).count();
    assert_eq!(diff, 1);
    assert_ne!(va.info.digest, vb.info.digest);
}

#[test]
fn series_selection() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("two");
    write_series(&dir.join("a"), 3, |_, _| {});
    write_series(&dir.join("b"), 3, |_, o| {
        put_str(
            o,
            tags::SERIES_INSTANCE_UID,
            VR::UI,
            &["1.2.826.0.1.3680043.10.2"],
        );
        put_str(o, tags::SERIES_NUMBER, VR::IS, &["7"]);
        put_str(o, tags::SERIES_DESCRIPTION, VR::LO, &["thin"]);
    });
    // A non-CT object beside them is ignored.
    write_series(&dir.join("sr"), 1, |_, o| {
        put_str(
            o,
            tags::SERIES_INSTANCE_UID,
            VR::UI,
            &["1.2.826.0.1.3680043.10.3"],
        );
        put_str(o, tags::MODALITY, VR::CS, &["SR"]);
    });
    let e = read(&dir).expect_err("two series");
    assert_eq!(e.kind(), "dicom_several_series");
    let m = e.to_string();
    assert!(m.contains("1.2.826.0.1.3680043.10.1") && m.contains("1.2.826.0.1.3680043.10.2"));
    assert!(m.contains("SeriesNumber 7") && m.contains("\"thin\"") && m.contains("3 slices"));
    let pick = |s: &str| {
        read_volume(
            &dir,
            &ReadOptions {
                series: Some(s.to_owned()),
                ..ReadOptions::default()
            },
        )
    };
    let by_number = pick("7").expect("by number");
    assert_eq!(
        by_number.info.dicom.as_ref().expect("i").series_number,
        Some(7)
    );
    let by_uid = pick("1.2.826.0.1.3680043.10.1").expect("by uid");
    assert_eq!(
        by_uid.info.dicom.as_ref().expect("i").series_number,
        Some(3)
    );
    assert!(by_uid.info.warnings.iter().any(|w| w.contains("\"SR\"")));
    assert_eq!(
        pick("9").expect_err("none").kind(),
        "dicom_series_not_found"
    );
    let listed = tavr_volume::dicom::list_series(&dir, &ReadOptions::default()).expect("list");
    assert_eq!(listed.len(), 2);
}

// ---- malformed corpus ----

/// Builds a case's series in the given directory and returns the slice paths.
type Build = Box<dyn Fn(&Path) -> Vec<PathBuf>>;

/// Where the error must point.
enum Blame {
    /// The file written for slice `i` (and this tag text, if any).
    File(usize, Option<&'static str>),
    /// The series directory.
    Dir,
}

struct Case {
    name: &'static str,
    kinds: &'static [&'static str],
    blame: Blame,
    /// Builds the series in the given directory; returns the slice paths.
    build: Build,
    opts: ReadOptions,
}

fn edit_one(n: usize, which: usize, f: impl Fn(&mut DefaultDicomObject) + 'static) -> Build {
    Box::new(move |d: &Path| {
        write_series(d, n, |i, o| {
            if i == which {
                f(o)
            }
        })
    })
}

fn bytes_one(n: usize, which: usize, f: impl Fn(Vec<u8>) -> Vec<u8> + 'static) -> Build {
    Box::new(move |d: &Path| {
        let files = write_series(d, n, |_, _| {});
        let b = std::fs::read(&files[which]).expect("read");
        std::fs::write(&files[which], f(b)).expect("write");
        files
    })
}

/// Offset of an explicit-VR element header (group, element little endian, then the VR).
fn find_element(b: &[u8], group: u16, elem: u16, vr: &[u8; 2]) -> usize {
    let mut pat = Vec::new();
    pat.extend_from_slice(&group.to_le_bytes());
    pat.extend_from_slice(&elem.to_le_bytes());
    pat.extend_from_slice(vr);
    b.windows(6)
        .position(|w| w == pat.as_slice())
        .unwrap_or_else(|| panic!("element ({group:04X},{elem:04X}) not found"))
}

/// Replaces TransferSyntaxUID (0002,0010) in a written file, fixing the lengths.
fn set_ts_bytes(mut b: Vec<u8>, uid: &str) -> Vec<u8> {
    let at = find_element(&b, 0x0002, 0x0010, b"UI");
    let old = u16::from_le_bytes([b[at + 6], b[at + 7]]) as usize;
    let mut value = uid.as_bytes().to_vec();
    if value.len() % 2 == 1 {
        value.push(0);
    }
    let new = value.len();
    b[at + 6..at + 8].copy_from_slice(&(new as u16).to_le_bytes());
    b.splice(at + 8..at + 8 + old, value);
    let g = find_element(&b, 0x0002, 0x0000, b"UL");
    let len = u32::from_le_bytes([b[g + 8], b[g + 9], b[g + 10], b[g + 11]]);
    let len = (len as i64 + new as i64 - old as i64) as u32;
    b[g + 8..g + 12].copy_from_slice(&len.to_le_bytes());
    b
}

fn case(name: &'static str, kinds: &'static [&'static str], blame: Blame, build: Build) -> Case {
    Case {
        name,
        kinds,
        blame,
        build,
        opts: ReadOptions::default(),
    }
}

/// One tag changed in one slice of a 3-slice series.
enum Edit {
    Us(dicom_core::Tag, u16),
    Put(dicom_core::Tag, VR, &'static [&'static str]),
    Remove(dicom_core::Tag),
}

const IPP: &str = "ImagePositionPatient (0020,0032)";
const IOP: &str = "ImageOrientationPatient (0020,0037)";
const PS: &str = "PixelSpacing (0028,0030)";
const BAD: &[&str] = &["dicom_bad_tag"];
const MISSING: &[&str] = &["dicom_missing_tag"];
const INCONSISTENT: &[&str] = &["dicom_inconsistent"];

/// (case, expected kinds, slice edited, the tag as errors name it, the edit).
#[rustfmt::skip]
const TAG_EDITS: &[(&str, &[&str], usize, &str, Edit)] = &[
    ("Rows 0", BAD, 1, "Rows (0028,0010)", Edit::Us(tags::ROWS, 0)),
    ("Rows differs in one slice", INCONSISTENT, 2, "Rows (0028,0010)", Edit::Us(tags::ROWS, 256)),
    ("missing PixelData", MISSING, 0, "PixelData (7FE0,0010)", Edit::Remove(tags::PIXEL_DATA)),
    ("missing ImagePositionPatient", MISSING, 1, IPP, Edit::Remove(tags::IMAGE_POSITION_PATIENT)),
    ("ImagePositionPatient with 2 values", BAD, 1, IPP, Edit::Put(tags::IMAGE_POSITION_PATIENT, VR::DS, &["1", "2"])),
    ("ImagePositionPatient not numeric", BAD, 2, IPP, Edit::Put(tags::IMAGE_POSITION_PATIENT, VR::DS, &["a", "b", "c"])),
    ("ImagePositionPatient NaN", BAD, 0, IPP, Edit::Put(tags::IMAGE_POSITION_PATIENT, VR::DS, &["NaN", "0", "0"])),
    ("ImagePositionPatient absurd", BAD, 0, IPP, Edit::Put(tags::IMAGE_POSITION_PATIENT, VR::DS, &["1e300", "0", "0"])),
    ("missing ImageOrientationPatient", MISSING, 1, IOP, Edit::Remove(tags::IMAGE_ORIENTATION_PATIENT)),
    ("ImageOrientationPatient not unit", BAD, 1, IOP, Edit::Put(tags::IMAGE_ORIENTATION_PATIENT, VR::DS, &["2", "0", "0", "0", "1", "0"])),
    ("ImageOrientationPatient not orthogonal", BAD, 0, IOP, Edit::Put(tags::IMAGE_ORIENTATION_PATIENT, VR::DS, &["1", "0", "0", "0.6", "0.8", "0"])),
    ("ImageOrientationPatient zero", BAD, 2, IOP, Edit::Put(tags::IMAGE_ORIENTATION_PATIENT, VR::DS, &["0", "0", "0", "0", "0", "0"])),
    ("mixed orientation", &["dicom_mixed_orientation"], 2, IOP, Edit::Put(tags::IMAGE_ORIENTATION_PATIENT, VR::DS, &["1", "0", "0", "0", "0", "-1"])),
    ("missing PixelSpacing", MISSING, 1, PS, Edit::Remove(tags::PIXEL_SPACING)),
    ("PixelSpacing 0", BAD, 1, PS, Edit::Put(tags::PIXEL_SPACING, VR::DS, &["0", "0.9765625"])),
    ("PixelSpacing differs in one slice", INCONSISTENT, 2, PS, Edit::Put(tags::PIXEL_SPACING, VR::DS, &["0.5", "0.5"])),
    ("modality mixed within a series", INCONSISTENT, 1, "Modality (0008,0060)", Edit::Put(tags::MODALITY, VR::CS, &["MR"])),
    ("NumberOfFrames 2", BAD, 1, "NumberOfFrames (0028,0008)", Edit::Put(tags::NUMBER_OF_FRAMES, VR::IS, &["2"])),
    ("SamplesPerPixel 3", BAD, 0, "SamplesPerPixel (0028,0002)", Edit::Us(tags::SAMPLES_PER_PIXEL, 3)),
    ("PhotometricInterpretation RGB", BAD, 2, "PhotometricInterpretation (0028,0004)", Edit::Put(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, &["RGB"])),
    ("BitsAllocated 32", BAD, 1, "BitsAllocated (0028,0100)", Edit::Us(tags::BITS_ALLOCATED, 32)),
    ("missing BitsAllocated", MISSING, 1, "BitsAllocated (0028,0100)", Edit::Remove(tags::BITS_ALLOCATED)),
    ("PixelRepresentation 2", BAD, 1, "PixelRepresentation (0028,0103)", Edit::Us(tags::PIXEL_REPRESENTATION, 2)),
    ("RescaleSlope 0", BAD, 2, "RescaleSlope (0028,1053)", Edit::Put(tags::RESCALE_SLOPE, VR::DS, &["0"])),
    ("RescaleIntercept not numeric", BAD, 0, "RescaleIntercept (0028,1052)", Edit::Put(tags::RESCALE_INTERCEPT, VR::DS, &["minus"])),
    ("RescaleSlope infinite", BAD, 1, "RescaleSlope (0028,1053)", Edit::Put(tags::RESCALE_SLOPE, VR::DS, &["inf"])),
    ("SeriesNumber not an integer", BAD, 1, "SeriesNumber (0020,0011)", Edit::Put(tags::SERIES_NUMBER, VR::IS, &["three"])),
];

fn apply(edit: &Edit, o: &mut DefaultDicomObject) {
    match edit {
        Edit::Us(tag, v) => put_us(o, *tag, *v),
        Edit::Put(tag, vr, v) => put_str(o, *tag, *vr, v),
        Edit::Remove(tag) => {
            o.remove_element(*tag);
        }
    }
}

/// Four slices, the last two under another SeriesInstanceUID (same SeriesNumber).
fn two_series() -> Build {
    Box::new(|d: &Path| {
        write_series(d, 4, |i, o| {
            if i >= 2 {
                put_str(
                    o,
                    tags::SERIES_INSTANCE_UID,
                    VR::UI,
                    &["1.2.826.0.1.3680043.10.9"],
                )
            }
        })
    })
}

fn corpus() -> Vec<Case> {
    use Blame::*;
    let ipp = Some(IPP);
    let pixel = Some("PixelData (7FE0,0010)");
    let parse: &[&str] = &["dicom_parse", "dicom_bad_tag"];
    let mut v = vec![
        case(
            "empty file",
            &["empty"],
            File(1, None),
            bytes_one(3, 1, |_| Vec::new()),
        ),
        case(
            "truncated in the preamble",
            &["dicom_not_part10"],
            File(1, None),
            bytes_one(3, 1, |b| b[..60].to_vec()),
        ),
        case(
            "no DICM magic",
            &["dicom_not_part10"],
            File(0, None),
            bytes_one(3, 0, |mut b| {
                b[128..132].copy_from_slice(b"DICX");
                b
            }),
        ),
        case(
            "truncated in the meta group",
            &["dicom_parse"],
            File(2, None),
            bytes_one(3, 2, |b| b[..180].to_vec()),
        ),
        case(
            "truncated in the data set",
            parse,
            File(1, None),
            bytes_one(3, 1, |b| b[..1200].to_vec()),
        ),
        case(
            "truncated in PixelData",
            &["dicom_parse", "dicom_bad_tag", "dicom_missing_tag"],
            File(1, None),
            bytes_one(3, 1, |b| {
                let n = b.len() - 5000;
                b[..n].to_vec()
            }),
        ),
        case(
            "a text file among the slices",
            &["dicom_not_part10"],
            File(3, None),
            Box::new(|d: &Path| {
                let mut f = write_series(d, 3, |_, _| {});
                let p = d.join("notes.txt");
                std::fs::write(&p, "exported by hand\n".repeat(20)).expect("write");
                f.push(p);
                f
            }),
        ),
        case(
            "wrong VR length: SeriesDescription longer than the file",
            &["dicom_bad_tag"],
            File(0, Some("value length (PS3.5 §7.1)")),
            bytes_one(3, 0, |mut b| {
                let at = find_element(&b, 0x0008, 0x103E, b"LO");
                b[at + 6..at + 8].copy_from_slice(&0xFFF0u16.to_le_bytes());
                b
            }),
        ),
        case(
            "wrong VR length: PixelData OW length past the end",
            &["dicom_bad_tag"],
            File(2, Some("value length (PS3.5 §7.1)")),
            bytes_one(3, 2, |mut b| {
                let at = find_element(&b, 0x7FE0, 0x0010, b"OW");
                b[at + 8..at + 12].copy_from_slice(&0x7FFF_FFF0u32.to_le_bytes());
                b
            }),
        ),
        case(
            "odd VR length in ImagePositionPatient",
            &[
                "dicom_parse",
                "dicom_bad_tag",
                "dicom_inconsistent",
                "dicom_mixed_orientation",
                "dicom_missing_tag",
            ],
            File(1, None),
            bytes_one(3, 1, |mut b| {
                let at = find_element(&b, 0x0020, 0x0032, b"DS");
                let len = u16::from_le_bytes([b[at + 6], b[at + 7]]);
                b[at + 6..at + 8].copy_from_slice(&(len + 7).to_le_bytes());
                b
            }),
        ),
        case(
            "garbage VR code",
            &["dicom_parse", "dicom_bad_tag", "dicom_missing_tag"],
            File(0, None),
            bytes_one(3, 0, |mut b| {
                let at = find_element(&b, 0x0028, 0x0030, b"DS");
                b[at + 4..at + 6].copy_from_slice(b"\x01\x02");
                b
            }),
        ),
        case(
            "meta group length wrong",
            &["dicom_parse", "dicom_transfer_syntax"],
            File(1, None),
            bytes_one(3, 1, |mut b| {
                let at = find_element(&b, 0x0002, 0x0000, b"UL");
                b[at + 8..at + 12].copy_from_slice(&0x00FF_FFFFu32.to_le_bytes());
                b
            }),
        ),
        case(
            "Rows × Columns huge",
            &["too_large", "dicom_bad_tag", "dicom_inconsistent"],
            Dir,
            Box::new(|d: &Path| {
                write_series(d, 3, |_, o| {
                    put_us(o, tags::ROWS, 65535);
                    put_us(o, tags::COLUMNS, 65535);
                })
            }),
        ),
        case(
            "PixelData shorter than Rows × Columns",
            &["dicom_bad_tag", "dicom_decode"],
            File(1, pixel),
            edit_one(3, 1, |o| {
                o.put(DataElement::new(
                    tags::PIXEL_DATA,
                    VR::OW,
                    PrimitiveValue::U16(C::from_vec(vec![0u16; 1000])),
                ));
            }),
        ),
        case(
            "unknown transfer syntax",
            &["dicom_transfer_syntax"],
            File(1, None),
            bytes_one(3, 1, |b| set_ts_bytes(b, "1.2.3.4.5.6")),
        ),
        case(
            "JPEG-LS (no decoder built)",
            &["dicom_transfer_syntax"],
            File(1, None),
            bytes_one(3, 1, |b| set_ts_bytes(b, "1.2.840.10008.1.2.4.80")),
        ),
        case(
            "big endian (retired) transfer syntax over little-endian data",
            &[
                "dicom_transfer_syntax",
                "dicom_parse",
                "dicom_bad_tag",
                "dicom_missing_tag",
                "dicom_decode",
            ],
            File(1, None),
            bytes_one(3, 1, |b| set_ts_bytes(b, "1.2.840.10008.1.2.2")),
        ),
        case(
            "duplicate positions",
            &["dicom_duplicate_position"],
            File(2, ipp),
            Box::new(|d: &Path| {
                write_series(d, 4, |i, o| {
                    if i == 2 {
                        set_z(o, -768.5)
                    }
                })
            }),
        ),
        case(
            "missing slice (gap)",
            &["dicom_missing_slice"],
            Dir,
            Box::new(|d: &Path| {
                let f = write_series(d, 6, |_, _| {});
                std::fs::remove_file(&f[2]).expect("rm");
                f
            }),
        ),
        case(
            "uneven spacing",
            &["dicom_uneven_spacing"],
            Dir,
            Box::new(|d: &Path| {
                write_series(d, 5, |i, o| {
                    if i == 2 {
                        set_z(o, -770.8)
                    }
                })
            }),
        ),
        case(
            "gantry tilt",
            &["dicom_gantry_tilt"],
            File(2, ipp),
            Box::new(|d: &Path| {
                write_series(d, 4, |i, o| {
                    let y = -437.51171875 + 0.35 * i as f64;
                    put_str(
                        o,
                        tags::IMAGE_POSITION_PATIENT,
                        VR::DS,
                        &[
                            "-249.51171875",
                            &format!("{y}"),
                            &format!("{}", -766.5 - 2.0 * i as f64),
                        ],
                    );
                })
            }),
        ),
        case(
            "a single slice",
            &["dicom_too_few_slices"],
            Dir,
            Box::new(|d: &Path| write_series(d, 1, |_, _| {})),
        ),
        case(
            "no files",
            &["dicom_no_files"],
            Dir,
            Box::new(|d: &Path| {
                std::fs::create_dir_all(d.join("empty")).expect("mkdir");
                Vec::new()
            }),
        ),
        case(
            "only MR",
            &["dicom_no_series"],
            Dir,
            Box::new(|d: &Path| {
                write_series(d, 3, |_, o| put_str(o, tags::MODALITY, VR::CS, &["MR"]))
            }),
        ),
        case("two series", &["dicom_several_series"], Dir, two_series()),
        case(
            "two series sharing a SeriesNumber, chosen by it",
            &["dicom_several_series"],
            Dir,
            two_series(),
        ),
        case(
            "corrupt JPEG 2000 code stream",
            &["dicom_decode", "dicom_parse"],
            File(0, None),
            Box::new(|d: &Path| {
                std::fs::create_dir_all(d).expect("mkdir");
                let files: Vec<PathBuf> = sample_files()
                    .iter()
                    .take(3)
                    .enumerate()
                    .map(|(i, f)| {
                        let p = d.join(format!("slice{i}.dcm"));
                        let mut b = std::fs::read(f).expect("read");
                        if i == 0 {
                            // The JPEG 2000 codestream starts with SOC SIZ (FF 4F FF 51); break the SIZ.
                            let at = b
                                .windows(4)
                                .position(|w| w == [0xFF, 0x4F, 0xFF, 0x51])
                                .expect("SOC");
                            for x in &mut b[at + 4..at + 40] {
                                *x = 0xFF;
                            }
                        }
                        std::fs::write(&p, b).expect("write");
                        p
                    })
                    .collect();
                files
            }),
        ),
    ];
    for (k, (name, kinds, which, tag, _)) in TAG_EDITS.iter().enumerate() {
        let which = *which;
        let build: Build = Box::new(move |d: &Path| {
            write_series(d, 3, |i, o| {
                if i == which {
                    apply(&TAG_EDITS[k].4, o)
                }
            })
        });
        v.push(case(name, kinds, File(which, Some(tag)), build));
    }
    // Cases that need options.
    let mut frame = case(
        "frame 1 of a series",
        &["frame_out_of_range"],
        Dir,
        Box::new(|d: &Path| write_series(d, 3, |_, _| {})),
    );
    frame.opts.frame = Some(1);
    v.push(frame);
    let mut small = case(
        "file over the cap",
        &["dicom_file_too_large"],
        File(0, None),
        Box::new(|d: &Path| write_series(d, 3, |_, _| {})),
    );
    small.opts.max_bytes = 100_000;
    v.push(small);
    let mut vol_cap = case(
        "volume over the cap",
        &["too_large"],
        Dir,
        Box::new(|d: &Path| write_series(d, 3, |_, _| {})),
    );
    vol_cap.opts.max_bytes = 2_000_000;
    v.push(vol_cap);
    for c in v.iter_mut() {
        if c.name == "two series sharing a SeriesNumber, chosen by it" {
            c.opts.series = Some("3".to_owned());
        }
    }
    v
}

#[test]
fn malformed_series_fail_cleanly_naming_file_and_tag() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cases = corpus();
    assert!(cases.len() >= 40, "{} cases", cases.len());
    let mut failures = Vec::new();
    for (n, c) in cases.iter().enumerate() {
        let dir = tmp.path().join(format!("case{n:02}"));
        let files = (c.build)(&dir);
        for header_only in [true, false] {
            let got = if header_only {
                read_header(&dir, &c.opts).map(|_| ())
            } else {
                read_volume(&dir, &c.opts).map(|_| ())
            };
            let e = match got {
                Ok(()) if header_only => continue, // pixel-level faults show only on reading
                Ok(()) => {
                    failures.push(format!("{}: accepted", c.name));
                    continue;
                }
                Err(e) => e,
            };
            let m = e.to_string();
            if !c.kinds.contains(&e.kind()) {
                failures.push(format!("{}: kind {} ({m})", c.name, e.kind()));
            }
            assert!(e.is_invalid_input(), "{}: {m}", c.name);
            match &c.blame {
                Blame::File(i, tag) => {
                    let name = files[*i]
                        .file_name()
                        .expect("name")
                        .to_string_lossy()
                        .into_owned();
                    if !m.contains(&name) {
                        failures.push(format!("{}: does not name {name}: {m}", c.name));
                    }
                    if let Some(t) = tag
                        && !m.contains(t)
                    {
                        failures.push(format!("{}: does not name {t}: {m}", c.name));
                    }
                }
                Blame::Dir => {
                    if !m.contains(&*dir.to_string_lossy()) {
                        failures.push(format!("{}: does not name the directory: {m}", c.name));
                    }
                }
            }
            eprintln!("{:<52} {:<26} {m}", c.name, e.kind());
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
