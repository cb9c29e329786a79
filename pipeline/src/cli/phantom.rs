//! `pipeline phantom`: generate a synthetic CT cohort with ground truth.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use tavr_phantom::{Appearance, CohortOptions, CtFormat, PhantomParams, Size};
use tavr_template::Resolution;

use crate::exit_codes::PipelineExitCode;

#[derive(Debug, Args)]
pub struct PhantomArgs {
    /// Output directory: `<study>/ct.nii.gz` (or `<study>/dicom/`), `<study>/truth/…` and
    /// `cohort.yaml`.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of studies.
    #[arg(long, default_value_t = 3)]
    pub count: usize,
    /// Random seed (the output is byte-identical for the same seed and options).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Volume size: `small` (≤ 200³, CI and demo) or `full` (512 × 512 × ~250).
    #[arg(long, default_value = "small")]
    pub size: Size,
    /// Template resolution of the ground-truth meshes.
    #[arg(long, default_value = "coarse")]
    pub resolution: Resolution,
    /// Appearance: `default` (the generator the shipped model was trained on, unchanged),
    /// `realistic` (arterial-phase cardiac CTA: contrast levels, right heart, surrounding
    /// chambers, coronaries, CT noise spectrum, blooming) or `randomised` (the same geometry
    /// with random intensities, blur, noise, bias field and resolution). The anatomy is the
    /// same for a seed in every mode; recorded in `truth/anatomy.json` (`appearance`).
    #[arg(long, default_value = "default")]
    pub appearance: Appearance,
    /// Template bundle to name in the written cohort.yaml (e.g. fea_templates/default-coarse).
    #[arg(long)]
    pub template: Option<PathBuf>,
    /// Also write each study's truth as a label map, `<study>/truth/labels.nii.gz` (int16 on the
    /// CT grid: LV 1, AORTA 2, LEAFLET1–3 3–5; opens in 3D Slicer as a segmentation), and
    /// `cohort-labels.yaml`, whose `truth:` are those label maps (training from label maps).
    #[arg(long)]
    pub labels: bool,
    /// How each study's CT is written: `nifti` (`<study>/ct.nii.gz`, int16) or `dicom`
    /// (`<study>/dicom/`, a DICOM CT series of the same int16 HU voxels and geometry: one
    /// file per slice, PatientID the study id, UIDs derived from the seed, the options and the
    /// study index, so the files are byte-identical for a seed). cohort.yaml's `ct:` names
    /// that file or folder; the truth files are the same either way.
    #[arg(long, default_value = "nifti")]
    pub format: CtFormat,
    /// With `--format dicom`: N series per study in `<study>/dicom/`, one per cardiac phase
    /// (NominalPercentageOfCardiacPhase 0, 100/N, … %, to a tenth) of a beating phantom (root
    /// dilating, leaflets opening and closing; phase 0 is the single-phase study; each phase's
    /// truth in `<study>/truth/phases/p<percent>/`), and cohort.yaml's `phase:` the one nearest
    /// 75 % with its truth. 1: one series without a phase.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=20))]
    pub phases: u16,
    /// Model folder to name in the written cohort.yaml (e.g. fea_templates/default/model); the
    /// crop stage is set to the model's input grid (`input.json`).
    #[arg(long)]
    pub model: Option<PathBuf>,
}

pub fn run(args: &PhantomArgs) -> anyhow::Result<u8> {
    if args.phases > 1 && args.format != CtFormat::Dicom {
        eprintln!(
            "error: `--phases {}` needs `--format dicom` (a NIfTI file holds one volume)",
            args.phases
        );
        return Ok(PipelineExitCode::USAGE);
    }
    if args.phases > 1 && args.labels {
        eprintln!(
            "error: `--labels` writes one phase's label map, not {} (leave out --labels or --phases)",
            args.phases
        );
        return Ok(PipelineExitCode::USAGE);
    }
    let params = PhantomParams {
        seed: args.seed,
        size: args.size,
        resolution: args.resolution,
    };
    let bar = indicatif::ProgressBar::new(args.count as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_prefix("phantom");
    let start = Instant::now();
    let progress = |id: &str| {
        bar.inc(1);
        bar.println(format!(
            "  {id} done ({:.1} s)",
            start.elapsed().as_secs_f64()
        ));
    };
    let template = match &args.template {
        Some(t) => Some(
            std::fs::canonicalize(t)
                .with_context(|| format!("template bundle `{}` not found", t.display()))?,
        ),
        None => None,
    };
    let opts = CohortOptions {
        look: args.appearance,
        template: template.as_deref(),
        labels: args.labels,
        format: args.format,
        phases: usize::from(args.phases),
    };
    let ids = tavr_phantom::generate_cohort_opts(&args.out, args.count, &params, &opts, &progress)
        .with_context(|| {
            format!(
                "failed to generate the phantom cohort in `{}`",
                args.out.display()
            )
        })?;
    bar.finish_and_clear();
    if let Some(m) = &args.model {
        add_model(&args.out.join("cohort.yaml"), m)?;
        if args.labels {
            add_model(&args.out.join("cohort-labels.yaml"), m)?;
        }
    }
    println!(
        "wrote {} studies and {} in {:.1} s",
        ids.len(),
        args.out.join("cohort.yaml").display(),
        start.elapsed().as_secs_f64()
    );
    Ok(PipelineExitCode::OK)
}

/// Names the model in the cohort file and sets the crop grid to the model's input.
fn add_model(cohort: &std::path::Path, model: &std::path::Path) -> anyhow::Result<()> {
    let dir = std::fs::canonicalize(model)
        .with_context(|| format!("model folder `{}` not found", model.display()))?;
    let files = tavr_infer::ModelFiles::from_dir(&dir)
        .with_context(|| format!("model folder `{}`", dir.display()))?;
    let mut text = std::fs::read_to_string(cohort)
        .with_context(|| format!("reading `{}`", cohort.display()))?;
    // JSON string syntax is valid YAML and quotes any path safely.
    text.push_str(&format!(
        "model: {}\n",
        serde_json::Value::String(dir.display().to_string())
    ));
    if let Some(spec) = files.input_spec()? {
        text.push_str(&format!(
            "stages:\n  crop:\n    size: {}\n    spacing_mm: {}\n",
            spec.size, spec.spacing_mm
        ));
    }
    tavr_mesh::fsutil::atomic_write(cohort, text.as_bytes())
        .with_context(|| format!("writing `{}`", cohort.display()))?;
    Ok(())
}
