//! The `load` and `crop` stage entry points and their on-disk records.
//!
//! Each entry point writes only into the directory it is given, every file atomically, JSON
//! last (so a directory with the JSON holds a complete output).

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::affine::Affine;
use crate::crop::{CentreChoice, Crop, CropGeometry, CropParams, HuWindow, crop_measured};
use crate::error::{CropError, VolumeError};
use crate::header::{DataType, Endian, XformSource};
use crate::read::{ReadOptions, SourceDigest, Volume, read_volume};
use crate::write::{write_json_atomic, write_nifti_f32};

/// Version of the `volume.json` and `crop.json` records; bump on any incompatible change.
pub const RECORD_FORMAT: u32 = 1;

/// HU statistics of the loaded frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HuStats {
    pub min: f64,
    pub max: f64,
    pub mean: f64,
}

/// The source file as read.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SourceRecord {
    pub path: PathBuf,
    /// File digests (BLAKE3, SHA-256) and length: what cache keys should use.
    pub digest: SourceDigest,
    pub gzip: bool,
    pub nifti_version: u8,
    pub endian: Endian,
    pub datatype: DataType,
}

/// Contents of `out_dir/volume.json`, returned by [`load_stage`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoadSummary {
    pub record_format: u32,
    pub source: SourceRecord,
    /// Voxels per axis of the chosen frame.
    pub dims: [usize; 3],
    pub frame: usize,
    pub frames: usize,
    /// Voxel sizes (mm): column norms of `affine`.
    pub spacing_mm: [f64; 3],
    /// Voxel → world RAS mm.
    pub affine: Affine,
    /// Orientation letters of the voxel axes (nibabel `aff2axcodes`), e.g. "LPS".
    pub axis_codes: String,
    /// Which header transform gave `affine`.
    pub xform: XformSource,
    pub sform_code: i32,
    pub qform_code: i32,
    pub scl_slope: f64,
    pub scl_inter: f64,
    pub hu: HuStats,
    pub warnings: Vec<String>,
    /// The series, when the source was a DICOM directory (then `xform` is `dicom`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dicom: Option<crate::dicom::DicomInfo>,
}

impl LoadSummary {
    /// Reads `dir/volume.json`.
    pub fn read(dir: impl AsRef<Path>) -> Result<LoadSummary, VolumeError> {
        read_json(
            &dir.as_ref().join("volume.json"),
            "load record (volume.json)",
        )
    }
}

/// The source a crop came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CropSource {
    pub path: PathBuf,
    /// Digest of the bytes read (equal to `volume.json`'s if the source is unchanged).
    pub digest: SourceDigest,
    pub dims: [usize; 3],
    pub frame: usize,
    pub affine: Affine,
    pub xform: XformSource,
}

/// Contents of `out_dir/crop.json`, returned by [`crop_stage`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CropSummary {
    pub record_format: u32,
    /// Size, spacing and centre; `geometry.affine()` == `affine`.
    pub geometry: CropGeometry,
    /// Crop voxel → world RAS mm (also the sform of crop.nii.gz).
    pub affine: Affine,
    /// How `geometry.centre` was chosen.
    pub centre_choice: CentreChoice,
    pub window: HuWindow,
    pub fill_hu: f32,
    /// Fraction of crop voxels outside the scan (filled with `fill_hu`).
    pub outside_fraction: f64,
    /// What the contrast check measured ([`crate::contrast`]); absent in records of stage
    /// version 1.
    #[serde(default)]
    pub contrast: Option<crate::contrast::ContrastEvidence>,
    /// The intensity normalisation applied before the window ([`crate::intensity`]); absent
    /// when it is off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normalisation: Option<crate::intensity::NormaliseRecord>,
    /// The parameters as given (for provenance; the orchestrator hashes these).
    pub params: CropParams,
    pub source: CropSource,
    pub warnings: Vec<String>,
}

/// Version of the `load` stage's behaviour; the orchestrator puts it in cache keys. Bump when a
/// change would alter `volume.json` for the same input.
pub const LOAD_STAGE_VERSION: u32 = 1;
/// Version of the `crop` stage's behaviour (resampling, locator, window, output format).
/// 2: the contrast check (`contrast` in `crop.json`; scans without a contrast-filled heart are
/// refused). 3: the atlas puts the template's aortic root on an ascending aorta the tube finder
/// sees (`auto_centre.aorta`; `centre_choice.aorta` in `crop.json`).
pub const CROP_STAGE_VERSION: u32 = 3;

/// The `load` stage: reads and validates `ct_path` (one frame of a 4-D series when `frame` is
/// given; a directory is a DICOM series, chosen by `ReadOptions::series` through
/// [`load_stage_with`]), and writes `out_dir/volume.json` ([`LoadSummary`]). The volume itself is not copied:
/// the source digest identifies it, and `crop` re-reads the source.
pub fn load_stage(
    ct_path: impl AsRef<Path>,
    frame: Option<usize>,
    out_dir: impl AsRef<Path>,
) -> Result<LoadSummary, VolumeError> {
    load_stage_with(ct_path, &ReadOptions::frame(frame), out_dir)
}

/// [`load_stage`] with explicit reader options (cap, plausibility ranges); `opts.frame` picks the
/// frame and digests are always computed.
pub fn load_stage_with(
    ct_path: impl AsRef<Path>,
    opts: &ReadOptions,
    out_dir: impl AsRef<Path>,
) -> Result<LoadSummary, VolumeError> {
    let ct_path = ct_path.as_ref();
    let out_dir = out_dir.as_ref();
    let opts = ReadOptions {
        digest: true,
        ..opts.clone()
    };
    let vol = read_volume(ct_path, &opts)?;
    let summary = summarise(&vol)?;
    ensure_dir(out_dir)?;
    write_json_atomic(&out_dir.join("volume.json"), &summary)?;
    Ok(summary)
}

fn summarise(vol: &Volume) -> Result<LoadSummary, VolumeError> {
    let info = &vol.info;
    let (min, max, sum) = vol
        .data
        .par_chunks(1 << 16)
        .map(|c| {
            c.iter().fold(
                (f64::INFINITY, f64::NEG_INFINITY, 0f64),
                |(lo, hi, s), &v| {
                    let v = f64::from(v);
                    (lo.min(v), hi.max(v), s + v)
                },
            )
        })
        .reduce(
            || (f64::INFINITY, f64::NEG_INFINITY, 0.0),
            |a, b| (a.0.min(b.0), a.1.max(b.1), a.2 + b.2),
        );
    let path = info.path.clone().unwrap_or_default();
    let digest = info
        .digest
        .clone()
        .ok_or_else(|| VolumeError::Inconsistent {
            path: path.clone(),
            reason: "the reader returned no digest".to_owned(),
        })?;
    Ok(LoadSummary {
        record_format: RECORD_FORMAT,
        source: SourceRecord {
            path,
            digest,
            gzip: info.gzip,
            nifti_version: info.nifti_version,
            endian: info.endian,
            datatype: info.datatype,
        },
        dims: vol.dims,
        frame: info.frame,
        frames: info.frames,
        spacing_mm: vol.spacing_mm(),
        affine: vol.affine,
        axis_codes: vol.affine.axis_codes(),
        xform: info.xform,
        sform_code: info.sform_code,
        qform_code: info.qform_code,
        scl_slope: info.scl_slope,
        scl_inter: info.scl_inter,
        hu: HuStats {
            min,
            max,
            mean: sum / vol.data.len() as f64,
        },
        warnings: info.warnings.clone(),
        dicom: info.dicom.clone(),
    })
}

/// The `crop` stage: reads `ct_path` (frame as for [`load_stage`]), crops it per `params`
/// ([`crate::crop()`]), and writes `out_dir/crop.nii.gz` (float32, windowed [0, 1], sform and
/// qform = crop→world, code 1) then `out_dir/crop.json` ([`CropSummary`]).
///
/// For the second, re-centred pass call it again with `params.centre = Some(point)`.
/// `CropSummary::source.digest` is the digest of the bytes this call read, so the orchestrator
/// can check it against `volume.json` (the source must not change between stages).
pub fn crop_stage(
    ct_path: impl AsRef<Path>,
    frame: Option<usize>,
    params: &CropParams,
    out_dir: impl AsRef<Path>,
) -> Result<CropSummary, VolumeError> {
    crop_stage_with(ct_path, &ReadOptions::frame(frame), params, out_dir)
}

/// [`crop_stage`] with explicit reader options.
pub fn crop_stage_with(
    ct_path: impl AsRef<Path>,
    opts: &ReadOptions,
    params: &CropParams,
    out_dir: impl AsRef<Path>,
) -> Result<CropSummary, VolumeError> {
    let ct_path = ct_path.as_ref();
    let out_dir = out_dir.as_ref();
    params.validate()?;
    let opts = ReadOptions {
        digest: true,
        ..opts.clone()
    };
    let vol = read_volume(ct_path, &opts)?;
    let digest = vol
        .info
        .digest
        .clone()
        .ok_or_else(|| VolumeError::Inconsistent {
            path: ct_path.to_owned(),
            reason: "the reader returned no digest".to_owned(),
        })?;
    let contrast = crate::contrast::measure(&vol, &params.contrast)?;
    if params.contrast.required && !contrast.passed {
        return Err(CropError::NotCardiacCta {
            path: ct_path.to_owned(),
            missing: contrast.missing.clone(),
        }
        .into());
    }
    let c = crop_measured(&vol, params, Some(&contrast))?;
    let mut warnings = vol.info.warnings.clone();
    warnings.extend(
        contrast
            .missing
            .iter()
            .map(|m| format!("contrast check: {m}")),
    );
    if let CentreChoice::ScanCentre { reason } = &c.centre_choice {
        warnings.push(format!(
            "automatic ROI centre failed ({reason}); scan centre used"
        ));
    }
    if let CentreChoice::Atlas { aorta: Some(g), .. } = &c.centre_choice
        && g.tube.is_none()
    {
        warnings.push(format!(
            "no ascending aorta found ({} tube(s) wide enough, none near a centre the atlas \
             accepts); the blood-pool atlas alone placed the crop",
            g.candidates
        ));
    }
    if c.outside_fraction > 0.25 {
        warnings.push(format!(
            "{:.0}% of the crop lies outside the scan",
            100.0 * c.outside_fraction
        ));
    }
    let summary = CropSummary {
        record_format: RECORD_FORMAT,
        geometry: c.geometry,
        affine: c.affine,
        centre_choice: c.centre_choice.clone(),
        window: c.window,
        fill_hu: c.fill_hu,
        outside_fraction: c.outside_fraction,
        contrast: Some(contrast),
        normalisation: c.normalisation,
        params: params.clone(),
        source: CropSource {
            path: ct_path.to_owned(),
            digest,
            dims: vol.dims,
            frame: vol.info.frame,
            affine: vol.affine,
            xform: vol.info.xform,
        },
        warnings,
    };
    ensure_dir(out_dir)?;
    let n = c.geometry.size;
    write_nifti_f32(out_dir.join("crop.nii.gz"), [n; 3], &c.data, &c.affine)?;
    write_json_atomic(&out_dir.join("crop.json"), &summary)?;
    Ok(summary)
}

impl Crop {
    /// Reads a crop written by [`crop_stage`] from `dir` (`crop.json` + `crop.nii.gz`). The JSON
    /// affine (f64) is authoritative; the NIfTI sform (f32) must agree with it to 1e-3 mm.
    pub fn read(dir: impl AsRef<Path>) -> Result<Crop, VolumeError> {
        let dir = dir.as_ref();
        let json = dir.join("crop.json");
        let s: CropSummary = read_json(&json, "crop record (crop.json)")?;
        let nii = dir.join("crop.nii.gz");
        let opts = ReadOptions {
            pixdim_range_mm: [1e-3, 1e3],
            ..ReadOptions::default()
        };
        let vol = read_volume(&nii, &opts)?;
        let n = s.geometry.size;
        let inconsistent = |reason: String| VolumeError::Inconsistent {
            path: nii.clone(),
            reason,
        };
        if vol.dims != [n; 3] {
            return Err(inconsistent(format!(
                "dims {:?}, crop.json says {n}³",
                vol.dims
            )));
        }
        let diff = vol.affine.max_abs_diff(&s.affine);
        if diff > 1e-3 {
            return Err(inconsistent(format!(
                "sform differs from crop.json's affine by {diff:.2e} mm"
            )));
        }
        Ok(Crop {
            geometry: s.geometry,
            affine: s.affine,
            window: s.window,
            fill_hu: s.fill_hu,
            centre_choice: s.centre_choice,
            normalisation: s.normalisation,
            outside_fraction: s.outside_fraction,
            data: vol.data,
        })
    }
}

impl Crop {
    /// The data in C order with axis 0 slowest: element `[i][j][k]` (i ↔ R, j ↔ A, k ↔ S) at
    /// `i·size² + j·size + k`. This is the reference network input layout (a `[D, H, W]` tensor
    /// with D = R, H = A, W = S, as the DeepCarve reference implementation's Slicer crop,
    /// `run_crop_volume_single`).
    pub fn to_c_order(&self) -> Vec<f32> {
        let n = self.geometry.size;
        let mut out = vec![0f32; self.data.len()];
        out.par_chunks_mut(n * n)
            .enumerate()
            .for_each(|(i, plane)| {
                for j in 0..n {
                    for k in 0..n {
                        plane[j * n + k] = self.data[i + n * (j + n * k)];
                    }
                }
            });
        out
    }
}

fn ensure_dir(dir: &Path) -> Result<(), VolumeError> {
    std::fs::create_dir_all(dir).map_err(|source| VolumeError::OutDir {
        path: dir.to_owned(),
        source,
    })
}

fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    what: &'static str,
) -> Result<T, VolumeError> {
    let text = std::fs::read(path).map_err(|source| VolumeError::Io {
        path: path.to_owned(),
        source,
    })?;
    serde_json::from_slice(&text).map_err(|source| VolumeError::Json {
        path: path.to_owned(),
        what,
        source,
    })
}
