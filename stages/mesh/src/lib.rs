//! Volumetric mesh core of the TAVR pipeline.
//!
//! - [`element`]: element kinds (C3D4, C3D5, C3D6, C3D8), Abaqus node order, outward faces,
//!   tet splits.
//! - [`mesh`]: the [`Mesh`] model (nodes in RAS mm, typed elements, components, sets) with
//!   surfaces, thickness directions, hex→tet split and connectivity.
//! - [`quality`]: Verdict-compatible quality metrics (scaled Jacobian, skew, volume,
//!   thickness) per element and summarised per component.
//! - [`inp`]: Abaqus `.inp` writer and strict reader for flat decks.
//! - [`inp_text`]: the ≤ 20-character number, id and data-line formatter of every deck writer
//!   ([`inp::tokens`], also at this path).
//! - [`vtu`]: VTK `.vtu` writer and reader (via vtkio) with quality cell data.
//! - [`error_class`]: [`ErrorClass`], the failure classes every stage error's `class()` gives.
//! - [`vec3`]: `[f64; 3]` arithmetic (sub, dot, cross, …) for every crate that does geometry.
//!
//! All file writes are atomic (temporary file in the same directory, fsync, rename).

pub mod element;
pub mod error_class;
pub mod fsutil;
pub mod inp;
pub mod mesh;
pub mod quality;
pub mod vec3;
pub mod vtu;

pub use element::{Element, ElementKind, FaceNodes};
pub use error_class::ErrorClass;
pub use inp::tokens as inp_text;
pub use mesh::{Component, ComponentKind, Mesh, bbox, hex_thickness};
