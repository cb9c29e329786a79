//! NIfTI-1 and NIfTI-2 header parsing (both byte orders) and validation.
//!
//! The header is parsed from bytes we read ourselves, so nothing is allocated from a header
//! value before it has been checked. `validate` applies the rules below (the NIfTI-1 and
//! NIfTI-2 header documentation, `nifti1.h` / `nifti2.h` of NIFTI-Imaging/nifti_clib, plus limits
//! of our own) in a fixed order (the order decides which error a
//! file with several defects gets; the corpus manifest relies on it):
//!
//! 1. `sizeof_hdr` (348 or 540, either byte order) → byte order and version;
//! 2. magic (`n+1`, `n+2` + eol_check; `ni1`/`ni2` pairs refused);
//! 3. `dim[0]` in 1..=7 and consistent with the byte order; ≥ 3;
//! 4. `dim[1..=dim0]` ≥ 1 (read signed); dims past 4 must be 1;
//! 5. `datatype` on the allow-list and `bitpix` equal to its size;
//! 6. `pixdim[1..=3]` finite, positive and CT-plausible (after `xyzt_units` scaling to mm);
//! 7. `vox_offset` finite, integral, ≥ header + 4, exact in f32, within the file;
//! 8. `scl_slope`/`scl_inter` finite (slope 0 means identity);
//! 9. `qform_code`/`sform_code` in 0..=4, qfac, unit quaternion, the chosen affine usable,
//!    sform/qform agreement;
//!
//! then [`crate::read`] checks the frame choice and sizes (overflow, cap, file-justified size)
//! before it allocates.

use serde::{Deserialize, Serialize};

use crate::affine::{Affine, Qform};
use crate::error::ReadError;
use crate::options::ReadOptions;
use std::path::Path;

/// Byte order of the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Endian {
    Little,
    Big,
}

impl Endian {
    fn name(self) -> &'static str {
        match self {
            Endian::Little => "little-endian",
            Endian::Big => "big-endian",
        }
    }
}

/// Voxel data types the reader accepts (our allow-list of the `nifti1.h` `DT_*` codes; `bitpix`
/// must equal the type's size).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DataType {
    Uint8,
    Int16,
    Uint16,
    Int32,
    Float32,
    Float64,
}

impl DataType {
    /// The NIfTI `datatype` code.
    pub fn code(self) -> i16 {
        match self {
            DataType::Uint8 => 2,
            DataType::Int16 => 4,
            DataType::Int32 => 8,
            DataType::Float32 => 16,
            DataType::Float64 => 64,
            DataType::Uint16 => 512,
        }
    }

    /// Bytes per voxel.
    pub fn size(self) -> usize {
        match self {
            DataType::Uint8 => 1,
            DataType::Int16 | DataType::Uint16 => 2,
            DataType::Int32 | DataType::Float32 => 4,
            DataType::Float64 => 8,
        }
    }

    /// Lowercase name (as in nifti1.h, without the `DT_` prefix).
    pub fn name(self) -> &'static str {
        match self {
            DataType::Uint8 => "uint8",
            DataType::Int16 => "int16",
            DataType::Uint16 => "uint16",
            DataType::Int32 => "int32",
            DataType::Float32 => "float32",
            DataType::Float64 => "float64",
        }
    }

    fn from_code(code: i16) -> Result<DataType, &'static str> {
        Ok(match code {
            2 => DataType::Uint8,
            4 => DataType::Int16,
            8 => DataType::Int32,
            16 => DataType::Float32,
            64 => DataType::Float64,
            512 => DataType::Uint16,
            0 => return Err("unknown"),
            1 => return Err("binary"),
            32 => return Err("complex64"),
            128 => return Err("rgb24"),
            256 => return Err("int8"),
            768 => return Err("uint32"),
            1024 => return Err("int64"),
            1280 => return Err("uint64"),
            1536 => return Err("float128"),
            1792 => return Err("complex128"),
            2048 => return Err("complex256"),
            2304 => return Err("rgba32"),
            _ => return Err("not a NIfTI datatype"),
        })
    }
}

/// Which header transform gave the voxel→world affine (NIfTI-1 "methods" 3, 2, 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum XformSource {
    /// `sform_code > 0`: the `srow_x/y/z` rows (method 3).
    Sform,
    /// `sform_code = 0`, `qform_code > 0`: quaternion + pixdim + qfac (method 2).
    Qform,
    /// Both codes 0: `diag(pixdim)` with origin 0 (method 1); a warning is recorded.
    Pixdim,
    /// Not NIfTI: a DICOM series' ImagePositionPatient / ImageOrientationPatient /
    /// PixelSpacing and slice step ([`crate::dicom`]).
    Dicom,
}

/// The header fields we use, widened so NIfTI-1 and NIfTI-2 share one representation.
#[derive(Clone, Debug)]
pub(crate) struct RawHeader {
    pub version: u8,
    pub endian: Endian,
    pub magic: [u8; 8],
    pub dim: [i64; 8],
    pub datatype: i16,
    pub bitpix: i16,
    pub pixdim: [f64; 8],
    pub vox_offset: f64,
    pub scl_slope: f64,
    pub scl_inter: f64,
    pub xyzt_units: i32,
    pub qform_code: i32,
    pub sform_code: i32,
    pub quatern: [f64; 3],
    pub qoffset: [f64; 3],
    pub srow: [[f64; 4]; 3],
}

/// Header sizes.
pub(crate) const NIFTI1_HDR: usize = 348;
pub(crate) const NIFTI2_HDR: usize = 540;

/// Reads the 4-byte `sizeof_hdr` and returns (version, byte order).
pub(crate) fn sniff_sizeof(path: &Path, first4: [u8; 4]) -> Result<(u8, Endian), ReadError> {
    let le = i32::from_le_bytes(first4);
    let be = i32::from_be_bytes(first4);
    match (le, be) {
        (348, _) => Ok((1, Endian::Little)),
        (_, 348) => Ok((1, Endian::Big)),
        (540, _) => Ok((2, Endian::Little)),
        (_, 540) => Ok((2, Endian::Big)),
        _ => Err(ReadError::BadSizeofHdr {
            path: path.to_owned(),
            little: le,
            big: be,
        }),
    }
}

struct Fields<'a> {
    b: &'a [u8],
    e: Endian,
}

impl Fields<'_> {
    fn bytes<const N: usize>(&self, off: usize) -> [u8; N] {
        let mut out = [0u8; N];
        // The caller sized `b` to the full header, so every offset used below is in range;
        // a short slice yields zeros rather than a panic.
        if let Some(s) = self.b.get(off..off + N) {
            out.copy_from_slice(s);
        }
        out
    }
    fn i16(&self, off: usize) -> i16 {
        let b = self.bytes::<2>(off);
        match self.e {
            Endian::Little => i16::from_le_bytes(b),
            Endian::Big => i16::from_be_bytes(b),
        }
    }
    fn i32(&self, off: usize) -> i32 {
        let b = self.bytes::<4>(off);
        match self.e {
            Endian::Little => i32::from_le_bytes(b),
            Endian::Big => i32::from_be_bytes(b),
        }
    }
    fn i64(&self, off: usize) -> i64 {
        let b = self.bytes::<8>(off);
        match self.e {
            Endian::Little => i64::from_le_bytes(b),
            Endian::Big => i64::from_be_bytes(b),
        }
    }
    fn f32(&self, off: usize) -> f64 {
        let b = self.bytes::<4>(off);
        f64::from(match self.e {
            Endian::Little => f32::from_le_bytes(b),
            Endian::Big => f32::from_be_bytes(b),
        })
    }
    fn f64(&self, off: usize) -> f64 {
        let b = self.bytes::<8>(off);
        match self.e {
            Endian::Little => f64::from_le_bytes(b),
            Endian::Big => f64::from_be_bytes(b),
        }
    }
}

/// Parses a full header (348 or 540 bytes) in the given byte order. Pure field extraction;
/// no validation.
pub(crate) fn parse(b: &[u8], version: u8, e: Endian) -> RawHeader {
    let f = Fields { b, e };
    if version == 1 {
        let mut dim = [0i64; 8];
        let mut pixdim = [0f64; 8];
        for i in 0..8 {
            dim[i] = i64::from(f.i16(40 + 2 * i));
            pixdim[i] = f.f32(76 + 4 * i);
        }
        let mut srow = [[0f64; 4]; 3];
        for (r, row) in srow.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = f.f32(280 + 16 * r + 4 * c);
            }
        }
        let m4: [u8; 4] = f.bytes(344);
        let mut magic = [0u8; 8];
        magic[..4].copy_from_slice(&m4);
        RawHeader {
            version,
            endian: e,
            magic,
            dim,
            datatype: f.i16(70),
            bitpix: f.i16(72),
            pixdim,
            vox_offset: f.f32(108),
            scl_slope: f.f32(112),
            scl_inter: f.f32(116),
            xyzt_units: i32::from(f.bytes::<1>(123)[0]),
            qform_code: i32::from(f.i16(252)),
            sform_code: i32::from(f.i16(254)),
            quatern: [f.f32(256), f.f32(260), f.f32(264)],
            qoffset: [f.f32(268), f.f32(272), f.f32(276)],
            srow,
        }
    } else {
        let mut dim = [0i64; 8];
        let mut pixdim = [0f64; 8];
        for i in 0..8 {
            dim[i] = f.i64(16 + 8 * i);
            pixdim[i] = f.f64(104 + 8 * i);
        }
        let mut srow = [[0f64; 4]; 3];
        for (r, row) in srow.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = f.f64(400 + 32 * r + 8 * c);
            }
        }
        RawHeader {
            version,
            endian: e,
            magic: f.bytes(4),
            dim,
            datatype: f.i16(12),
            bitpix: f.i16(14),
            pixdim,
            // An i64 offset above 2^53 loses precision here, which is harmless: any value that
            // large is rejected as beyond the file anyway.
            vox_offset: f.i64(168) as f64,
            scl_slope: f.f64(176),
            scl_inter: f.f64(184),
            xyzt_units: f.i32(500),
            qform_code: f.i32(344),
            sform_code: f.i32(348),
            quatern: [f.f64(352), f.f64(360), f.f64(368)],
            qoffset: [f.f64(376), f.f64(384), f.f64(392)],
            srow,
        }
    }
}

/// A header that passed every rule.
#[derive(Clone, Debug)]
pub(crate) struct ValidHeader {
    pub version: u8,
    pub endian: Endian,
    pub dims: [usize; 3],
    pub frames: usize,
    pub datatype: DataType,
    pub vox_offset: u64,
    pub slope: f64,
    pub inter: f64,
    pub affine: Affine,
    pub xform: XformSource,
    pub qform_code: i32,
    pub sform_code: i32,
    pub warnings: Vec<String>,
}

fn magic_str(m: &[u8]) -> String {
    m.iter()
        .take_while(|&&c| c != 0)
        .map(|&c| if c.is_ascii_graphic() { c as char } else { '?' })
        .collect()
}

/// What the reader knows about the container when validating.
pub(crate) struct FileFacts<'a> {
    pub path: &'a Path,
    /// Length of the file on disk (compressed length for gzip).
    pub file_len: u64,
    pub gzip: bool,
}

/// Largest vox_offset we accept for a gzip stream or NIfTI-2 (the extension area it implies must
/// be streamed through before the data; 64 MiB is far beyond any real extension block).
const MAX_VOX_OFFSET: f64 = 64.0 * 1024.0 * 1024.0;

/// Applies the validation rules; see the module docs for the order (rule 1, sizeof_hdr, is
/// [`sniff_sizeof`]'s). One function per rule below.
pub(crate) fn validate(
    h: &RawHeader,
    facts: &FileFacts<'_>,
    opts: &ReadOptions,
) -> Result<ValidHeader, ReadError> {
    let path = facts.path;
    let mut warnings = Vec::new();
    check_magic(h, path)?;
    let dim0 = check_dim0(h, path)?;
    let [nx, ny, nz, nt] = check_dims(h, dim0, path)?;
    let datatype = check_datatype(h, path)?;
    let unit_scale = spatial_unit_scale(h, &mut warnings);
    check_pixdim(h, unit_scale, opts, path)?;
    let vox_offset = check_vox_offset(h, facts, &mut warnings)?;
    let (slope, inter) = check_scaling(h, path, &mut warnings)?;
    let (affine, xform) = orientation(h, unit_scale, [nx, ny, nz], opts, path, &mut warnings)?;
    Ok(ValidHeader {
        version: h.version,
        endian: h.endian,
        dims: [nx, ny, nz],
        frames: nt,
        datatype,
        vox_offset,
        slope,
        inter,
        affine,
        xform,
        qform_code: h.qform_code,
        sform_code: h.sform_code,
        warnings,
    })
}

/// Rule 2: the magic, NIfTI-1 or -2 single file (not a .hdr/.img pair) as sizeof_hdr says.
fn check_magic(h: &RawHeader, path: &Path) -> Result<(), ReadError> {
    let p = || path.to_owned();
    let (single, pair): (&[u8], &[u8]) = if h.version == 1 {
        (b"n+1\0", b"ni1\0")
    } else {
        (b"n+2\0", b"ni2\0")
    };
    let m = &h.magic[..4];
    if m == pair {
        return Err(ReadError::PairFile {
            path: p(),
            magic: magic_str(m),
        });
    }
    if m != single {
        let other: &[u8] = if h.version == 1 { b"n+2\0" } else { b"n+1\0" };
        let reason = if m == other {
            "magic disagrees with sizeof_hdr"
        } else {
            "not a NIfTI magic"
        };
        return Err(ReadError::BadMagic {
            path: p(),
            magic: magic_str(m),
            reason,
        });
    }
    if h.version == 2 && h.magic[4..8] != [13, 10, 26, 10] {
        return Err(ReadError::BadMagic {
            path: p(),
            magic: magic_str(m),
            reason: "NIfTI-2 eol_check bytes are not 13 10 26 10 (file was mangled by a text-mode transfer)",
        });
    }
    Ok(())
}

/// Rule 3: dim[0], the spec's byte-order test; it must agree with sizeof_hdr's.
fn check_dim0(h: &RawHeader, path: &Path) -> Result<usize, ReadError> {
    let p = || path.to_owned();
    let dim0 = h.dim[0];
    if !(1..=7).contains(&dim0) {
        let swapped = if h.version == 1 {
            i64::from((dim0 as i16).swap_bytes())
        } else {
            dim0.swap_bytes()
        };
        if (1..=7).contains(&swapped) {
            return Err(ReadError::EndianMismatch {
                path: p(),
                sizeof_order: h.endian.name(),
                dim0,
            });
        }
        return Err(ReadError::Dim0OutOfRange {
            path: p(),
            value: dim0,
        });
    }
    if dim0 < 3 {
        return Err(ReadError::NotAVolume { path: p(), dim0 });
    }
    Ok(dim0 as usize)
}

/// Rule 4: the dimensions, read signed (the nifti crate reads them unsigned, turning −1 into
/// 65535): `[nx, ny, nz, frames]`.
fn check_dims(h: &RawHeader, dim0: usize, path: &Path) -> Result<[usize; 4], ReadError> {
    let p = || path.to_owned();
    for axis in 1..=dim0 {
        if h.dim[axis] < 1 {
            return Err(ReadError::NonPositiveDim {
                path: p(),
                axis,
                value: h.dim[axis],
            });
        }
    }
    for axis in 5..=dim0 {
        if h.dim[axis] != 1 {
            return Err(ReadError::UnsupportedDims {
                path: p(),
                axis,
                value: h.dim[axis],
            });
        }
    }
    // Per the spec, dims beyond dim[0] are ignored whatever they hold.
    let frames = if dim0 >= 4 { h.dim[4] } else { 1 };
    let to_usize = |v: i64| usize::try_from(v).ok();
    let (Some(nx), Some(ny), Some(nz), Some(nt)) = (
        to_usize(h.dim[1]),
        to_usize(h.dim[2]),
        to_usize(h.dim[3]),
        to_usize(frames),
    ) else {
        return Err(ReadError::SizeOverflow {
            path: p(),
            dims: h.dim[1..=dim0].to_vec(),
        });
    };
    Ok([nx, ny, nz, nt])
}

/// Rule 5: datatype and bitpix; sizes come from the datatype, never from bitpix.
fn check_datatype(h: &RawHeader, path: &Path) -> Result<DataType, ReadError> {
    let p = || path.to_owned();
    let datatype =
        DataType::from_code(h.datatype).map_err(|name| ReadError::UnsupportedDatatype {
            path: p(),
            code: h.datatype,
            name,
        })?;
    let expected_bitpix = (datatype.size() * 8) as i16;
    if h.bitpix != expected_bitpix {
        return Err(ReadError::BitpixMismatch {
            path: p(),
            bitpix: h.bitpix,
            datatype: datatype.name(),
            expected: expected_bitpix,
        });
    }
    Ok(datatype)
}

/// Rule 6, first half: the factor from the spatial unit code to millimetres.
fn spatial_unit_scale(h: &RawHeader, warnings: &mut Vec<String>) -> f64 {
    match h.xyzt_units & 0x07 {
        2 => 1.0,
        0 => {
            warnings.push("xyzt_units has no spatial unit; millimetres assumed".to_owned());
            1.0
        }
        1 => {
            warnings.push("spatial unit is metres; geometry scaled to millimetres".to_owned());
            1000.0
        }
        3 => {
            warnings.push("spatial unit is micrometres; geometry scaled to millimetres".to_owned());
            0.001
        }
        other => {
            warnings.push(format!(
                "xyzt_units spatial code {other} is not defined; millimetres assumed"
            ));
            1.0
        }
    }
}

/// Rule 6: voxel sizes, in mm after the spatial unit code, in the plausible CT range.
fn check_pixdim(
    h: &RawHeader,
    unit_scale: f64,
    opts: &ReadOptions,
    path: &Path,
) -> Result<(), ReadError> {
    let p = || path.to_owned();
    let [lo, hi] = opts.pixdim_range_mm;
    for axis in 1..=3 {
        let v = h.pixdim[axis];
        let bad = |reason: String| ReadError::BadPixdim {
            path: p(),
            axis,
            value: v,
            reason,
        };
        if !v.is_finite() {
            return Err(bad("not finite".to_owned()));
        }
        if v <= 0.0 {
            return Err(bad("voxel sizes must be positive".to_owned()));
        }
        let mm = v * unit_scale;
        if !(lo..=hi).contains(&mm) {
            return Err(bad(format!(
                "{mm} mm is outside the plausible CT range {lo}..={hi} mm"
            )));
        }
    }
    Ok(())
}

/// Rule 7: vox_offset.
fn check_vox_offset(
    h: &RawHeader,
    facts: &FileFacts<'_>,
    warnings: &mut Vec<String>,
) -> Result<u64, ReadError> {
    let p = || facts.path.to_owned();
    let hdr_len = if h.version == 1 {
        NIFTI1_HDR
    } else {
        NIFTI2_HDR
    } as f64;
    let vo = h.vox_offset;
    let bad_vo = |reason: String| ReadError::BadVoxOffset {
        path: p(),
        value: vo,
        reason,
    };
    if !vo.is_finite() {
        return Err(bad_vo("not finite".to_owned()));
    }
    if vo.fract() != 0.0 {
        return Err(bad_vo("not an integer".to_owned()));
    }
    if vo < hdr_len + 4.0 {
        return Err(bad_vo(format!(
            "below the minimum {} for a single-file NIfTI",
            hdr_len + 4.0
        )));
    }
    if h.version == 1 && vo > 16_777_216.0 {
        return Err(bad_vo(
            "above 2^24, where float32 offsets are no longer exact".to_owned(),
        ));
    }
    if !facts.gzip && vo > facts.file_len as f64 {
        return Err(bad_vo(format!(
            "past the end of the {}-byte file",
            facts.file_len
        )));
    }
    if vo > MAX_VOX_OFFSET {
        return Err(bad_vo(format!(
            "implausibly large (over {MAX_VOX_OFFSET} bytes of extensions)"
        )));
    }
    let vox_offset = vo as u64;
    if !vox_offset.is_multiple_of(16) {
        warnings.push(format!(
            "vox_offset {vox_offset} is not a multiple of 16 (allowed, but unusual)"
        ));
    }
    Ok(vox_offset)
}

/// Rule 8: scaling; NaN/Inf would silently turn every voxel into NaN. `(slope, intercept)`.
fn check_scaling(
    h: &RawHeader,
    path: &Path,
    warnings: &mut Vec<String>,
) -> Result<(f64, f64), ReadError> {
    let p = || path.to_owned();
    if !h.scl_slope.is_finite() {
        return Err(ReadError::BadScaling {
            path: p(),
            field: "scl_slope",
            value: h.scl_slope,
        });
    }
    if !h.scl_inter.is_finite() {
        return Err(ReadError::BadScaling {
            path: p(),
            field: "scl_inter",
            value: h.scl_inter,
        });
    }
    let (slope, inter) = if h.scl_slope == 0.0 {
        // nifti1.h: slope 0 means "no scaling", intercept included.
        if h.scl_inter != 0.0 {
            warnings.push(format!(
                "scl_slope is 0 so scaling is off; scl_inter {} ignored",
                h.scl_inter
            ));
        }
        (1.0, 0.0)
    } else {
        (h.scl_slope, h.scl_inter)
    };
    Ok((slope, inter))
}

/// Rule 9: orientation: the transform codes, the qform, the sform, the one used (sform, else
/// qform, else pixdim) checked, and sform/qform agreement.
fn orientation(
    h: &RawHeader,
    unit_scale: f64,
    [nx, ny, nz]: [usize; 3],
    opts: &ReadOptions,
    path: &Path,
    warnings: &mut Vec<String>,
) -> Result<(Affine, XformSource), ReadError> {
    let p = || path.to_owned();
    for (field, value) in [("qform_code", h.qform_code), ("sform_code", h.sform_code)] {
        if !(0..=4).contains(&value) {
            return Err(ReadError::BadXformCode {
                path: p(),
                field,
                value,
            });
        }
    }
    let scale_aff = |a: Affine| {
        if unit_scale == 1.0 {
            return a;
        }
        let mut a = a;
        for row in a.0.iter_mut().take(3) {
            for v in row.iter_mut() {
                *v *= unit_scale;
            }
        }
        a
    };
    let qform = if h.qform_code > 0 {
        let qfac = h.pixdim[0];
        let qfac = if qfac == 1.0 || qfac == -1.0 {
            qfac
        } else if qfac == 0.0 {
            // Common in files from older tools; nifti1.h says to treat it as 1.
            warnings.push("qfac (pixdim[0]) is 0; taken as 1".to_owned());
            1.0
        } else {
            return Err(ReadError::BadQfac {
                path: p(),
                value: qfac,
            });
        };
        let [b, c, d] = h.quatern;
        let n2 = b * b + c * c + d * d;
        if !n2.is_finite() || n2 > 1.0 + 1e-4 || !h.qoffset.iter().all(|v| v.is_finite()) {
            return Err(ReadError::BadQuaternion { path: p(), b, c, d });
        }
        let q = Qform {
            quatern: h.quatern,
            offset: h.qoffset,
            pixdim: [h.pixdim[1], h.pixdim[2], h.pixdim[3]],
            qfac,
        };
        Some(scale_aff(q.to_affine()))
    } else {
        None
    };
    let sform = (h.sform_code > 0).then(|| scale_aff(Affine::from_rows(h.srow)));

    let (affine, xform, field) = match (sform, qform) {
        (Some(s), _) => (s, XformSource::Sform, "sform"),
        (None, Some(q)) => (q, XformSource::Qform, "qform"),
        (None, None) => {
            warnings.push("qform_code and sform_code are both 0; orientation from pixdim only (NIfTI method 1)".to_owned());
            let s = [h.pixdim[1], h.pixdim[2], h.pixdim[3]];
            (
                scale_aff(Affine::scale_translate(s, [0.0; 3])),
                XformSource::Pixdim,
                "pixdim",
            )
        }
    };
    check_affine(path, field, &affine, opts)?;
    if affine.shear() > 1e-4 {
        // Resampling uses the full affine, so sheared (gantry-tilt) geometry is honoured exactly;
        // ITK would drop the shear (its image direction is a rigid rotation), which is why
        // rejecting such files was considered; we warn instead.
        warnings.push(format!(
            "the {field} affine is not orthogonal (max |cos| between axes {:.4}); shear kept as is (gantry tilt?)",
            affine.shear()
        ));
    }
    if let (Some(s), Some(q)) = (sform, qform) {
        let diff = corner_distance(&s, &q, [nx, ny, nz]);
        if diff > opts.xform_tolerance_mm {
            // Both fields claiming the same space while both are rigid is a genuine ambiguity:
            // refuse it. Different codes describe different spaces by design, and a sheared sform
            // cannot be represented by a qform at all, so those only warn.
            if h.sform_code == h.qform_code && s.shear() <= 1e-4 {
                return Err(ReadError::XformDisagree {
                    path: p(),
                    code: h.sform_code,
                    max_diff_mm: diff,
                });
            }
            warnings.push(format!(
                "sform (code {}) and qform (code {}) differ by up to {diff:.3} mm; sform used",
                h.sform_code, h.qform_code
            ));
        }
    }
    Ok((affine, xform))
}

fn check_affine(
    path: &Path,
    field: &'static str,
    a: &Affine,
    opts: &ReadOptions,
) -> Result<(), ReadError> {
    let bad = |reason: String| ReadError::BadAffine {
        path: path.to_owned(),
        field,
        reason,
    };
    if !a.is_finite() {
        return Err(bad("non-finite entries".to_owned()));
    }
    let n = a.column_norms();
    let [lo, hi] = opts.pixdim_range_mm;
    for (axis, v) in n.iter().enumerate() {
        if !(lo..=hi).contains(v) {
            return Err(bad(format!(
                "voxel axis {axis} is {v} mm long, outside {lo}..={hi} mm"
            )));
        }
    }
    // Relative determinant: near 0 means (nearly) coplanar voxel axes.
    let rel = a.det3().abs() / (n[0] * n[1] * n[2]);
    if rel < 1e-3 {
        return Err(bad(format!(
            "singular or nearly singular (normalised determinant {rel:.2e})"
        )));
    }
    if a.translation().iter().any(|t| t.abs() > 1e6) {
        return Err(bad(
            "origin more than 1 km from the scanner isocentre".to_owned()
        ));
    }
    Ok(())
}

/// Largest distance between where two affines place the volume's eight corner voxels.
fn corner_distance(a: &Affine, b: &Affine, dims: [usize; 3]) -> f64 {
    let mut worst: f64 = 0.0;
    for c in 0..8 {
        let v = [
            if c & 1 == 0 {
                0.0
            } else {
                (dims[0] - 1) as f64
            },
            if c & 2 == 0 {
                0.0
            } else {
                (dims[1] - 1) as f64
            },
            if c & 4 == 0 {
                0.0
            } else {
                (dims[2] - 1) as f64
            },
        ];
        let (pa, pb) = (a.apply(v), b.apply(v));
        let d =
            ((pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2) + (pa[2] - pb[2]).powi(2)).sqrt();
        worst = worst.max(d);
    }
    worst
}

/// Checks the NIfTI-1 extension chain in the bytes between the header and vox_offset
/// (rule 8): a malformed chain is ignored, as the spec says, with a warning.
pub(crate) fn check_extensions(ext: &[u8], endian: Endian, warnings: &mut Vec<String>) {
    // ext[0..4] is the extension flag; ext[0] != 0 means extensions follow.
    if ext.first().copied().unwrap_or(0) == 0 {
        return;
    }
    let f = Fields { b: ext, e: endian };
    let mut off = 4usize;
    while off + 8 <= ext.len() {
        let esize = f.i32(off);
        if esize < 8 || esize % 16 != 0 {
            warnings.push(format!("extension at byte {off} has esize {esize} (must be ≥ 8 and a multiple of 16); extensions ignored"));
            return;
        }
        off = off.saturating_add(esize as usize);
        if off > ext.len() {
            warnings.push("extension chain runs past vox_offset; extensions ignored".to_owned());
            return;
        }
    }
}
