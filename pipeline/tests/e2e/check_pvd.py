"""Opens a ParaView collection (.pvd) as ParaView does and prints what it holds as JSON: the
reader used, and per dataset its timestep, point and cell counts, and the `displacement` point
array's component count and largest magnitude.

The reader is ParaView's own `vtkPVDReader` (a `vtkXMLCollectionReader`; both live in
ParaView's VTKExtensions, not in VTK) when ParaView's Python modules are installed (Debian's
python3-paraview). VTK alone (Debian's python3-vtk9, VTK 9.1) has no collection reader: then
the collection's XML is read as the VTK file-format documentation defines it (`<VTKFile
type="Collection">`, one `<DataSet timestep=… file=…>` per dataset, files relative to the
.pvd) and each file with VTK's `vtkXMLUnstructuredGridReader`.

Run by pipeline/tests/e2e/beat.rs with Debian's python3:

    /usr/bin/python3 check_pvd.py REPORT_FILES/cycle/<patient>/<patient>.pvd
"""

import json
import math
import os
import sys
import xml.etree.ElementTree as ET


def describe(grid, timestep):
    disp = grid.GetPointData().GetArray("displacement")
    entry = {
        "timestep": float(timestep),
        "points": grid.GetNumberOfPoints(),
        "cells": grid.GetNumberOfCells(),
        "class": grid.GetClassName(),
    }
    if disp is not None:
        entry["components"] = disp.GetNumberOfComponents()
        entry["max_displacement"] = max(
            math.sqrt(sum(c * c for c in disp.GetTuple3(k)))
            for k in range(disp.GetNumberOfTuples())
        )
    return entry


def with_paraview(path):
    from paraview.modules.vtkPVVTKExtensionsIOCore import vtkPVDReader

    reader = vtkPVDReader()
    reader.SetFileName(path)
    reader.UpdateInformation()
    steps = [
        reader.GetAttributeValue("timestep", i)
        for i in range(reader.GetNumberOfAttributeValues(reader.GetAttributeIndex("timestep")))
    ]
    out = []
    for i, t in enumerate(steps):
        reader.SetTimeStep(i)
        reader.Update()
        grid = reader.GetOutputDataObject(0)
        out.append(describe(grid, t))
    return "ParaView vtkPVDReader", out


def with_vtk(path):
    import vtk

    root = ET.parse(path).getroot()
    if root.get("type") != "Collection":
        raise SystemExit(f"{path}: VTKFile type {root.get('type')!r}, not Collection")
    out = []
    for ds in root.iter("DataSet"):
        reader = vtk.vtkXMLUnstructuredGridReader()
        reader.SetFileName(os.path.join(os.path.dirname(path), ds.get("file")))
        reader.Update()
        if reader.GetErrorCode() != 0:
            raise SystemExit(f"VTK could not read {ds.get('file')}")
        out.append(describe(reader.GetOutput(), ds.get("timestep")))
    return f"VTK {vtk.vtkVersion.GetVTKVersion()} vtkXMLUnstructuredGridReader", out


def main(path):
    try:
        reader, sets = with_paraview(path)
    except ImportError:
        reader, sets = with_vtk(path)
    print(json.dumps({"reader": reader, "datasets": sets}))


if __name__ == "__main__":
    main(sys.argv[1])
