//! Abaqus TAVR input decks and a CalculiX check that each deck's mesh solves (issue 9).
//!
//! - [`template_deck`]: the reviewed template deck of a bundle (`fea_templates/<b>/tavr/`):
//!   heart element sets with materials, a parametric self-expanding stent ([`stent`]), a
//!   surface-element crimper, the crimp and release steps of Pak et al. 2024 §V-F, general
//!   contact, outputs (stages/deck/README.md).
//! - [`deck`]: the `deck` stage: swaps a study's node coordinates into the template deck
//!   (only `*NODE` data lines change; ids are kept, never renumbered), appends the
//!   calcification nodes and C3D4 tets, places the chosen device size and the cylindrical
//!   boundary systems.
//! - [`devices`]: the device library (`fea_templates/devices/`) and the size choice.
//! - [`ccx`]: the `fea_check` stage: a linear static CalculiX deck of the same heart +
//!   calcification mesh, run with a timeout and judged from its outputs.
//! - [`frame_check`]: the frame-alone CalculiX check of the frame mesh's convergence (radial
//!   force of the crimped frame, austenite elasticity).
//! - [`text`]: the deck writer and the rule checks every emitted deck passes.
//! - [`keywords`]: the strict check against the Abaqus Keywords Reference.
//!
//! Units everywhere: mm, N, s, tonne (stresses in MPa).

pub mod ccx;
pub mod deck;
pub mod devices;
pub mod error;
pub mod frame_check;
pub mod geom;
pub mod keywords;
pub mod materials;
pub mod stage;
pub mod stent;
pub mod study;
pub mod template_deck;
pub mod text;

pub use error::DeckError;
pub use stage::{
    DECK_JSON, DECK_VERSION, DeckParams, DeckSummary, FEA_CHECK_VERSION, FEA_INP, FEA_SUMMARY_JSON,
    FeaCheckParams, FeaSummary, Provenance, TAVR_INP, deck_stage, deck_stage_sized,
    fea_check_stage,
};
pub use template_deck::TemplateDeckParams;
