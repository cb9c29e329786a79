//! Writes a volume as a DICOM CT series: one classic single-frame CT Image Storage file
//! (SOP Class 1.2.840.10008.5.1.4.1.1.2, PS3.4 B.5) per slice, explicit VR little endian,
//! signed 16-bit stored values holding whole HU (RescaleSlope 1, RescaleIntercept 0). Made
//! with dicom-object, for tests and synthetic data; what [`super::read_series`] reads back is
//! the volume with its values rounded to whole HU (clamped to the int16 range).
//!
//! Geometry (PS3.3 C.7.6.2.1.1): ImageOrientationPatient is the voxel→world affine's i and j
//! columns turned into LPS (x and y negated) and normalised; PixelSpacing is (|j column|,
//! |i column|); slice k's ImagePositionPatient is the LPS position of voxel (0, 0, k). An
//! affine whose k column is not along i × j therefore writes a sheared (gantry-tilted) stack,
//! which the reader refuses; tests use that on purpose.

use std::path::{Path, PathBuf};

use dicom_core::value::{C, PrimitiveValue};
use dicom_core::{DataElement, Tag, VR};
use dicom_dictionary_std::tags;
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};

use crate::affine::Affine;
use crate::error::WriteError;

/// CT Image Storage (PS3.4 B.5).
pub const CT_IMAGE_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.2";
/// Explicit VR little endian (PS3.5 A.2).
const EXPLICIT_VR_LE: &str = "1.2.840.10008.1.2.1";

/// The identifying attributes written into every file of a series.
#[derive(Clone, Debug, PartialEq)]
pub struct SeriesTags {
    /// PatientID (0010,0020).
    pub patient_id: String,
    /// PatientName (0010,0010).
    pub patient_name: String,
    /// StudyInstanceUID (0020,000D).
    pub study_instance_uid: String,
    /// StudyDescription (0008,1030).
    pub study_description: String,
    /// StudyDate (0008,0020), `YYYYMMDD`.
    pub study_date: String,
    /// SeriesInstanceUID (0020,000E); each SOPInstanceUID is it plus `.<k + 1>`, so it must
    /// leave room within the 64 characters of a UID.
    pub series_instance_uid: String,
    /// SeriesNumber (0020,0011).
    pub series_number: i64,
    /// SeriesDescription (0008,103E).
    pub series_description: String,
    /// Modality (0008,0060).
    pub modality: String,
    /// ImageType (0008,0008).
    pub image_type: Vec<String>,
    /// NominalPercentageOfCardiacPhase (0020,9241), written when given.
    pub phase_percent: Option<f64>,
    /// ImageComments (0020,4000), written when given.
    pub image_comments: Option<String>,
    /// ContrastBolusAgent (0018,0010), written when given.
    pub contrast_agent: Option<String>,
    /// SliceThickness (0018,0050), written when given.
    pub slice_thickness_mm: Option<f64>,
}

impl SeriesTags {
    /// An axial CT series of `patient` with the given UIDs and number; the rest empty.
    pub fn new(patient: &str, study_uid: &str, series_uid: &str, number: i64) -> SeriesTags {
        SeriesTags {
            patient_id: patient.to_owned(),
            patient_name: format!("{patient}^TEST"),
            study_instance_uid: study_uid.to_owned(),
            study_description: String::new(),
            study_date: "20260101".to_owned(),
            series_instance_uid: series_uid.to_owned(),
            series_number: number,
            series_description: String::new(),
            modality: "CT".to_owned(),
            image_type: vec!["ORIGINAL".into(), "PRIMARY".into(), "AXIAL".into()],
            phase_percent: None,
            image_comments: None,
            contrast_agent: None,
            slice_thickness_mm: None,
        }
    }
}

fn text(tag: Tag, vr: VR, v: &str) -> DataElement<InMemDicomObject> {
    DataElement::new(tag, vr, PrimitiveValue::from(v))
}

fn texts(tag: Tag, vr: VR, v: &[String]) -> DataElement<InMemDicomObject> {
    DataElement::new(
        tag,
        vr,
        PrimitiveValue::Strs(v.iter().cloned().collect::<C<String>>()),
    )
}

/// A DS value as text (PS3.5 §6.2: at most 16 characters).
fn ds(v: f64) -> String {
    let s = format!("{v}");
    if s.len() <= 16 {
        return s;
    }
    let mut p = 15usize;
    loop {
        let t = format!("{v:.p$}");
        if t.len() <= 16 || p == 0 {
            return t;
        }
        p -= 1;
    }
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

/// Writes `data` (HU, x fastest: index i + nx·(j + ny·k)) with `affine` (voxel → RAS mm) as
/// `dir/<SOPInstanceUID>.dcm` (one file per slice k, in order; unique names, so several
/// series may share a folder); returns the paths.
pub fn write_series(
    dir: &Path,
    dims: [usize; 3],
    data: &[f32],
    affine: &Affine,
    t: &SeriesTags,
) -> Result<Vec<PathBuf>, WriteError> {
    let [nx, ny, nz] = dims;
    let expected = nx * ny * nz;
    if data.len() != expected {
        return Err(WriteError::LengthMismatch {
            path: dir.to_owned(),
            dims,
            expected,
            got: data.len(),
        });
    }
    if nx > usize::from(u16::MAX) || ny > usize::from(u16::MAX) {
        return Err(WriteError::DimTooLarge {
            path: dir.to_owned(),
            value: nx.max(ny),
        });
    }
    if !affine.is_finite() || affine.det3().abs() < 1e-12 {
        return Err(WriteError::BadAffine {
            path: dir.to_owned(),
        });
    }
    let io = |path: &Path, e: std::io::Error| WriteError::Io {
        path: path.to_owned(),
        source: e,
    };
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let m = affine.linear();
    let lps = |v: [f64; 3]| [-v[0], -v[1], v[2]];
    let col = |c: usize| [m[0][c], m[1][c], m[2][c]];
    let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let row_cos = unit(lps(col(0)));
    let col_cos = unit(lps(col(1)));
    let iop: Vec<String> = row_cos.iter().chain(&col_cos).map(|&v| ds(v)).collect();
    let spacing = vec![ds(norm(col(1))), ds(norm(col(0)))];
    let mut paths = Vec::with_capacity(nz);
    for k in 0..nz {
        let p = lps(affine.apply([0.0, 0.0, k as f64]));
        let sop_uid = format!("{}.{}", t.series_instance_uid, k + 1);
        let mut obj = InMemDicomObject::new_empty();
        obj.put(text(tags::SOP_CLASS_UID, VR::UI, CT_IMAGE_STORAGE));
        obj.put(text(tags::SOP_INSTANCE_UID, VR::UI, &sop_uid));
        obj.put(texts(tags::IMAGE_TYPE, VR::CS, &t.image_type));
        obj.put(text(tags::MODALITY, VR::CS, &t.modality));
        obj.put(text(tags::PATIENT_ID, VR::LO, &t.patient_id));
        obj.put(text(tags::PATIENT_NAME, VR::PN, &t.patient_name));
        obj.put(text(
            tags::STUDY_INSTANCE_UID,
            VR::UI,
            &t.study_instance_uid,
        ));
        obj.put(text(tags::STUDY_DESCRIPTION, VR::LO, &t.study_description));
        obj.put(text(tags::STUDY_DATE, VR::DA, &t.study_date));
        obj.put(text(
            tags::SERIES_INSTANCE_UID,
            VR::UI,
            &t.series_instance_uid,
        ));
        obj.put(text(
            tags::SERIES_NUMBER,
            VR::IS,
            &t.series_number.to_string(),
        ));
        obj.put(text(
            tags::SERIES_DESCRIPTION,
            VR::LO,
            &t.series_description,
        ));
        obj.put(text(tags::INSTANCE_NUMBER, VR::IS, &(k + 1).to_string()));
        if let Some(v) = t.phase_percent {
            obj.put(DataElement::new(
                tags::NOMINAL_PERCENTAGE_OF_CARDIAC_PHASE,
                VR::FL,
                PrimitiveValue::F32(C::from_vec(vec![v as f32])),
            ));
        }
        if let Some(v) = &t.image_comments {
            obj.put(text(tags::IMAGE_COMMENTS, VR::LT, v));
        }
        if let Some(v) = &t.contrast_agent {
            obj.put(text(tags::CONTRAST_BOLUS_AGENT, VR::LO, v));
        }
        if let Some(v) = t.slice_thickness_mm {
            obj.put(text(tags::SLICE_THICKNESS, VR::DS, &ds(v)));
        }
        obj.put(texts(
            tags::IMAGE_POSITION_PATIENT,
            VR::DS,
            &p.iter().map(|&v| ds(v)).collect::<Vec<_>>(),
        ));
        obj.put(texts(tags::IMAGE_ORIENTATION_PATIENT, VR::DS, &iop));
        obj.put(texts(tags::PIXEL_SPACING, VR::DS, &spacing));
        let us =
            |tag, v: u16| DataElement::new(tag, VR::US, PrimitiveValue::U16(C::from_vec(vec![v])));
        obj.put(us(tags::SAMPLES_PER_PIXEL, 1));
        obj.put(text(
            tags::PHOTOMETRIC_INTERPRETATION,
            VR::CS,
            "MONOCHROME2",
        ));
        obj.put(us(tags::ROWS, ny as u16));
        obj.put(us(tags::COLUMNS, nx as u16));
        obj.put(us(tags::BITS_ALLOCATED, 16));
        obj.put(us(tags::BITS_STORED, 16));
        obj.put(us(tags::HIGH_BIT, 15));
        obj.put(us(tags::PIXEL_REPRESENTATION, 1));
        obj.put(text(tags::RESCALE_INTERCEPT, VR::DS, "0"));
        obj.put(text(tags::RESCALE_SLOPE, VR::DS, "1"));
        let slice = &data[k * nx * ny..(k + 1) * nx * ny];
        let values: Vec<i16> = slice
            .iter()
            .map(|&v| v.round().clamp(f32::from(i16::MIN), f32::from(i16::MAX)) as i16)
            .collect();
        obj.put(DataElement::new(
            tags::PIXEL_DATA,
            VR::OW,
            PrimitiveValue::I16(C::from_vec(values)),
        ));
        let path = dir.join(format!("{sop_uid}.dcm"));
        let file = obj
            .with_meta(FileMetaTableBuilder::new().transfer_syntax(EXPLICIT_VR_LE))
            .map_err(|e| io(&path, std::io::Error::other(e.to_string())))?;
        file.write_to_file(&path)
            .map_err(|e| io(&path, std::io::Error::other(e.to_string())))?;
        paths.push(path);
    }
    Ok(paths)
}
