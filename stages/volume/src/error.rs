//! Error types, one enum per operation: reading ([`ReadError`]), writing ([`WriteError`]),
//! cropping ([`CropError`]) and the stage entry points ([`VolumeError`], which wraps the others).
//!
//! Every [`ReadError`] names the file and, where one is to blame, the header field, and has a
//! stable machine-readable [`ReadError::kind`] (used by the malformed-input corpus manifest and
//! suitable for events/reports).

use std::path::PathBuf;

/// Failure to read or validate a NIfTI file or a DICOM series. Each NIfTI variant is one
/// validation rule (listed in `header.rs`), each `Dicom*` variant one rule
/// of [`crate::dicom`]; all of them mean "invalid input" except `Io`, `Panicked` and
/// `DicomChanged`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReadError {
    #[error("failed to read `{path}`")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("`{path}` is empty (0 bytes)")]
    Empty { path: PathBuf },
    #[error("`{path}` is corrupt gzip: {message} (hint: `gzip -t` the file; re-export it)")]
    Gzip { path: PathBuf, message: String },
    #[error(
        "`{path}` ends inside the header: {got} of {needed} bytes (hint: the file is truncated)"
    )]
    TruncatedHeader {
        path: PathBuf,
        got: u64,
        needed: u64,
    },
    #[error(
        "`{path}` is not NIfTI: header field sizeof_hdr = {little} (little-endian) / {big} (big-endian), \
         expected 348 or 540"
    )]
    BadSizeofHdr {
        path: PathBuf,
        little: i32,
        big: i32,
    },
    #[error("`{path}` has header field magic {magic:?}, expected \"n+1\" or \"n+2\" ({reason})")]
    BadMagic {
        path: PathBuf,
        magic: String,
        reason: &'static str,
    },
    #[error(
        "`{path}` is a two-file NIfTI header (magic {magic:?}) (hint: convert the .hdr/.img pair to a single .nii.gz)"
    )]
    PairFile { path: PathBuf, magic: String },
    #[error("`{path}` has header field dim[0] = {value}, outside 1..=7")]
    Dim0OutOfRange { path: PathBuf, value: i64 },
    #[error(
        "`{path}`: byte order from sizeof_hdr ({sizeof_order}) disagrees with the dim[0] test (dim[0] = {dim0} in that order)"
    )]
    EndianMismatch {
        path: PathBuf,
        sizeof_order: &'static str,
        dim0: i64,
    },
    #[error(
        "`{path}` has header field dim[0] = {dim0}: not a 3-D volume (hint: CT must have at least 3 dimensions)"
    )]
    NotAVolume { path: PathBuf, dim0: i64 },
    #[error("`{path}` has header field dim[{axis}] = {value}, expected a positive size")]
    NonPositiveDim {
        path: PathBuf,
        axis: usize,
        value: i64,
    },
    #[error(
        "`{path}` has header field dim[{axis}] = {value}: only 3-D volumes and 4-D series are supported"
    )]
    UnsupportedDims {
        path: PathBuf,
        axis: usize,
        value: i64,
    },
    #[error(
        "`{path}` has header field datatype = {code} ({name}), not one of uint8, int16, uint16, int32, float32, float64"
    )]
    UnsupportedDatatype {
        path: PathBuf,
        code: i16,
        name: &'static str,
    },
    #[error(
        "`{path}` has header field bitpix = {bitpix}, but datatype {datatype} needs {expected}"
    )]
    BitpixMismatch {
        path: PathBuf,
        bitpix: i16,
        datatype: &'static str,
        expected: i16,
    },
    #[error("`{path}` has header field pixdim[{axis}] = {value} ({reason})")]
    BadPixdim {
        path: PathBuf,
        axis: usize,
        value: f64,
        reason: String,
    },
    #[error("`{path}` has header field vox_offset = {value} ({reason})")]
    BadVoxOffset {
        path: PathBuf,
        value: f64,
        reason: String,
    },
    #[error("`{path}` has header field {field} = {value}: scaling must be finite")]
    BadScaling {
        path: PathBuf,
        field: &'static str,
        value: f64,
    },
    #[error("`{path}` has header field {field} = {value}, expected 0..=4")]
    BadXformCode {
        path: PathBuf,
        field: &'static str,
        value: i32,
    },
    #[error("`{path}` has header field pixdim[0] (qfac) = {value}, expected -1 or 1")]
    BadQfac { path: PathBuf, value: f64 },
    #[error(
        "`{path}` has a qform quaternion (quatern_b/c/d = {b}, {c}, {d}) that is not a unit quaternion"
    )]
    BadQuaternion {
        path: PathBuf,
        b: f64,
        c: f64,
        d: f64,
    },
    #[error("`{path}`: the {field} affine is unusable ({reason})")]
    BadAffine {
        path: PathBuf,
        field: &'static str,
        reason: String,
    },
    #[error(
        "`{path}`: sform and qform both claim code {code} but place the volume up to {max_diff_mm:.3} mm apart \
         (hint: fix the file's geometry; ReadOptions::xform_tolerance_mm relaxes this check)"
    )]
    XformDisagree {
        path: PathBuf,
        code: i32,
        max_diff_mm: f64,
    },
    #[error(
        "`{path}` is a 4-D series of {frames} volumes and no frame was chosen (hint: pass a frame index 0..{frames})"
    )]
    FrameRequired { path: PathBuf, frames: usize },
    #[error("`{path}` has {frames} volume(s); frame {frame} does not exist")]
    FrameOutOfRange {
        path: PathBuf,
        frame: usize,
        frames: usize,
    },
    #[error("`{path}` declares a size that overflows 64 bits (header field dim = {dims:?})")]
    SizeOverflow { path: PathBuf, dims: Vec<i64> },
    #[error(
        "`{path}` declares a volume of {bytes} bytes in memory, over the cap of {cap} bytes \
         (hint: raise ReadOptions::max_bytes if the scan is genuine)"
    )]
    TooLarge { path: PathBuf, bytes: u64, cap: u64 },
    #[error(
        "`{path}` declares {declared} bytes of voxel data but can hold at most {available} ({why})"
    )]
    DataExceedsFile {
        path: PathBuf,
        declared: u64,
        available: u64,
        why: &'static str,
    },
    #[error(
        "`{path}` ends inside the voxel data: {got} of {expected} bytes (hint: the file is truncated)"
    )]
    TruncatedData {
        path: PathBuf,
        got: u64,
        expected: u64,
    },
    #[error("reading `{path}` panicked: {message} (this is a bug; please report it with the file)")]
    Panicked { path: PathBuf, message: String },
    // ---- DICOM (crate::dicom; PS3.x section numbers in that module's docs) ----
    #[error(
        "`{dir}` holds no DICOM files (hint: `ct:` must be a NIfTI file or a directory of DICOM files)"
    )]
    DicomNoFiles { dir: PathBuf },
    #[error(
        "`{path}` is not a DICOM file: no \"DICM\" prefix after the 128-byte preamble (PS3.10 §7.1) \
         (hint: remove it from the series directory)"
    )]
    DicomNotPart10 { path: PathBuf },
    #[error("`{path}` is {bytes} bytes, over the cap of {cap} bytes for one DICOM file")]
    DicomFileTooLarge { path: PathBuf, bytes: u64, cap: u64 },
    #[error("`{path}` is not readable DICOM: {message}")]
    DicomParse { path: PathBuf, message: String },
    #[error("`{path}` lacks {tag}, which a CT slice needs")]
    DicomMissingTag { path: PathBuf, tag: &'static str },
    #[error("`{path}` has {tag}: {reason}")]
    DicomBadTag {
        path: PathBuf,
        tag: &'static str,
        reason: String,
    },
    #[error(
        "`{path}` uses transfer syntax {uid} ({name}), which this reader cannot decode \
         (hint: convert the series to explicit VR little endian, e.g. with `gdcmconv --raw`)"
    )]
    DicomTransferSyntax {
        path: PathBuf,
        uid: String,
        name: String,
    },
    #[error("`{path}`: decoding PixelData (7FE0,0010) in transfer syntax {uid} failed: {message}")]
    DicomDecode {
        path: PathBuf,
        uid: String,
        message: String,
    },
    #[error("`{dir}` holds no CT series (found: {found}) (hint: `ct:` must point at a CT series)")]
    DicomNoSeries { dir: PathBuf, found: String },
    #[error(
        "`{dir}` holds {count} CT series; choose one with the study's `series:` (SeriesInstanceUID or SeriesNumber): {candidates}"
    )]
    DicomSeveralSeries {
        dir: PathBuf,
        count: usize,
        candidates: String,
    },
    #[error("`{dir}` has no CT series matching `series: {wanted}`; candidates: {candidates}")]
    DicomSeriesNotFound {
        dir: PathBuf,
        wanted: String,
        candidates: String,
    },
    #[error("the series in `{dir}` has {slices} slice(s); a volume needs at least 2")]
    DicomTooFewSlices { dir: PathBuf, slices: usize },
    #[error(
        "`{path}` has ImageOrientationPatient (0020,0037) {this_iop:?}, but `{other}` has {other_iop:?} \
         (component {component} differs): mixed orientations in one series are refused"
    )]
    DicomMixedOrientation {
        path: PathBuf,
        other: PathBuf,
        this_iop: Box<[f64; 6]>,
        other_iop: Box<[f64; 6]>,
        component: usize,
    },
    #[error(
        "`{path}` has {tag} = {}, but `{other}` has {}: one series must share it",
        values.0,
        values.1
    )]
    DicomInconsistent {
        path: PathBuf,
        other: PathBuf,
        tag: &'static str,
        /// (this file's value, the other file's); boxed to keep `ReadError` small.
        values: Box<(String, String)>,
    },
    #[error(
        "`{path}` and `{other}` lie at the same position along the slice normal \
         (ImagePositionPatient (0020,0032) {:?} and {:?}) \
         (hint: two acquisitions or phases share the series; separate them)",
        positions_mm[0],
        positions_mm[1]
    )]
    DicomDuplicatePosition {
        path: PathBuf,
        other: PathBuf,
        /// (this file's, the other file's); boxed to keep `ReadError` small.
        positions_mm: Box<[[f64; 3]; 2]>,
    },
    #[error(
        "the series in `{dir}` misses slice(s) between `{before}` and `{after}`: a gap of {gap_mm:.3} mm \
         where the median step is {median_mm:.3} mm (ImagePositionPatient (0020,0032))"
    )]
    DicomMissingSlice {
        dir: PathBuf,
        before: PathBuf,
        after: PathBuf,
        gap_mm: f64,
        median_mm: f64,
    },
    #[error(
        "the series in `{dir}` has uneven slice spacing: steps from {min_mm:.4} to {max_mm:.4} mm put `{path}` \
         {deviation_mm:.4} mm off the uniform grid from the first to the last slice, more than the \
         {tolerance_mm} mm tolerance (ImagePositionPatient (0020,0032); ReadOptions::slice_tolerance_mm)"
    )]
    DicomUnevenSpacing {
        dir: PathBuf,
        path: PathBuf,
        deviation_mm: f64,
        min_mm: f64,
        max_mm: f64,
        tolerance_mm: f64,
    },
    #[error(
        "`{path}`: ImagePositionPatient (0020,0032) is {offset_mm:.3} mm off the slice normal through the first \
         slice (a gantry tilt of about {angle_deg:.2}°); tilted series are refused for now \
         (hint: `dcm2niix` corrects the tilt; use its NIfTI)"
    )]
    DicomGantryTilt {
        path: PathBuf,
        offset_mm: f64,
        angle_deg: f64,
    },
    #[error(
        "a DICOM series was chosen (`series: {series}`), but `{path}` is a file, not a DICOM directory"
    )]
    SeriesForFile { path: PathBuf, series: String },
    #[error(
        "a cardiac phase was chosen (`phase: {phase}`), but `{path}` is a file, not a DICOM directory \
         (hint: a NIfTI file holds one phase; remove `phase:`)"
    )]
    PhaseForFile { path: PathBuf, phase: f64 },
    #[error(
        "`{dir}` has no CT series at phase {phase} % of the R-R interval (within {tolerance} percentage \
         points; NominalPercentageOfCardiacPhase (0020,9241) or a percentage in SeriesDescription \
         (0008,103E) / ImageComments (0020,4000)); candidates: {candidates}"
    )]
    DicomPhaseNotFound {
        dir: PathBuf,
        phase: f64,
        tolerance: f64,
        candidates: String,
    },
    #[error("`{path}` changed while the series was read: {reason} (hint: re-run)")]
    DicomChanged { path: PathBuf, reason: String },
}

impl ReadError {
    /// A stable snake_case code for the variant (the corpus manifest and reports use it).
    pub fn kind(&self) -> &'static str {
        match self {
            ReadError::Io { .. } => "io",
            ReadError::Empty { .. } => "empty",
            ReadError::Gzip { .. } => "gzip",
            ReadError::TruncatedHeader { .. } => "truncated_header",
            ReadError::BadSizeofHdr { .. } => "bad_sizeof_hdr",
            ReadError::BadMagic { .. } => "bad_magic",
            ReadError::PairFile { .. } => "pair_file",
            ReadError::Dim0OutOfRange { .. } => "dim0_out_of_range",
            ReadError::EndianMismatch { .. } => "endian_mismatch",
            ReadError::NotAVolume { .. } => "not_a_volume",
            ReadError::NonPositiveDim { .. } => "non_positive_dim",
            ReadError::UnsupportedDims { .. } => "unsupported_dims",
            ReadError::UnsupportedDatatype { .. } => "unsupported_datatype",
            ReadError::BitpixMismatch { .. } => "bitpix_mismatch",
            ReadError::BadPixdim { .. } => "bad_pixdim",
            ReadError::BadVoxOffset { .. } => "bad_vox_offset",
            ReadError::BadScaling { .. } => "bad_scaling",
            ReadError::BadXformCode { .. } => "bad_xform_code",
            ReadError::BadQfac { .. } => "bad_qfac",
            ReadError::BadQuaternion { .. } => "bad_quaternion",
            ReadError::BadAffine { .. } => "bad_affine",
            ReadError::XformDisagree { .. } => "xform_disagree",
            ReadError::FrameRequired { .. } => "frame_required",
            ReadError::FrameOutOfRange { .. } => "frame_out_of_range",
            ReadError::SizeOverflow { .. } => "size_overflow",
            ReadError::TooLarge { .. } => "too_large",
            ReadError::DataExceedsFile { .. } => "data_exceeds_file",
            ReadError::TruncatedData { .. } => "truncated_data",
            ReadError::Panicked { .. } => "panicked",
            ReadError::DicomNoFiles { .. } => "dicom_no_files",
            ReadError::DicomNotPart10 { .. } => "dicom_not_part10",
            ReadError::DicomFileTooLarge { .. } => "dicom_file_too_large",
            ReadError::DicomParse { .. } => "dicom_parse",
            ReadError::DicomMissingTag { .. } => "dicom_missing_tag",
            ReadError::DicomBadTag { .. } => "dicom_bad_tag",
            ReadError::DicomTransferSyntax { .. } => "dicom_transfer_syntax",
            ReadError::DicomDecode { .. } => "dicom_decode",
            ReadError::DicomNoSeries { .. } => "dicom_no_series",
            ReadError::DicomSeveralSeries { .. } => "dicom_several_series",
            ReadError::DicomSeriesNotFound { .. } => "dicom_series_not_found",
            ReadError::DicomTooFewSlices { .. } => "dicom_too_few_slices",
            ReadError::DicomMixedOrientation { .. } => "dicom_mixed_orientation",
            ReadError::DicomInconsistent { .. } => "dicom_inconsistent",
            ReadError::DicomDuplicatePosition { .. } => "dicom_duplicate_position",
            ReadError::DicomMissingSlice { .. } => "dicom_missing_slice",
            ReadError::DicomUnevenSpacing { .. } => "dicom_uneven_spacing",
            ReadError::DicomGantryTilt { .. } => "dicom_gantry_tilt",
            ReadError::DicomChanged { .. } => "dicom_changed",
            ReadError::SeriesForFile { .. } => "series_for_file",
            ReadError::PhaseForFile { .. } => "phase_for_file",
            ReadError::DicomPhaseNotFound { .. } => "dicom_phase_not_found",
        }
    }

    /// Whether the file itself is at fault (as opposed to the environment: I/O errors).
    pub fn is_invalid_input(&self) -> bool {
        !matches!(
            self,
            ReadError::Io { .. } | ReadError::Panicked { .. } | ReadError::DicomChanged { .. }
        )
    }
}

/// Failure to write a NIfTI or JSON output.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WriteError {
    #[error("failed to write `{path}`")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write `{path}`: dims {dims:?} hold {expected} voxels but {got} were given")]
    LengthMismatch {
        path: PathBuf,
        dims: [usize; 3],
        expected: usize,
        got: usize,
    },
    #[error("cannot write `{path}`: dim {value} does not fit the NIfTI-1 header (max 32767)")]
    DimTooLarge { path: PathBuf, value: usize },
    #[error("cannot write `{path}`: the affine is singular or not finite")]
    BadAffine { path: PathBuf },
    #[error("cannot write `{path}`: the path has no file name or parent directory")]
    BadPath { path: PathBuf },
}

/// Invalid crop parameters.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CropError {
    #[error("crop parameter {field} = {value} is invalid ({reason})")]
    BadParam {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
    #[error(
        "the source volume's affine is singular (hint: this volume did not come from read_volume)"
    )]
    SingularSource,
    #[error("the volume is unusable: {reason}")]
    BadVolume { reason: String },
    #[error("locator atlas `{path}`: {reason}")]
    Atlas { path: PathBuf, reason: String },
    #[error(
        "`{path}` is not a contrast-enhanced cardiac CT the model can mesh: {} (hint: the \
         pipeline needs an arterial-phase cardiac CTA with the aortic root opacified; check the \
         study's `ct:`, or set `stages.crop.contrast.required: false` to crop it anyway)",
        missing.join("; ")
    )]
    NotCardiacCta { path: PathBuf, missing: Vec<String> },
}

/// Failure of a stage entry point ([`crate::load_stage`], [`crate::crop_stage`], [`crate::Crop::read`]).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum VolumeError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Crop(#[from] CropError),
    #[error("failed to create output directory `{path}`")]
    OutDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("failed to read `{path}`")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("`{path}` is not a valid {what}")]
    Json {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: serde_json::Error,
    },
    #[error(
        "`{path}` does not match its JSON sidecar: {reason} (hint: the stage output is stale or was edited; rerun the stage)"
    )]
    Inconsistent { path: PathBuf, reason: String },
}

impl VolumeError {
    /// Whether the input data is at fault (bad file or bad parameters), so the orchestrator can
    /// mark the study `FAILED(invalid_input)` rather than retry.
    pub fn is_invalid_input(&self) -> bool {
        match self {
            VolumeError::Read(e) => e.is_invalid_input(),
            VolumeError::Crop(_) => true,
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    /// Callers wrap `ReadError` in their own errors (tavr-calcify's `ReadVolume` adds a path);
    /// keep it small enough that they stay under clippy's `result_large_err` bound of 128 bytes.
    #[test]
    fn read_error_stays_small() {
        assert!(std::mem::size_of::<super::ReadError>() <= 96);
    }
}
