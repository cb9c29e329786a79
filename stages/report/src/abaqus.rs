//! The Abaqus analyses' metrics: `workflows/abaqus/extract_odb.py` writes [`METRICS_JSON`]
//! beside each analysis that `pipeline submit --with-abaqus` ran, in
//! `<work_dir>/abaqus/<study>/` (a deck variant's in `<work_dir>/abaqus/<study>@<variant>/`,
//! the layout of the job script, `pipeline/src/exec/slurm/script.rs`). The report
//! reads every such file of a study, lists its figures in the study's section, plots them
//! across the cohort, and flags an analysis that was not quasi-static.
//!
//! Read as loose JSON like the stage outputs: a missing field shows as "—".

use std::path::Path;

use serde_json::Value;

/// The metrics file of one analysis (`tavr_metrics.py`'s `metrics()` with `job`, `odb`,
/// `step`).
pub const METRICS_JSON: &str = "tavr_metrics.json";

/// The metrics shown and plotted: JSON field, label.
pub const METRICS: [(&str, &str); 7] = [
    (
        "ke_ie_ratio_max",
        "Abaqus: largest kinetic / internal energy",
    ),
    (
        "max_contact_pressure_annulus_mpa",
        "Abaqus: max contact pressure on the annulus (MPa)",
    ),
    (
        "max_contact_pressure_lvot_mpa",
        "Abaqus: max contact pressure on the LVOT (MPa)",
    ),
    (
        "max_principal_stress_calcium_mpa",
        "Abaqus: max principal stress in calcium (MPa)",
    ),
    ("frame_radial_force_n", "Abaqus: frame radial force (N)"),
    (
        "paravalvular_gap_area_mm2",
        "Abaqus: paravalvular gap area (mm²)",
    ),
    (
        "ke_ie_ratio_final",
        "Abaqus: final kinetic / internal energy",
    ),
];

/// A kinetic energy above this share of the internal energy flags the analysis: the Abaqus
/// Analysis User's Guide ("Quasi-static analysis", Abaqus/Explicit) asks that it stay a small
/// fraction, typically 5–10 %, over most of the process.
pub const MAX_KE_IE: f64 = 0.1;

/// One analysis's metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct AbaqusJob {
    /// The deck variant (empty for the study's own deck).
    pub variant: String,
    /// Value per [`METRICS`] entry, in that order.
    pub values: Vec<Option<f64>>,
}

impl AbaqusJob {
    /// The value of the metric called `key`.
    pub fn get(&self, key: &str) -> Option<f64> {
        METRICS
            .iter()
            .position(|(k, _)| *k == key)
            .and_then(|i| self.values[i])
    }
}

/// Every analysis of `study` under `work_dir` (`abaqus/<study>/`, then its variants'
/// `abaqus/<study>@<variant>/` by name); unreadable files, and an analysis that completed
/// without its metrics, become `warnings` (the report's amber flags).
pub fn read_jobs(work_dir: &Path, study: &str, warnings: &mut Vec<String>) -> Vec<AbaqusJob> {
    let root = work_dir.join("abaqus");
    let prefix = format!("{study}@");
    let mut dirs: Vec<(String, std::path::PathBuf)> = std::fs::read_dir(&root)
        .into_iter()
        .flatten()
        .filter_map(Result::ok)
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let variant = if name == study {
                String::new()
            } else {
                name.strip_prefix(&prefix)?.to_string()
            };
            Some((variant, e.path()))
        })
        .collect();
    dirs.sort();
    let mut jobs = Vec::new();
    for (variant, dir) in dirs {
        let path = dir.join(METRICS_JSON);
        if !path.is_file() {
            let sta = std::fs::read_to_string(dir.join("tavr.sta")).unwrap_or_default();
            if sta.contains("THE ANALYSIS HAS COMPLETED SUCCESSFULLY") {
                warnings.push(format!(
                    "Abaqus analysis in {} completed without {METRICS_JSON} (the job \
                     script's `abaqus python extract_odb.py` failed or did not run)",
                    dir.display()
                ));
            }
            continue;
        }
        let v: Value = match std::fs::read(&path)
            .map_err(|e| e.to_string())
            .and_then(|b| serde_json::from_slice(&b).map_err(|e| e.to_string()))
        {
            Ok(v) => v,
            Err(e) => {
                warnings.push(format!("unreadable {}: {e}", path.display()));
                continue;
            }
        };
        let job = AbaqusJob {
            variant,
            values: METRICS
                .iter()
                .map(|(k, _)| v.get(*k).and_then(Value::as_f64))
                .collect(),
        };
        if let Some(r) = job.get("ke_ie_ratio_max").filter(|r| *r > MAX_KE_IE) {
            let name = if job.variant.is_empty() {
                "the analysis".to_string()
            } else {
                format!("variant {}", job.variant)
            };
            warnings.push(format!(
                "Abaqus, {name}: kinetic energy reached {:.0} % of the internal energy \
                 (a quasi-static run keeps it under 5–10 %)",
                100.0 * r
            ));
        }
        jobs.push(job);
    }
    jobs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_study_and_its_variants_and_flags_a_dynamic_run() {
        let dir = tempfile::tempdir().expect("tmp");
        let s = dir.path().join("abaqus/p1");
        let v = dir.path().join("abaqus/p1@d3-auto");
        let done = dir.path().join("abaqus/p1@d5");
        let other = dir.path().join("abaqus/p10");
        for d in [&s, &v, &done, &other] {
            std::fs::create_dir_all(d).expect("mkdir");
        }
        std::fs::write(
            done.join("tavr.sta"),
            " THE ANALYSIS HAS COMPLETED SUCCESSFULLY\n",
        )
        .expect("write");
        std::fs::write(other.join(METRICS_JSON), "{}").expect("write");
        std::fs::write(
            s.join(METRICS_JSON),
            r#"{"format": 1, "ke_ie_ratio_max": 0.03, "frame_radial_force_n": 41.5,
                "max_principal_stress_calcium_mpa": null}"#,
        )
        .expect("write");
        std::fs::write(v.join(METRICS_JSON), r#"{"ke_ie_ratio_max": 0.25}"#).expect("write");
        let mut flags = Vec::new();
        let jobs = read_jobs(dir.path(), "p1", &mut flags);
        assert_eq!(jobs.len(), 2, "p10 is another study: {jobs:?}");
        assert_eq!(jobs[0].variant, "");
        assert_eq!(jobs[0].get("frame_radial_force_n"), Some(41.5));
        assert_eq!(jobs[0].get("max_principal_stress_calcium_mpa"), None);
        assert_eq!(jobs[1].variant, "d3-auto");
        assert_eq!(flags.len(), 2, "{flags:?}");
        assert!(flags[0].contains("variant d3-auto") && flags[0].contains("25 %"));
        assert!(flags[1].contains("p1@d5") && flags[1].contains("without"));
        assert!(read_jobs(dir.path(), "other", &mut flags).is_empty());
    }
}
