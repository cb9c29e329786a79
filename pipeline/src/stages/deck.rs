//! `deck`: the Abaqus/Explicit TAVR deck by node swap into the bundle's template deck, with the
//! stent placed 5 mm below the annulus (`tavr.inp`, `deck.json`). Refuses a mesh whose QC gates
//! failed (no deck for a mesh `qc` refused: `tavr_qc`).

use std::path::Path;

use super::{JobContext, Reads, Stage, StageError, StageErrorKind, Variant, VariantGrid};

mod variants;

/// The `deck` stage.
pub struct Deck;

/// The mesh the FE stages use (heart + calcification), after the heart's QC gates passed.
pub(super) fn checked_mesh<P>(ctx: &JobContext<'_, P>) -> Result<tavr_mesh::Mesh, StageError> {
    checked(ctx).map(|(mesh, _)| mesh)
}

/// [`checked_mesh`] and the QC verdict it obeyed (`qc.json`, typed).
fn checked<P>(
    ctx: &JobContext<'_, P>,
) -> Result<(tavr_mesh::Mesh, tavr_qc::QcVerdict), StageError> {
    let qc_path = ctx.upstream("qc")?.join(tavr_qc::QC_JSON);
    let qc = tavr_qc::read_verdict(&qc_path)
        .map_err(|e| StageError::internal(format!("unreadable `{}`: {e}", qc_path.display())))?;
    if !qc.passed {
        return Err(StageError::new(
            StageErrorKind::InvalidInput,
            format!(
                "mesh failed its QC gates: {} (see qc/qc.json)",
                qc.failures.join("; ")
            ),
        ));
    }
    // `ca_mesh`'s merged mesh: the heart unchanged (template node and element ids) plus the
    // calcification tets sharing its contact nodes, empty without calcium.
    let merged = ctx.upstream("ca_mesh")?.join(tavr_calcify::HEART_CA_VTU);
    let mesh = tavr_mesh::vtu::read_vtu(&merged).map_err(StageError::invalid_input)?;
    Ok((mesh, qc))
}

/// The model digest the heart stage recorded (`heart.json` → `model.digest`).
fn model_digest<P>(ctx: &JobContext<'_, P>) -> Result<String, StageError> {
    let path = ctx.upstream("heart")?.join(tavr_infer::HEART_JSON);
    let bytes = std::fs::read(&path).map_err(|e| {
        StageError::external(e).context(format!("failed to read `{}`", path.display()))
    })?;
    let heart: tavr_infer::HeartSummary = serde_json::from_slice(&bytes)
        .map_err(|e| StageError::internal(format!("unreadable `{}`: {e}", path.display())))?;
    Ok(heart.model.digest)
}

/// What `tavr.inp` says it comes from: the study, the cohort, the heart model and this binary.
pub(crate) fn provenance(
    study: &str,
    cohort: Option<&str>,
    model: Option<String>,
) -> tavr_deck::Provenance {
    tavr_deck::Provenance {
        study: study.to_string(),
        cohort: cohort.map(str::to_string),
        model_digest: model,
        generator: format!("pipeline {}", env!("CARGO_PKG_VERSION")),
    }
}

impl Stage for Deck {
    type Params = tavr_deck::DeckParams;
    const ID: &'static str = "deck";
    const VERSION: u32 = tavr_deck::DECK_VERSION;
    // `heart` for the model digest of its record (already upstream through ca_mesh and qc).
    const UPSTREAM: &'static [&'static str] = &["ca_mesh", "qc", "heart"];
    const READS: Reads = Reads {
        bundle: true,
        cohort: true,
        ..Reads::NONE
    };

    // `deck.variants`: a grid of depths and device sizes per study (`variants.rs`).
    const VARIANTS: bool = true;

    fn variants(options: &serde_json::Value, grid: &VariantGrid) -> Result<Vec<Variant>, String> {
        let v = variants::expand(options, grid)?;
        variants::check_devices(&v)?;
        Ok(v)
    }

    fn run(ctx: &JobContext<'_, Self::Params>, out_dir: &Path) -> Result<(), StageError> {
        let (mesh, qc) = checked(ctx)?;
        let bundle = tavr_template::bundle::Bundle::load(ctx.require_bundle()?)
            .map_err(StageError::invalid_input)?;
        let prov = provenance(&ctx.study.id, ctx.cohort, Some(model_digest(ctx)?));
        // The device size is chosen from qc's annulus diameter (`qc.json` `annulus`).
        let annulus = qc.annulus.and_then(|a| a.diameter_mm).ok_or_else(|| {
            StageError::internal("`qc/qc.json` has no annulus diameter".to_string())
        })?;
        tavr_deck::deck_stage_sized(&mesh, &bundle, ctx.params, &prov, Some(annulus), out_dir)
            .map_err(|e| StageError::classified(e.class(), e))?;
        Ok(())
    }
}
