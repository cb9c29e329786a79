//! Enhanced multi-frame CT: one file holds every slice of a series as a frame (Enhanced CT
//! Image Storage, PS3.3 A.38; Legacy Converted Enhanced CT, A.70). A frame's geometry,
//! rescale and cardiac phase are not top-level attributes but functional group macros
//! (PS3.3 C.7.6.16): the item of a macro's sequence in the frame's
//! PerFrameFunctionalGroupsSequence (5200,9230) item, else in the
//! SharedFunctionalGroupsSequence (5200,9229) item (C.7.6.16.1):
//!
//! | macro (PS3.3) | sequence | attributes read |
//! |---|---|---|
//! | Plane Position (Patient), C.7.6.16.2.3 | PlanePositionSequence (0020,9113) | ImagePositionPatient |
//! | Plane Orientation (Patient), C.7.6.16.2.4 | PlaneOrientationSequence (0020,9116) | ImageOrientationPatient |
//! | Pixel Measures, C.7.6.16.2.1 | PixelMeasuresSequence (0028,9110) | PixelSpacing |
//! | Pixel Value Transformation, C.7.6.16.2.9b | PixelValueTransformationSequence (0028,9145) | RescaleSlope, RescaleIntercept |
//! | Cardiac Synchronization, C.7.6.16.2.7 | CardiacSynchronizationSequence (0018,9118) | NominalPercentageOfCardiacPhase |
//!
//! Rows and Columns are the file's (one matrix for every frame). Each frame then is a slice
//! like a single-frame file's, and the geometry rules of [`super::geometry`] apply to the
//! frames as they do to files: ordered by position along the normal, never by frame number.

use std::path::Path;

use dicom_core::Tag;
use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;

use super::attrs::{floats, lenient_f64};
use super::geometry::SliceGeom;
use crate::error::ReadError;

const TAG_PER_FRAME: &str = "PerFrameFunctionalGroupsSequence (5200,9230)";

/// A file's functional groups: the shared item (if any) and one item per frame.
pub(super) struct Groups<'a> {
    shared: Option<&'a InMemDicomObject>,
    per_frame: &'a [InMemDicomObject],
}

/// Whether the data set has a PerFrameFunctionalGroupsSequence (is enhanced multi-frame).
pub(super) fn is_enhanced(obj: &InMemDicomObject) -> bool {
    matches!(
        obj.element_opt(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE),
        Ok(Some(_))
    )
}

/// The functional groups of `obj`, whose NumberOfFrames is `frames`: refused unless the
/// per-frame sequence holds exactly one item per frame.
pub(super) fn groups<'a>(
    obj: &'a InMemDicomObject,
    path: &Path,
    frames: usize,
) -> Result<Groups<'a>, ReadError> {
    let bad = |reason: String| ReadError::DicomBadTag {
        path: path.to_owned(),
        tag: TAG_PER_FRAME,
        reason,
    };
    let per_frame = obj
        .element_opt(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE)
        .map_err(|e| bad(e.to_string()))?
        .ok_or_else(|| ReadError::DicomMissingTag {
            path: path.to_owned(),
            tag: TAG_PER_FRAME,
        })?
        .items()
        .ok_or_else(|| bad("not a sequence".to_owned()))?;
    if per_frame.len() != frames {
        return Err(bad(format!(
            "{} item(s), but NumberOfFrames (0028,0008) is {frames}",
            per_frame.len()
        )));
    }
    let shared = obj
        .element_opt(tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE)
        .ok()
        .flatten()
        .and_then(|e| e.items())
        .and_then(|i| i.first());
    Ok(Groups { shared, per_frame })
}

impl<'a> Groups<'a> {
    /// The first item of macro sequence `seq` for frame `f` (0-based): the frame's own, else
    /// the shared one.
    fn item(&self, f: usize, seq: Tag) -> Option<&'a InMemDicomObject> {
        [Some(&self.per_frame[f]), self.shared]
            .into_iter()
            .flatten()
            .find_map(|g| {
                g.element_opt(seq)
                    .ok()
                    .flatten()
                    .and_then(|e| e.items())
                    .and_then(|i| i.first())
            })
    }

    /// `n` values of `tag` in macro `seq` of frame `f`, refused when missing or malformed.
    fn required_floats(
        &self,
        f: usize,
        path: &Path,
        seq: Tag,
        tag: Tag,
        name: &'static str,
        n: usize,
    ) -> Result<Vec<f64>, ReadError> {
        let found = match self.item(f, seq) {
            Some(item) => floats(item, path, tag, name, n)?,
            None => None,
        };
        found.ok_or_else(|| ReadError::DicomBadTag {
            path: path.to_owned(),
            tag: name,
            reason: format!(
                "missing from frame {}'s functional groups and from the shared ones",
                f + 1
            ),
        })
    }

    /// Frame `f`'s geometry (`rows` × `columns`: the file's matrix).
    pub(super) fn geom(
        &self,
        f: usize,
        rows: usize,
        columns: usize,
        path: &Path,
    ) -> Result<SliceGeom, ReadError> {
        let ipp = self.required_floats(
            f,
            path,
            tags::PLANE_POSITION_SEQUENCE,
            tags::IMAGE_POSITION_PATIENT,
            "PlanePositionSequence (0020,9113) > ImagePositionPatient (0020,0032)",
            3,
        )?;
        let iop = self.required_floats(
            f,
            path,
            tags::PLANE_ORIENTATION_SEQUENCE,
            tags::IMAGE_ORIENTATION_PATIENT,
            "PlaneOrientationSequence (0020,9116) > ImageOrientationPatient (0020,0037)",
            6,
        )?;
        let ps = self.required_floats(
            f,
            path,
            tags::PIXEL_MEASURES_SEQUENCE,
            tags::PIXEL_SPACING,
            "PixelMeasuresSequence (0028,9110) > PixelSpacing (0028,0030)",
            2,
        )?;
        Ok(SliceGeom::from_values(path, &ipp, &iop, &ps, rows, columns))
    }

    /// Frame `f`'s RescaleSlope and RescaleIntercept, when its Pixel Value Transformation
    /// macro has them (`None` each otherwise).
    pub(super) fn rescale(
        &self,
        f: usize,
        path: &Path,
    ) -> Result<(Option<f64>, Option<f64>), ReadError> {
        let Some(item) = self.item(f, tags::PIXEL_VALUE_TRANSFORMATION_SEQUENCE) else {
            return Ok((None, None));
        };
        let slope = floats(
            item,
            path,
            tags::RESCALE_SLOPE,
            "PixelValueTransformationSequence (0028,9145) > RescaleSlope (0028,1053)",
            1,
        )?;
        let intercept = floats(
            item,
            path,
            tags::RESCALE_INTERCEPT,
            "PixelValueTransformationSequence (0028,9145) > RescaleIntercept (0028,1052)",
            1,
        )?;
        Ok((slope.map(|v| v[0]), intercept.map(|v| v[0])))
    }

    /// Frame `f`'s NominalPercentageOfCardiacPhase, when readable.
    pub(super) fn phase_percent(&self, f: usize) -> Option<f64> {
        self.item(f, tags::CARDIAC_SYNCHRONIZATION_SEQUENCE)
            .and_then(|i| lenient_f64(i, tags::NOMINAL_PERCENTAGE_OF_CARDIAC_PHASE))
    }
}
