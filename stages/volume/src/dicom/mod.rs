//! DICOM series input: a study's `ct:` may be a directory of DICOM files, read into the same
//! [`Volume`] (HU as f32, voxel→RAS affine) as a NIfTI file.
//!
//! Parsing and pixel decoding are the dicom-rs crates' (`dicom-object`, `dicom-pixeldata`,
//! `dicom-dictionary-std`); this module only finds the files, groups and orders them, checks
//! the geometry and assembles the volume.
//!
//! # Files
//! The directory is walked recursively (symbolic links followed, depth ≤ 32, entries in name
//! order). Skipped: names starting with `.`, and `DICOMDIR` files (the media directory of
//! PS3.10 §8; the slices are found by walking instead, so a DICOMDIR that lists a different
//! set does not matter). Every other regular file must be a DICOM Part 10 file (128-byte
//! preamble then `DICM`, PS3.10 §7.1), otherwise the series is refused naming the file: a
//! stray file in a CT export is more often a damaged slice than a harmless note.
//!
//! # Series
//! Files are grouped by SeriesInstanceUID (0020,000E); only groups whose Modality (0008,0060)
//! is `CT` are candidates (others are listed in the warnings). One CT series: it is read.
//! Several: refused with the candidates (SeriesInstanceUID, SeriesNumber (0020,0011),
//! SeriesDescription (0008,103E), slice count) unless [`ReadOptions::series`] names one, by
//! SeriesInstanceUID or by SeriesNumber (a number shared by two series is refused as
//! ambiguous). An empty or missing SeriesInstanceUID (anonymised exports) groups those files
//! together, with a warning.
//!
//! [`ReadOptions::phase`] (a study's `phase:`) first keeps only the CT series at that cardiac
//! phase (percent of the R-R interval, within [`phase::PHASE_TOLERANCE`]; where the phase is
//! read from: [`phase`]); `series`, if given too, then chooses among those. No series at the
//! phase is refused listing the candidates with their phases. A series' phase is that of its
//! first file (in name order). [`survey`] lists every series of a tree with its facts and
//! what would be refused, for `pipeline dicom ls` and `pipeline cohort import`.
//!
//! # Geometry rules ([`geometry`])
//! - Slices are ordered by ImagePositionPatient (0020,0032) · n, with the slice normal
//!   n = row cosine × column cosine of ImageOrientationPatient (0020,0037) (PS3.3
//!   C.7.6.2.1.1), never by file name or InstanceNumber. Voxel k = 0 is the lowest position
//!   along n.
//! - Each ImageOrientationPatient must hold two unit, orthogonal cosines (to 1e-3); every
//!   slice must share the first's to 1e-4 per component, else *mixed orientation* is refused.
//!   Rows, Columns and PixelSpacing (0028,0030) must agree across the series.
//! - Two slices closer than 1e-3 mm along n are *duplicate positions* (refused, naming both
//!   files: typically two phases or two reconstructions sharing a UID).
//! - A step ≥ 1.5× the median step is a *missing slice* (refused, naming the files on both
//!   sides and the gap).
//! - *Uneven spacing*: the affine places slice k at first + k·(last − first)/(n − 1) (as
//!   dcm2niix does), so each slice's distance from that uniform grid is exactly the error the
//!   volume would carry. The series is refused when one exceeds
//!   [`ReadOptions::slice_tolerance_mm`], default [`SLICE_TOLERANCE_MM`] = 0.1 mm: a tenth of a
//!   millimetre is under a tenth of the model's 1.25 mm crop voxel and of the usual 0.5–3 mm
//!   reconstruction step, and well above the rounding of ImagePositionPatient's DS values. The
//!   series is not resampled.
//! - *Gantry tilt*: every ImagePositionPatient must lie on the line through the first along
//!   n, within the same tolerance; a tilted series (slices sheared relative to the normal) is
//!   refused with the offset and the approximate tilt angle. dcm2niix would resample it; this
//!   reader does not yet.
//! - At least 2 slices.
//!
//! # Values
//! One slice per file, or per frame of an enhanced multi-frame CT file (NumberOfFrames
//! (0028,0008) > 1 with a PerFrameFunctionalGroupsSequence: each frame's geometry, rescale and
//! phase from its functional groups, [`enhanced`]; a multi-frame file without them is refused,
//! as where its frames lie is not recorded), SamplesPerPixel 1, PhotometricInterpretation
//! MONOCHROME2 (PS3.3 C.8.2.1.1.2 requires it for CT), BitsAllocated 8 or 16. Stored values
//! are decoded by dicom-pixeldata without its LUTs, then RescaleSlope (0028,1053) /
//! RescaleIntercept (0028,1052) of *each* file (frame) are applied in f64 (PS3.3 C.11.1.1.2;
//! absent in a file: 1 and 0, with a warning).
//!
//! # World frame
//! DICOM's patient frame is LPS (PS3.3 C.7.6.2.1.1); this project's world is RAS, so the
//! affine's x and y rows are negated. Voxel (i, j, k) = (column, row, slice):
//! column i moves by PixelSpacing\[1\] along the row cosine, row j by PixelSpacing\[0\] along the
//! column cosine.
//!
//! # Transfer syntaxes
//! Implicit and explicit VR little endian, deflated explicit VR little endian, RLE lossless,
//! JPEG baseline/extended/lossless (jpeg-decoder), JPEG 2000 (the pure-Rust OpenJPEG port
//! `openjp2`): all through dicom-rs, with no system library. Others (e.g. JPEG-LS, for which
//! dicom-rs needs the CharLS C++ library) are refused naming the file and the UID.
//! `tests/dicom.rs` checks JPEG 2000 lossless (the fixture), implicit, explicit and deflated
//! little endian (rewritten by dicom-object), RLE lossless and JPEG lossless SV1 (transcoded
//! by DCMTK) against the same voxels; JPEG baseline/extended (lossy) are not exercised.
//! `tests/dicom_enhanced.rs` reads an enhanced multi-frame CT file written by pydicom (frames
//! stored out of order) to the volume of its golden (checked against dcm2niix) and of the same
//! frames as a classic series.
//!
//! # Hardening
//! Every error names the file and, where one is to blame, the tag. Before anything sized by
//! the data is allocated: each file's length against [`ReadOptions::max_bytes`]; the decoded
//! volume (`Rows × Columns × slices × 4` bytes) against the same cap; and for native
//! (uncompressed) transfer syntaxes the PixelData length against `Rows × Columns ×
//! BitsAllocated/8`. Files are read whole (they are one slice each, at most the cap) and parsed
//! from memory, so the digest covers exactly the bytes parsed. Panics inside the dicom-rs
//! crates are caught and reported as [`ReadError::Panicked`] naming the file. dicom-parser
//! reserves an element's declared length (up to 4 GiB) before reading it, so every file is
//! first tokenised lazily (dicom-parser's `LazyDataSetReader`, values skipped, not read) and
//! refused if an element, item or fragment declares more bytes than remain in the file (for a
//! deflated data set, more than the cap). Process isolation beyond `catch_unwind`, if needed,
//! belongs to the orchestrator (as for NIfTI).
//!
//! # Speed
//! Headers are scanned, and files read, digested and decoded, in parallel (rayon), each slice
//! (frame) straight into its place in the volume; where several files are at fault, the error reported
//! is still the first in name order (scan) or slice order (read). 16-bit frames are converted
//! from dicom-pixeldata's decoded bytes directly (the values `to_vec_frame_with_options` would
//! give). `cargo bench -p tavr-volume --bench dicom_read` times a 512×512×600 series against
//! pydicom + numpy.
//!
//! # Digest
//! [`SourceDigest`] of a series: `bytes` is the sum of the file lengths; `blake3` is
//! [`combine_blake3`] of the files' BLAKE3 digests (sorted, so independent of names, order and
//! location; changing any byte of any slice changes it); `sha256` likewise over SHA-256. The
//! planner computes the same `blake3` from [`series_files`] and its per-file digest cache.

mod attrs;
mod enhanced;
pub mod geometry;
pub mod phase;
pub mod survey;
pub mod write;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use dicom_dictionary_std::tags;
use dicom_encoding::TransferSyntaxIndex;
use dicom_object::file::ReadPreamble;
use dicom_object::{DefaultDicomObject, FileMetaTable, InMemDicomObject, OpenFileOptions};
use dicom_pixeldata::{ConvertOptions, ModalityLutOption, PixelDecoder, PixelRepresentation};
use dicom_transfer_syntax_registry::TransferSyntaxRegistry;
use rayon::prelude::*;
use sha2::Digest as _;

use crate::affine::Affine;
use crate::error::ReadError;
use crate::header::{DataType, Endian, XformSource};
use crate::options::ReadOptions;
use crate::volume::{SourceDigest, Volume, VolumeInfo, hex};
use attrs::{floats, lenient_f64, lenient_str, opt_str, required, uint};
use geometry::SliceGeom;
use phase::Phase;

// Defined below the readers that share them (options and volume import nothing from them).
pub use crate::options::SLICE_TOLERANCE_MM;
pub use crate::volume::DicomInfo;

/// Domain separator of [`combine_blake3`]; bump the suffix if the rule ever changes.
const DIGEST_DOMAIN: &[u8] = b"tavr-dicom-series-v1\n";

/// One series found in a directory.
#[derive(Clone, Debug, PartialEq)]
pub struct SeriesCandidate {
    pub uid: String,
    pub number: Option<i64>,
    pub description: String,
    pub modality: String,
    /// The cardiac phase of the first file ([`phase`]).
    pub phase: Option<Phase>,
    /// Files in name order.
    pub files: Vec<PathBuf>,
    /// Slices: one per file, or per frame of an enhanced multi-frame file.
    pub slices: usize,
}

impl SeriesCandidate {
    fn describe(&self) -> String {
        format!(
            "SeriesInstanceUID {:?}, SeriesNumber {}, {:?}, {}{} slices",
            self.uid,
            self.number
                .map_or_else(|| "none".to_owned(), |n| n.to_string()),
            self.description,
            self.phase.map_or_else(String::new, |p| format!(
                "phase {} %, ",
                phase::format_percent(p.percent)
            )),
            self.slices
        )
    }
}

/// Header values of one file (everything but the pixels).
#[derive(Clone, Debug, PartialEq)]
struct SliceHeader {
    /// The frame of its file (0-based; 0 for a single-frame file).
    frame: usize,
    uid: String,
    number: Option<i64>,
    description: String,
    modality: String,
    phase: Option<Phase>,
    ts: String,
    geom: SliceGeom,
    bits_allocated: u16,
    signed: bool,
    slope: Option<f64>,
    intercept: Option<f64>,
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".to_owned())
}

fn guarded<T>(path: &Path, f: impl FnOnce() -> Result<T, ReadError>) -> Result<T, ReadError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => Err(ReadError::Panicked {
            path: path.to_owned(),
            message: panic_message(payload.as_ref()),
        }),
    }
}

/// Walks `dir` (rules in the module docs) and returns the candidate files in name order.
fn list_files(dir: &Path) -> Result<Vec<PathBuf>, ReadError> {
    fn walk(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<(), ReadError> {
        let io = |source| ReadError::Io {
            path: dir.to_owned(),
            source,
        };
        if depth > 32 {
            return Err(ReadError::Io {
                path: dir.to_owned(),
                source: std::io::Error::other("directories nested deeper than 32 levels"),
            });
        }
        let mut entries = Vec::new();
        for e in std::fs::read_dir(dir).map_err(io)? {
            entries.push(e.map_err(io)?.path());
        }
        entries.sort();
        for p in entries {
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned());
            let name = name.unwrap_or_default();
            if name.starts_with('.') || name.eq_ignore_ascii_case("DICOMDIR") {
                continue;
            }
            let meta = std::fs::metadata(&p).map_err(|source| ReadError::Io {
                path: p.clone(),
                source,
            })?;
            if meta.is_dir() {
                walk(&p, depth + 1, out)?;
            } else if meta.is_file() {
                out.push(p);
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, 0, &mut out)?;
    if out.is_empty() {
        return Err(ReadError::DicomNoFiles {
            dir: dir.to_owned(),
        });
    }
    Ok(out)
}

/// Checks the file's length and Part-10 prefix; returns its length.
fn check_prefix(path: &Path, file: &mut File, cap: u64) -> Result<u64, ReadError> {
    let io = |source| ReadError::Io {
        path: path.to_owned(),
        source,
    };
    let len = file.metadata().map_err(io)?.len();
    if len == 0 {
        return Err(ReadError::Empty {
            path: path.to_owned(),
        });
    }
    if len > cap {
        return Err(ReadError::DicomFileTooLarge {
            path: path.to_owned(),
            bytes: len,
            cap,
        });
    }
    let mut head = [0u8; 132];
    let mut got = 0;
    while got < head.len() {
        match file.read(&mut head[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(io(e)),
        }
    }
    if got < 132 || &head[128..132] != b"DICM" {
        return Err(ReadError::DicomNotPart10 {
            path: path.to_owned(),
        });
    }
    Ok(len)
}

/// The transfer syntax of a file, refused unless dicom-rs can decode its data set and pixels.
fn check_ts(path: &Path, meta: &FileMetaTable) -> Result<String, ReadError> {
    let uid = meta.transfer_syntax().to_owned();
    match TransferSyntaxRegistry.get(&uid) {
        Some(ts) if ts.can_decode_all() => Ok(uid),
        Some(ts) => Err(ReadError::DicomTransferSyntax {
            path: path.to_owned(),
            uid,
            name: ts.name().to_owned(),
        }),
        None => Err(ReadError::DicomTransferSyntax {
            path: path.to_owned(),
            uid,
            name: "unknown".to_owned(),
        }),
    }
}

fn parse_error(path: &Path, e: &dyn std::error::Error) -> ReadError {
    let mut message = e.to_string();
    let mut cur = e.source();
    while let Some(s) = cur {
        let t = s.to_string();
        if !message.ends_with(&t) {
            message.push_str(": ");
            message.push_str(&t);
        }
        cur = s.source();
    }
    ReadError::DicomParse {
        path: path.to_owned(),
        message,
    }
}

/// Opens a file's header (everything before PixelData) from disk.
fn open_header(path: &Path, cap: u64) -> Result<(DefaultDicomObject, u64), ReadError> {
    open_header_with(path, cap, true).map(|(obj, len, _)| (obj, len))
}

/// [`open_header`]; with `strict` false, a transfer syntax whose data set dicom-rs can parse
/// but whose pixels it cannot decode (e.g. JPEG-LS) is returned as the third value instead of
/// refusing the file, so that [`survey`] can still list the file's series.
fn open_header_with(
    path: &Path,
    cap: u64,
    strict: bool,
) -> Result<(DefaultDicomObject, u64, Option<ReadError>), ReadError> {
    let io = |source| ReadError::Io {
        path: path.to_owned(),
        source,
    };
    let mut file = File::open(path).map_err(io)?;
    let len = check_prefix(path, &mut file, cap)?;
    file.seek(SeekFrom::Start(128)).map_err(io)?;
    let mut reader = BufReader::new(file);
    let meta = FileMetaTable::from_reader(&mut reader).map_err(|e| parse_error(path, &e))?;
    let (uid, ts_problem) = match check_ts(path, &meta) {
        Ok(uid) => (uid, None),
        Err(e)
            if !strict
                && TransferSyntaxRegistry
                    .get(meta.transfer_syntax())
                    .is_some_and(|ts| ts.can_decode_dataset()) =>
        {
            (meta.transfer_syntax().to_owned(), Some(e))
        }
        Err(e) => return Err(e),
    };
    // dicom-parser's decoder reports positions in the reader's coordinates (file offsets here).
    check_lengths(path, &mut reader, len, &uid, cap)?;
    let mut file = reader.into_inner();
    file.seek(SeekFrom::Start(128)).map_err(io)?;
    let obj = OpenFileOptions::new()
        .read_preamble(ReadPreamble::Never)
        .read_until(tags::PIXEL_DATA)
        .from_reader(BufReader::new(file))
        .map_err(|e| parse_error(path, &e))?;
    Ok((obj, len, ts_problem))
}

/// Refuses an element, item or fragment whose declared length exceeds what follows it in the
/// file, before dicom-parser would allocate that length (it reserves an element's declared
/// length, up to 4 GiB, before reading it). Uses dicom-parser's own lazy tokeniser, which
/// skips values without reading them. A deflated data set is only bounded by `cap`, as its
/// lengths count inflated bytes.
/// `total` is the end of the data in the reader's coordinates (its length).
fn check_lengths<R: Read + Seek>(
    path: &Path,
    dataset: R,
    total: u64,
    uid: &str,
    cap: u64,
) -> Result<(), ReadError> {
    use dicom_parser::StatefulDecode;
    use dicom_parser::dataset::LazyDataToken;
    use dicom_parser::dataset::lazy_read::LazyDataSetReader;
    let Some(ts) = TransferSyntaxRegistry.get(uid) else {
        return Ok(()); // check_ts has refused it already
    };
    if ts.uid() == "1.2.840.10008.1.2.1.99" || ts.uid() == "1.2.840.10008.1.2.8.1" {
        return Ok(()); // deflated: bounded by read_file's cap only
    }
    let mut reader =
        LazyDataSetReader::new_with_ts(dataset, ts).map_err(|e| parse_error(path, &e))?;
    let too_long = |what: String, len: u64, at: u64| ReadError::DicomBadTag {
        path: path.to_owned(),
        tag: "a value length (PS3.5 §7.1)",
        reason: format!(
            "{what} declares {len} bytes at offset {at}, but only {} remain in the file",
            total.saturating_sub(at)
        ),
    };
    while let Some(token) = reader.advance() {
        let token = token.map_err(|e| parse_error(path, &e))?;
        let checked = match &token {
            LazyDataToken::LazyValue { header, decoder } => header.len.get().map(|len| {
                (
                    format!("element {}", header.tag),
                    u64::from(len),
                    decoder.position(),
                )
            }),
            LazyDataToken::LazyItemValue { len, decoder } => Some((
                "a pixel data fragment".to_owned(),
                u64::from(*len),
                decoder.position(),
            )),
            _ => None,
        };
        if let Some((what, len, at)) = checked
            && len > total.saturating_sub(at).min(cap)
        {
            return Err(too_long(what, len, at));
        }
        if matches!(
            token,
            LazyDataToken::LazyValue { .. } | LazyDataToken::LazyItemValue { .. }
        ) {
            token.skip().map_err(|e| parse_error(path, &e))?;
        }
    }
    Ok(())
}

/// Opens a whole file from bytes already read (and digested).
fn open_bytes(path: &Path, bytes: &[u8], cap: u64) -> Result<DefaultDicomObject, ReadError> {
    if bytes.len() < 132 || bytes.get(128..132) != Some(b"DICM".as_slice()) {
        return Err(ReadError::DicomNotPart10 {
            path: path.to_owned(),
        });
    }
    let body = bytes.get(128..).unwrap_or_default();
    let mut rest = body;
    let meta = FileMetaTable::from_reader(&mut rest).map_err(|e| parse_error(path, &e))?;
    let uid = check_ts(path, &meta)?;
    check_lengths(
        path,
        std::io::Cursor::new(rest),
        rest.len() as u64,
        &uid,
        cap,
    )?;
    OpenFileOptions::new()
        .read_preamble(ReadPreamble::Never)
        .from_reader(body)
        .map_err(|e| parse_error(path, &e))
}

const TAG_UID: &str = "SeriesInstanceUID (0020,000E)";
const TAG_IPP: &str = "ImagePositionPatient (0020,0032)";
const TAG_IOP: &str = "ImageOrientationPatient (0020,0037)";
const TAG_PS: &str = "PixelSpacing (0028,0030)";
const TAG_ROWS: &str = "Rows (0028,0010)";
const TAG_COLS: &str = "Columns (0028,0011)";
const TAG_FRAMES: &str = "NumberOfFrames (0028,0008)";

/// The slice's cardiac phase ([`phase`]), `nominal` (an enhanced frame's
/// NominalPercentageOfCardiacPhase) first: optional, so an unreadable or implausible value is
/// no phase rather than a refused file.
fn read_phase(obj: &InMemDicomObject, description: &str, nominal: Option<f64>) -> Option<Phase> {
    phase::phase_of(
        nominal.or_else(|| lenient_f64(obj, tags::NOMINAL_PERCENTAGE_OF_CARDIAC_PHASE)),
        description,
        lenient_str(obj, tags::IMAGE_COMMENTS).as_deref(),
    )
}

/// Reads the header values this module uses and applies the per-file rules, one header per
/// slice the file holds: the series' identity, then for CT its pixel format
/// (`pixel_format`) and, for a single-frame file, its geometry (`slice_geom`) and rescale
/// (`rescale`), for an enhanced multi-frame file each frame's ([`enhanced`]); then the
/// geometry rules of [`geometry::check_slice`] for each slice.
fn slice_headers(
    obj: &DefaultDicomObject,
    path: &Path,
    opts: &ReadOptions,
) -> Result<Vec<SliceHeader>, ReadError> {
    let ts = obj.meta().transfer_syntax().to_owned();
    let uid = opt_str(obj, path, tags::SERIES_INSTANCE_UID, TAG_UID)?.unwrap_or_default();
    let number = match opt_str(obj, path, tags::SERIES_NUMBER, "SeriesNumber (0020,0011)")? {
        None => None,
        Some(s) if s.is_empty() => None,
        Some(s) => Some(s.parse::<i64>().map_err(|_| ReadError::DicomBadTag {
            path: path.to_owned(),
            tag: "SeriesNumber (0020,0011)",
            reason: format!("{s:?} is not an integer"),
        })?),
    };
    let description = opt_str(
        obj,
        path,
        tags::SERIES_DESCRIPTION,
        "SeriesDescription (0008,103E)",
    )?
    .unwrap_or_default();
    let modality = opt_str(obj, path, tags::MODALITY, "Modality (0008,0060)")?.unwrap_or_default();
    let header = |frame, phase, geom, bits_allocated, signed, slope, intercept| SliceHeader {
        frame,
        uid: uid.clone(),
        number,
        description: description.clone(),
        modality: modality.clone(),
        phase,
        ts: ts.clone(),
        geom,
        bits_allocated,
        signed,
        slope,
        intercept,
    };
    if modality != "CT" {
        // Not a candidate: geometry is not required of it.
        let geom = SliceGeom {
            path: path.to_owned(),
            ipp: [0.0; 3],
            iop: [0.0; 6],
            pixel_spacing: [0.0; 2],
            rows: 0,
            columns: 0,
        };
        let phase = read_phase(obj, &description, None);
        return Ok(vec![header(0, phase, geom, 0, false, None, None)]);
    }
    let frames = number_of_frames(obj, path)?;
    let (bits, signed) = pixel_format(obj, path)?;
    if frames == 1 && !enhanced::is_enhanced(obj) {
        let geom = slice_geom(obj, path)?;
        let (slope, intercept) = rescale(obj, path)?;
        geometry::check_slice(&geom, opts.pixdim_range_mm)?;
        let phase = read_phase(obj, &description, None);
        return Ok(vec![header(0, phase, geom, bits, signed, slope, intercept)]);
    }
    if !enhanced::is_enhanced(obj) {
        return Err(ReadError::DicomBadTag {
            path: path.to_owned(),
            tag: TAG_FRAMES,
            reason: format!(
                "{frames} frames but no PerFrameFunctionalGroupsSequence (5200,9230): where each frame lies is not recorded"
            ),
        });
    }
    let groups = enhanced::groups(obj, path, frames)?;
    let (rows, columns) = matrix(obj, path)?;
    // The file's own rescale, where its frames' Pixel Value Transformation has none.
    let (top_slope, top_intercept) = rescale(obj, path)?;
    let mut out = Vec::with_capacity(frames);
    for f in 0..frames {
        let geom = groups.geom(f, rows, columns, path)?;
        geometry::check_slice(&geom, opts.pixdim_range_mm)?;
        let (slope, intercept) = groups.rescale(f, path)?;
        let slope = slope.or(top_slope);
        if slope == Some(0.0) {
            return Err(ReadError::DicomBadTag {
                path: path.to_owned(),
                tag: "RescaleSlope (0028,1053)",
                reason: format!("0 in frame {} would erase the image", f + 1),
            });
        }
        let phase = read_phase(obj, &description, groups.phase_percent(f));
        out.push(header(
            f,
            phase,
            geom,
            bits,
            signed,
            slope,
            intercept.or(top_intercept),
        ));
    }
    Ok(out)
}

/// NumberOfFrames (0028,0008): 1 when absent or empty, else a positive integer.
fn number_of_frames(obj: &DefaultDicomObject, path: &Path) -> Result<usize, ReadError> {
    match opt_str(obj, path, tags::NUMBER_OF_FRAMES, TAG_FRAMES)? {
        None => Ok(1),
        Some(f) if f.is_empty() => Ok(1),
        Some(f) => match f.parse::<usize>() {
            Ok(n) if n > 0 => Ok(n),
            _ => Err(ReadError::DicomBadTag {
                path: path.to_owned(),
                tag: TAG_FRAMES,
                reason: format!("{f:?}, expected a positive integer"),
            }),
        },
    }
}

/// Rows and Columns, both required and positive.
fn matrix(obj: &DefaultDicomObject, path: &Path) -> Result<(usize, usize), ReadError> {
    let rows = required(uint(obj, path, tags::ROWS, TAG_ROWS)?, path, TAG_ROWS)?;
    let columns = required(uint(obj, path, tags::COLUMNS, TAG_COLS)?, path, TAG_COLS)?;
    for (v, name) in [(rows, TAG_ROWS), (columns, TAG_COLS)] {
        if v == 0 {
            return Err(ReadError::DicomBadTag {
                path: path.to_owned(),
                tag: name,
                reason: "0, expected a positive size".to_owned(),
            });
        }
    }
    Ok((rows as usize, columns as usize))
}

/// A CT slice's geometry: ImagePositionPatient, ImageOrientationPatient, PixelSpacing, Rows
/// and Columns, all required, the sizes positive.
fn slice_geom(obj: &DefaultDicomObject, path: &Path) -> Result<SliceGeom, ReadError> {
    let ipp = required(
        floats(obj, path, tags::IMAGE_POSITION_PATIENT, TAG_IPP, 3)?,
        path,
        TAG_IPP,
    )?;
    let iop = required(
        floats(obj, path, tags::IMAGE_ORIENTATION_PATIENT, TAG_IOP, 6)?,
        path,
        TAG_IOP,
    )?;
    let ps = required(
        floats(obj, path, tags::PIXEL_SPACING, TAG_PS, 2)?,
        path,
        TAG_PS,
    )?;
    let (rows, columns) = matrix(obj, path)?;
    Ok(SliceGeom::from_values(path, &ipp, &iop, &ps, rows, columns))
}

/// A CT file's pixel format: one greyscale sample (MONOCHROME2), 8 or 16 bits
/// allocated, unsigned or signed. Returns (BitsAllocated, signed).
fn pixel_format(obj: &DefaultDicomObject, path: &Path) -> Result<(u16, bool), ReadError> {
    let spp = uint(
        obj,
        path,
        tags::SAMPLES_PER_PIXEL,
        "SamplesPerPixel (0028,0002)",
    )?;
    if spp.is_some_and(|s| s != 1) {
        return Err(ReadError::DicomBadTag {
            path: path.to_owned(),
            tag: "SamplesPerPixel (0028,0002)",
            reason: format!("{spp:?}, expected 1 (CT is greyscale)"),
        });
    }
    let pi = opt_str(
        obj,
        path,
        tags::PHOTOMETRIC_INTERPRETATION,
        "PhotometricInterpretation (0028,0004)",
    )?;
    if pi.as_deref().is_some_and(|p| p != "MONOCHROME2") {
        return Err(ReadError::DicomBadTag {
            path: path.to_owned(),
            tag: "PhotometricInterpretation (0028,0004)",
            reason: format!("{pi:?}, expected MONOCHROME2 (PS3.3 C.8.2.1.1.2)"),
        });
    }
    let bits = required(
        uint(obj, path, tags::BITS_ALLOCATED, "BitsAllocated (0028,0100)")?,
        path,
        "BitsAllocated (0028,0100)",
    )?;
    if bits != 8 && bits != 16 {
        return Err(ReadError::DicomBadTag {
            path: path.to_owned(),
            tag: "BitsAllocated (0028,0100)",
            reason: format!("{bits}, expected 8 or 16"),
        });
    }
    let repr = uint(
        obj,
        path,
        tags::PIXEL_REPRESENTATION,
        "PixelRepresentation (0028,0103)",
    )?;
    let signed = match repr {
        None | Some(0) => false,
        Some(1) => true,
        Some(v) => {
            return Err(ReadError::DicomBadTag {
                path: path.to_owned(),
                tag: "PixelRepresentation (0028,0103)",
                reason: format!("{v}, expected 0 or 1"),
            });
        }
    };
    Ok((bits as u16, signed))
}

/// A CT slice's RescaleSlope (not 0) and RescaleIntercept, when present.
fn rescale(obj: &DefaultDicomObject, path: &Path) -> Result<(Option<f64>, Option<f64>), ReadError> {
    let slope = floats(
        obj,
        path,
        tags::RESCALE_SLOPE,
        "RescaleSlope (0028,1053)",
        1,
    )?;
    let intercept = floats(
        obj,
        path,
        tags::RESCALE_INTERCEPT,
        "RescaleIntercept (0028,1052)",
        1,
    )?;
    if let Some(s) = &slope
        && s[0] == 0.0
    {
        return Err(ReadError::DicomBadTag {
            path: path.to_owned(),
            tag: "RescaleSlope (0028,1053)",
            reason: "0 would erase the image".to_owned(),
        });
    }
    Ok((slope.map(|v| v[0]), intercept.map(|v| v[0])))
}

/// A scanned directory: the chosen series' headers, in name order.
struct Chosen {
    candidate: SeriesCandidate,
    headers: Vec<SliceHeader>,
    warnings: Vec<String>,
}

type Group = (SeriesCandidate, Vec<SliceHeader>);

/// The files of `hs` (a file's frames are consecutive), each once, in order.
fn file_paths(hs: &[SliceHeader]) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = Vec::new();
    for h in hs {
        if v.last() != Some(&h.geom.path) {
            v.push(h.geom.path.clone());
        }
    }
    v
}

/// Scans `dir` (headers only): the CT series, and a line per non-CT group.
fn scan(dir: &Path, opts: &ReadOptions) -> Result<(Vec<Group>, Vec<String>), ReadError> {
    let files = list_files(dir)?;
    // Headers are parsed in parallel; the first error in name order is the one reported, as a
    // sequential scan would.
    let scanned: Vec<Result<Vec<SliceHeader>, ReadError>> = files
        .par_iter()
        .map(|path| {
            guarded(path, || {
                let (obj, _) = open_header(path, opts.max_bytes)?;
                slice_headers(&obj, path, opts)
            })
        })
        .collect();
    // A file's slices (its frames) stay together, in frame order.
    let mut groups: BTreeMap<String, Vec<SliceHeader>> = BTreeMap::new();
    for hs in scanned {
        let hs = hs?;
        groups.entry(hs[0].uid.clone()).or_default().extend(hs);
    }
    let mut candidates = Vec::new();
    let mut others = Vec::new();
    for (uid, hs) in groups {
        let first = &hs[0];
        if let Some(h) = hs.iter().find(|h| h.modality != first.modality) {
            return Err(ReadError::DicomInconsistent {
                path: h.geom.path.clone(),
                other: first.geom.path.clone(),
                tag: "Modality (0008,0060)",
                values: Box::new((h.modality.clone(), first.modality.clone())),
            });
        }
        let cand = SeriesCandidate {
            uid,
            number: first.number,
            description: first.description.clone(),
            modality: first.modality.clone(),
            phase: first.phase,
            files: file_paths(&hs),
            slices: hs.len(),
        };
        if cand.modality == "CT" {
            candidates.push((cand, hs));
        } else {
            others.push(format!(
                "{} file(s) of modality {:?} (SeriesInstanceUID {:?})",
                cand.files.len(),
                cand.modality,
                cand.uid
            ));
        }
    }
    Ok((candidates, others))
}

fn list(c: &[&SeriesCandidate]) -> String {
    c.iter()
        .map(|s| format!("[{}]", s.describe()))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Scans `dir` and chooses the series per `opts.series` (module docs).
fn scan_and_choose(dir: &Path, opts: &ReadOptions) -> Result<Chosen, ReadError> {
    let (mut candidates, others) = scan(dir, opts)?;
    let mut warnings = Vec::new();
    if !others.is_empty() {
        warnings.push(format!("not CT, ignored: {}", others.join("; ")));
    }
    if candidates.is_empty() {
        return Err(ReadError::DicomNoSeries {
            dir: dir.to_owned(),
            found: if others.is_empty() {
                "nothing".to_owned()
            } else {
                others.join("; ")
            },
        });
    }
    if let Some(want) = opts.phase {
        let at_phase: Vec<Group> = candidates
            .iter()
            .filter(|(c, _)| c.phase.is_some_and(|p| phase::matches(p.percent, want)))
            .cloned()
            .collect();
        if at_phase.is_empty() {
            let all: Vec<&SeriesCandidate> = candidates.iter().map(|(c, _)| c).collect();
            return Err(ReadError::DicomPhaseNotFound {
                dir: dir.to_owned(),
                phase: want,
                tolerance: phase::PHASE_TOLERANCE,
                candidates: list(&all),
            });
        }
        candidates = at_phase;
    }
    let all: Vec<&SeriesCandidate> = candidates.iter().map(|(c, _)| c).collect();
    let index = match &opts.series {
        None if candidates.len() == 1 => 0,
        None => {
            return Err(ReadError::DicomSeveralSeries {
                dir: dir.to_owned(),
                count: candidates.len(),
                candidates: list(&all),
            });
        }
        Some(want) => {
            let by_uid = all.iter().position(|c| &c.uid == want);
            let by_number: Vec<usize> = match want.trim().parse::<i64>() {
                Ok(n) => (0..all.len())
                    .filter(|&i| all[i].number == Some(n))
                    .collect(),
                Err(_) => Vec::new(),
            };
            match (by_uid, by_number.as_slice()) {
                (Some(i), _) => i,
                (None, [i]) => *i,
                (None, []) => {
                    return Err(ReadError::DicomSeriesNotFound {
                        dir: dir.to_owned(),
                        wanted: want.clone(),
                        candidates: list(&all),
                    });
                }
                (None, _) => {
                    let same: Vec<&SeriesCandidate> = by_number.iter().map(|&i| all[i]).collect();
                    return Err(ReadError::DicomSeveralSeries {
                        dir: dir.to_owned(),
                        count: same.len(),
                        candidates: list(&same),
                    });
                }
            }
        }
    };
    let (candidate, headers) = candidates.swap_remove(index);
    if candidate.uid.is_empty() {
        warnings.push(format!(
            "{} file(s) have no SeriesInstanceUID (0020,000E); they were read as one series",
            candidate.files.len()
        ));
    }
    Ok(Chosen {
        candidate,
        headers,
        warnings,
    })
}

/// Lists the CT series of a directory (headers only), for tools and error messages.
pub fn list_series(dir: &Path, opts: &ReadOptions) -> Result<Vec<SeriesCandidate>, ReadError> {
    Ok(scan(dir, opts)?.0.into_iter().map(|(c, _)| c).collect())
}

/// The files of the series [`read_series`] would read (headers only, geometry not checked),
/// in name order: what the planner digests.
pub fn series_files(dir: &Path, opts: &ReadOptions) -> Result<Vec<PathBuf>, ReadError> {
    Ok(scan_and_choose(dir, opts)?.candidate.files)
}

/// The series digest rule (module docs): BLAKE3 over the sorted per-file hex digests.
pub fn combine_blake3<S: AsRef<str>>(file_digests: &[S]) -> String {
    let mut v: Vec<&str> = file_digests.iter().map(AsRef::as_ref).collect();
    v.sort_unstable();
    let mut h = blake3::Hasher::new();
    h.update(DIGEST_DOMAIN);
    for d in v {
        h.update(d.as_bytes());
        h.update(b"\n");
    }
    h.finalize().to_hex().to_string()
}

fn combine_sha256(file_digests: &[String]) -> String {
    let mut v: Vec<&String> = file_digests.iter().collect();
    v.sort_unstable();
    let mut h = sha2::Sha256::new();
    h.update(DIGEST_DOMAIN);
    for d in v {
        h.update(d.as_bytes());
        h.update(b"\n");
    }
    hex(&h.finalize())
}

fn check_frame(dir: &Path, opts: &ReadOptions) -> Result<(), ReadError> {
    match opts.frame {
        None | Some(0) => Ok(()),
        Some(f) => Err(ReadError::FrameOutOfRange {
            path: dir.to_owned(),
            frame: f,
            frames: 1,
        }),
    }
}

/// Geometry and size checks shared by [`read_series`] and [`read_series_header`].
struct Planned {
    chosen: Chosen,
    geom: geometry::SeriesGeom,
    dims: [usize; 3],
    voxels: usize,
}

fn plan(dir: &Path, opts: &ReadOptions) -> Result<Planned, ReadError> {
    check_frame(dir, opts)?;
    let chosen = scan_and_choose(dir, opts)?;
    let geoms: Vec<SliceGeom> = chosen.headers.iter().map(|h| h.geom.clone()).collect();
    let geom =
        geometry::series_geometry(dir, &geoms, opts.slice_tolerance_mm, opts.pixdim_range_mm)?;
    let first = &chosen.headers[0].geom;
    let dims = [first.columns, first.rows, geoms.len()];
    let overflow = || ReadError::SizeOverflow {
        path: dir.to_owned(),
        dims: dims.iter().map(|&d| d as i64).collect(),
    };
    let voxels = (dims[0] as u64)
        .checked_mul(dims[1] as u64)
        .and_then(|v| v.checked_mul(dims[2] as u64))
        .ok_or_else(overflow)?;
    let bytes = voxels.checked_mul(4).ok_or_else(overflow)?;
    if bytes > opts.max_bytes {
        return Err(ReadError::TooLarge {
            path: dir.to_owned(),
            bytes,
            cap: opts.max_bytes,
        });
    }
    let voxels = usize::try_from(voxels).map_err(|_| overflow())?;
    Ok(Planned {
        chosen,
        geom,
        dims,
        voxels,
    })
}

fn info(
    dir: &Path,
    p: &Planned,
    warnings: Vec<String>,
    digest: Option<SourceDigest>,
) -> VolumeInfo {
    let hs = &p.chosen.headers;
    let mut tss: Vec<String> = hs.iter().map(|h| h.ts.clone()).collect();
    tss.sort();
    tss.dedup();
    let first = &hs[p.geom.order[0]];
    let datatype = match (first.bits_allocated, first.signed) {
        (8, _) => DataType::Uint8,
        (_, true) => DataType::Int16,
        (_, false) => DataType::Uint16,
    };
    VolumeInfo {
        path: Some(dir.to_owned()),
        nifti_version: 0,
        datatype,
        endian: Endian::Little,
        gzip: false,
        frame: 0,
        frames: 1,
        xform: XformSource::Dicom,
        sform_code: 0,
        qform_code: 0,
        scl_slope: first.slope.unwrap_or(1.0),
        scl_inter: first.intercept.unwrap_or(0.0),
        warnings,
        digest,
        dicom: Some(DicomInfo {
            series_instance_uid: p.chosen.candidate.uid.clone(),
            series_number: p.chosen.candidate.number,
            series_description: p.chosen.candidate.description.clone(),
            slices: hs.len(),
            transfer_syntaxes: tss,
            slice_step_mm: p.geom.slice_step_mm,
            step_spread_mm: p.geom.step_spread_mm,
            grid_deviation_mm: p.geom.grid_deviation_mm,
            files: p
                .geom
                .order
                .iter()
                .map(|&i| {
                    let f = &hs[i].geom.path;
                    f.strip_prefix(dir).unwrap_or(f).to_owned()
                })
                .collect(),
        }),
    }
}

fn rescale_warnings(hs: &[SliceHeader]) -> Vec<String> {
    let mut w = Vec::new();
    let missing = hs
        .iter()
        .filter(|h| h.slope.is_none() || h.intercept.is_none())
        .count();
    if missing > 0 {
        w.push(format!(
            "{missing} slice(s) lack RescaleSlope (0028,1053) or RescaleIntercept (0028,1052); 1 and 0 were used"
        ));
    }
    let first = (hs[0].slope, hs[0].intercept);
    if hs.iter().any(|h| (h.slope, h.intercept) != first) {
        w.push(
            "rescale slope/intercept differ between slices; each slice's own was applied (scl_slope/scl_inter show the first slice's)"
                .to_owned(),
        );
    }
    w
}

/// Validates a DICOM series without decoding pixels: file rules, series choice, geometry and
/// the size cap. Returns what [`crate::read_header`] returns (no digest).
pub fn read_series_header(
    dir: &Path,
    opts: &ReadOptions,
) -> Result<([usize; 3], Affine, VolumeInfo), ReadError> {
    let p = plan(dir, opts)?;
    let mut warnings = p.chosen.warnings.clone();
    warnings.extend(p.geom.warnings.iter().cloned());
    warnings.extend(rescale_warnings(&p.chosen.headers));
    let info = info(dir, &p, warnings, None);
    Ok((p.dims, p.geom.affine, info))
}

/// Reads a DICOM series directory into a [`Volume`] (rules in the module docs). Never panics:
/// a panic inside a dicom-rs crate becomes [`ReadError::Panicked`] naming the file.
pub fn read_series(dir: &Path, opts: &ReadOptions) -> Result<Volume, ReadError> {
    let p = plan(dir, opts)?;
    let mut warnings = p.chosen.warnings.clone();
    warnings.extend(p.geom.warnings.iter().cloned());
    warnings.extend(rescale_warnings(&p.chosen.headers));

    let mut data: Vec<f32> = Vec::new();
    data.try_reserve_exact(p.voxels)
        .map_err(|_| ReadError::TooLarge {
            path: dir.to_owned(),
            bytes: (p.voxels as u64).saturating_mul(4),
            cap: opts.max_bytes,
        })?;
    data.resize(p.voxels, 0.0);
    let per_slice = p.dims[0] * p.dims[1]; // > 0: Rows and Columns are checked positive
    // Files are read, digested and decoded in parallel, each frame straight into its place in
    // the volume (one file may hold several: enhanced multi-frame); the first error in slice
    // order is the one reported, as a sequential read would.
    let files = file_slots(&p, &mut data, per_slice);
    /// A file read: its length and (BLAKE3, SHA-256) hex digests when asked for.
    type FileRead = (u64, Option<(String, String)>);
    let read: Vec<Result<FileRead, ReadError>> = files
        .into_par_iter()
        .map(|(headers, mut slots)| {
            let path = headers[0].geom.path.as_path();
            let bytes = read_file(path, opts.max_bytes)?;
            let digests = opts.digest.then(|| {
                (
                    blake3::hash(&bytes).to_hex().to_string(),
                    hex(&sha2::Sha256::digest(&bytes)),
                )
            });
            guarded(path, || {
                decode_file(path, &bytes, headers, &mut slots, opts)
            })?;
            Ok((bytes.len() as u64, digests))
        })
        .collect();
    let mut total_bytes = 0u64;
    let mut b3s = Vec::with_capacity(read.len());
    let mut shas = Vec::with_capacity(read.len());
    for r in read {
        let (len, digests) = r?;
        total_bytes += len;
        if let Some((b3, sha)) = digests {
            b3s.push(b3);
            shas.push(sha);
        }
    }
    let digest = opts.digest.then(|| SourceDigest {
        bytes: total_bytes,
        blake3: combine_blake3(&b3s),
        sha256: combine_sha256(&shas),
    });
    let info = info(dir, &p, warnings, digest);
    Ok(Volume {
        dims: p.dims,
        data,
        affine: p.geom.affine,
        info,
    })
}

/// A file's scanned headers (its frames, in frame order) and where each of them goes: (frame,
/// its slice of the volume).
type FileSlots<'d> = (&'d [SliceHeader], Vec<(usize, &'d mut [f32])>);

/// Splits `data` into the slices of `p`'s order and hands each file the slices of its frames;
/// files in the order of their first slice.
fn file_slots<'d>(p: &'d Planned, data: &'d mut [f32], per_slice: usize) -> Vec<FileSlots<'d>> {
    let hs = &p.chosen.headers;
    // Each file's headers are consecutive in `hs`: the range of the file of header `i`.
    let mut start = vec![0usize; hs.len()];
    let mut end = vec![hs.len(); hs.len()];
    for i in 1..hs.len() {
        start[i] = if hs[i].geom.path == hs[i - 1].geom.path {
            start[i - 1]
        } else {
            i
        };
    }
    for i in (0..hs.len().saturating_sub(1)).rev() {
        end[i] = if hs[i].geom.path == hs[i + 1].geom.path {
            end[i + 1]
        } else {
            i + 1
        };
    }
    let mut of_file: BTreeMap<usize, usize> = BTreeMap::new();
    let mut files: Vec<FileSlots<'d>> = Vec::new();
    for (out, &i) in data.chunks_mut(per_slice).zip(&p.geom.order) {
        let n = *of_file.entry(start[i]).or_insert_with(|| {
            files.push((&hs[start[i]..end[i]], Vec::new()));
            files.len() - 1
        });
        files[n].1.push((hs[i].frame, out));
    }
    files
}

/// Reads one DICOM file as a slice (the first frame of a multi-frame file): the per-file rules
/// of [`read_series`] (header, transfer syntax, sizes, pixels, rescale) without the series
/// rules. Returns (Columns, Rows, HU in
/// row-major order). For tools and the fuzz target; panics are caught as in [`read_series`].
pub fn read_slice(path: &Path, opts: &ReadOptions) -> Result<(usize, usize, Vec<f32>), ReadError> {
    guarded(path, || {
        let (obj, _) = open_header(path, opts.max_bytes)?;
        let headers = slice_headers(&obj, path, opts)?;
        let scanned = &headers[0];
        if scanned.modality != "CT" {
            return Err(ReadError::DicomNoSeries {
                dir: path.to_owned(),
                found: format!("modality {:?}", scanned.modality),
            });
        }
        let (nx, ny) = (scanned.geom.columns, scanned.geom.rows);
        let per_slice = nx
            .checked_mul(ny)
            .filter(|&n| (n as u64) * 4 <= opts.max_bytes);
        let per_slice = per_slice.ok_or_else(|| ReadError::TooLarge {
            path: path.to_owned(),
            bytes: (nx as u64) * (ny as u64) * 4,
            cap: opts.max_bytes,
        })?;
        let bytes = read_file(path, opts.max_bytes)?;
        let mut values = Vec::new();
        values
            .try_reserve_exact(per_slice)
            .map_err(|_| ReadError::TooLarge {
                path: path.to_owned(),
                bytes: (per_slice as u64) * 4,
                cap: opts.max_bytes,
            })?;
        values.resize(per_slice, 0.0);
        decode_file(path, &bytes, &headers, &mut [(0, &mut values[..])], opts)?;
        Ok((nx, ny, values))
    })
}

fn read_file(path: &Path, cap: u64) -> Result<Vec<u8>, ReadError> {
    let io = |source| ReadError::Io {
        path: path.to_owned(),
        source,
    };
    let file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    if len > cap {
        return Err(ReadError::DicomFileTooLarge {
            path: path.to_owned(),
            bytes: len,
            cap,
        });
    }
    let mut bytes = Vec::new();
    // `take` bounds what is read even if the file grows meanwhile.
    file.take(cap.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > cap {
        return Err(ReadError::DicomFileTooLarge {
            path: path.to_owned(),
            bytes: bytes.len() as u64,
            cap,
        });
    }
    Ok(bytes)
}

/// Parses one whole file, checks it against its scanned headers (`scanned`: every frame's, in
/// frame order), decodes its pixel data once and writes each frame of `slots` (frame, Rows ×
/// Columns values, all written on success) with that frame's rescale.
fn decode_file(
    path: &Path,
    bytes: &[u8],
    scanned: &[SliceHeader],
    slots: &mut [(usize, &mut [f32])],
    opts: &ReadOptions,
) -> Result<(), ReadError> {
    let obj = open_bytes(path, bytes, opts.max_bytes)?;
    let hs = slice_headers(&obj, path, opts)?;
    if hs != scanned {
        return Err(ReadError::DicomChanged {
            path: path.to_owned(),
            reason: "its header differs from the one scanned before".to_owned(),
        });
    }
    let h = &hs[0];
    let per_slice = h.geom.rows * h.geom.columns;
    let pixel = obj
        .element_opt(tags::PIXEL_DATA)
        .map_err(|e| ReadError::DicomBadTag {
            path: path.to_owned(),
            tag: "PixelData (7FE0,0010)",
            reason: e.to_string(),
        })?
        .ok_or_else(|| ReadError::DicomMissingTag {
            path: path.to_owned(),
            tag: "PixelData (7FE0,0010)",
        })?;
    let native = TransferSyntaxRegistry
        .get(&h.ts)
        .is_some_and(|ts| !ts.is_encapsulated_pixel_data());
    if native {
        let expected = (per_slice * hs.len()) as u64 * u64::from(h.bits_allocated / 8);
        // The byte length of the parsed value (what `to_bytes` would return, without the copy);
        // 0 for an encapsulated value in a native transfer syntax.
        let got = pixel
            .value()
            .primitive()
            .map_or(0, |v| v.calculate_byte_len() as u64);
        if got < expected {
            return Err(ReadError::DicomBadTag {
                path: path.to_owned(),
                tag: "PixelData (7FE0,0010)",
                reason: format!(
                    "{got} bytes, but Rows × Columns × BitsAllocated/8 × frames needs {expected}"
                ),
            });
        }
    }
    let decode_err = |message: String| ReadError::DicomDecode {
        path: path.to_owned(),
        uid: h.ts.clone(),
        message,
    };
    let decoded = obj.decode_pixel_data().map_err(|e| decode_err(chain(&e)))?;
    if decoded.rows() as usize != h.geom.rows || decoded.columns() as usize != h.geom.columns {
        return Err(decode_err(format!(
            "decoded {}×{}, Rows × Columns say {}×{}",
            decoded.rows(),
            decoded.columns(),
            h.geom.rows,
            h.geom.columns
        )));
    }
    if decoded.number_of_frames() as usize != hs.len() {
        return Err(decode_err(format!(
            "decoded {} frame(s), NumberOfFrames says {}",
            decoded.number_of_frames(),
            hs.len()
        )));
    }
    for (frame, out) in slots.iter_mut() {
        let f = &hs[*frame];
        decode_frame(&decoded, *frame, f.slope, f.intercept, out, &decode_err)?;
    }
    Ok(())
}

/// Writes frame `frame` of `decoded` into `out` as HU (stored × slope + intercept; 1 and 0
/// when absent).
fn decode_frame(
    decoded: &dicom_pixeldata::DecodedPixelData<'_>,
    frame: usize,
    slope: Option<f64>,
    intercept: Option<f64>,
    out: &mut [f32],
    decode_err: &dyn Fn(String) -> ReadError,
) -> Result<(), ReadError> {
    let per_slice = out.len();
    let slope = slope.unwrap_or(1.0);
    let inter = intercept.unwrap_or(0.0);
    let hu = |v: f64| (v * slope + inter) as f32;
    if decoded.bits_allocated() == 16 && decoded.samples_per_pixel() == 1 {
        // What `to_vec_frame_with_options` does for 16-bit samples without the modality LUT
        // (the frame's bytes as native-endian u16 or i16, by PixelRepresentation), without its
        // intermediate f64 vector: the same values, written in place.
        let data = decoded
            .frame_data(frame as u32)
            .map_err(|e| decode_err(chain(&e)))?;
        if data.len() != per_slice * 2 {
            return Err(decode_err(format!(
                "{} values decoded, Rows × Columns = {per_slice}",
                data.len() / 2
            )));
        }
        // Plain slice zips (no adapter in between) so that the loops vectorise.
        let signed = decoded.pixel_representation() == PixelRepresentation::Signed;
        for (o, b) in out.iter_mut().zip(data.chunks_exact(2)) {
            let b = [b[0], b[1]];
            let v = if signed {
                f64::from(i16::from_ne_bytes(b))
            } else {
                f64::from(u16::from_ne_bytes(b))
            };
            *o = hu(v);
        }
        return Ok(());
    }
    let stored: Vec<f64> = decoded
        .to_vec_frame_with_options(
            frame as u32,
            &ConvertOptions::new().with_modality_lut(ModalityLutOption::None),
        )
        .map_err(|e| decode_err(chain(&e)))?;
    if stored.len() != per_slice {
        return Err(decode_err(format!(
            "{} values decoded, Rows × Columns = {per_slice}",
            stored.len()
        )));
    }
    for (o, v) in out.iter_mut().zip(stored) {
        *o = hu(v);
    }
    Ok(())
}

fn chain(e: &dyn std::error::Error) -> String {
    let mut message = e.to_string();
    let mut cur = e.source();
    while let Some(s) = cur {
        let t = s.to_string();
        if !message.ends_with(&t) {
            message.push_str(": ");
            message.push_str(&t);
        }
        cur = s.source();
    }
    message
}
