# Demo cohort: three synthetic studies. Generate the CTs first (the lead's phantom command):
#   pipeline phantom --out workflows/demo/phantom --count 3
# then:
#   pipeline validate workflows/demo/cohort.yaml
#   pipeline run workflows/demo/cohort.yaml --explain
# Schema: pipeline/COHORT.md. Relative paths resolve against this file's directory.

cohort: demo                          # a name for run records
work_dir: ../../target/demo-work      # store, studies/ links, runs/ (created)
template: ../../fea_templates/default # template bundle directory (read by heart, qc, deck)
# model: <weights file or directory>  # read by heart (not needed until that stage lands)

# Options per stage id; every field is optional (defaults in COHORT.md). Unknown stage ids and
# unknown fields are errors that name their line.
stages:
  crop:
    size: 128            # voxels per side
    spacing_mm: 1.25     # isotropic
    fill_hu: 0.0         # HU outside the scan
    window: { min_hu: -158.0, max_hu: 864.0 }
    # centre: per study, through `roi_centre` below
  load: {}

# Executor resources (not part of any cache key).
resources:
  jobs: 2                # CPU slots; `pipeline run --jobs N` overrides
  gpus: 1                # slots for gpu-class stages
  isolation: auto        # `process`: every job in a child `pipeline exec-job`

studies:
  - id: phantom-000
    ct: phantom/phantom-000/ct.nii.gz
  - id: phantom-001
    ct: phantom/phantom-001/ct.nii.gz
    roi_centre: [0.0, 0.0, 0.0]       # world RAS mm; skips the automatic locator
    ca_hu_threshold: 600              # calcium threshold override (ca_segment)
  - id: phantom-002
    ct: phantom/phantom-002/ct.nii.gz
    frame: 0                          # 4D series: which frame
    stages:                           # per-study overrides, merged over `stages:` above
      crop: { size: 96 }
