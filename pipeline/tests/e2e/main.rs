//! End-to-end tests of the `pipeline` binary on generated cohorts (real stages, real
//! processes). One test binary; modules by topic.

/// Shared helpers: synthetic CTs, cohort files, directory snapshots.
mod util;

/// First run, no-op second run, ROI change, `--explain`, `status`, `clean`.
mod run;

/// Corrupt inputs: partial exit code, summary naming the file; `validate`.
mod failures;

/// A DICOM series directory as a study's `ct:` (load, crop, cache key).
mod dicom;

/// `pipeline dicom ls` and `pipeline cohort import` on a two-patient DICOM tree.
mod dicom_import;

/// `pipeline phantom --format dicom`: the same volume and heart mesh as the NIfTI phantom, and
/// the series still loads shuffled into sub-folders.
mod phantom_dicom;

/// A 10-phase DICOM phantom patient: cohort import of every phase, the report's ParaView cycle
/// (opened with VTK's reader) and the annulus over the cycle against the phantom's truth.
mod beat;

/// The public real CTA on the shipped defaults: meshed and decked, or refused with reasons.
mod real_cta;

/// `kill -9` at random moments, resume, compare with a clean run.
mod crash;

/// `heart` (seeded test model) and `export` on a phantom study.
mod heart;

/// `workflows/demo/cohort.yaml`: validate, and a run of its first study on the shipped defaults.
mod demo;

/// `pipeline submit`: dry run of 2,500 studies; a real single-node Slurm (`#[ignore]`d: run by
/// scripts/test.sh under CI=true or PIPELINE_SLURM_TESTS=1).
mod slurm;

/// `stages.deck.variants`: a depth grid's decks per study (keyword check, meshio), cached,
/// changed, removed; the Abaqus array over every variant deck (dry run).
mod variants;

/// `pipeline report` on a phantom cohort with failing studies, opened in headless Chromium.
mod report;

/// `pipeline train` (stop, refuse to overwrite, resume) and `pipeline eval` with baselines.
mod train;
