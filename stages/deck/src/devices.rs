//! The device library (`fea_templates/devices/*.yaml`, compiled into the crate so a device
//! change is a source change and re-runs the deck stage) and the choice of a size for a study.
//!
//! A family is one frame design in several nominal sizes, each chosen for a range of annulus
//! diameters (the maker's sizing chart; cited in each YAML file). Every size of a family has
//! the same frame mesh connectivity (the frame is the parametric [`crate::stent`] frame with
//! the nominal outer diameter), so one template deck serves the whole family and the deck stage
//! only places the chosen size's nodes (and the crimper's) and sets its crimp travel.

use serde::{Deserialize, Serialize};

use crate::error::DeckError;
use crate::stent::StentParams;

/// The families shipped in `fea_templates/devices/` (file name, text).
pub const LIBRARY: &[(&str, &str)] = &[(
    "self-expanding-diamond.yaml",
    include_str!("../../../fea_templates/devices/self-expanding-diamond.yaml"),
)];

/// blake3 of the library's files (names and texts, in order). The deck stage's cache key does
/// not read the library: change this together with the deck stage's `VERSION`
/// (pipeline/src/stages/deck.rs) when a device file changes.
pub const LIBRARY_DIGEST: &str = "7c1af981923d0fa2cfc2d774b0d35da447700b1313880c74a70c1564bb759d0f";

/// Digest of [`LIBRARY`] as [`LIBRARY_DIGEST`] records it.
pub fn library_digest() -> String {
    let mut h = blake3::Hasher::new();
    for (name, text) in LIBRARY {
        h.update(name.as_bytes());
        h.update(&[0]);
        h.update(text.as_bytes());
        h.update(&[0]);
    }
    h.finalize().to_hex().to_string()
}

/// The family a deck uses unless the cohort names another.
pub const DEFAULT_FAMILY: &str = "self-expanding-diamond";

/// One size of a family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Size {
    /// Nominal (stress-free) outer diameter of the frame (mm).
    pub size_mm: f64,
    /// Annulus diameters the size is for, inclusive (mm).
    pub annulus_mm: [f64; 2],
}

/// A device family (`fea_templates/devices/<family>.yaml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Family {
    pub family: String,
    /// What the annulus ranges are in (e.g. the perimeter-derived diameter).
    pub sizing_measure: String,
    /// Ascending sizes with ascending, non-overlapping ranges (touching ends allowed).
    pub sizes: Vec<Size>,
}

/// The device a cohort asks for (`stages: deck: device:`); all fields optional.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceChoice {
    /// Family name (default [`DEFAULT_FAMILY`]).
    pub family: Option<String>,
    /// A fixed size (mm) of the family; without it the size is chosen from the annulus.
    pub size_mm: Option<f64>,
    /// Sizes up (positive) or down (negative) in the family from the size chosen from the
    /// annulus (a study variant's `device_size: +1`); 0, the default, is that size. Refused
    /// with a fixed `size_mm`, and when the family has no such size. Left out of the
    /// serialised params when 0, so the params (and cache keys) without it are unchanged.
    #[serde(skip_serializing_if = "is_zero")]
    pub size_step: i32,
}

fn is_zero(v: &i32) -> bool {
    *v == 0
}

impl DeviceChoice {
    /// That the family is in the library and holds the fixed size, if one is asked for: what
    /// `pipeline validate` checks before any study runs.
    pub fn check(&self) -> Result<(), DeckError> {
        let fam = family(self.family.as_deref().unwrap_or(DEFAULT_FAMILY))?;
        self.check_step()?;
        match self.size_mm {
            Some(want) if !fam.sizes.iter().any(|s| (s.size_mm - want).abs() < 1e-9) => {
                Err(DeckError::Param {
                    field: "device",
                    reason: format!(
                        "family `{}` has no {want} mm size (it has: {})",
                        fam.family,
                        fam.sizes
                            .iter()
                            .map(|s| format!("{} mm", s.size_mm))
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                })
            }
            _ => Ok(()),
        }
    }
}

impl DeviceChoice {
    /// A `size_step` counts from the annulus's size, so it cannot go with a fixed `size_mm`.
    fn check_step(&self) -> Result<(), DeckError> {
        if self.size_step != 0 && self.size_mm.is_some() {
            return Err(DeckError::Param {
                field: "device",
                reason: format!(
                    "`size_step` ({:+}) counts from the size chosen from the annulus, but `size_mm` fixes the size; give one",
                    self.size_step
                ),
            });
        }
        Ok(())
    }
}

/// The device a deck was made with, and why (recorded in `deck.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChosenDevice {
    pub family: String,
    pub size_mm: f64,
    pub annulus_range_mm: [f64; 2],
    /// The annulus diameter the choice was made from (mm) and what it is.
    pub annulus_diameter_mm: f64,
    pub sizing_measure: String,
    /// Whether the annulus is within the chosen size's range.
    pub in_range: bool,
    /// `"cohort"` (the cohort named the size), `"annulus"` (chosen from it) or
    /// `"annulus_step"` (`size_step` sizes up or down from the annulus's size).
    pub chosen_by: String,
    /// One sentence: why this size.
    pub reason: String,
}

impl Family {
    /// Checks the family is usable: sizes ascending, ranges ascending and ordered.
    fn check(&self, file: &str) -> Result<(), DeckError> {
        let bad = |reason: String| DeckError::Param {
            field: "device",
            reason: format!("{file}: {reason}"),
        };
        if self.sizes.is_empty() {
            return Err(bad("no sizes".into()));
        }
        for (k, s) in self.sizes.iter().enumerate() {
            let [lo, hi] = s.annulus_mm;
            if !(s.size_mm.is_finite() && s.size_mm > 0.0 && lo.is_finite() && lo < hi) {
                return Err(bad(format!("size {k} is not a size with a range")));
            }
            if k > 0 {
                let p = &self.sizes[k - 1];
                if p.size_mm >= s.size_mm || p.annulus_mm[1] > lo {
                    return Err(bad(format!("size {k} does not follow size {}", k - 1)));
                }
            }
        }
        Ok(())
    }

    /// The frame parameters of a size: the family's frame with the size's outer diameter.
    pub fn stent(&self, base: &StentParams, size_mm: f64) -> StentParams {
        StentParams {
            outer_diameter_mm: size_mm,
            ..base.clone()
        }
    }
}

/// Loads a family of the library by name.
pub fn family(name: &str) -> Result<Family, DeckError> {
    let (file, text) = LIBRARY
        .iter()
        .find(|(f, _)| f.strip_suffix(".yaml") == Some(name))
        .ok_or_else(|| DeckError::Param {
            field: "device",
            reason: format!(
                "no device family `{name}` (the library has: {})",
                LIBRARY
                    .iter()
                    .map(|(f, _)| f.trim_end_matches(".yaml"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })?;
    let fam: Family = serde_yaml_ng::from_str(text).map_err(|e| DeckError::Param {
        field: "device",
        reason: format!("{file}: {e}"),
    })?;
    fam.check(file)?;
    Ok(fam)
}

/// The size `step` sizes up (positive) or down from `from` in `fam`, or an error naming what
/// the family has.
fn stepped<'f>(fam: &'f Family, from: &Size, step: i32) -> Result<&'f Size, DeckError> {
    let at = fam
        .sizes
        .iter()
        .position(|s| s.size_mm == from.size_mm)
        .unwrap_or(0);
    i64::try_from(at)
        .ok()
        .and_then(|at| usize::try_from(at + i64::from(step)).ok())
        .and_then(|k| fam.sizes.get(k))
        .ok_or_else(|| DeckError::Param {
            field: "device",
            reason: format!(
                "{step:+} size(s) from the {} mm size chosen from the annulus: family `{}` has no such size (it has: {})",
                from.size_mm,
                fam.family,
                fam.sizes
                    .iter()
                    .map(|s| format!("{} mm", s.size_mm))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })
}

/// Chooses the size for an annulus of `annulus_mm` (or takes the cohort's): the smallest size
/// whose range contains the annulus (where two ranges touch, the smaller size); outside every
/// range, the nearest size, with `in_range: false`. A `size_step` then moves that many sizes
/// up or down (`chosen_by: "annulus_step"`).
pub fn choose(choice: &DeviceChoice, annulus_mm: f64) -> Result<ChosenDevice, DeckError> {
    choice.check_step()?;
    let fam = family(choice.family.as_deref().unwrap_or(DEFAULT_FAMILY))?;
    if !annulus_mm.is_finite() {
        return Err(DeckError::Param {
            field: "annulus_diameter_mm",
            reason: format!("{annulus_mm} is not a diameter"),
        });
    }
    let inside = |s: &Size| (s.annulus_mm[0]..=s.annulus_mm[1]).contains(&annulus_mm);
    let (size, chosen_by, reason) = match choice.size_mm {
        Some(want) => {
            let s = fam
                .sizes
                .iter()
                .find(|s| (s.size_mm - want).abs() < 1e-9)
                .ok_or_else(|| DeckError::Param {
                    field: "device",
                    reason: format!("family `{}` has no {want} mm size", fam.family),
                })?;
            (
                s,
                "cohort",
                format!("the cohort asks for the {want} mm size"),
            )
        }
        None => match fam.sizes.iter().find(|s| inside(s)) {
            Some(s) => (
                s,
                "annulus",
                format!(
                    "annulus {annulus_mm:.2} mm is within the {} mm size's {}-{} mm",
                    s.size_mm, s.annulus_mm[0], s.annulus_mm[1]
                ),
            ),
            None => {
                let dist = |s: &Size| {
                    (s.annulus_mm[0] - annulus_mm)
                        .max(annulus_mm - s.annulus_mm[1])
                        .max(0.0)
                };
                let s = fam
                    .sizes
                    .iter()
                    .min_by(|a, b| dist(a).total_cmp(&dist(b)))
                    .unwrap_or(&fam.sizes[0]);
                (
                    s,
                    "annulus",
                    format!(
                        "annulus {annulus_mm:.2} mm is outside every size's range; nearest: {} mm ({}-{} mm)",
                        s.size_mm, s.annulus_mm[0], s.annulus_mm[1]
                    ),
                )
            }
        },
    };
    let (size, chosen_by, reason) = match choice.size_step {
        0 => (size, chosen_by, reason),
        step => (
            stepped(&fam, size, step)?,
            "annulus_step",
            format!("{reason}; {step:+} size(s) from it"),
        ),
    };
    Ok(ChosenDevice {
        family: fam.family.clone(),
        size_mm: size.size_mm,
        annulus_range_mm: size.annulus_mm,
        annulus_diameter_mm: annulus_mm,
        sizing_measure: fam.sizing_measure.clone(),
        in_range: inside(size),
        chosen_by: chosen_by.into(),
        reason,
    })
}
