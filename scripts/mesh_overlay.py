#!/usr/bin/env python3
"""Axial slices of a CT with one or more heart meshes' nodes drawn on them, one row per mesh:
for comparing runs of the `heart` stage on the same scan (e.g. with and without
`heart.refine`), or a mesh against the scan it came from.

    python3 scripts/mesh_overlay.py CT.nii.gz OUT.png LABEL=HEART.vtu [LABEL=HEART.vtu ...]

Each `HEART.vtu` is a `heart` (or `ca_mesh`) output in world RAS mm with its `component` cell
data; nodes within 0.7 voxel of a slice are drawn in the component's colour of the export
pictures (LV red, aortic wall green, leaflets blue/orange/magenta). The six slices are 5 voxels
apart about the aortic wall's centroid of the last mesh, and every row shows the same slices.
Needs nibabel, meshio and matplotlib.
"""
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import meshio  # noqa: E402
import nibabel as nib  # noqa: E402
import numpy as np  # noqa: E402

COLOURS = ["#e63c3c", "#3cc850", "#3c8cff", "#ffa01e", "#dc50e6", "#ffe100"]
OFFSETS = (-15, -10, -5, 0, 5, 10)  # voxels along the CT's third axis
HALF_FOV = 35  # voxels either side of the centroid


def load_mesh(path, inv):
    m = meshio.read(path)
    comp = np.concatenate(m.cell_data["component"]).astype(int)
    cells = [c.data.astype(int) for c in m.cells]
    vox = (inv[:3, :3] @ m.points.T).T + inv[:3, 3]
    by_comp = {}
    start = 0
    for block in cells:
        for k in np.unique(comp[start : start + len(block)]):
            sel = block[comp[start : start + len(block)] == k].ravel()
            by_comp.setdefault(int(k), set()).update(sel.tolist())
        start += len(block)
    return vox, {k: np.array(sorted(v)) for k, v in by_comp.items()}


def main(argv):
    if len(argv) < 4:
        sys.exit(__doc__)
    img = nib.load(argv[1])
    ct = img.get_fdata()
    inv = np.linalg.inv(img.affine)
    runs = []
    for arg in argv[3:]:
        label, _, path = arg.partition("=")
        runs.append((label, *load_mesh(path, inv)))
    _, vox, comps = runs[-1]
    centre = vox[comps[1]].mean(0) if 1 in comps else vox.mean(0)
    slices = [int(round(centre[2])) + o for o in OFFSETS]
    fig, axes = plt.subplots(len(runs), len(slices), figsize=(3 * len(slices), 3 * len(runs)))
    axes = np.atleast_2d(axes)
    for row, (label, vox, comps) in zip(axes, runs):
        for ax, z in zip(row, slices):
            z = min(max(z, 0), ct.shape[2] - 1)
            ax.imshow(ct[:, :, z].T, origin="lower", cmap="gray", vmin=-200, vmax=800)
            for k, nodes in comps.items():
                v = vox[nodes]
                near = np.abs(v[:, 2] - z) < 0.7
                ax.scatter(v[near, 0], v[near, 1], s=2, c=COLOURS[k % len(COLOURS)])
            ax.set_xlim(centre[0] - HALF_FOV, centre[0] + HALF_FOV)
            ax.set_ylim(centre[1] - HALF_FOV, centre[1] + HALF_FOV)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{label}, slice {z}", fontsize=9)
    fig.tight_layout()
    fig.savefig(argv[2], dpi=60)


if __name__ == "__main__":
    main(sys.argv)
