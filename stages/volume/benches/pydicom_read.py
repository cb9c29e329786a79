"""pydicom + numpy side of the DICOM series benchmark (benches/dicom_read.rs).

usage: python pydicom_read.py DIR REPS

Times, median of REPS: what `read_volume` does with a single-series directory, the usual
pydicom way. Every file under DIR (recursively, names starting with "." skipped) is read with
`pydicom.dcmread`; the slices are sorted by ImagePositionPatient . n, n = row cosine x column
cosine of ImageOrientationPatient; each slice's stored values (`pixel_array`) are turned into
float32 HU with that file's RescaleSlope / RescaleIntercept (1 and 0 when absent), and the
slices are `numpy.stack`ed into one float32 array of shape (slices, rows, columns), which is
the memory layout of our Volume (x fastest). Our loader's output is f32 HU too, so both sides
produce the same 4-byte-per-voxel array; the checks our loader makes beyond that (geometry,
sizes, transfer syntax, header consistency) are not done here.

Prints one JSON line: {"pydicom", "numpy", "reps", "runs_s", "median_s", "shape", "sum"}
(sum: float64 sum of the last run's voxels, which the Rust side compares with its own).
Exits 3 when pydicom or numpy is missing.
"""

import json
import os
import statistics
import sys
import time

try:
    import numpy as np
    import pydicom
except ImportError as e:  # the Rust bench prints the reason and skips the ratio
    print(f"missing python package: {e.name}", file=sys.stderr)
    sys.exit(3)


def files_of(top):
    out = []
    for root, dirs, names in os.walk(top):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        out.extend(os.path.join(root, n) for n in sorted(names) if not n.startswith("."))
    return out


def load(top):
    slices = []
    for path in files_of(top):
        ds = pydicom.dcmread(path)
        iop = np.array([float(v) for v in ds.ImageOrientationPatient])
        normal = np.cross(iop[:3], iop[3:])
        pos = float(np.dot(normal, [float(v) for v in ds.ImagePositionPatient]))
        slope = float(getattr(ds, "RescaleSlope", 1.0))
        inter = float(getattr(ds, "RescaleIntercept", 0.0))
        hu = ds.pixel_array.astype(np.float32)
        hu *= np.float32(slope)
        hu += np.float32(inter)
        slices.append((pos, hu))
    slices.sort(key=lambda s: s[0])
    return np.stack([hu for _, hu in slices])


def main() -> None:
    top, reps = sys.argv[1], int(sys.argv[2])
    runs = []
    vol = None
    for _ in range(reps):
        t0 = time.perf_counter()
        vol = load(top)
        runs.append(time.perf_counter() - t0)
    print(
        json.dumps(
            {
                "pydicom": pydicom.__version__,
                "numpy": np.__version__,
                "reps": reps,
                "runs_s": runs,
                "median_s": statistics.median(runs),
                "shape": list(vol.shape),
                "sum": float(vol.sum(dtype=np.float64)),
            }
        )
    )


if __name__ == "__main__":
    main()
