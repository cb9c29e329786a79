//! `pipeline eval`: Table-I metrics of a finished cohort run against its truth meshes, next to
//! two baselines (the undeformed template rigidly centred in each study's crop, and an
//! affine-only fit of the template to the truth surfaces — an oracle, so an upper bound for
//! affine registration). Reads each study's `heart` stage output through `studies/<id>/heart`.
//!
//! Writes `<out>/metrics.csv` (per study × method × component), `<out>/summary.json`
//! (mean ± std per method) and prints the table.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use tavr_train::eval::{self, EvalInput, Prepared};
use tavr_train::train::TrainParams;

use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;
use crate::stages::registry;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Cohort file whose studies have `truth:` meshes and whose `heart` stage has run.
    pub cohort: PathBuf,
    /// Work dir of the run (default: the cohort's `work_dir`).
    #[arg(long)]
    pub work_dir: Option<PathBuf>,
    /// Output folder (default: `<work_dir>/eval`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Truth/prediction points per mm² (paper ≈ 15).
    #[arg(long, default_value_t = 15.0)]
    pub points_per_mm2: f64,
    #[arg(long, default_value_t = 20_000)]
    pub max_points: usize,
}

pub fn run(args: &EvalArgs) -> anyhow::Result<u8> {
    let cohort = crate::cohort::load(&args.cohort, registry()).map_err(ExpectedError::Cohort)?;
    let work = args
        .work_dir
        .clone()
        .unwrap_or_else(|| cohort.work_dir.clone());
    let out = args.out.clone().unwrap_or_else(|| work.join("eval"));
    let Some(tdir) = &cohort.template else {
        return Err(ExpectedError::Invalid(format!(
            "{}: the cohort names no `template:`",
            args.cohort.display()
        ))
        .into());
    };
    let bundle = tavr_template::bundle::Bundle::load(tdir).map_err(|e| {
        ExpectedError::Invalid(format!("template bundle `{}`: {e}", tdir.display()))
    })?;
    let mut rows = Vec::new();
    let mut skipped = Vec::new();
    let mut prep_for: Option<(usize, Prepared)> = None;
    for s in &cohort.studies {
        let id = &s.info.id;
        let Some(truth_path) = s.truth.as_ref().and_then(|t| t.mesh()) else {
            // Landmark and thickness errors need the template's node correspondence, which
            // label maps do not have.
            skipped.push(format!(
                "{id}: no truth mesh{}",
                if s.truth.is_some() {
                    " (label-map truth trains, but eval needs a mesh)"
                } else {
                    ""
                }
            ));
            continue;
        };
        let hdir = work.join("studies").join(id).join("heart");
        let summary = match tavr_infer::HeartSummary::read(&hdir) {
            Ok(h) => h,
            Err(e) => {
                skipped.push(format!("{id}: no heart output ({e})"));
                continue;
            }
        };
        let pred = tavr_mesh::vtu::read_vtu(&hdir.join(tavr_infer::HEART_VTU))
            .with_context(|| format!("reading {}", hdir.join(tavr_infer::HEART_VTU).display()))?;
        let truth = tavr_mesh::vtu::read_vtu_with(truth_path, Some(&bundle.mesh.components))
            .map_err(|e| {
                ExpectedError::Invalid(format!("{id}: truth `{}`: {e}", truth_path.display()))
            })?
            .mesh;
        if truth.nodes.len() != bundle.mesh.nodes.len()
            || pred.nodes.len() != bundle.mesh.nodes.len()
        {
            skipped.push(format!(
                "{id}: mesh does not have the template's connectivity"
            ));
            continue;
        }
        let n = summary.crop.size;
        if prep_for.as_ref().is_none_or(|(k, _)| *k != n) {
            let mut p = TrainParams {
                input_size: n,
                fov_mm: n as f64 * summary.crop.spacing_mm,
                ..TrainParams::default()
            };
            p.sampling.points_per_mm2 = args.points_per_mm2;
            p.sampling.max_points = args.max_points;
            prep_for = Some((n, Prepared::new(&bundle, &p)?));
        }
        let prep = &prep_for.as_ref().expect("prepared").1;
        // The rigid baseline sits where the pipeline's `crop` stage put the crop (the heart
        // stage's first pass), not where re-centring ended: that centre came from the model.
        let crop_centre = summary.first_crop.unwrap_or(summary.crop).centre;
        let input = EvalInput {
            study: id,
            pred: &pred.nodes,
            crop_centre,
            truth: &truth,
        };
        rows.extend(eval::evaluate_study(prep, &bundle.mesh, &input, 7));
        eprintln!("evaluated {id}");
    }
    for s in &skipped {
        eprintln!("skipped {s}");
    }
    if rows.is_empty() {
        return Err(ExpectedError::Invalid("no study could be evaluated".into()).into());
    }
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let names = &prep_for
        .as_ref()
        .expect("a study was evaluated")
        .1
        .landmark_names;
    let csv = eval::rows_csv(&rows);
    tavr_mesh::fsutil::atomic_write(&out.join("metrics.csv"), csv.as_bytes())?;
    tavr_mesh::fsutil::atomic_write(
        &out.join("landmarks.csv"),
        eval::landmarks_csv(&rows, names).as_bytes(),
    )?;
    let summ = eval::summarise(&rows, names);
    let mut text =
        serde_json::to_vec_pretty(&serde_json::json!({ "methods": summ, "skipped": skipped }))?;
    text.push(b'\n');
    tavr_mesh::fsutil::atomic_write(&out.join("summary.json"), &text)?;
    println!(
        "{:<16} {:>4} {:>15} {:>15} {:>15} {:>15} {:>6} {:>15} {:>15}",
        "method", "n", "CD mm", "HD mm", "Corr mm", "Thick diff mm", "J<=0", "1-|Jac|", "skew"
    );
    let f = |(m, s): (f64, f64)| format!("{m:.3} ± {s:.3}");
    for m in &summ {
        println!(
            "{:<16} {:>4} {:>15} {:>15} {:>15} {:>15} {:>6} {:>15} {:>15}",
            m.method,
            m.studies,
            f(m.cd_mm),
            f(m.hd_mm),
            f(m.corr_mm),
            f(m.thick_diff_mm),
            m.jac_nonpositive,
            f(m.one_minus_jac),
            f(m.skew)
        );
    }
    // Which landmarks carry the correspondence error (Corr is their mean).
    print!("\n{:<16}", "Corr by landmark");
    for n in names {
        print!(" {n:>11}");
    }
    println!();
    for m in &summ {
        print!("{:<16}", m.method);
        for (_, (mean, _)) in &m.landmarks {
            print!(" {mean:>11.3}");
        }
        println!();
    }
    println!(
        "wrote {}, {} and {}",
        out.join("metrics.csv").display(),
        out.join("landmarks.csv").display(),
        out.join("summary.json").display()
    );
    Ok(PipelineExitCode::OK)
}
