//! The in-memory [`Volume`] and the record of how it was read ([`VolumeInfo`]), shared by the
//! NIfTI and DICOM readers ([`crate::read`], [`crate::dicom`]); this module imports nothing from
//! them.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::affine::Affine;
use crate::error::CropError;
use crate::header::{DataType, Endian, XformSource};

/// Digests of the source file's bytes (the whole file as stored, compressed or not).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceDigest {
    /// File length in bytes.
    pub bytes: u64,
    /// Lowercase hex BLAKE3.
    pub blake3: String,
    /// Lowercase hex SHA-256 (comparable with `sha256sum` and cohort manifests).
    pub sha256: String,
}

/// How a [`Volume`] was obtained from its file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VolumeInfo {
    /// The file read, if any (`None` for synthetic volumes).
    pub path: Option<PathBuf>,
    /// 1 or 2.
    pub nifti_version: u8,
    pub datatype: DataType,
    pub endian: Endian,
    pub gzip: bool,
    /// The frame read (0 for 3-D input).
    pub frame: usize,
    /// Frames in the file (1 for 3-D input).
    pub frames: usize,
    /// Which header transform gave [`Volume::affine`].
    pub xform: XformSource,
    pub sform_code: i32,
    pub qform_code: i32,
    /// Effective scaling (`scl_slope` 0 is reported as 1).
    pub scl_slope: f64,
    pub scl_inter: f64,
    /// Things that were accepted but deserve a look (lowercase sentences).
    pub warnings: Vec<String>,
    /// Present when [`ReadOptions::digest`](crate::read::ReadOptions::digest) was set.
    pub digest: Option<SourceDigest>,
    /// Present when the source was a DICOM series (then `nifti_version` is 0 and `xform` is
    /// `dicom`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dicom: Option<DicomInfo>,
}

impl VolumeInfo {
    fn synthetic() -> Self {
        VolumeInfo {
            path: None,
            nifti_version: 1,
            datatype: DataType::Float32,
            endian: Endian::Little,
            gzip: false,
            frame: 0,
            frames: 1,
            xform: XformSource::Sform,
            sform_code: 1,
            qform_code: 1,
            scl_slope: 1.0,
            scl_inter: 0.0,
            warnings: Vec::new(),
            digest: None,
            dicom: None,
        }
    }
}

/// A 3-D scalar volume in memory.
///
/// # Shapes
/// `data.len() == dims[0] * dims[1] * dims[2]`, NIfTI (Fortran) order: `i` fastest, so voxel
/// `(i, j, k)` is `data[i + dims[0] * (j + dims[1] * k)]`.
///
/// # Frames
/// `affine` maps voxel `(i, j, k)` (centres at integers) to world RAS+ mm.
///
/// # Units
/// Values are HU (stored values after `scl_slope`/`scl_inter`) for CT read from file.
#[derive(Clone, Debug, PartialEq)]
pub struct Volume {
    pub dims: [usize; 3],
    pub data: Vec<f32>,
    pub affine: Affine,
    pub info: VolumeInfo,
}

impl Volume {
    /// A volume from raw parts (synthetic data, tests, other stages).
    pub fn new(dims: [usize; 3], data: Vec<f32>, affine: Affine) -> Result<Volume, CropError> {
        let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if n != Some(data.len()) || data.is_empty() {
            return Err(CropError::BadVolume {
                reason: format!("dims {dims:?} do not match {} values", data.len()),
            });
        }
        if affine.inverse().is_none() {
            return Err(CropError::BadVolume {
                reason: "affine is singular or not finite".to_owned(),
            });
        }
        Ok(Volume {
            dims,
            data,
            affine,
            info: VolumeInfo::synthetic(),
        })
    }

    /// Linear index of voxel `(i, j, k)`.
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    /// World RAS mm of a (possibly fractional) voxel index.
    pub fn voxel_to_world(&self, ijk: [f64; 3]) -> [f64; 3] {
        self.affine.apply(ijk)
    }

    /// Voxel index of a world point (`None` only for a singular affine).
    pub fn world_to_voxel(&self, xyz: [f64; 3]) -> Option<[f64; 3]> {
        Some(self.affine.inverse()?.apply(xyz))
    }

    /// Voxel spacing in mm (column norms of the affine).
    pub fn spacing_mm(&self) -> [f64; 3] {
        self.affine.column_norms()
    }

    /// World position of the volume's centre `((dims − 1) / 2)`.
    pub fn centre_world(&self) -> [f64; 3] {
        self.affine.apply([
            (self.dims[0] as f64 - 1.0) / 2.0,
            (self.dims[1] as f64 - 1.0) / 2.0,
            (self.dims[2] as f64 - 1.0) / 2.0,
        ])
    }

    /// Axis-aligned world bounding box (min, max) of the voxel centres.
    pub fn world_bounds(&self) -> ([f64; 3], [f64; 3]) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for c in 0..8 {
            let v = [
                if c & 1 == 0 {
                    0.0
                } else {
                    (self.dims[0] - 1) as f64
                },
                if c & 2 == 0 {
                    0.0
                } else {
                    (self.dims[1] - 1) as f64
                },
                if c & 4 == 0 {
                    0.0
                } else {
                    (self.dims[2] - 1) as f64
                },
            ];
            let p = self.affine.apply(v);
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        (lo, hi)
    }
}

/// What a DICOM source was (recorded in `volume.json` as `dicom`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DicomInfo {
    /// SeriesInstanceUID (0020,000E) (may be empty in anonymised data).
    pub series_instance_uid: String,
    /// SeriesNumber (0020,0011).
    pub series_number: Option<i64>,
    /// SeriesDescription (0008,103E).
    pub series_description: String,
    pub slices: usize,
    /// Transfer syntax UIDs found in the series.
    pub transfer_syntaxes: Vec<String>,
    /// Mean step between slices along the normal (mm).
    pub slice_step_mm: f64,
    /// Largest minus smallest step (mm).
    pub step_spread_mm: f64,
    /// Largest distance of a slice from the uniform grid (mm, ≤ the tolerance).
    pub grid_deviation_mm: f64,
    /// The files in slice order (k = 0 first), relative to the directory.
    pub files: Vec<PathBuf>,
}

pub(crate) fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        let _ = write!(s, "{b:02x}");
    }
    s
}
