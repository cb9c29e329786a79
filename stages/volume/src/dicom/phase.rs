//! The cardiac phase of a CT slice: where in the R-R interval an ECG-gated reconstruction
//! was made, in percent (0 % and 100 % are R waves).
//!
//! Sources, in this order (the first that gives a value in 0–100 wins):
//! 1. NominalPercentageOfCardiacPhase (0020,9241) (FL; the standard attribute, defined in
//!    PS3.3's Cardiac Synchronization functional group macro, C.7.6.16.2), read from the top
//!    level of the data set, where classic single-frame CT images carry it when they do. In
//!    enhanced multi-frame CT it sits inside each frame's CardiacSynchronizationSequence
//!    (0018,9118) (or the shared one), which is read first (`super::enhanced`).
//! 2. A percentage written in SeriesDescription (0008,103E), then in ImageComments
//!    (0020,4000): exactly one number from 0 to 100 directly followed by `%` (a space
//!    between is allowed), e.g. `"Cardiac 75%"`, `"CTA 0.6 Bv36 75 %"`. Reconstructions of
//!    several phases are commonly told apart by such free text; it is a heuristic on
//!    standard text attributes, not a vendor field. Text with two different percentages
//!    (`"70% - 80%"`) gives no phase.
//!
//! Not read: vendors' private cardiac tags (e.g. GE's `GEMS_CT_CARDIAC_001` group, Philips'
//! and Canon's private groups). Their element numbers and meanings could not be checked
//! against a vendor's conformance statement here, so they are left out rather than guessed;
//! such a series shows no phase in `pipeline dicom ls` unless it has one of the fields above.
//! TriggerTime (0018,1060) is in milliseconds after the R wave and needs the heart rate to
//! become a percentage, so it is not used either.

use serde::{Deserialize, Serialize};

/// Two phases within this many percentage points are the same phase (`phase: 75` matches a
/// series at 75 % and at 75.4 %; reconstructions are usually 5 or 10 points apart).
pub const PHASE_TOLERANCE: f64 = 0.5;

/// Where a slice's phase came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseSource {
    /// NominalPercentageOfCardiacPhase (0020,9241).
    NominalPercentage,
    /// A percentage in SeriesDescription (0008,103E).
    SeriesDescription,
    /// A percentage in ImageComments (0020,4000).
    ImageComments,
}

impl PhaseSource {
    /// The attribute's name and tag.
    pub fn tag(self) -> &'static str {
        match self {
            PhaseSource::NominalPercentage => "NominalPercentageOfCardiacPhase (0020,9241)",
            PhaseSource::SeriesDescription => "SeriesDescription (0008,103E)",
            PhaseSource::ImageComments => "ImageComments (0020,4000)",
        }
    }
}

/// A slice's cardiac phase.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Phase {
    /// Percent of the R-R interval, 0–100.
    pub percent: f64,
    pub source: PhaseSource,
}

/// Whether a series at `have` % is the phase `want` % asks for.
pub fn matches(have: f64, want: f64) -> bool {
    (have - want).abs() <= PHASE_TOLERANCE
}

/// A plausible phase value (finite, 0–100).
pub fn plausible(p: f64) -> bool {
    p.is_finite() && (0.0..=100.0).contains(&p)
}

/// The one percentage in `text` (rule 2 of the module docs), if exactly one value occurs.
pub fn percent_in_text(text: &str) -> Option<f64> {
    let b = text.as_bytes();
    let mut found: Option<f64> = None;
    let mut i = 0;
    while i < b.len() {
        if b[i].is_ascii_digit() && (i == 0 || !(b[i - 1].is_ascii_digit() || b[i - 1] == b'.')) {
            let start = i;
            while i < b.len() && (b[i].is_ascii_digit() || b[i] == b'.') {
                i += 1;
            }
            let num = &text[start..i];
            let mut j = i;
            while j < b.len() && b[j] == b' ' {
                j += 1;
            }
            if j < b.len()
                && b[j] == b'%'
                && let Ok(v) = num.parse::<f64>()
                && plausible(v)
            {
                match found {
                    Some(f) if f != v => return None,
                    _ => found = Some(v),
                }
            }
            continue;
        }
        i += 1;
    }
    found
}

/// The phase from the three sources (module docs), given their values as read.
pub fn phase_of(nominal: Option<f64>, description: &str, comments: Option<&str>) -> Option<Phase> {
    if let Some(p) = nominal.filter(|&p| plausible(p)) {
        return Some(Phase {
            percent: p,
            source: PhaseSource::NominalPercentage,
        });
    }
    if let Some(p) = percent_in_text(description) {
        return Some(Phase {
            percent: p,
            source: PhaseSource::SeriesDescription,
        });
    }
    comments.and_then(percent_in_text).map(|p| Phase {
        percent: p,
        source: PhaseSource::ImageComments,
    })
}

/// `75`, `72.5`: a phase as people write it.
pub fn format_percent(p: f64) -> String {
    if p.fract() == 0.0 {
        format!("{p:.0}")
    } else {
        let s = format!("{p:.2}");
        s.trim_end_matches('0').trim_end_matches('.').to_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentages_in_text() {
        assert_eq!(percent_in_text("Cardiac 75%"), Some(75.0));
        assert_eq!(percent_in_text("CTA 0.6 Bv36 72.5 %"), Some(72.5));
        assert_eq!(percent_in_text("75% BestDiast 75%"), Some(75.0));
        assert_eq!(percent_in_text("70% - 80%"), None);
        assert_eq!(percent_in_text("CTA 0.6 Bv36"), None);
        assert_eq!(percent_in_text("150%"), None);
        assert_eq!(percent_in_text("v1.75%"), Some(1.75));
        assert_eq!(percent_in_text(""), None);
    }

    #[test]
    fn sources_in_order() {
        let p = phase_of(Some(40.0), "75%", Some("80%")).expect("phase");
        assert_eq!(
            (p.percent, p.source),
            (40.0, PhaseSource::NominalPercentage)
        );
        let p = phase_of(Some(400.0), "75%", None).expect("phase");
        assert_eq!(
            (p.percent, p.source),
            (75.0, PhaseSource::SeriesDescription)
        );
        let p = phase_of(None, "CTA", Some("Phase 80 %")).expect("phase");
        assert_eq!((p.percent, p.source), (80.0, PhaseSource::ImageComments));
        assert_eq!(phase_of(None, "CTA", None), None);
        assert!(matches(75.4, 75.0) && !matches(76.0, 75.0));
        assert_eq!(format_percent(75.0), "75");
        assert_eq!(format_percent(72.5), "72.5");
    }
}
