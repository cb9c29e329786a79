//! Hardened NIfTI reading: [`read_volume`] → [`Volume`] (HU as f32, voxel→RAS affine).
//!
//! The nifti crate is deliberately not used for reading: it sizes allocations from unchecked header
//! fields, panics on a bitpix/datatype mismatch and decodes only the first gzip member (nifti
//! 0.16–0.18: `dim` read as `u16`, `try_reserve_exact` of the declared size, `expect` on an
//! inconsistent raw size, `flate2::bufread::GzDecoder`; reproduced with crafted files when this
//! reader was written). Instead the header is parsed here from a bounded read, every size is
//! computed with checked arithmetic and compared against the cap and against what the file can
//! possibly hold *before* anything is allocated, and the voxel data is streamed through a `take`
//! limit in fixed-size chunks.
//!
//! # Memory
//! Peak memory is the f32 output (4 bytes per voxel of the chosen frame) plus a 1 MiB chunk
//! buffer. For gzip input the output grows with the data actually decoded, so a file that
//! lies about its size costs only what it really inflates to.

use std::fs::File;
use std::io::{self, BufReader, Read, Seek, SeekFrom};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use flate2::bufread::MultiGzDecoder;
use sha2::Digest as _;

use crate::affine::Affine;
use crate::error::ReadError;
use crate::header::{self, DataType, Endian, FileFacts, NIFTI1_HDR, NIFTI2_HDR};
// Defined below the readers that share them (options and volume import nothing from them).
pub use crate::options::ReadOptions;
use crate::volume::hex;
pub use crate::volume::{SourceDigest, Volume, VolumeInfo};

/// Reads and validates a `.nii` / `.nii.gz` (gzip detected from the content, multi-member
/// streams supported), returning one 3-D frame as HU. A directory is read as a DICOM series
/// ([`crate::dicom::read_series`]).
///
/// Never panics on any input: a panic inside the reader would be a bug and is turned into
/// [`ReadError::Panicked`] so one bad file costs one study.
///
/// # Errors
/// One [`ReadError`] variant per validation rule, naming the file and the header field.
pub fn read_volume(path: impl AsRef<Path>, opts: &ReadOptions) -> Result<Volume, ReadError> {
    let path = path.as_ref();
    if path.is_dir() {
        return crate::dicom::read_series(path, opts);
    }
    series_needs_dir(path, opts)?;
    match catch_unwind(AssertUnwindSafe(|| read_inner(path, opts))) {
        Ok(r) => r,
        Err(payload) => {
            let message = payload
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_owned());
            Err(ReadError::Panicked {
                path: path.to_owned(),
                message,
            })
        }
    }
}

/// Validates a file without reading its voxel data: every header rule, the frame choice and the
/// size checks (cap, file length / gzip ceiling) that [`read_volume`] applies before allocating.
/// A file that passes can still fail [`read_volume`] on truncated or corrupt data.
/// Returns the dims, the voxel→RAS affine and the [`VolumeInfo`] (no digest). A directory is
/// checked as a DICOM series ([`crate::dicom::read_series_header`]).
pub fn read_header(
    path: impl AsRef<Path>,
    opts: &ReadOptions,
) -> Result<([usize; 3], Affine, VolumeInfo), ReadError> {
    let path = path.as_ref();
    if path.is_dir() {
        return crate::dicom::read_series_header(path, opts);
    }
    series_needs_dir(path, opts)?;
    let mut opened = open(path, false)?;
    let h = read_and_validate(path, &mut opened, opts)?;
    let plan = plan(path, &h, &opened, opts)?;
    let info = info_from(path, &h, &opened, plan.frame);
    Ok((h.dims, h.affine, info))
}

/// `ReadOptions::series` names a DICOM series and `ReadOptions::phase` a phase among a
/// directory's series; on a file either is a mistake, not something to ignore.
fn series_needs_dir(path: &Path, opts: &ReadOptions) -> Result<(), ReadError> {
    if let Some(s) = &opts.series {
        return Err(ReadError::SeriesForFile {
            path: path.to_owned(),
            series: s.clone(),
        });
    }
    if let Some(phase) = opts.phase {
        return Err(ReadError::PhaseForFile {
            path: path.to_owned(),
            phase,
        });
    }
    Ok(())
}

/// File reader that optionally hashes every byte it hands out and remembers whether the
/// underlying file failed (to tell I/O errors apart from gzip corruption).
struct Hashing {
    file: File,
    hash: Option<Box<(blake3::Hasher, sha2::Sha256)>>,
    failed: bool,
}

impl Read for Hashing {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self.file.read(buf) {
            Ok(n) => {
                if let Some(h) = self.hash.as_mut() {
                    let chunk = buf.get(..n).unwrap_or_default();
                    h.0.update(chunk);
                    h.1.update(chunk);
                }
                Ok(n)
            }
            Err(e) => {
                self.failed = true;
                Err(e)
            }
        }
    }
}

enum Src {
    Plain(BufReader<Hashing>),
    // Boxed: the inflate state is large and Plain is the common uncompressed case.
    Gz(Box<MultiGzDecoder<BufReader<Hashing>>>),
}

impl Read for Src {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self {
            Src::Plain(r) => r.read(buf),
            Src::Gz(r) => r.read(buf),
        }
    }
}

struct Opened {
    src: Src,
    file_len: u64,
    gzip: bool,
}

impl Opened {
    fn hashing(&self) -> &Hashing {
        match &self.src {
            Src::Plain(r) => r.get_ref(),
            Src::Gz(r) => r.get_ref().get_ref(),
        }
    }

    /// Maps an error from the decoded stream: gzip corruption vs. file I/O.
    fn err(&self, path: &Path, e: io::Error) -> ReadError {
        if self.gzip && !self.hashing().failed {
            ReadError::Gzip {
                path: path.to_owned(),
                message: e.to_string(),
            }
        } else {
            ReadError::Io {
                path: path.to_owned(),
                source: e,
            }
        }
    }
}

fn open(path: &Path, digest: bool) -> Result<Opened, ReadError> {
    let io_err = |source| ReadError::Io {
        path: path.to_owned(),
        source,
    };
    let mut file = File::open(path).map_err(io_err)?;
    let file_len = file.metadata().map_err(io_err)?.len();
    if file_len == 0 {
        return Err(ReadError::Empty {
            path: path.to_owned(),
        });
    }
    let mut magic = [0u8; 2];
    let got = read_full(&mut file, &mut magic).map_err(io_err)?;
    file.seek(SeekFrom::Start(0)).map_err(io_err)?;
    let gzip = got == 2 && magic == [0x1f, 0x8b];
    let hash = digest.then(|| Box::new((blake3::Hasher::new(), sha2::Sha256::new())));
    let reader = BufReader::with_capacity(
        256 * 1024,
        Hashing {
            file,
            hash,
            failed: false,
        },
    );
    let src = if gzip {
        Src::Gz(Box::new(MultiGzDecoder::new(reader)))
    } else {
        Src::Plain(reader)
    };
    Ok(Opened {
        src,
        file_len,
        gzip,
    })
}

/// Reads until `buf` is full or the stream ends. A truncated gzip stream (UnexpectedEof from
/// the decoder) counts as the end, so the caller reports it as truncation with a byte count.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        let Some(rest) = buf.get_mut(got..) else {
            break;
        };
        match r.read(rest) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => break,
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// Discards exactly `n` bytes (or fewer at end of stream); returns how many were discarded.
fn skip(r: &mut impl Read, n: u64) -> io::Result<u64> {
    let mut buf = vec![0u8; 64 * 1024];
    let mut done = 0u64;
    while done < n {
        let want = usize::try_from((n - done).min(buf.len() as u64)).unwrap_or(buf.len());
        let Some(slice) = buf.get_mut(..want) else {
            break;
        };
        let got = read_full(r, slice)?;
        done += got as u64;
        if got < want {
            break;
        }
    }
    Ok(done)
}

/// Like [`skip`], but a stream that ends without its gzip trailer is an error: after the
/// voxel data we want the member's CRC and length checked, not a silent acceptance.
fn drain_strict(r: &mut impl Read, n: u64) -> io::Result<u64> {
    let mut buf = vec![0u8; 64 * 1024];
    let mut done = 0u64;
    while done < n {
        let want = usize::try_from((n - done).min(buf.len() as u64)).unwrap_or(buf.len());
        let Some(slice) = buf.get_mut(..want) else {
            break;
        };
        match r.read(slice) {
            Ok(0) => break,
            Ok(got) => done += got as u64,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    "stream ends before the gzip trailer (truncated file)",
                ));
            }
            Err(e) => return Err(e),
        }
    }
    Ok(done)
}

/// Deflate's hard ceiling: a 258-byte match (RFC 1951 §3.2.5) costs at least 2 bits, so at most
/// 1032:1 (zlib technical details, zlib.net/zlib_tech.html).
const MAX_DEFLATE_RATIO: u64 = 1032;

fn read_and_validate(
    path: &Path,
    o: &mut Opened,
    opts: &ReadOptions,
) -> Result<header::ValidHeader, ReadError> {
    let mut buf = vec![0u8; NIFTI2_HDR];
    let got = read_full(&mut o.src, &mut buf[..4]).map_err(|e| o.err(path, e))?;
    if got < 4 {
        return Err(ReadError::TruncatedHeader {
            path: path.to_owned(),
            got: got as u64,
            needed: NIFTI1_HDR as u64,
        });
    }
    let mut first4 = [0u8; 4];
    first4.copy_from_slice(&buf[..4]);
    let (version, endian) = header::sniff_sizeof(path, first4)?;
    let hdr_len = if version == 1 { NIFTI1_HDR } else { NIFTI2_HDR };
    let got = 4 + read_full(&mut o.src, &mut buf[4..hdr_len]).map_err(|e| o.err(path, e))?;
    if got < hdr_len {
        return Err(ReadError::TruncatedHeader {
            path: path.to_owned(),
            got: got as u64,
            needed: hdr_len as u64,
        });
    }
    let raw = header::parse(&buf[..hdr_len], version, endian);
    let facts = FileFacts {
        path,
        file_len: o.file_len,
        gzip: o.gzip,
    };
    header::validate(&raw, &facts, opts)
}

fn info_from(path: &Path, h: &header::ValidHeader, o: &Opened, frame: usize) -> VolumeInfo {
    VolumeInfo {
        path: Some(path.to_owned()),
        nifti_version: h.version,
        datatype: h.datatype,
        endian: h.endian,
        gzip: o.gzip,
        frame,
        frames: h.frames,
        xform: h.xform,
        sform_code: h.sform_code,
        qform_code: h.qform_code,
        scl_slope: h.slope,
        scl_inter: h.inter,
        warnings: h.warnings.clone(),
        digest: None,
        dicom: None,
    }
}

/// What the checks decided: the frame and its sizes, all confirmed against the cap and the file.
struct Plan {
    frame: usize,
    voxels: usize,
    frame_bytes: u64,
    end_of_data: u64,
}

/// Frame choice and every size check, before anything is allocated: checked products, the
/// memory cap, and what the file can hold (its length, or deflate's ceiling for gzip).
fn plan(
    path: &Path,
    h: &header::ValidHeader,
    o: &Opened,
    opts: &ReadOptions,
) -> Result<Plan, ReadError> {
    let p = || path.to_owned();
    // Frame choice.
    let frame = match (h.frames, opts.frame) {
        (1, None) => 0,
        (n, None) => {
            return Err(ReadError::FrameRequired {
                path: p(),
                frames: n,
            });
        }
        (n, Some(f)) if f >= n => {
            return Err(ReadError::FrameOutOfRange {
                path: p(),
                frame: f,
                frames: n,
            });
        }
        (_, Some(f)) => f,
    };

    // Sizes, all checked, all before any allocation.
    let [nx, ny, nz] = h.dims;
    let bpv = h.datatype.size() as u64;
    let overflow = || ReadError::SizeOverflow {
        path: p(),
        dims: vec![nx as i64, ny as i64, nz as i64, h.frames as i64],
    };
    let voxels = (nx as u64)
        .checked_mul(ny as u64)
        .and_then(|v| v.checked_mul(nz as u64))
        .ok_or_else(overflow)?;
    let frame_bytes = voxels.checked_mul(bpv).ok_or_else(overflow)?;
    let total_bytes = frame_bytes
        .checked_mul(h.frames as u64)
        .ok_or_else(overflow)?;
    let mem_bytes = voxels.checked_mul(bpv.max(4)).ok_or_else(overflow)?;
    if mem_bytes > opts.max_bytes {
        return Err(ReadError::TooLarge {
            path: p(),
            bytes: mem_bytes,
            cap: opts.max_bytes,
        });
    }
    let end_of_data = total_bytes.checked_add(h.vox_offset).ok_or_else(overflow)?;
    if o.gzip {
        let ceiling = o
            .file_len
            .saturating_mul(MAX_DEFLATE_RATIO)
            .saturating_add(1024);
        if end_of_data > ceiling {
            return Err(ReadError::DataExceedsFile {
                path: p(),
                declared: total_bytes,
                available: ceiling.saturating_sub(h.vox_offset),
                why: "more than a gzip file of this size can inflate to at deflate's 1032:1 maximum",
            });
        }
    } else if end_of_data > o.file_len {
        return Err(ReadError::DataExceedsFile {
            path: p(),
            declared: total_bytes,
            available: o.file_len.saturating_sub(h.vox_offset),
            why: "the file is shorter than vox_offset plus the data",
        });
    }
    let voxels = usize::try_from(voxels).map_err(|_| overflow())?;
    Ok(Plan {
        frame,
        voxels,
        frame_bytes,
        end_of_data,
    })
}

fn read_inner(path: &Path, opts: &ReadOptions) -> Result<Volume, ReadError> {
    let p = || path.to_owned();
    let mut o = open(path, opts.digest)?;
    let mut h = read_and_validate(path, &mut o, opts)?;

    let Plan {
        frame,
        voxels,
        frame_bytes,
        end_of_data,
    } = plan(path, &h, &o, opts)?;

    // Extensions: between the header and vox_offset; inspected for warnings, otherwise skipped.
    let hdr_len = if h.version == 1 {
        NIFTI1_HDR
    } else {
        NIFTI2_HDR
    } as u64;
    let ext_len = h.vox_offset - hdr_len;
    if ext_len <= 1 << 20 {
        let mut ext = vec![0u8; ext_len as usize];
        let got = read_full(&mut o.src, &mut ext).map_err(|e| o.err(path, e))?;
        if (got as u64) < ext_len {
            return Err(ReadError::TruncatedData {
                path: p(),
                got: 0,
                expected: frame_bytes,
            });
        }
        header::check_extensions(&ext, h.endian, &mut h.warnings);
    } else {
        let got = skip(&mut o.src, ext_len).map_err(|e| o.err(path, e))?;
        if got < ext_len {
            return Err(ReadError::TruncatedData {
                path: p(),
                got: 0,
                expected: frame_bytes,
            });
        }
        h.warnings.push(format!(
            "{ext_len} bytes of extensions before the data were not inspected"
        ));
    }

    // Earlier frames of a 4-D series.
    let before = frame_bytes * frame as u64;
    let got = skip(&mut o.src, before).map_err(|e| o.err(path, e))?;
    if got < before {
        return Err(ReadError::TruncatedData {
            path: p(),
            got: 0,
            expected: frame_bytes,
        });
    }

    // The frame itself, in chunks, decoded as we go. Uncompressed sizes were confirmed against
    // the file length, so the output can be reserved exactly; a gzip stream has only passed the
    // ratio ceiling, so its output grows with what actually arrives.
    let mut data: Vec<f32> = Vec::new();
    let reserve = if o.gzip { voxels.min(16 << 20) } else { voxels };
    data.try_reserve_exact(reserve)
        .map_err(|_| ReadError::TooLarge {
            path: p(),
            bytes: (reserve as u64).saturating_mul(4),
            cap: opts.max_bytes,
        })?;
    let chunk_len = 1 << 20; // a multiple of every voxel size
    let mut chunk = vec![0u8; chunk_len];
    let mut done = 0u64;
    while done < frame_bytes {
        let want = (frame_bytes - done).min(chunk_len as u64) as usize;
        let slice = &mut chunk[..want];
        let got = read_full(&mut o.src, slice).map_err(|e| o.err(path, e))?;
        done += got as u64;
        if got < want {
            return Err(ReadError::TruncatedData {
                path: p(),
                got: done,
                expected: frame_bytes,
            });
        }
        decode(h.datatype, h.endian, slice, h.slope, h.inter, &mut data);
    }

    // Non-finite voxels never leave the reader.
    let fill = opts.nonfinite_fill_hu;
    let mut nonfinite = 0usize;
    for v in data.iter_mut() {
        if !v.is_finite() {
            *v = fill;
            nonfinite += 1;
        }
    }
    if nonfinite > 0 {
        h.warnings.push(format!(
            "{nonfinite} non-finite voxel values replaced with {fill} HU"
        ));
    }

    // For gzip, read on to the end of the last member (bounded) so its CRC is verified; skipped
    // when later frames follow, which would mean inflating the rest of the series.
    if o.gzip && frame + 1 == h.frames {
        let limit = 64u64 << 20;
        let trailing = drain_strict(&mut o.src, limit + 1).map_err(|e| o.err(path, e))?;
        if trailing > limit {
            h.warnings.push(format!(
                "more than {limit} bytes after the voxel data; gzip CRC not verified"
            ));
        } else if trailing > 0 {
            h.warnings
                .push(format!("{trailing} bytes after the voxel data ignored"));
        }
    } else if !o.gzip {
        let trailing = o.file_len - end_of_data;
        if trailing > 0 {
            h.warnings
                .push(format!("{trailing} bytes after the voxel data ignored"));
        }
    }

    let mut info = info_from(path, &h, &o, frame);
    if opts.digest {
        info.digest = Some(finish_digest(path, o)?);
    }
    Ok(Volume {
        dims: h.dims,
        data,
        affine: h.affine,
        info,
    })
}

/// Hashes the rest of the file (bytes not yet pulled through the decoder) and finalises.
fn finish_digest(path: &Path, o: Opened) -> Result<SourceDigest, ReadError> {
    let mut reader = match o.src {
        Src::Plain(r) => r,
        Src::Gz(r) => r.into_inner(),
    };
    io::copy(&mut reader, &mut io::sink()).map_err(|source| ReadError::Io {
        path: path.to_owned(),
        source,
    })?;
    let hashing = reader.into_inner();
    let bytes = o.file_len;
    match hashing.hash {
        Some(h) => {
            let (b3, sha) = *h;
            Ok(SourceDigest {
                bytes,
                blake3: b3.finalize().to_hex().to_string(),
                sha256: hex(&sha.finalize()),
            })
        }
        None => Err(ReadError::Io {
            path: path.to_owned(),
            source: io::Error::other("digest was not enabled"),
        }),
    }
}

/// Computes BLAKE3 and SHA-256 of a file (streamed).
pub fn digest_file(path: impl AsRef<Path>) -> Result<SourceDigest, ReadError> {
    let path = path.as_ref();
    let io_err = |source| ReadError::Io {
        path: path.to_owned(),
        source,
    };
    let mut file = File::open(path).map_err(io_err)?;
    let mut b3 = blake3::Hasher::new();
    let mut sha = sha2::Sha256::new();
    let mut buf = vec![0u8; 256 * 1024];
    let mut bytes = 0u64;
    loop {
        let n = match file.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(io_err(e)),
        };
        let chunk = buf.get(..n).unwrap_or_default();
        b3.update(chunk);
        sha.update(chunk);
        bytes += n as u64;
    }
    Ok(SourceDigest {
        bytes,
        blake3: b3.finalize().to_hex().to_string(),
        sha256: hex(&sha.finalize()),
    })
}

macro_rules! decode_as {
    ($t:ty, $n:expr, $endian:expr, $bytes:expr, $slope:expr, $inter:expr, $out:expr) => {{
        let conv = |c: &[u8]| {
            let mut a = [0u8; $n];
            a.copy_from_slice(c);
            match $endian {
                Endian::Little => <$t>::from_le_bytes(a),
                Endian::Big => <$t>::from_be_bytes(a),
            }
        };
        let it = $bytes.chunks_exact($n).map(conv);
        if $slope == 1.0 && $inter == 0.0 {
            $out.extend(it.map(|v| v as f32));
        } else {
            // Scale in f64 (int32 and float64 data lose precision in f32 arithmetic), then
            // narrow; never truncate to an integer type (the nifti crate's integer path does).
            $out.extend(it.map(|v| (v as f64 * $slope + $inter) as f32));
        }
    }};
}

fn decode(dt: DataType, e: Endian, bytes: &[u8], slope: f64, inter: f64, out: &mut Vec<f32>) {
    match dt {
        DataType::Uint8 => decode_as!(u8, 1, e, bytes, slope, inter, out),
        DataType::Int16 => decode_as!(i16, 2, e, bytes, slope, inter, out),
        DataType::Uint16 => decode_as!(u16, 2, e, bytes, slope, inter, out),
        DataType::Int32 => decode_as!(i32, 4, e, bytes, slope, inter, out),
        DataType::Float32 => decode_as!(f32, 4, e, bytes, slope, inter, out),
        DataType::Float64 => decode_as!(f64, 8, e, bytes, slope, inter, out),
    }
}
