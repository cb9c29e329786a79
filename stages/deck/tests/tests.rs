//! Integration tests of tavr-deck (one binary, ripgrep's layout).

/// Shared fixtures: bundles, phantom patients, calcification patches.
mod util;

/// The CalculiX check on the coarse template and phantom patients, and its failure modes.
mod fea_check;

/// The committed template decks are reproducible and tamper-evident.
mod template_deck;

/// The deck stage on a phantom cohort (correspondence, counts, placement, meshio, ccx).
mod deck;

/// The strict keyword check against the Abaqus Keywords Reference.
mod keywords;

/// Deck-injection tests: hostile names, numbers and ids.
mod injection;

/// The Abaqus metric code of `workflows/abaqus/` on hand-built cases and a CalculiX frame check.
mod abaqus_metrics;
