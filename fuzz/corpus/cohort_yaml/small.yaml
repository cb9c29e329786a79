cohort: e2e
work_dir: /w
model: m
template: t
stages:
  crop: { size: 32, spacing_mm: 2.0, centre: [1, 2, 3], auto_centre: { grid_mm: 4 } }
  ca_segment: { hu_lower: 590 }
  heart: { scaling_steps: 7 }
  deck: { depth_below_annulus_mm: 5.0 }
resources: { jobs: 2, gpus: 1, isolation: process }
studies:
  - { id: k1, ct: ct/k1.nii.gz, roi_centre: [0.0, 1.5, -3.0] }
  - { id: k2, ct: /abs/k2.nii, frame: 2, ca_hu_threshold: 600, truth: t/mesh.vtu, stages: { crop: { size: 96 }, qc: { fail_scaled_jacobian: 0.1 } } }
