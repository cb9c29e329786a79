//! Label maps of a phantom's truth (`pipeline phantom --labels`): the truth mesh rasterised onto
//! the CT's grid as one multi-label NIfTI, `truth/labels.nii.gz`, the kind of segmentation a
//! user draws in 3D Slicer, so that a phantom cohort can be opened there beside its CT and can
//! train the heart net from label maps (`cohort-labels.yaml`) as a user's own data would.
//!
//! Each voxel is labelled from the fraction of it the truth mesh's components cover (27
//! supersamples, [`crate::render::rasterise_components`]): the LV myocardium and the aortic
//! wall by majority (the component covering the largest fraction, if that is at least half),
//! a leaflet wherever it covers any supersample. The leaflets (0.6–1 mm) are thinner than
//! the voxels (0.7–1 mm), so a majority vote would leave holes in them; covering every touched
//! voxel keeps each a connected sheet one or two voxels thick, as annotators draw them.

use std::path::{Path, PathBuf};

use tavr_volume::affine::Affine;

use crate::{CohortOptions, Patient, PhantomError, Study, werr};

/// Label value of each truth component in `truth/labels.nii.gz` (0 is background).
pub const LABELS: [(&str, i16); 5] = [
    ("LV", 1),
    ("AORTA", 2),
    ("LEAFLET1", 3),
    ("LEAFLET2", 4),
    ("LEAFLET3", 5),
];

/// File name of the label map under a study's `truth/`.
pub const LABELS_FILE: &str = "labels.nii.gz";

/// The label map of `p` on the grid `dims` with voxel → world `affine` (i fastest).
pub fn label_map(p: &Patient, affine: &Affine, dims: [usize; 3]) -> Vec<i16> {
    let n = dims[0] * dims[1] * dims[2];
    let mut label = vec![0i16; n];
    let mut best = vec![0f32; n];
    for (name, value) in LABELS {
        let leaflet = name.starts_with("LEAFLET");
        let frac = crate::render::rasterise_components(p, affine, dims, &[name]);
        if leaflet && value == LABELS[2].1 {
            // Leaflets compete among themselves only: reset the running best.
            best.iter_mut().for_each(|b| *b = 0.0);
        }
        for i in 0..n {
            let f = frac[i];
            let claims = if leaflet { f > 0.0 } else { f >= 0.5 };
            if claims && f > best[i] {
                label[i] = value;
                best[i] = f;
            }
        }
    }
    label
}

/// Writes `dir/truth/labels.nii.gz` (int16, the CT's grid and affine) and returns its path.
pub fn write_labels(dir: &Path, s: &Study) -> Result<PathBuf, PhantomError> {
    let p = &s.params;
    let labels = label_map(&s.patient, &p.affine, p.dims);
    let path = dir.join("truth").join(LABELS_FILE);
    tavr_volume::write_nifti_i16(&path, p.dims, &labels, &p.affine)
        .map_err(|e| werr(&path)(Box::new(e)))?;
    Ok(path)
}

/// The cohort file whose studies' `truth:` are their label maps (`cohort-labels.yaml` beside
/// `cohort.yaml`, which names the truth meshes).
pub fn labels_cohort_yaml(ids: &[String], opts: &CohortOptions<'_>) -> String {
    let mesh = crate::cohort_yaml(ids, opts);
    let map = LABELS
        .iter()
        .map(|(n, v)| format!("{n}: {v}"))
        .collect::<Vec<_>>()
        .join(", ");
    let mut s = String::from(
        "# Synthetic cohort written by `pipeline phantom --labels`: the truth of each study is its\n\
         # label map (truth/labels.nii.gz, the truth mesh rasterised on the CT grid), as a user's\n\
         # own segmentations would be given; cohort.yaml names the truth meshes. Schema:\n\
         # pipeline/COHORT.md.\n",
    );
    for line in mesh.lines().filter(|l| !l.starts_with('#')) {
        if let Some(id) = line
            .strip_prefix("    truth: ")
            .and_then(|t| t.strip_suffix("/truth/mesh.vtu"))
        {
            s.push_str(&format!(
                "    truth: {{ labels: {id}/truth/{LABELS_FILE}, map: {{ {map} }} }}\n"
            ));
        } else {
            s.push_str(line);
            s.push('\n');
        }
    }
    s
}
