//! `pipeline dicom ls DIR [--json]`: what a DICOM tree holds, one row per series, from the
//! headers (`tavr_volume::dicom::survey`; no pixel data is decoded).

use std::path::PathBuf;

use clap::Subcommand;
use tavr_volume::dicom::phase::format_percent;
use tavr_volume::dicom::survey::{self, SeriesSummary, Survey};

use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;

#[derive(Debug, Subcommand)]
pub enum DicomCmd {
    /// List the series of a DICOM tree: patient, study, series number and description, cardiac
    /// phase, slices, spacing, orientation, tilt, transfer syntax, modality, and what reading
    /// it as a study's `ct:` would refuse (headers only).
    Ls {
        /// A folder of DICOM files (searched recursively, as a study's `ct:` is).
        dir: PathBuf,
        /// One JSON document on stdout instead of the table (fields: COHORT.md, "Listing
        /// and importing a DICOM tree").
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: DicomCmd) -> anyhow::Result<u8> {
    match cmd {
        DicomCmd::Ls { dir, json } => {
            let s = survey_dir(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&to_json(&s))?);
            } else {
                print!("{}", table(&s));
            }
            Ok(PipelineExitCode::OK)
        }
    }
}

/// The survey of `dir`, or the reason it cannot be walked (exit 96).
pub fn survey_dir(dir: &std::path::Path) -> anyhow::Result<Survey> {
    survey::survey(dir, &tavr_volume::ReadOptions::default())
        .map_err(|e| ExpectedError::Invalid(crate::stages::chain(&e)).into())
}

/// The survey as JSON: every [`SeriesSummary`] field, plus `readable` and the transfer
/// syntaxes' names.
pub fn to_json(s: &Survey) -> serde_json::Value {
    let mut v = serde_json::to_value(s).unwrap_or_default();
    if let Some(list) = v.get_mut("series").and_then(|x| x.as_array_mut()) {
        for (row, series) in list.iter_mut().zip(&s.series) {
            row["readable"] = serde_json::Value::Bool(series.readable());
            row["transfer_syntax_names"] = series
                .transfer_syntaxes
                .iter()
                .map(|u| survey::transfer_syntax_name(u))
                .collect();
        }
    }
    v
}

/// A short label for a transfer syntax UID (PS3.5 Annex A and PS3.6 Annex A names,
/// abbreviated), else the UID.
fn ts_label(uid: &str) -> String {
    match uid {
        "1.2.840.10008.1.2" => "implicit LE",
        "1.2.840.10008.1.2.1" => "explicit LE",
        "1.2.840.10008.1.2.1.99" => "deflate",
        "1.2.840.10008.1.2.2" => "explicit BE",
        "1.2.840.10008.1.2.5" => "RLE",
        "1.2.840.10008.1.2.4.50" => "JPEG baseline",
        "1.2.840.10008.1.2.4.51" => "JPEG extended",
        "1.2.840.10008.1.2.4.57" => "JPEG lossless",
        "1.2.840.10008.1.2.4.70" => "JPEG lossless SV1",
        "1.2.840.10008.1.2.4.80" => "JPEG-LS lossless",
        "1.2.840.10008.1.2.4.81" => "JPEG-LS near-lossless",
        "1.2.840.10008.1.2.4.90" => "JPEG 2000 lossless",
        "1.2.840.10008.1.2.4.91" => "JPEG 2000",
        other => other,
    }
    .to_owned()
}

fn mm(v: Option<f64>) -> String {
    v.map_or_else(
        || "-".to_owned(),
        |x| {
            format!("{x:.3}")
                .trim_end_matches('0')
                .trim_end_matches('.')
                .to_owned()
        },
    )
}

/// One table row's cells.
fn row(s: &SeriesSummary) -> Vec<String> {
    let patient = match (s.patient_id.is_empty(), s.patient_name.is_empty()) {
        (false, false) => format!("{} ({})", s.patient_id, s.patient_name),
        (false, true) => s.patient_id.clone(),
        (true, false) => format!("({})", s.patient_name),
        (true, true) => "-".to_owned(),
    };
    let study = [s.study_date.as_str(), s.study_description.as_str()]
        .iter()
        .filter(|t| !t.is_empty())
        .copied()
        .collect::<Vec<_>>()
        .join(" ");
    let spacing = match s.pixel_spacing_mm {
        Some([r, c]) => format!("{}×{}", mm(Some(c)), mm(Some(r))),
        None => "-".to_owned(),
    };
    let tilt = match (s.tilt_deg, s.gantry_detector_tilt_deg) {
        (Some(t), _) if t.abs() >= 0.005 => format!("{t:.2}°"),
        (Some(_), Some(g)) if g.abs() >= 0.005 => format!("0° (header {g:.2}°)"),
        (Some(_), _) => "0°".to_owned(),
        (None, Some(g)) => format!("header {g:.2}°"),
        (None, None) => "-".to_owned(),
    };
    vec![
        patient,
        if study.is_empty() {
            "-".to_owned()
        } else {
            study
        },
        s.series_number
            .map_or_else(|| "-".to_owned(), |n| n.to_string()),
        if s.series_description.is_empty() {
            "-".to_owned()
        } else {
            s.series_description.clone()
        },
        s.phase.map_or_else(
            || "-".to_owned(),
            |p| format!("{} %", format_percent(p.percent)),
        ),
        s.slices.to_string(),
        spacing,
        mm(s.slice_step_mm),
        s.orientation.clone().map_or_else(
            || "-".to_owned(),
            |o| format!("{o} {}", s.plane.as_deref().unwrap_or("")),
        ),
        tilt,
        s.transfer_syntaxes
            .iter()
            .map(|u| ts_label(u))
            .collect::<Vec<_>>()
            .join(", "),
        if s.modality.is_empty() {
            "-".to_owned()
        } else {
            s.modality.clone()
        },
        if s.readable() {
            "ok".to_owned()
        } else {
            format!("{} problem(s)", s.problems.len())
        },
    ]
}

/// The table: a header, one row per series, each series' problems and notes indented below
/// it, then the unreadable files.
pub fn table(s: &Survey) -> String {
    let head: Vec<String> = [
        "PATIENT",
        "STUDY",
        "SERIES",
        "DESCRIPTION",
        "PHASE",
        "SLICES",
        "PIXEL MM",
        "STEP MM",
        "ORIENT",
        "TILT",
        "TRANSFER SYNTAX",
        "MOD",
        "STATUS",
    ]
    .iter()
    .map(|h| (*h).to_owned())
    .collect();
    let rows: Vec<Vec<String>> = s.series.iter().map(row).collect();
    let mut width = vec![0usize; head.len()];
    for r in std::iter::once(&head).chain(&rows) {
        for (w, c) in width.iter_mut().zip(r) {
            *w = (*w).max(c.chars().count());
        }
    }
    let line = |r: &[String]| {
        let mut out = String::new();
        for (k, (c, w)) in r.iter().zip(&width).enumerate() {
            out.push_str(c);
            if k + 1 < r.len() {
                out.extend(std::iter::repeat_n(' ', w - c.chars().count() + 2));
            }
        }
        out.push('\n');
        out
    };
    let mut out = line(&head);
    for (r, series) in rows.iter().zip(&s.series) {
        out.push_str(&line(r));
        out.push_str(&format!(
            "    SeriesInstanceUID {}  in `{}`\n",
            if series.series_instance_uid.is_empty() {
                "(none)"
            } else {
                &series.series_instance_uid
            },
            series.dir.display()
        ));
        for p in &series.problems {
            out.push_str(&format!("    ✖ {p}\n"));
        }
        for n in &series.notes {
            out.push_str(&format!("    note: {n}\n"));
        }
    }
    for u in &s.unreadable {
        out.push_str(&format!("✖ unreadable: {}\n", u.problem));
    }
    out.push_str(&format!(
        "{} series ({} readable CT), {} unreadable file(s) in `{}`\n",
        s.series.len(),
        s.series
            .iter()
            .filter(|x| x.readable() && x.modality == "CT")
            .count(),
        s.unreadable.len(),
        s.dir.display()
    ));
    out
}
