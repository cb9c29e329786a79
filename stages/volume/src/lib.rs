//! CT volume input for the pipeline: hardened NIfTI reading, DICOM series directories
//! ([`dicom`]), world affines, the ROI crop and HU windows, and NIfTI writing for crops and
//! phantoms.
//!
//! # Stage API (what the orchestrator calls)
//! ```text
//! load_stage(ct_path, frame: Option<usize>, out_dir) -> Result<LoadSummary, VolumeError>
//!     writes out_dir/volume.json
//! crop_stage(ct_path, frame: Option<usize>, &CropParams, out_dir) -> Result<CropSummary, VolumeError>
//!     writes out_dir/crop.nii.gz, then out_dir/crop.json
//! ```
//! `load_stage_with` / `crop_stage_with` take a full [`ReadOptions`] (e.g. a different memory
//! cap). Put [`LOAD_STAGE_VERSION`] / [`CROP_STAGE_VERSION`] in the stages' cache keys.
//! Both write only into `out_dir` (created if missing), each file atomically (temp file in the
//! same directory, fsync, rename, directory fsync), JSON last. `load` does not copy the volume:
//! `LoadSummary::source.digest` (BLAKE3 + SHA-256 of the file bytes, computed in the same
//! pass that parsed them) is what cache keys should use, and `crop` re-reads the source.
//! [`VolumeError::is_invalid_input`] tells "bad data for this study" from environment errors.
//! [`CropParams`] and [`ReadOptions`] are serde types with defaults for every field and
//! `deny_unknown_fields`, so they can be embedded in a cohort file and hashed.
//!
//! `crop_stage` first checks that the scan holds a contrast-filled heart ([`contrast`]) and
//! refuses it otherwise ([`CropError::NotCardiacCta`], naming what is missing); the in-memory
//! [`crop()`] does not.
//!
//! Second pass: call `crop_stage` again with `CropParams { centre: Some(p), .. }`, `p` being the
//! world RAS point to re-centre on (e.g. the centre of the predicted mesh's bounding box);
//! [`CropGeometry::recentred`] gives the resulting geometry without running the stage.
//!
//! # In-memory API
//! - [`read_volume`]`(path, &ReadOptions) -> Result<Volume, ReadError>`; [`read_header`] for
//!   the header only; [`digest_file`]. A directory `path` is a DICOM series
//!   ([`dicom::read_series`]; [`ReadOptions::series`] picks one of several), with the same
//!   [`Volume`] out (HU, voxel → RAS), `info.xform = dicom` and `info.dicom` describing the
//!   series; its `info.digest` is the series digest ([`dicom::combine_blake3`]), which the
//!   planner reproduces from [`dicom::series_files`]. `volume.json` then carries a `dicom`
//!   object ([`dicom::DicomInfo`]).
//! - [`Volume`] `{ dims: [usize; 3], data: Vec<f32> (HU, i fastest), affine: Affine (voxel → RAS mm), info }`.
//! - [`crop()`]`(&Volume, &CropParams) -> Result<Crop, CropError>` (with
//!   `CropParams::normalise` on, the crop's HU are scaled to the scan's blood pool first:
//!   [`intensity`]), [`crop_measured`] (the contrast evidence already measured),
//!   [`crop::recrop`] (the same crop and scale around a new centre), [`crop_hu`] (unwindowed),
//!   [`resample`] (any target grid), [`auto_centre`].
//! - [`Crop::read`]`(dir)` reads a `crop_stage` output back; [`Crop::to_c_order`] gives the
//!   network's `[D, H, W]` = `[R, A, S]` C-order layout.
//! - [`write_nifti_i16`] / [`write_nifti_f32`]`(path, dims, data, &Affine)`: NIfTI-1 with sform
//!   and qform (code 1), `.nii.gz` when the path ends in `.gz`, atomic.
//!
//! # Frames
//! World = RAS+ mm (the NIfTI frame). The source affine is chosen per the NIfTI standard: sform
//! if `sform_code > 0`, else qform if `qform_code > 0`, else `diag(pixdim)` (method 1, with a
//! warning; note nibabel instead centres such images). Crops are axis-aligned in RAS: crop
//! voxel `(i, j, k)` → `centre − size·spacing/2 + spacing·(i, j, k)`, array axis 0 ↔ R,
//! 1 ↔ A, 2 ↔ S, voxel `size/2` on the centre (the reference DeepCarve convention); see
//! [`crop`](mod@crop).
//!
//! # On-disk formats (`record_format` = [`RECORD_FORMAT`] = 1)
//! `volume.json` ([`LoadSummary`]):
//! ```json
//! { "record_format": 1,
//!   "source": { "path": "...", "digest": { "bytes": 123, "blake3": "<hex>", "sha256": "<hex>" },
//!               "gzip": true, "nifti_version": 1, "endian": "little", "datatype": "int16" },
//!   "dims": [512, 512, 300], "frame": 0, "frames": 1, "spacing_mm": [0.4, 0.4, 0.5],
//!   "affine": [[..4], [..4], [..4], [0, 0, 0, 1]], "axis_codes": "LPS",
//!   "xform": "sform" | "qform" | "pixdim", "sform_code": 1, "qform_code": 1,
//!   "scl_slope": 1.0, "scl_inter": -1024.0, "hu": { "min": .., "max": .., "mean": .. },
//!   "warnings": ["..."] }
//! ```
//! `crop.nii.gz`: float32, `size³`, windowed to [0, 1], sform = qform = crop→world (code 1),
//! pixdim = spacing, units mm. `crop.json` ([`CropSummary`]):
//! ```json
//! { "record_format": 1,
//!   "geometry": { "size": 128, "spacing_mm": 1.25, "centre": [x, y, z] },
//!   "affine": [[1.25, 0, 0, x - 80], [0, 1.25, 0, y - 80], [0, 0, 1.25, z - 80], [0, 0, 0, 1]],
//!   "centre_choice": { "kind": "given" }
//!                  | { "kind": "blood_pool", "volume_ml": .., "mean_hu": .., "offset_from_scan_centre_mm": .., "grid_mm": 4.0 }
//!                  | { "kind": "atlas", "score": .., "from_blood_pool_mm": .., "grid_mm": 4.0,
//!                      "aorta": { "tube": { "bottom", "top", "axis", "radius_mm", "length_mm" } | null,
//!                                 "candidates": .., "atlas_alone": [x, y, z], "moved_mm": .. } }
//!                  | { "kind": "scan_centre", "reason": "..." },
//!   "window": { "min_hu": -158.0, "max_hu": 864.0 }, "fill_hu": 0.0, "outside_fraction": 0.0,
//!   "contrast": { "grid_mm", "bright_ml", "air_fraction", "widest_radius_mm", "widest_centre",
//!                 "region_ml", "core_median_hu", "passed", "missing": ["..."] },
//!   "params": { CropParams as given },
//!   "source": { "path", "digest": { "bytes", "blake3", "sha256" }, "dims", "frame", "affine", "xform" },
//!   "warnings": ["..."] }
//! ```
//!
//! # Input hardening
//! DICOM: see [`dicom`](mod@dicom) (file, series and geometry rules, each a `Dicom*`
//! [`ReadError`] naming the file and tag; `tests/dicom.rs` generates the malformed corpus from
//! the JPEG 2000 fixture). NIfTI: see [`read`](mod@read) and [`header`](mod@header): every
//! validation rule listed in [`header`](mod@header) has its own [`ReadError`] variant with a stable
//! [`ReadError::kind`]; sizes are checked (overflow, a 2 GiB default cap, what the file can
//! hold, including deflate's 1032:1 ceiling for gzip) before anything is allocated; panics are
//! caught. The malformed corpus in `tests/fixtures/nifti/malformed/` exercises each rule.
//!
//! Where this reader departs from the proposed rules, and why:
//! - rule 10 (orthonormal affine): a sheared sform (gantry tilt) is accepted with a warning,
//!   because resampling uses the full affine; sform/qform disagreement beyond
//!   [`ReadOptions::xform_tolerance_mm`] is refused only when both carry the same code and the
//!   sform is rigid (a genuine ambiguity); different codes describe different spaces by design
//!   and only warn. The sform wins, as in the standard and nibabel.
//! - rule 6 (qfac): `qfac = 0` is read as 1 with a warning, as nifti1.h says; other values
//!   except ±1 are refused when the qform is used.
//! - non-finite voxels in float data are replaced by [`ReadOptions::nonfinite_fill_hu`]
//!   (−1024 HU) and counted in a warning, so NaN never leaves the reader.
//! - rule 12 (child process with `RLIMIT_AS`): only `catch_unwind` here; process isolation, if
//!   wanted, belongs to the orchestrator. Memory is bounded by [`ReadOptions::max_bytes`].
//! - bytes after the last gzip member that are not a gzip member are refused (`gzip`), like
//!   a CRC mismatch; a missing gzip trailer is refused too.
//!
//! # Performance
//! `cargo bench -p tavr-volume --bench crop` (512×512×300 int16 → 128³ crop, 2 threads):
//! about 35 ms on an idle 2-core machine, 100–150 ms while other builds load it; the .nii.gz
//! read of such a scan (~110 MB compressed) takes 0.9–1.1 s, inflate-bound.

pub mod affine;
pub mod aorta;
pub mod contrast;
pub mod crop;
pub mod dicom;
pub mod error;
pub mod header;
pub mod intensity;
pub mod lattice;
pub mod locator;
mod options;
pub mod read;
pub mod sample;
pub mod stage;
mod volume;
pub mod write;

pub use affine::{Affine, Qform};
pub use crop::{
    AutoCentreParams, CentreChoice, Crop, CropGeometry, CropParams, HuWindow, Normalise,
    NormaliseRecord, auto_centre, crop, crop_hu, crop_measured, resample,
};
pub use error::{CropError, ReadError, VolumeError, WriteError};
pub use header::{DataType, Endian, XformSource};
pub use read::{
    ReadOptions, SourceDigest, Volume, VolumeInfo, digest_file, read_header, read_volume,
};
pub use sample::WorldSampler;
pub use stage::{
    CROP_STAGE_VERSION, CropSource, CropSummary, HuStats, LOAD_STAGE_VERSION, LoadSummary,
    RECORD_FORMAT, SourceRecord, crop_stage, crop_stage_with, load_stage, load_stage_with,
};
pub use write::{write_atomic, write_json_atomic, write_nifti_f32, write_nifti_i16};
