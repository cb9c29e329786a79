//! A study's CT as a DICOM series (`pipeline phantom --format dicom`): the same int16 HU
//! voxels and voxel → world affine as `ct.nii.gz`, written by [`tavr_volume::dicom::write`]
//! (classic single-frame CT Image Storage, one file per slice, explicit VR little endian) into
//! `<study>/dicom/`; with `--phases N`, N series tagged with cardiac phases, one per phase of
//! the beating phantom ([`crate::beat`]: the first is the single-phase study's voxels).
//!
//! The UIDs are derived from the generator's options, the appearance, the study index and the
//! phase series' number (a BLAKE3 hash turned into a UUID-derived UID, `2.25.<decimal>`, PS3.5
//! B.2), so the files stay byte-identical for a seed, and phantoms made with different options
//! never share a UID.

use std::path::Path;

use tavr_volume::dicom::write::{SeriesTags, write_series};

use crate::{Appearance, PhantomError, PhantomParams, Study, werr};

/// Folder of a study's series, relative to the study directory.
pub const DICOM_DIR: &str = "dicom";

/// A UUID-derived UID (PS3.5 B.2: `2.25.` then the UUID as one decimal integer) whose UUID is
/// the first 128 bits of BLAKE3 of `what`, marked as a version 8 (custom) RFC 9562 UUID. At
/// most 44 characters, which leaves the 20 that a SOPInstanceUID's `.<slice>` suffix needs.
fn uid(what: &str) -> String {
    let h = blake3::hash(format!("tavr-phantom-uid-v1\n{what}").as_bytes());
    let mut b = [0u8; 16];
    b.copy_from_slice(&h.as_bytes()[..16]);
    b[6] = (b[6] & 0x0f) | 0x80;
    b[8] = (b[8] & 0x3f) | 0x80;
    format!("2.25.{}", u128::from_be_bytes(b))
}

/// The phase (percent of the R-R interval, to a tenth) of series `k` of `n`: `k · 100 / n`,
/// so 10 series are 0, 10, … 90 %.
pub fn phase_percent(k: usize, n: usize) -> f64 {
    (k as f64 * 1000.0 / n.max(1) as f64).round() / 10.0
}

/// The phase a cohort file names for a study of `n > 1` phase series: of the phases written,
/// the one nearest 75 % (mid-diastole, where `pipeline cohort import` looks first), the lower
/// on a tie; `None` for one series (which carries no phase).
pub fn cohort_phase(n: usize) -> Option<f64> {
    if n <= 1 {
        return None;
    }
    (0..n).map(|k| phase_percent(k, n)).min_by(|a, b| {
        let d = |p: f64| ((p - 75.0).abs() * 10.0).round() as i64;
        d(*a).cmp(&d(*b)).then(a.total_cmp(b))
    })
}

/// The identifying attributes of study `index`'s series: PatientID = the study id,
/// StudyInstanceUID and SeriesInstanceUID derived from `params`, `look` and `index`,
/// SeriesNumber 1, SliceThickness = the slice spacing, and the generator's options in
/// ImageComments. With `phases` > 1, that many series (one per phase of the beating phantom,
/// [`crate::beat`]), series `k` numbered `k + 1` with its own UID and NominalPercentageOfCardiacPhase
/// (0020,9241) = [`phase_percent`]`(k, phases)`; with 0 or 1, one series without a phase.
pub fn series_tags(
    params: &PhantomParams,
    look: Appearance,
    index: usize,
    s: &Study,
    phases: usize,
) -> Vec<SeriesTags> {
    // serde_json of the options: every option that changes the pixels is in the UID.
    let opts = serde_json::to_string(params).unwrap_or_default();
    let key = format!("{opts}\n{look:?}\n{index}");
    let look_name = serde_json::to_value(look)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default();
    let one = SeriesTags {
        study_description: "Synthetic cardiac CTA (pipeline phantom)".to_owned(),
        series_description: format!("Phantom CTA seed {}", params.seed),
        image_comments: Some(format!(
            "synthetic phantom: seed {}, study {index}, appearance {look_name}",
            params.seed
        )),
        slice_thickness_mm: Some(s.params.spacing[2]),
        ..SeriesTags::new(
            &s.id,
            &uid(&format!("{key}\nstudy")),
            &uid(&format!("{key}\nseries")),
            1,
        )
    };
    if phases <= 1 {
        return vec![one];
    }
    (0..phases)
        .map(|k| SeriesTags {
            series_instance_uid: uid(&format!("{key}\nseries\n{k} of {phases}")),
            series_number: k as i64 + 1,
            phase_percent: Some(phase_percent(k, phases)),
            ..one.clone()
        })
        .collect()
}

/// Writes `s`'s CT as DICOM series (one per entry of `series`, [`series_tags`]) into
/// `dir/dicom/` (replacing that folder, so a series of an earlier run with other options
/// cannot linger beside them).
pub fn write_ct_dicom(dir: &Path, s: &Study, series: &[SeriesTags]) -> Result<(), PhantomError> {
    let out = dir.join(DICOM_DIR);
    if out.exists() {
        std::fs::remove_dir_all(&out).map_err(|e| werr(&out)(Box::new(e)))?;
    }
    for tags in series {
        add_series(dir, s, tags)?;
    }
    Ok(())
}

/// Writes `s`'s CT as one more series (`tags`) into `dir/dicom/`, leaving the folder's other
/// series as they are (a beating phantom's phases, [`crate::beat`]).
pub fn add_series(dir: &Path, s: &Study, tags: &SeriesTags) -> Result<(), PhantomError> {
    let out = dir.join(DICOM_DIR);
    let p = &s.params;
    let hu: Vec<f32> = s.ct.iter().map(|&v| f32::from(v)).collect();
    write_series(&out, p.dims, &hu, &p.affine, tags).map_err(|e| werr(&out)(Box::new(e)))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uids_are_uuid_derived_and_leave_room_for_slice_numbers() {
        for what in ["", "a", "seed 0 study 1"] {
            let u = uid(what);
            assert!(u.starts_with("2.25."), "{u}");
            assert!(u.len() <= 44, "{u}");
            let digits = &u[5..];
            assert!(digits.bytes().all(|c| c.is_ascii_digit()), "{u}");
            assert!(!digits.starts_with('0'), "{u}");
            assert_eq!(u, uid(what));
        }
        assert_ne!(uid("a"), uid("b"));
    }

    #[test]
    fn phases_split_the_rr_interval_and_the_cohort_takes_the_one_nearest_75() {
        let all = |n: usize| (0..n).map(|k| phase_percent(k, n)).collect::<Vec<_>>();
        assert_eq!(all(4), [0.0, 25.0, 50.0, 75.0]);
        assert_eq!(all(3), [0.0, 33.3, 66.7]);
        assert_eq!(all(10)[7], 70.0);
        assert_eq!(cohort_phase(1), None);
        assert_eq!(cohort_phase(4), Some(75.0));
        assert_eq!(cohort_phase(10), Some(70.0));
        assert_eq!(cohort_phase(3), Some(66.7));
        assert_eq!(cohort_phase(2), Some(50.0));
    }
}
