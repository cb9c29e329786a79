"""nibabel + scipy side of the crop benchmark (benches/crop.rs).

usage: python nibabel_crop.py CT.nii.gz CX CY CZ SIZE SPACING_MM REPS

Times, best of REPS: reading the .nii.gz into float32 HU with nibabel (`get_fdata`), and the
crop the crop stage makes: a SIZE^3 RAS-aligned grid at SPACING_MM centred on (CX, CY, CZ)
world RAS mm, trilinear (scipy.ndimage.map_coordinates, order=1, 0 HU outside), clipped to
the [-158, 864] HU window and scaled to [0, 1]. Prints one JSON line:
{"nibabel", "scipy", "read_s", "crop_s"}. Exits 3 when nibabel or scipy is missing.
"""

import json
import sys
import time

try:
    import nibabel as nib
    import numpy as np
    import scipy
    from scipy import ndimage
except ImportError as e:  # the Rust bench prints the reason and skips the ratio
    print(f"missing python package: {e.name}", file=sys.stderr)
    sys.exit(3)


def best(reps, f):
    t = float("inf")
    out = None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = f()
        t = min(t, time.perf_counter() - t0)
    return t, out


def main() -> None:
    path = sys.argv[1]
    centre = np.array([float(v) for v in sys.argv[2:5]])
    n, sp, reps = int(sys.argv[5]), float(sys.argv[6]), int(sys.argv[7])
    read_s, (data, affine) = best(
        reps, lambda: (lambda img: (img.get_fdata(dtype=np.float32), img.affine))(nib.load(path))
    )

    def crop():
        half = (n - 1) / 2.0
        ax = (np.arange(n) - half) * sp
        x, y, z = np.meshgrid(ax + centre[0], ax + centre[1], ax + centre[2], indexing="ij")
        world = np.stack([x.ravel(), y.ravel(), z.ravel(), np.ones(n**3)])
        ijk = (np.linalg.inv(affine) @ world)[:3]
        hu = ndimage.map_coordinates(data, ijk, order=1, mode="constant", cval=0.0)
        return (np.clip(hu, -158.0, 864.0) + 158.0) / (864.0 + 158.0)

    crop_s, _ = best(reps, crop)
    print(json.dumps({"nibabel": nib.__version__, "scipy": scipy.__version__, "read_s": read_s, "crop_s": crop_s}))


if __name__ == "__main__":
    main()
