//! DICOM series read timing: a 512×512×600 int16 CT series (single-frame CT Image Storage,
//! explicit VR little endian, written by `tavr_volume::dicom::write`) read into a [`Volume`] by
//! `read_volume` (what the `load` stage calls for a `ct:` directory), against pydicom + numpy
//! doing the same in the same run (benches/pydicom_read.py: every file read, slices sorted by
//! ImagePositionPatient · normal, RescaleSlope/Intercept applied, `numpy.stack` into float32).
//!
//! Run: `cargo bench -p tavr-volume --bench dicom_read` (release profile). The series (~315 MB)
//! is written to a temporary directory under `TMPDIR` and removed at the end (or kept in
//! `TAVR_BENCH_SERIES`, see `main`). Before timing,
//! every file is read once (page cache warm for both sides) and each side makes one untimed
//! run. Then `TAVR_BENCH_REPS` rounds (default 5; 2 with `TAVR_BENCH_QUICK=1`), each timing our
//! read and then one pydicom read (a fresh interpreter per round; the import is not timed), so
//! both sides see the same load; the medians and their ratio are printed. Ours is timed without
//! and with the source digest (BLAKE3 + SHA-256 of every file, which the `load` stage also
//! computes; pydicom hashes nothing). The two volumes' voxel sums are compared.
//!
//! Python: `TAVR_BENCH_PYTHON`, else `/usr/bin/python3` (Debian's `python3-pydicom`, installed
//! by scripts/setup.sh), else `/var/tmp/venv/bin/python`, else `python3`; the first that
//! imports pydicom and numpy. Without one the bench says so, prints a `skipped` row and exits 1.
//! Lines starting `@row` are for `scripts/bench.sh`. No timing is asserted.

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use tavr_volume::dicom::write::{SeriesTags, write_series};
use tavr_volume::{Affine, ReadOptions, Volume, read_volume};

const DIMS: [usize; 3] = [512, 512, 600];

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// A CTA-like volume in whole HU: air, a body ellipse of soft tissue, a spine-like bone
/// column, a contrast-filled "heart" ball, ±16 HU of deterministic noise.
fn phantom(aff: &Affine) -> Vec<f32> {
    let [nx, ny, nz] = DIMS;
    let mut data = Vec::with_capacity(nx * ny * nz);
    let mut state = 0x2545_f491_4f6c_dd1du64;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let p = aff.apply([i as f64, j as f64, k as f64]);
                let body = (p[0] / 95.0).powi(2) + (p[1] / 80.0).powi(2) < 1.0;
                let spine = p[0].powi(2) + (p[1] + 55.0).powi(2) < 15.0f64.powi(2);
                let heart = (p[0] - 10.0).powi(2) + (p[1] + 5.0).powi(2) + (p[2] - 5.0).powi(2)
                    < 45.0f64.powi(2);
                let v = if heart {
                    380
                } else if spine {
                    700
                } else if body {
                    40
                } else {
                    -1000
                };
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                data.push((v + (state % 33) as i32 - 16) as f32);
            }
        }
    }
    data
}

/// The first interpreter that imports pydicom and numpy, or why there is none.
fn python() -> Result<String, String> {
    let cands = match std::env::var("TAVR_BENCH_PYTHON") {
        Ok(p) => vec![p],
        Err(_) => vec![
            "/usr/bin/python3".to_owned(),
            "/var/tmp/venv/bin/python".to_owned(),
            "python3".to_owned(),
        ],
    };
    let mut why = Vec::new();
    for p in cands {
        match Command::new(&p)
            .args(["-c", "import pydicom, numpy"])
            .output()
        {
            Ok(o) if o.status.success() => return Ok(p),
            Ok(o) => {
                let e = String::from_utf8_lossy(&o.stderr);
                why.push(format!(
                    "{p}: {}",
                    e.lines().last().unwrap_or("import failed")
                ));
            }
            Err(e) => why.push(format!("{p}: {e}")),
        }
    }
    Err(format!(
        "no python with pydicom and numpy ({}); on Debian: apt-get install python3-pydicom python3-numpy (scripts/setup.sh does)",
        why.join("; ")
    ))
}

struct PyRun {
    seconds: f64,
    sum: f64,
    shape: Vec<u64>,
    versions: String,
}

fn pydicom_read(py: &str, dir: &Path) -> Result<PyRun, String> {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/pydicom_read.py");
    let o = Command::new(py)
        .arg(script)
        .arg(dir)
        .arg("1")
        .output()
        .map_err(|e| e.to_string())?;
    if !o.status.success() {
        return Err(String::from_utf8_lossy(&o.stderr).trim().to_string());
    }
    let v: serde_json::Value =
        serde_json::from_slice(&o.stdout).map_err(|e| format!("bad output: {e}"))?;
    Ok(PyRun {
        seconds: v["median_s"].as_f64().ok_or("no median_s in output")?,
        sum: v["sum"].as_f64().ok_or("no sum in output")?,
        shape: v["shape"]
            .as_array()
            .map(|a| a.iter().filter_map(serde_json::Value::as_u64).collect())
            .unwrap_or_default(),
        versions: format!(
            "pydicom {} + numpy {}",
            v["pydicom"].as_str().unwrap_or("?"),
            v["numpy"].as_str().unwrap_or("?")
        ),
    })
}

fn time_ours(dir: &Path, opts: &ReadOptions) -> (f64, Volume) {
    let t = Instant::now();
    let vol = read_volume(dir, opts).expect("read_volume of the series");
    (t.elapsed().as_secs_f64(), black_box(vol))
}

fn main() {
    let quick = std::env::var_os("TAVR_BENCH_QUICK").is_some();
    let reps: usize = std::env::var("TAVR_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(if quick { 2 } else { 5 })
        .max(1);
    let [nx, ny, nz] = DIMS;
    // LPS voxel axes (as scanners store axial CT), 0.4 × 0.4 × 0.5 mm.
    let aff = Affine::scale_translate([-0.4, -0.4, 0.5], [102.0, 102.0, -150.0]);
    let tmp = tempfile::tempdir().expect("tempdir");
    // `TAVR_BENCH_SERIES=DIR` keeps the series in DIR (written there when DIR has no files) for
    // repeated runs and profiling; otherwise it lives in a temporary directory.
    let series = std::env::var_os("TAVR_BENCH_SERIES")
        .map_or_else(|| tmp.path().join("series"), PathBuf::from);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&series)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    files.sort();
    let t = Instant::now();
    let reused = !files.is_empty();
    if !reused {
        let tags = SeriesTags::new(
            "BENCH",
            "1.2.826.0.1.3680043.10.1234.1",
            "1.2.826.0.1.3680043.10.1234.1.2",
            2,
        );
        files = write_series(&series, DIMS, &phantom(&aff), &aff, &tags).expect("write_series");
    }
    let made = if reused {
        "reused".to_owned()
    } else {
        format!("made and written in {:.1} s", t.elapsed().as_secs_f64())
    };
    let mut bytes = 0u64;
    for f in &files {
        bytes += std::fs::read(f).expect("read back").len() as u64; // warms the page cache
    }
    let mb = bytes as f64 / 1e6;
    let threads = rayon::current_num_threads();
    println!(
        "series {nx}×{ny}×{nz} int16, {} files, {mb:.0} MB, {made}; rayon threads: {threads}; {reps} rounds",
        files.len()
    );

    let plain = ReadOptions::default();
    let digest = ReadOptions {
        digest: true,
        ..ReadOptions::default()
    };
    let py = python();
    // Untimed warm-up of each side.
    let (_, vol) = time_ours(&series, &plain);
    let ours_sum: f64 = vol.data.iter().map(|&v| f64::from(v)).sum();
    drop(vol);
    let mut py_err = py.as_ref().err().cloned();
    let mut py_versions = String::new();
    if let Ok(p) = &py {
        match pydicom_read(p, &series) {
            Ok(r) => {
                py_versions = r.versions.clone();
                let want = [nz as u64, ny as u64, nx as u64];
                if r.shape != want || r.sum != ours_sum {
                    py_err = Some(format!(
                        "pydicom's volume differs from ours: shape {:?} sum {} vs {want:?} sum {ours_sum}",
                        r.shape, r.sum
                    ));
                }
            }
            Err(e) => py_err = Some(e),
        }
    }

    let (mut ours, mut ours_digest, mut theirs) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..reps {
        ours.push(time_ours(&series, &plain).0);
        ours_digest.push(time_ours(&series, &digest).0);
        if py_err.is_none()
            && let Ok(p) = &py
        {
            match pydicom_read(p, &series) {
                Ok(r) => theirs.push(r.seconds),
                Err(e) => py_err = Some(e),
            }
        }
        println!(
            "round {}: ours {:.3} s, ours + digest {:.3} s{}",
            round + 1,
            ours[round],
            ours_digest[round],
            theirs
                .get(round)
                .map_or_else(String::new, |t| format!(", pydicom {t:.3} s"))
        );
    }
    let (m_ours, m_digest) = (median(&ours), median(&ours_digest));
    println!("read_volume (DICOM dir → f32 HU Volume), median of {reps}: {m_ours:.3} s");
    println!("read_volume + source digest, median of {reps}: {m_digest:.3} s");
    let fig = format!(
        "read DICOM series {nx}×{ny}×{nz} int16 ({} files, {mb:.0} MB)",
        files.len()
    );
    match (&py_err, theirs.is_empty()) {
        (None, false) => {
            let m_py = median(&theirs);
            let (r, r_d) = (m_ours / m_py, m_digest / m_py);
            println!(
                "{py_versions}, float32 stack, median of {reps}: {m_py:.3} s; ours/pydicom = {r:.2} ({r_d:.2} with digest)"
            );
            println!(
                "@row\t{fig} vs pydicom, median of {reps}\t{m_ours:.3} s\t{m_py:.3} s ({py_versions})\t{r:.2}× pydicom time\t≤ 1.0×: {}",
                if r <= 1.0 { "met" } else { "NOT met" }
            );
            println!(
                "@row\tthe same read with the source digest (as the `load` stage)\t{m_digest:.3} s\t\t{r_d:.2}×\t"
            );
        }
        _ => {
            let why = py_err.unwrap_or_else(|| "no pydicom run".to_owned());
            println!("pydicom comparison skipped: {why}");
            println!("@row\t{fig}\t{m_ours:.3} s\tskipped: {why}\t\t");
            drop(tmp); // `exit` runs no destructors: remove the series first
            std::process::exit(1);
        }
    }
}
