"""Per-job metrics of a TAVR deployment analysis, from plain arrays.

Nothing here reads a solver file: `extract_odb.py` (Abaqus ODB, run by `abaqus python`) and
the tests (CalculiX `.frd`, hand-built cases) turn their results into numpy arrays and call
these functions, so the metric code is the same whichever solver produced the numbers.
Written for both Python 2.7 (Abaqus up to 2023) and Python 3 (Abaqus 2024 and later, and
the tests); needs numpy only.

Units are the deck's: mm, N, MPa (N/mm^2), s.

Metrics (the JSON fields of `metrics()`; definitions in workflows/abaqus/README.md):
- `ke_ie_ratio_max`, `ke_ie_ratio_final`: kinetic over internal energy (ALLKE / ALLIE).
- `max_contact_pressure_annulus_mpa`, `max_contact_pressure_lvot_mpa`: largest CPRESS on
  the tissue nodes of the ANNULUS and LVOT element sets.
- `max_principal_stress_calcium_mpa`: largest maximum principal stress in the calcium.
- `frame_radial_force_n`: the radial force the frame exerts on what surrounds it.
- `paravalvular_gap_area_mm2`: open area between the frame and the tissue in the annulus
  plane.
"""

from __future__ import division, print_function

import numpy as np

#: `metrics()` output format; bump when a field changes meaning.
FORMAT = 1

#: Frames where ALLIE is below this share of its largest value are left out of
#: `ke_ie_ratio_max`: at the start of a step both energies are near zero and their ratio says
#: nothing about whether the analysis is quasi-static.
MIN_IE_SHARE = 0.05

#: Half-thickness (mm) of the slab about the annulus plane whose nodes define the frame and
#: tissue contours of the gap area.
GAP_SLAB_MM = 1.0

#: Angular bins of the gap area (2 degrees each): the innermost tissue node of a bin lies
#: below the bin's mean radius where the lumen is not round, by about half a bin's angle times
#: dr/dtheta; for an elliptic lumen of 12 x 10 mm around a 10 mm frame that makes the area
#: ~2 % low at 2 degrees and 6 % low at 5.
GAP_BINS = 180


def energy_ratio(allke, allie, min_ie_share=MIN_IE_SHARE):
    """(largest, last) ALLKE/ALLIE over the frames where ALLIE >= min_ie_share * max(ALLIE).

    The Abaqus Analysis User's Guide ("Quasi-static analysis", Abaqus/Explicit) asks that the
    kinetic energy stay a small fraction (typically 5-10 %) of the internal energy over most
    of a quasi-static process; the largest ratio shows the worst moment, the last one the
    state the results are read from.
    """
    ke = np.asarray(allke, dtype=float)
    ie = np.asarray(allie, dtype=float)
    if ke.shape != ie.shape or ke.size == 0:
        raise ValueError("ALLKE and ALLIE must be non-empty and of one length")
    top = ie.max()
    if not top > 0.0:
        return None, None
    keep = ie >= min_ie_share * top
    ratio = ke[keep] / ie[keep]
    return float(ratio.max()), float(ke[-1] / ie[-1]) if ie[-1] > 0.0 else None


def max_on(labels, values, wanted):
    """Largest of `values` whose label is in `wanted` (None when none is)."""
    labels = np.asarray(labels)
    values = np.asarray(values, dtype=float)
    mask = np.isin(labels, np.asarray(list(wanted)))
    if not mask.any():
        return None
    return float(values[mask].max())


def max_principal(stress):
    """Maximum principal value of each stress in `stress` (N x 6: S11, S22, S33, S12, S13,
    S23, the component order of Abaqus's 3-D solid output)."""
    s = np.asarray(stress, dtype=float).reshape(-1, 6)
    t = np.empty((s.shape[0], 3, 3))
    t[:, 0, 0], t[:, 1, 1], t[:, 2, 2] = s[:, 0], s[:, 1], s[:, 2]
    t[:, 0, 1] = t[:, 1, 0] = s[:, 3]
    t[:, 0, 2] = t[:, 2, 0] = s[:, 4]
    t[:, 1, 2] = t[:, 2, 1] = s[:, 5]
    return np.linalg.eigvalsh(t)[:, -1]


def _radial_frame(coords, centre, axis):
    """(unit axis, radial vectors from the axis, axial heights) of points `coords`."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    d = np.asarray(coords, dtype=float).reshape(-1, 3) - np.asarray(centre, dtype=float)
    h = d.dot(a)
    radial = d - np.outer(h, a)
    return a, radial, h


def radial_force(coords, forces, centre, axis):
    """Outward radial force (N) of a frame from the forces acting *on* its nodes.

    The sum over nodes of the force's component along the node's outward radial unit vector
    (perpendicular to the axis through `centre` along `axis`), with the sign flipped: what
    surrounds the frame pushes it inwards, so a frame pressing outwards gives a positive
    force. For a frame crimped by prescribed radial displacements these forces are its
    reactions; in a deployment they are the contact normal forces (Abaqus CNORMF).
    """
    f = np.asarray(forces, dtype=float).reshape(-1, 3)
    _, radial, _ = _radial_frame(coords, centre, axis)
    r = np.linalg.norm(radial, axis=1)
    ok = r > 1e-9
    unit = radial[ok] / r[ok, None]
    return float(-(f[ok] * unit).sum())


def gap_area(frame_xyz, tissue_xyz, centre, axis, slab_mm=GAP_SLAB_MM, bins=GAP_BINS):
    """Paravalvular gap area (mm^2) in the plane through `centre` normal to `axis`.

    Nodes within `slab_mm` of the plane are binned by angle about the axis. Per bin, the
    frame's radius is its outermost node there (the sealing skirt spans the frame's cells,
    so the frame's envelope, not its struts, seals); bins without a frame node take the
    radius linearly interpolated from their neighbours around the circle. The tissue's
    radius is its innermost node at or beyond the frame's radius (leaflets pressed between
    frame and wall lie inside the seal, not across the gap), or the frame's radius where all
    its nodes lie inside (contact), interpolated like the frame's where a bin has none. The gap
    is the sum over bins of the annular sector between the two,
    0.5 * dtheta * (r_tissue^2 - r_frame^2), where the tissue lies outside the frame.
    """
    a, rf_vec, hf = _radial_frame(frame_xyz, centre, axis)
    _, rt_vec, ht = _radial_frame(tissue_xyz, centre, axis)
    # An in-plane basis (e1, e2) for the angle.
    e1 = np.cross(a, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(a, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)

    def polar(vec, h):
        keep = np.abs(h) <= slab_mm
        v = vec[keep]
        theta = np.arctan2(v.dot(e2), v.dot(e1)) % (2.0 * np.pi)
        k = np.minimum((theta / (2.0 * np.pi) * bins).astype(int), bins - 1)
        return k, np.linalg.norm(v, axis=1)

    kf, rf = polar(rf_vec, hf)
    kt, rt = polar(rt_vec, ht)
    if kf.size == 0:
        raise ValueError("no frame node within %g mm of the annulus plane" % slab_mm)
    r_frame = np.full(bins, np.nan)
    for k, r in zip(kf, rf):
        if not r_frame[k] >= r:
            r_frame[k] = r
    r_frame = _fill_around(r_frame)
    # Tissue: innermost node at or beyond the frame; the frame's own radius where every node
    # of the bin lies inside it (pressed leaflets, contact); interpolated where a bin has no
    # tissue node at all (a coarse mesh with fewer node columns than bins).
    r_tissue = np.full(bins, np.nan)
    for k in range(bins):
        here = rt[kt == k]
        if here.size:
            outside = here[here >= r_frame[k]]
            r_tissue[k] = outside.min() if outside.size else r_frame[k]
    if np.isnan(r_tissue).all():
        return 0.0
    r_tissue = _fill_around(r_tissue)
    dtheta = 2.0 * np.pi / bins
    gap = np.clip(r_tissue**2 - r_frame**2, 0.0, None)
    return float(0.5 * dtheta * gap.sum())


def _fill_around(r):
    """`r` (per angular bin, NaN where unknown) with its unknown bins linearly interpolated
    around the circle from the known ones."""
    have = np.flatnonzero(~np.isnan(r))
    if have.size == r.size:
        return r
    n = r.size
    xs = np.concatenate([have - n, have, have + n])
    return np.interp(np.arange(n), xs, np.tile(r[have], 3))


def metrics(
    allke,
    allie,
    cpress_labels,
    cpress,
    annulus_nodes,
    lvot_nodes,
    calcium_stress,
    frame_xyz,
    frame_forces,
    tissue_xyz,
    centre,
    axis,
):
    """Every metric of one job as a JSON-ready dict (module docs); arrays as the functions
    above take them, `calcium_stress` empty when the study has no calcium, `frame_forces`
    None when the results hold no contact forces (the radial force is then None)."""
    ke_max, ke_final = energy_ratio(allke, allie)
    cs = np.asarray(calcium_stress, dtype=float).reshape(-1, 6)
    return {
        "format": FORMAT,
        "ke_ie_ratio_max": ke_max,
        "ke_ie_ratio_final": ke_final,
        "max_contact_pressure_annulus_mpa": max_on(cpress_labels, cpress, annulus_nodes),
        "max_contact_pressure_lvot_mpa": max_on(cpress_labels, cpress, lvot_nodes),
        "max_principal_stress_calcium_mpa": (
            float(max_principal(cs).max()) if cs.shape[0] else None
        ),
        "frame_radial_force_n": (
            radial_force(frame_xyz, frame_forces, centre, axis)
            if frame_forces is not None
            else None
        ),
        "paravalvular_gap_area_mm2": gap_area(frame_xyz, tissue_xyz, centre, axis),
    }
