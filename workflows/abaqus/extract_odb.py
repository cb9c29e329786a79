"""Metrics of one TAVR deployment job from its Abaqus output database.

    abaqus python extract_odb.py tavr.odb deck.json tavr_metrics.json

`deck.json` is the deck stage's summary beside `tavr.inp` (its `annulus_centre` and `axis`
place the annulus plane and the frame axis). Writes `tavr_metrics.json`: the fields of
`tavr_metrics.metrics()` plus `job`, `odb` and `step`. `pipeline submit --with-abaqus` runs
it after each analysis; `pipeline report` plots the files across the cohort.

Only this file reads the ODB (Abaqus Scripting Reference Guide, "Odb commands":
`openOdb`, `historyRegions`, `fieldOutputs`, `getSubset`); every number is computed by
`tavr_metrics` from the arrays it gathers, which the repository tests on CalculiX results
and hand-built cases. Set and step names are the template deck's (stages/deck).
"""

from __future__ import division, print_function

import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import tavr_metrics  # noqa: E402

#: The deck's last step: the deployed state the metrics describe.
STEP = "RELEASE"
FRAME_SET = "STENT_NODES"
CRIMPER_SET = "CRIMPER_NODES"
CALCIUM_SET = "CA"
ANNULUS_SET = "ANNULUS"
LVOT_SET = "LVOT"


def _find_set(odb, name, kind):
    """An element or node set by name, in the assembly or any instance (a flat input file
    puts its sets on the one instance Abaqus creates for it)."""
    asm = odb.rootAssembly
    sets = getattr(asm, kind)
    if name in sets.keys():
        return sets[name]
    for inst in asm.instances.values():
        sets = getattr(inst, kind)
        if name in sets.keys():
            return sets[name]
    return None


def _members(seq):
    """The nodes or elements of a set: an assembly-level set holds one sequence per instance,
    an instance-level set the members themselves."""
    out = []
    for x in seq:
        if hasattr(x, "label"):
            out.append(x)
        else:
            out.extend(x)
    return out


def _set_node_labels(odb, elset_name):
    """Labels of the nodes of an element set (empty when the set does not exist)."""
    es = _find_set(odb, elset_name, "elementSets")
    labels = set()
    if es is None:
        return labels
    for e in _members(es.elements):
        labels.update(e.connectivity)
    return labels


def _energies(odb):
    """ALLKE and ALLIE over every step, in time order."""
    ke, ie = [], []
    for step in odb.steps.values():
        for region in step.historyRegions.values():
            out = region.historyOutputs
            if "ALLKE" in out.keys() and "ALLIE" in out.keys():
                ke.extend(v for _, v in out["ALLKE"].data)
                ie.extend(v for _, v in out["ALLIE"].data)
                break
    return ke, ie


def _nodal(field, region=None):
    """(labels, data rows) of a nodal field output, optionally on a region."""
    values = field.getSubset(region=region).values if region is not None else field.values
    labels = np.array([v.nodeLabel for v in values], dtype=int)
    data = np.array([v.data for v in values], dtype=float)
    return labels, data


def _deformed_coords(odb, frame):
    """Deformed coordinates of every node by label: initial coordinates plus U."""
    xyz = {}
    for inst in odb.rootAssembly.instances.values():
        for n in inst.nodes:
            xyz[n.label] = np.array(n.coordinates, dtype=float)
    labels, u = _nodal(frame.fieldOutputs["U"])
    for lab, d in zip(labels, u):
        xyz[lab] = xyz[lab] + d[:3]
    return xyz


def extract(odb_path, deck_json):
    from odbAccess import openOdb  # Abaqus's own module: only under `abaqus python`

    with open(deck_json) as f:
        deck = json.load(f)
    odb = openOdb(path=odb_path, readOnly=True)
    try:
        frame = odb.steps[STEP].frames[-1]
        fo = frame.fieldOutputs
        ke, ie = _energies(odb)
        c_labels, c_data = _nodal(fo["CPRESS"])
        xyz = _deformed_coords(odb, frame)
        stent = _find_set(odb, FRAME_SET, "nodeSets")
        crimper = _find_set(odb, CRIMPER_SET, "nodeSets")
        frame_labels = set(n.label for n in _members(stent.nodes))
        crimper_labels = set(n.label for n in _members(crimper.nodes))
        if "CNORMF" in fo.keys():
            f_labels, f_data = _nodal(fo["CNORMF"], stent)
            frame_xyz = np.array([xyz[lab] for lab in f_labels])
            frame_forces = f_data[:, :3]
        else:
            # A deck written before CFORCE was requested (deck stage version < 9).
            frame_xyz = np.array([xyz[lab] for lab in sorted(frame_labels)])
            frame_forces = None
        tissue_xyz = np.array(
            [x for lab, x in xyz.items() if lab not in frame_labels and lab not in crimper_labels]
        )
        ca = _find_set(odb, CALCIUM_SET, "elementSets")
        stress = np.zeros((0, 6))
        if ca is not None:
            stress = np.array([v.data for v in fo["S"].getSubset(region=ca).values])
        out = tavr_metrics.metrics(
            ke,
            ie,
            c_labels,
            c_data.reshape(len(c_labels), -1)[:, 0],
            _set_node_labels(odb, ANNULUS_SET),
            _set_node_labels(odb, LVOT_SET),
            stress,
            frame_xyz,
            frame_forces,
            tissue_xyz,
            deck["annulus_centre"],
            deck["axis"],
        )
    finally:
        odb.close()
    out["job"] = os.path.splitext(os.path.basename(odb_path))[0]
    out["odb"] = os.path.abspath(odb_path)
    out["step"] = STEP
    return out


def main(argv):
    if len(argv) != 4:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    out = extract(argv[1], argv[2])
    tmp = argv[3] + ".tmp"
    with open(tmp, "w") as f:
        json.dump(out, f, indent=1, sort_keys=True)
    os.rename(tmp, argv[3])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
