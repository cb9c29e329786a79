//! The heart template: the procedural default ([`procedural`]) and template bundles
//! ([`bundle`]: manifest, mesh, landmarks, digests).
//!
//! A bundle is a folder; its digest enters every cache key that uses it, so changing any file of
//! a bundle re-runs every stage that used it.

pub mod procedural;

pub mod bundle;

pub use procedural::{Anatomy, Grid, Landmarks, Placement, Pose, Resolution, Template};
