# A self-expanding Nitinol frame family for the deck stage (tavr-deck `devices`): the generic
# diamond-cell frame of tavr-deck's stent.rs in four nominal sizes, each with the annulus range
# it is chosen for. The sizes and ranges follow the patient-sizing table of the Medtronic
# Evolut R and Evolut PRO systems' instructions for use (23, 26, 29 and 34 mm valves for
# perimeter-derived annulus diameters of 18-20, 20-23, 23-26 and 26-30 mm). The frame itself is
# not the Evolut frame (whose geometry is not public): a straight tube of diamond cells of the
# nominal outer diameter, same cell pattern at every size, so every size has the same mesh
# connectivity and one template deck serves them all. A change here needs the deck stage
# VERSION bumped and tavr-deck's devices::LIBRARY_DIGEST updated (the cache key does not read it).
family: self-expanding-diamond
# What the ranges are in: the annulus diameter derived from its perimeter (perimeter / pi).
sizing_measure: perimeter-derived annulus diameter
sizes:
  - size_mm: 23
    annulus_mm: [18.0, 20.0]
  - size_mm: 26
    annulus_mm: [20.0, 23.0]
  - size_mm: 29
    annulus_mm: [23.0, 26.0]
  - size_mm: 34
    annulus_mm: [26.0, 30.0]
