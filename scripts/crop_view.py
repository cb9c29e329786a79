#!/usr/bin/env python3
"""The crop a study's `heart` stage saw: axial, coronal and sagittal slices through the crop
centre (windowed crop values, `crop/crop.nii.gz`), with what the locator recorded in
`crop/crop.json` drawn on them: the crop centre (white cross), the template's aortic root where
the centre puts it (`root_offset_mm` of the aorta guide; yellow disc), the blood-pool atlas's own
centre (red cross) and the centre line of the tube the guide used (cyan, bottom to top).

    python3 scripts/crop_view.py STUDY_DIR OUT.png

STUDY_DIR is `<work_dir>/studies/<id>`. Every position is read from crop.json in world RAS mm and
mapped through the crop's affine, so the picture shows the stage's own record.
"""
import json
import sys

import nibabel as nib
import numpy as np
from PIL import Image, ImageDraw

SCALE = 4  # screen pixels per crop voxel


def main():
    study, out = sys.argv[1], sys.argv[2]
    img = nib.load(f"{study}/crop/crop.nii.gz")
    vol = np.asarray(img.dataobj, dtype=np.float32)
    inv = np.linalg.inv(img.affine)
    rec = json.load(open(f"{study}/crop/crop.json"))
    cc = rec["centre_choice"]
    centre = np.array(rec["geometry"]["centre"])
    guide = rec["params"]["auto_centre"].get("aorta", {})
    off = np.array(guide.get("root_offset_mm", [0.0, 0.0, 0.0]))
    aorta = cc.get("aorta") or {}
    tube = aorta.get("tube")
    alone = aorta.get("atlas_alone")

    def vox(x):
        return (inv @ np.append(np.asarray(x, float), 1.0))[:3]

    n = vol.shape[0]
    c = vox(centre).round().astype(int).clip(0, n - 1)
    # (slice array, picture axes (u, v) as crop axes, title): u to the right, v upwards.
    views = [
        (vol[:, :, c[2]], (0, 1), "axial (R right, A up)"),
        (vol[:, c[1], :], (0, 2), "coronal (R right, S up)"),
        (vol[c[0], :, :], (1, 2), "sagittal (A right, S up)"),
    ]
    panels = []
    for sl, (a, b), title in views:
        g = (255 * np.clip(sl.T[::-1, :], 0, 1)).astype(np.uint8)
        im = Image.fromarray(g).resize((n * SCALE, n * SCALE), Image.NEAREST).convert("RGB")
        d = ImageDraw.Draw(im)

        def px(x):
            v = vox(x)
            return (v[a] + 0.5) * SCALE, (n - 0.5 - v[b]) * SCALE

        def cross(x, colour):
            u, w = px(x)
            d.line([(u - 8, w), (u + 8, w)], fill=colour, width=2)
            d.line([(u, w - 8), (u, w + 8)], fill=colour, width=2)

        if tube:
            d.line([px(tube["bottom"]), px(tube["top"])], fill=(0, 255, 255), width=3)
        if alone:
            cross(alone, (255, 60, 60))
        cross(centre, (255, 255, 255))
        u, w = px(centre + off)
        d.ellipse([u - 6, w - 6, u + 6, w + 6], outline=(255, 220, 0), width=3)
        d.text((6, 6), title, fill=(255, 255, 0))
        panels.append(im)
    W = sum(p.width for p in panels)
    sheet = Image.new("RGB", (W, panels[0].height + 22), (0, 0, 0))
    x = 0
    for p in panels:
        sheet.paste(p, (x, 22))
        x += p.width
    moved = aorta.get("moved_mm")
    head = f"{cc['kind']} centre" + (f", moved {moved:.1f} mm from the atlas alone" if moved else "")
    ImageDraw.Draw(sheet).text((6, 4), head, fill=(255, 255, 255))
    sheet.save(out)


if __name__ == "__main__":
    main()
