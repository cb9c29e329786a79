//! Abaqus `.inp` writer and strict reader for **flat** decks (no `*PART` / `*INSTANCE`).
//!
//! # Writing
//! [`write_inp`] / [`to_inp_string`] emit `*HEADING`, `*NODE`, one
//! `*ELEMENT, TYPE=…, ELSET=<component>` block per component × element kind, then the extra
//! element sets (`*ELSET`) and node sets (`*NSET`), keeping [`Mesh::node_ids`] and
//! [`Mesh::element_ids`]. Component kinds (thin/bulk) travel in comment lines
//! (`** component <NAME> thin`), which solvers ignore and [`parse_inp`] reads back.
//!
//! Before writing, the writer enforces the limits of the Abaqus input syntax (Abaqus Analysis
//! User's Guide, "Input syntax rules": 7-bit ASCII, lines of at most 256 characters, names of at
//! most 80 characters starting with a letter, at most 16 entries per data line; "Node definition"
//! and "Element definition": ids positive, at most 999,999,999) plus our own stricter rules: set
//! names `[A-Za-z0-9_]` only (`-` is not allowed either) and unique after upper-casing (CalculiX
//! upper-cases names, so `lv` and `LV` would merge) across components, element sets and node sets;
//! ids unique; finite coordinates. It then re-parses its own output and compares it with the mesh.
//!
//! # Number format
//! Node lines are `id,x,y,z` with each coordinate at most 20 characters, from the shared
//! formatter [`tokens`]: the shortest text that reads back exactly whenever it fits in
//! 20 characters (always for 0.1 ≤ |x| < 10¹⁵), else the most digits that fit (≥ 13
//! significant digits, relative error ≤ [`tokens::MAX_REL_ERROR`] ≈ 5 · 10⁻¹³).
//! Abaqus allows at most 20 characters per number and ccx 2.20 reads no more. Coordinates must
//! be finite with |x| ≤ 10³⁰. The self-check and the tests assert these bounds.
//!
//! # Reading
//! [`parse_inp`] understands `*HEADING`, `*NODE` (optional `NSET=`), `*ELEMENT` (`TYPE=`
//! required, `ELSET=` optional, data continued over several lines when a line ends with a
//! comma), `*ELSET` / `*NSET` (ids, names of earlier sets, or `GENERATE` triples), `**` comments,
//! keywords and parameters in any case and with blanks. Every other keyword is skipped with its
//! data lines, so template decks with `*MATERIAL`, `*STEP`, … can be read for their mesh; all
//! keyword blocks are listed in [`InpDeck::blocks`] with their line ranges, so a caller can
//! later rewrite only the `*NODE` data lines of a template.
//!
//! Malformed input is an [`InpError::Parse`] naming the line and keyword, never a panic:
//! bad numbers or ids, wrong node counts, unknown node ids in elements or sets, duplicate node
//! or element ids (Abaqus would silently keep the last), unknown element types, and the
//! constructs a flat deck must not contain (`*INCLUDE`, `*PARAMETER`, `*PART`, `*INSTANCE`,
//! `*ASSEMBLY`). Sets must refer to nodes and elements defined above them.
//!
//! Elements of an `*ELEMENT` block without `ELSET=` go to the component
//! [`UNASSIGNED_COMPONENT`]. Integration variants (C3D8R, C3D8I, C3D4H, …) are read as their
//! node layout and written back as the plain type (C3D8, C3D4, …).
//!
//! # Files
//! - [`tokens`]: the lexical layer, imports nothing from the others: the syntax limits (ids,
//!   line and name lengths), names ([`validate_name`]), the number, id and data-line formatter of
//!   every deck writer (also at its older path `tavr_mesh::inp_text`), and the reader's line and
//!   token splitting;
//! - `error`: [`InpError`] and [`ParseProblem`];
//! - `read`: [`parse_inp`] and the file readers;
//! - `write`: [`to_inp_string`] and [`write_inp`], with the self-check (it re-reads its output
//!   with [`parse_inp`]).

mod error;
mod read;
pub mod tokens;
mod write;

#[cfg(test)]
mod tests;

pub use error::{InpError, ParseProblem};
pub use read::{InpDeck, KeywordBlock, UNASSIGNED_COMPONENT, parse_inp, read_inp, read_inp_deck};
pub use tokens::{MAX_ID, MAX_LINE, MAX_NAME, NameProblem, SET_ENTRIES_PER_LINE, validate_name};
pub use write::{to_inp_string, write_inp};
