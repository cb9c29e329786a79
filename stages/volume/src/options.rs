//! Options of the NIfTI and DICOM readers ([`crate::read`], [`crate::dicom`]); this module
//! imports nothing from them, so both can share it.

use serde::{Deserialize, Serialize};

/// Default of [`ReadOptions::slice_tolerance_mm`] (see [`crate::dicom`]'s module docs for the
/// reason).
pub const SLICE_TOLERANCE_MM: f64 = 0.1;

/// Options for [`read_volume`](crate::read::read_volume). Serde-serialisable so callers can hash them into cache keys.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReadOptions {
    /// Which volume of a 4-D series to read. `None` refuses 4-D input with more than one frame;
    /// `Some(0)` is accepted for 3-D input.
    pub frame: Option<usize>,
    /// Cap on the in-memory size of the decoded frame, in bytes, counted as
    /// `voxels × max(4, bytes per stored voxel)`. Default 2 GiB.
    pub max_bytes: u64,
    /// Plausible voxel size range in mm (applies to pixdim and to the chosen affine's axes).
    pub pixdim_range_mm: [f64; 2],
    /// Largest allowed distance (mm, at the volume corners) between sform and qform when both
    /// claim the same space; beyond it the file is refused as ambiguous.
    pub xform_tolerance_mm: f64,
    /// Value (HU) that replaces non-finite voxels (NaN/Inf in float data); a warning counts them.
    pub nonfinite_fill_hu: f32,
    /// Compute the BLAKE3 and SHA-256 digests of the file bytes while reading.
    pub digest: bool,
    /// DICOM only: which series of the directory to read, by SeriesInstanceUID or
    /// SeriesNumber; `None` requires the directory to hold exactly one CT series
    /// ([`crate::dicom`]).
    pub series: Option<String>,
    /// DICOM only: the cardiac phase (percent of the R-R interval) of the series to read,
    /// matched within `dicom::phase::PHASE_TOLERANCE` percentage points of each CT series'
    /// phase (read as the `dicom::phase` module docs say); applied before `series`. `None`
    /// ignores phases.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub phase: Option<f64>,
    /// DICOM only: largest distance (mm) of a slice from the uniform grid between the first
    /// and last slice, and largest lateral offset (gantry tilt), before the series is refused.
    pub slice_tolerance_mm: f64,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            frame: None,
            max_bytes: 2 << 30,
            pixdim_range_mm: [0.05, 20.0],
            xform_tolerance_mm: 0.5,
            nonfinite_fill_hu: -1024.0,
            digest: false,
            series: None,
            phase: None,
            slice_tolerance_mm: SLICE_TOLERANCE_MM,
        }
    }
}

impl ReadOptions {
    /// Default options reading the given frame.
    pub fn frame(frame: Option<usize>) -> Self {
        ReadOptions {
            frame,
            ..ReadOptions::default()
        }
    }
}
