//! `pipeline deck`: the TAVR deck generator on its own, for a mesh made outside a cohort run.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;

#[derive(Debug, Args)]
pub struct DeckArgs {
    /// Study mesh with the bundle template's connectivity (`.vtu`, world RAS mm), optionally
    /// with an extra tet component of calcification sharing heart node ids.
    #[arg(long)]
    pub mesh: PathBuf,
    /// Template bundle the mesh corresponds to (its `tavr/` template deck is used).
    #[arg(long)]
    pub bundle: PathBuf,
    /// Output deck (`.inp`); the placement figures go next to it with the extension replaced
    /// by `.json` (`--out study.inp` writes `study.json`). Atomic.
    #[arg(long)]
    pub out: PathBuf,
    /// Study id for the deck's heading and provenance comments (1–64 ASCII letters, digits,
    /// `-`, `_`, `.`; the deck stage writes the cohort's study id).
    #[arg(long)]
    pub study: String,
    /// Cohort name for the provenance comments (escaped when written).
    #[arg(long)]
    pub cohort: Option<String>,
    /// Digest of the heart model that made the mesh (`heart/heart.json` → `model.digest`).
    #[arg(long)]
    pub model_digest: Option<String>,
    /// Depth of the crimped stent's lowest point below the annulus plane (mm).
    #[arg(long, default_value_t = 5.0)]
    pub depth_below_annulus_mm: f64,
}

pub fn run(args: &DeckArgs) -> anyhow::Result<u8> {
    let mesh = tavr_mesh::vtu::read_vtu(&args.mesh)
        .map_err(|e| ExpectedError::Invalid(format!("{:#}", anyhow::Error::new(e))))?;
    let bundle = tavr_template::bundle::Bundle::load(&args.bundle)
        .map_err(|e| ExpectedError::Invalid(format!("{:#}", anyhow::Error::new(e))))?;
    let tpl = tavr_deck::template_deck::load(&bundle)
        .map_err(|e| ExpectedError::Invalid(format!("{:#}", anyhow::Error::new(e))))?;
    let params = tavr_deck::DeckParams {
        depth_below_annulus_mm: args.depth_below_annulus_mm,
        ..Default::default()
    };
    let prov = crate::stages::deck_provenance(
        &args.study,
        args.cohort.as_deref(),
        args.model_digest.clone(),
    );
    let (text, summary) = tavr_deck::deck::build_deck(&mesh, &bundle, &tpl, &params, &prov)
        .map_err(|e| ExpectedError::Invalid(format!("{:#}", anyhow::Error::new(e))))?;
    tavr_mesh::fsutil::atomic_write(&args.out, text.as_bytes())
        .with_context(|| format!("failed to write `{}`", args.out.display()))?;
    let json_path = args.out.with_extension("json");
    tavr_mesh::fsutil::atomic_write(&json_path, &serde_json::to_vec_pretty(&summary)?)
        .with_context(|| format!("failed to write `{}`", json_path.display()))?;
    println!(
        "wrote {} ({} nodes, {} elements; annulus Ø {:.1} mm; stent lowest point {:.3} mm below the annulus) and {}",
        args.out.display(),
        summary.n_nodes,
        summary.n_elements,
        summary.annulus_diameter_mm,
        summary.stent_lowest_point_below_annulus_mm,
        json_path.display()
    );
    Ok(PipelineExitCode::OK)
}
