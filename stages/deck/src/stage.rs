//! The contract of this crate's two stages, `deck` and `fea_check`: the stage functions, their
//! params, their versions (part of each job's cache key with the params) and the files they
//! write. The pipeline's adapters (`pipeline/src/stages/{deck,fea_check}.rs`) use these and
//! nothing else.

use std::path::Path;

use tavr_mesh::Mesh;
use tavr_template::bundle::Bundle;

pub use crate::ccx::{FEA_INP, FEA_SUMMARY_JSON, FeaCheckParams, FeaSummary, fea_check_stage};
use crate::deck::build_deck_with;
pub use crate::deck::{DeckParams, DeckSummary, Provenance};
use crate::error::DeckError;
use crate::template_deck as td;

/// Version of the deck writer.
// 3: the heading names the study; provenance comments (cohort, digests, params).
// 4: Nitinol as Abaqus' superelastic user material with *DEPVAR, frame at 37 °C.
// 5: SFM3D4R crimper, outflow held in release, self-, leaflet-wall and calcium contact.
// 6: energy, contact-force, SDV and restart output; ANNULUS and LVOT regions.
// 7: device size chosen from qc's annulus (devices library); deck.json `device`.
// 8: frame meshed 3 × 3 hexes through each strut's width × thickness; deck.json
//    `components` (elements and nodes per component) and `frame_mesh`.
// 9: general-contact field output adds CFORCE (nodal contact forces, for the frame's radial
//    force in workflows/abaqus/).
pub const DECK_VERSION: u32 = 9;
/// Version of the CalculiX check.
// 3: the 20 mm near-singular bound judges the aortic wall and LV only, a 100 mm one every
// node (leaflet free edges swing with the root); `max_displacement_by_set_mm`.
pub const FEA_CHECK_VERSION: u32 = 3;

/// `deck` writes: the Abaqus/Explicit input deck.
pub const TAVR_INP: &str = "tavr.inp";
/// `deck` writes: its summary ([`DeckSummary`]).
pub const DECK_JSON: &str = "deck.json";

/// The deck stage: writes [`TAVR_INP`] and then [`DECK_JSON`] into `out_dir`, each atomically.
pub fn deck_stage(
    mesh: &Mesh,
    bundle: &Bundle,
    p: &DeckParams,
    prov: &Provenance,
    out_dir: &Path,
) -> Result<DeckSummary, DeckError> {
    deck_stage_sized(mesh, bundle, p, prov, None, out_dir)
}

/// [`deck_stage`] with the annulus diameter the device size is chosen from (the `qc` stage's;
/// `None`: measured on the mesh, the same circle through the hinges).
pub fn deck_stage_sized(
    mesh: &Mesh,
    bundle: &Bundle,
    p: &DeckParams,
    prov: &Provenance,
    annulus_mm: Option<f64>,
    out_dir: &Path,
) -> Result<DeckSummary, DeckError> {
    let t0 = std::time::Instant::now();
    let tpl = td::load(bundle)?;
    if std::env::var_os("TAVR_DECK_PROFILE").is_some() {
        eprintln!(
            "deck profile: template load {:.3} s",
            t0.elapsed().as_secs_f64()
        );
    }
    // `tavr.inp` is written and fsynced while it is checked, and published only if the checks
    // pass (an uncommitted temporary file is removed when dropped).
    let deck = out_dir.join(TAVR_INP);
    let (_, summary, pending) = build_deck_with(mesh, bundle, &tpl, p, prov, annulus_mm, |text| {
        tavr_mesh::fsutil::write_pending(&deck, text.as_bytes())
    })?;
    let wr = |path: std::path::PathBuf, bytes: &[u8]| {
        tavr_mesh::fsutil::atomic_write(&path, bytes)
            .map_err(|source| DeckError::Write { path, source })
    };
    pending
        .and_then(|w| w.commit())
        .map_err(|source| DeckError::Write {
            path: deck.clone(),
            source,
        })?;
    let path = out_dir.join(DECK_JSON);
    let json = serde_json::to_vec_pretty(&summary).map_err(|source| DeckError::Json {
        path: path.clone(),
        source,
    })?;
    wr(path, &json)?;
    Ok(summary)
}
