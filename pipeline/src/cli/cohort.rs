//! `pipeline cohort import DIR --out cohort.yaml [--phases best|all|<percent>]`: a cohort
//! file from a DICOM tree, one study per patient (or per phase), the CTA series chosen by the
//! rules of COHORT.md ("Listing and importing a DICOM tree"), each choice explained in YAML
//! comments. The series facts come from `tavr_volume::dicom::survey`.

use std::cmp::Ordering;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Subcommand;
use tavr_volume::dicom::phase::{self, format_percent};
use tavr_volume::dicom::survey::SeriesSummary;

use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;

#[derive(Debug, Subcommand)]
pub enum CohortCmd {
    /// Write a cohort file from a DICOM tree: one study per patient with its CTA series
    /// chosen by documented rules (shown as comments in the file), or one per phase.
    Import(ImportArgs),
}

#[derive(Debug, Clone, clap::Args)]
pub struct ImportArgs {
    /// The DICOM tree (patients' folders, searched recursively).
    pub dir: PathBuf,
    /// The cohort file to write (refused if it exists, unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// `best`: one study per patient; `all`: one study per cardiac phase of the patient's
    /// chosen study (`<patient>-p75`); a percentage: one study per patient at that phase.
    #[arg(long, default_value = "best")]
    pub phases: Phases,
    /// Study ids: `patient` (the PatientID, made a valid id) or `index` (`p001`, `p002`, …
    /// in PatientID order, for pseudonymous ids; no PatientID is written into the file).
    #[arg(long, default_value = "patient")]
    pub ids: IdMode,
    /// `cohort:` name (default: the tree's folder name).
    #[arg(long)]
    pub name: Option<String>,
    /// `work_dir:` as written (relative to the cohort file).
    #[arg(long, default_value = "work")]
    pub work_dir: PathBuf,
    /// `template:` bundle to write (none: the cohort runs the stages that need no template).
    #[arg(long)]
    pub template: Option<PathBuf>,
    /// Overwrite `--out`.
    #[arg(long)]
    pub force: bool,
}

/// `--phases`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phases {
    Best,
    All,
    Percent(f64),
}

impl std::str::FromStr for Phases {
    type Err = String;
    fn from_str(s: &str) -> Result<Phases, String> {
        match s {
            "best" => Ok(Phases::Best),
            "all" => Ok(Phases::All),
            _ => match s.trim_end_matches('%').trim().parse::<f64>() {
                Ok(p) if phase::plausible(p) => Ok(Phases::Percent(p)),
                _ => Err(format!(
                    "`{s}`: expected `best`, `all` or a percentage of the R-R interval (0–100)"
                )),
            },
        }
    }
}

/// `--ids`.
#[derive(Debug, Clone, Copy, PartialEq, clap::ValueEnum)]
pub enum IdMode {
    Patient,
    Index,
}

pub fn run(cmd: CohortCmd) -> anyhow::Result<u8> {
    match cmd {
        CohortCmd::Import(args) => import(&args),
    }
}

// ---- the rules (COHORT.md, "Listing and importing a DICOM tree") ----

/// Words in a SeriesDescription that say "contrast-enhanced" (rule 3), lower case.
const CONTRAST_WORDS: &[&str] = &["cta", "angio", "arterial", "contrast", "c+", "tavi", "tavr"];
/// Words that say "not contrast-enhanced" (rule 3), lower case.
const NON_CONTRAST_WORDS: &[&str] = &[
    "calcium",
    "cascore",
    "ca score",
    "ca-score",
    "casc",
    "non-con",
    "noncon",
    "non con",
    "native",
    "w/o",
    "without contrast",
];
/// Descriptions of localizer images (rule 2), lower case.
const LOCALIZER_WORDS: &[&str] = &[
    "scout",
    "topogram",
    "localizer",
    "localiser",
    "surview",
    "scanogram",
];
/// The preferred phase window (rule 6), percent of the R-R interval: mid-diastole, where the
/// heart moves least at usual heart rates (e.g. Horii et al., Acad Radiol 2011, for
/// dual-source CT below 70 bpm).
const PREFERRED_PHASE: (f64, f64) = (70.0, 80.0);
const PREFERRED_CENTRE: f64 = 75.0;

fn contains_any(text: &str, words: &'static [&'static str]) -> Option<&'static str> {
    let t = text.to_ascii_lowercase();
    words.iter().copied().find(|w| t.contains(w))
}

/// Contrast evidence (rule 3): 1 with ContrastBolusAgent or a contrast word, −1 with a
/// non-contrast word, else 0; and the reason.
fn contrast(s: &SeriesSummary) -> (i32, String) {
    if let Some(w) = contains_any(&s.series_description, NON_CONTRAST_WORDS) {
        return (
            -1,
            format!("description says {w:?} (not contrast-enhanced)"),
        );
    }
    if !s.contrast_agent.is_empty() {
        return (
            1,
            format!(
                "ContrastBolusAgent (0018,0010) {:?}",
                clean(&s.contrast_agent)
            ),
        );
    }
    if let Some(w) = contains_any(&s.series_description, CONTRAST_WORDS) {
        return (1, format!("description says {w:?}"));
    }
    (0, "no contrast information".to_owned())
}

/// Slice thickness for rule 4: SliceThickness (0018,0050), else the slice step.
fn thickness(s: &SeriesSummary) -> Option<f64> {
    s.slice_thickness_mm.or(s.slice_step_mm)
}

fn in_window(p: f64) -> bool {
    (PREFERRED_PHASE.0..=PREFERRED_PHASE.1).contains(&p)
}

/// Why a candidate is not one (rules 1–2), if it is not.
fn excluded(s: &SeriesSummary) -> Option<String> {
    if s.modality != "CT" {
        return Some(format!("not CT (Modality {:?})", s.modality));
    }
    if s.is_localizer() {
        return Some("a localizer (ImageType LOCALIZER)".to_owned());
    }
    if let Some(w) = contains_any(&s.series_description, LOCALIZER_WORDS) {
        return Some(format!("a localizer (description says {w:?})"));
    }
    if let Some(p) = s.problems.first() {
        return Some(format!("would be refused: {}", clean(p)));
    }
    None
}

/// Compares two candidates by rules 3–7: `Less` means `a` is better.
fn rank(a: &SeriesSummary, b: &SeriesSummary) -> (Ordering, &'static str) {
    let thick = |s: &SeriesSummary| thickness(s).map_or(i64::MAX, |t| (t * 100.0).round() as i64);
    let phase_key = |s: &SeriesSummary| match s.phase {
        Some(p) => (
            !in_window(p.percent),
            ((p.percent - PREFERRED_CENTRE).abs() * 100.0).round() as i64,
        ),
        None => (true, i64::MAX),
    };
    let steps: [(Ordering, &'static str); 5] = [
        (contrast(b).0.cmp(&contrast(a).0), "contrast evidence"),
        (thick(a).cmp(&thick(b)), "thinner slices"),
        (b.slices.cmp(&a.slices), "more slices"),
        (
            phase_key(a).cmp(&phase_key(b)),
            "phase nearer 75 % (70–80 % preferred)",
        ),
        (
            (a.series_number.unwrap_or(i64::MAX), &a.series_instance_uid)
                .cmp(&(b.series_number.unwrap_or(i64::MAX), &b.series_instance_uid)),
            "lower SeriesNumber",
        ),
    ];
    steps
        .into_iter()
        .find(|(o, _)| *o != Ordering::Equal)
        .unwrap_or((Ordering::Equal, "identical"))
}

fn best<'a>(c: &[&'a SeriesSummary]) -> Option<&'a SeriesSummary> {
    c.iter().copied().min_by(|a, b| rank(a, b).0)
}

/// Text safe inside a one-line YAML comment.
fn clean(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect()
}

/// `series 4 "CTA 75%" (UID)`.
fn name(s: &SeriesSummary) -> String {
    format!(
        "series {} {:?} ({})",
        s.series_number
            .map_or_else(|| "-".to_owned(), |n| n.to_string()),
        clean(&s.series_description),
        s.series_instance_uid
    )
}

/// The facts a choice rests on: `phase 75 %, 0.6 mm, 300 slices, ContrastBolusAgent …`.
fn facts(s: &SeriesSummary) -> String {
    let mut v = Vec::new();
    if let Some(p) = s.phase {
        v.push(format!(
            "phase {} % (from {})",
            format_percent(p.percent),
            p.source.tag()
        ));
    }
    if let Some(t) = thickness(s) {
        v.push(format!("{t:.2} mm slices"));
    }
    v.push(format!("{} slices", s.slices));
    v.push(contrast(s).1);
    v.join(", ")
}

/// A valid, unique study id from a patient id (`validate_study_id`'s rules).
fn study_id(raw: &str, suffix: &str, used: &mut BTreeSet<String>) -> String {
    let mut id: String = raw
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect();
    while id.contains("..") {
        id = id.replace("..", "_");
    }
    let id = id.trim_start_matches(['.', '-']);
    let mut id: String = id.chars().take(64 - suffix.len() - 4).collect();
    if id.is_empty() {
        id = "patient".to_owned();
    }
    let base = format!("{id}{suffix}");
    let mut out = base.clone();
    let mut n = 2;
    while used.contains(&out) || crate::cohort::validate_study_id(&out).is_err() {
        out = format!("{base}-{n}");
        n += 1;
    }
    used.insert(out.clone());
    out
}

/// `ct` relative to the cohort file's folder when inside it, else absolute.
fn ct_path(ct: &Path, cohort_dir: &Path) -> PathBuf {
    match ct.strip_prefix(cohort_dir) {
        Ok(rel) if rel.as_os_str().is_empty() => PathBuf::from("."),
        Ok(rel) => rel.to_owned(),
        Err(_) => ct.to_owned(),
    }
}

fn yaml_str(s: &str) -> String {
    serde_json::to_string(s).unwrap_or_else(|_| "\"\"".to_owned())
}

struct Chosen<'a> {
    id: String,
    series: &'a SeriesSummary,
    phase: Option<f64>,
    why: String,
}

/// One patient's studies and the comment lines that explain them.
fn choose<'a>(
    series: &[&'a SeriesSummary],
    phases: Phases,
    id_base: &str,
    used: &mut BTreeSet<String>,
) -> (Vec<Chosen<'a>>, Vec<String>) {
    let mut notes = Vec::new();
    let mut candidates = Vec::new();
    for s in series {
        match excluded(s) {
            Some(why) => notes.push(format!("skipped: {}: {why}", name(s))),
            None => candidates.push(*s),
        }
    }
    if let Phases::Percent(p) = phases {
        let (at, off): (Vec<&SeriesSummary>, Vec<&SeriesSummary>) = candidates
            .iter()
            .partition(|s| s.phase.is_some_and(|q| phase::matches(q.percent, p)));
        for s in off {
            notes.push(format!(
                "skipped: {}: not at phase {} % (--phases)",
                name(s),
                format_percent(p)
            ));
        }
        candidates = at;
    }
    let Some(top) = best(&candidates) else {
        notes.push("no study: no series qualifies".to_owned());
        return (Vec::new(), notes);
    };
    // One study (StudyInstanceUID) per patient: the best series' study.
    let (same, other): (Vec<&SeriesSummary>, Vec<&SeriesSummary>) = candidates
        .iter()
        .partition(|s| s.study_instance_uid == top.study_instance_uid);
    for s in other {
        notes.push(format!(
            "skipped: {}: another study ({} {:?}) than the chosen series'",
            name(s),
            s.study_date,
            clean(&s.study_description)
        ));
    }
    let top_contrast = contrast(top).0;
    let mut chosen = Vec::new();
    let explain = |c: &SeriesSummary, pool: &[&SeriesSummary], notes: &mut Vec<String>| {
        for s in pool {
            if std::ptr::eq(*s, c) {
                continue;
            }
            notes.push(format!(
                "skipped: {}: lost to the chosen series on {}",
                name(s),
                rank(c, s).1
            ));
        }
    };
    let with_phase: Vec<&SeriesSummary> =
        same.iter().copied().filter(|s| s.phase.is_some()).collect();
    if phases == Phases::All && !with_phase.is_empty() {
        // One study per phase, among the series as contrast-enhanced as the best one.
        let mut by_phase: BTreeMap<i64, Vec<&SeriesSummary>> = BTreeMap::new();
        for s in &same {
            match s.phase {
                Some(_) if contrast(s).0 < top_contrast => notes.push(format!(
                    "skipped: {}: less contrast evidence than the chosen series ({})",
                    name(s),
                    contrast(s).1
                )),
                Some(p) => by_phase
                    .entry((p.percent * 100.0).round() as i64)
                    .or_default()
                    .push(s),
                None => notes.push(format!(
                    "skipped: {}: no cardiac phase (--phases all lists phases)",
                    name(s)
                )),
            }
        }
        for pool in by_phase.values() {
            let Some(c) = best(pool) else { continue };
            let p = c.phase.map(|p| p.percent);
            let label = format_percent(p.unwrap_or_default());
            let why = if pool.len() > 1 {
                format!("best of {} series at this phase: {}", pool.len(), facts(c))
            } else {
                facts(c)
            };
            explain(c, pool, &mut notes);
            chosen.push(Chosen {
                id: study_id(id_base, &format!("-p{label}"), used),
                series: c,
                phase: p,
                why,
            });
        }
    } else {
        if phases == Phases::All {
            notes
                .push("no series has a cardiac phase: one study, as with --phases best".to_owned());
        }
        let why = match same.len() {
            1 => format!("the only candidate: {}", facts(top)),
            n => format!("best of {n} candidates: {}", facts(top)),
        };
        explain(top, &same, &mut notes);
        chosen.push(Chosen {
            id: study_id(id_base, "", used),
            series: top,
            phase: top.phase.map(|p| p.percent),
            why,
        });
    }
    (chosen, notes)
}

fn import(args: &ImportArgs) -> anyhow::Result<u8> {
    if args.out.exists() && !args.force {
        return Err(ExpectedError::Invalid(format!(
            "`{}` exists (hint: --force overwrites it)",
            args.out.display()
        ))
        .into());
    }
    let dir = std::fs::canonicalize(&args.dir)
        .map_err(|e| ExpectedError::Invalid(format!("`{}`: {e}", args.dir.display())))?;
    let survey = super::dicom::survey_dir(&dir)?;
    let out_parent = args
        .out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(out_parent)
        .with_context(|| format!("creating `{}`", out_parent.display()))?;
    let cohort_dir =
        std::fs::canonicalize(out_parent).with_context(|| format!("`{}`", out_parent.display()))?;

    let mut patients: BTreeMap<String, Vec<&SeriesSummary>> = BTreeMap::new();
    for s in &survey.series {
        let key = if !s.patient_id.is_empty() {
            s.patient_id.clone()
        } else if !s.patient_name.is_empty() {
            s.patient_name.clone()
        } else {
            String::new()
        };
        patients.entry(key).or_default().push(s);
    }
    let phases_arg = match args.phases {
        Phases::Best => "best".to_owned(),
        Phases::All => "all".to_owned(),
        Phases::Percent(p) => format_percent(p),
    };
    let cohort_name = args.name.clone().unwrap_or_else(|| {
        dir.file_name()
            .map_or_else(|| "dicom".to_owned(), |n| n.to_string_lossy().into_owned())
    });
    let mut y = String::new();
    y.push_str(&format!(
        "# Written by `pipeline cohort import {} --phases {phases_arg}` (pipeline {}).\n\
         # Series choice rules: pipeline/COHORT.md, \"Listing and importing a DICOM tree\".\n",
        clean(&dir.display().to_string()),
        env!("CARGO_PKG_VERSION")
    ));
    y.push_str(&format!("cohort: {}\n", yaml_str(&cohort_name)));
    y.push_str(&format!(
        "work_dir: {}\n",
        yaml_str(&args.work_dir.display().to_string())
    ));
    if let Some(t) = &args.template {
        let t = std::fs::canonicalize(t).unwrap_or_else(|_| t.clone());
        y.push_str(&format!(
            "template: {}\n",
            yaml_str(&ct_path(&t, &cohort_dir).display().to_string())
        ));
    }
    y.push_str("studies:\n");
    let mut used = BTreeSet::new();
    // `patient:` names (study-id rules, unique: two PatientIDs that clean to the same name
    // must not merge into one cardiac cycle).
    let mut used_patients = BTreeSet::new();
    let (mut studies, mut skipped_patients) = (0usize, 0usize);
    for (index, (patient, series)) in patients.iter().enumerate() {
        let id_base = match args.ids {
            IdMode::Patient if !patient.is_empty() => patient.clone(),
            _ => format!("p{:03}", index + 1),
        };
        let (chosen, notes) = choose(series, args.phases, &id_base, &mut used);
        y.push('\n');
        let who = match args.ids {
            IdMode::Patient if patient.is_empty() => "(no PatientID or PatientName)".to_owned(),
            IdMode::Patient => clean(patient),
            IdMode::Index => format!("#{}", index + 1),
        };
        y.push_str(&format!("  # patient {who}: {} series\n", series.len()));
        if let Some(c) = chosen.first() {
            y.push_str(&format!(
                "  # study {} ({} {:?})\n",
                c.series.study_instance_uid,
                c.series.study_date,
                clean(&c.series.study_description)
            ));
        } else {
            skipped_patients += 1;
        }
        for c in &chosen {
            y.push_str(&format!(
                "  # {}: chosen {}: {}\n",
                c.id,
                name(c.series),
                c.why
            ));
        }
        for n in &notes {
            y.push_str(&format!("  # {n}\n"));
        }
        // `--phases all`: the phases of one patient, which the report joins into a cycle.
        let patient_name = (args.phases == Phases::All && chosen.iter().any(|c| c.phase.is_some()))
            .then(|| study_id(&id_base, "", &mut used_patients));
        for c in &chosen {
            studies += 1;
            y.push_str(&format!("  - id: {}\n", c.id));
            if let (Some(p), Some(_)) = (&patient_name, c.phase) {
                y.push_str(&format!("    patient: {}\n", yaml_str(p)));
            }
            y.push_str(&format!(
                "    ct: {}\n",
                yaml_str(&ct_path(&c.series.dir, &cohort_dir).display().to_string())
            ));
            y.push_str(&format!(
                "    series: {}\n",
                yaml_str(&c.series.series_instance_uid)
            ));
            if let Some(p) = c.phase {
                y.push_str(&format!("    phase: {}\n", format_percent(p)));
            }
        }
    }
    if studies == 0 {
        return Err(ExpectedError::Invalid(format!(
            "`{}`: no patient has a series to import ({} series found; `pipeline dicom ls` shows why)",
            dir.display(),
            survey.series.len()
        ))
        .into());
    }
    // The file must parse as a cohort (ids, fields): check before writing it.
    let out_abs = cohort_dir.join(args.out.file_name().unwrap_or_default());
    crate::cohort::parse(&y, &out_abs, crate::stages::registry())
        .map_err(|e| anyhow::anyhow!("the generated cohort does not parse (a bug): {e}"))?;
    std::fs::write(&args.out, &y).with_context(|| format!("writing `{}`", args.out.display()))?;
    eprintln!(
        "wrote `{}`: {studies} stud{} from {} patient(s){}",
        args.out.display(),
        if studies == 1 { "y" } else { "ies" },
        patients.len() - skipped_patients,
        if skipped_patients > 0 {
            format!(", {skipped_patients} patient(s) without a usable series (see the comments)")
        } else {
            String::new()
        }
    );
    Ok(PipelineExitCode::OK)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn study_ids_are_valid_and_unique() {
        let mut used = BTreeSet::new();
        assert_eq!(study_id("P001", "", &mut used), "P001");
        assert_eq!(study_id("P001", "", &mut used), "P001-2");
        assert_eq!(study_id("P001", "-p75", &mut used), "P001-p75");
        assert_eq!(study_id("B 002/x", "", &mut used), "B_002_x");
        assert_eq!(study_id("..-a..b", "", &mut used), "_-a_b");
        assert_eq!(study_id("-.x", "", &mut used), "x");
        assert_eq!(study_id("Müller^Hans", "", &mut used), "M_ller_Hans");
        assert_eq!(study_id("", "", &mut used), "patient");
        let long = study_id(&"x".repeat(200), "-p72.5", &mut used);
        assert!(long.len() <= 64 && long.ends_with("-p72.5"), "{long}");
        for id in &used {
            assert!(crate::cohort::validate_study_id(id).is_ok(), "{id}");
        }
    }

    #[test]
    fn phases_argument() {
        assert_eq!("best".parse::<Phases>(), Ok(Phases::Best));
        assert_eq!("all".parse::<Phases>(), Ok(Phases::All));
        assert_eq!("75%".parse::<Phases>(), Ok(Phases::Percent(75.0)));
        assert!("120".parse::<Phases>().is_err());
        assert!("most".parse::<Phases>().is_err());
    }
}
