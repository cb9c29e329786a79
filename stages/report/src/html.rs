//! The page (maud templates: escaping is automatic, so study ids and error texts are safe).

use maud::{DOCTYPE, Markup, PreEscaped, html};

use crate::cycle::PatientCycle;
use crate::facts::{Fea, Level, StudyFacts, StudyStatus};
use crate::plots::Plot;
use crate::{Assets, CohortInput, ReportError, StageState};

const CSS: &str = r#"
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }
h1 { margin-bottom: 0.2em; } h2 { margin: 0 0 0.3em 0; }
.meta { color: #555; font-size: 0.9em; }
table { border-collapse: collapse; font-size: 0.85em; }
div.wide { overflow-x: auto; max-height: 70vh; }
th, td { border: 1px solid #ccc; padding: 3px 6px; text-align: right; white-space: nowrap; }
th { background: #eee; position: sticky; top: 0; }
table.sortable th { cursor: pointer; user-select: none; }
table.sortable th[data-dir=asc]::after { content: " ▲"; } table.sortable th[data-dir=desc]::after { content: " ▼"; }
td.l, th.l { text-align: left; }
td.problem { white-space: normal; max-width: 32em; text-align: left; }
.error, .bad { color: #b00000; } .warning { color: #a86200; } .info { color: #555; }
td.bad, td.error { background: #fde8e8; font-weight: 600; } td.ok { color: #137333; }
tr.flagged td:first-child { border-left: 4px solid #d00; }
.badge { font-size: 0.7em; padding: 2px 8px; border-radius: 8px; color: white; vertical-align: middle; }
.badge.done { background: #137333; } .badge.failed { background: #c00; } .badge.pending { background: #888; }
.plots img { border: 1px solid #ddd; margin: 4px; }
section.cycle { margin: 0.8em 0 1.6em 0; }
section.study { border: 1px solid #ccc; border-radius: 6px; padding: 0.8em 1em; margin: 1.2em 0; }
section.study.flagged { border: 2px solid #d00; background: #fff7f7; }
ul.flags { padding-left: 1.2em; } ul.flags li.error { font-weight: 600; }
.pics { display: flex; flex-wrap: wrap; gap: 8px; }
.pics figure { margin: 0; } .pics img { width: 260px; height: 260px; border: 1px solid #999; }
figcaption { font-size: 0.8em; text-align: center; }
.legend span { display: inline-block; margin-right: 1em; font-size: 0.85em; }
.legend i { display: inline-block; width: 1.2em; height: 0.5em; margin-right: 0.3em; vertical-align: middle; }
#broken-images { background: #c00; color: white; padding: 0.5em 1em; display: none; }
"#;

/// Table sorting (click a header; numbers by `data-v`) and the broken-image check.
const JS: &str = r#"
document.querySelectorAll('table.sortable th').forEach((th, col) => th.addEventListener('click', () => {
  const body = th.closest('table').tBodies[0];
  const dir = th.dataset.dir === 'asc' ? 'desc' : 'asc';
  th.closest('tr').querySelectorAll('th').forEach(h => delete h.dataset.dir);
  th.dataset.dir = dir;
  const key = r => { const c = r.cells[col]; const v = c.dataset.v !== undefined ? c.dataset.v : c.textContent.trim();
                     const n = parseFloat(v); return v === '' ? null : (isNaN(n) ? v : n); };
  const rows = [...body.rows];
  rows.sort((a, b) => { const x = key(a), y = key(b);
    if (x === null || y === null) return (x === null) - (y === null);   // blanks last either way
    const c = (typeof x === typeof y) ? (x < y ? -1 : x > y ? 1 : 0) : (typeof x === 'number' ? -1 : 1);
    return dir === 'asc' ? c : -c; });
  rows.forEach(r => body.appendChild(r));
}));
window.addEventListener('load', () => {
  const imgs = [...document.images];
  const broken = imgs.filter(i => i.complete && i.naturalWidth === 0);
  document.body.dataset.images = imgs.length;
  document.body.dataset.brokenImages = broken.length;
  document.body.dataset.pendingImages = imgs.filter(i => !i.complete).length;
  if (broken.length) {
    const b = document.getElementById('broken-images');
    b.textContent = broken.length + ' image(s) failed to load: ' + broken.map(i => i.getAttribute('src').slice(0, 80)).join(', ');
    b.style.display = 'block';
  }
});
"#;

/// Studies above which images load lazily (a big cohort would otherwise fetch every picture).
const LAZY_ABOVE: usize = 20;

fn num(v: Option<f64>, prec: usize) -> (String, String) {
    match v {
        Some(x) if x.is_finite() => (format!("{x:.prec$}"), format!("{x}")),
        _ => ("—".into(), String::new()),
    }
}

fn cell(v: Option<f64>, prec: usize, class: &str) -> Markup {
    let (text, key) = num(v, prec);
    html! { td class=(class) data-v=(key) { (text) } }
}

fn level_class(l: Level) -> &'static str {
    match l {
        Level::Error => "error",
        Level::Warning => "warning",
        Level::Info => "info",
    }
}

fn legend() -> Markup {
    let names = ["LV", "AORTA", "LEAFLET1", "LEAFLET2", "LEAFLET3", "CA"];
    html! {
        p.legend {
            "Contours, and the swatches at each picture's top left (left to right, components present): "
            @for n in names {
                @let c = tavr_export::component_colour(n).0;
                span { i style=(format!("background: rgb({},{},{})", c[0], c[1], c[2])) {} (n) }
            }
            (format!("Scale bar (bottom left): {} mm. ", tavr_export::SCALE_BAR_MM))
            "calcium: a short-axis slice at the height of the largest calcium piece. "
            "snapshot3d: the mesh seen face-on to the commissural plane, the heart in front of it cut away."
        }
    }
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        format!("{}…", s.chars().take(n).collect::<String>())
    }
}

fn row(input: &CohortInput, f: &StudyFacts) -> Markup {
    let red = f.flags.iter().filter(|g| g.level == Level::Error).count();
    let amber = f.flags.iter().filter(|g| g.level == Level::Warning).count();
    let problem = f
        .flags
        .iter()
        .find(|g| g.level == Level::Error)
        .map(|g| g.text.as_str())
        .unwrap_or("");
    let cd = f
        .chamfer
        .as_ref()
        .and_then(|c| c.as_ref().ok())
        .map(|c| c.mean_mm);
    let inv_class = if f.inverted.is_some_and(|n| n > 0) {
        "bad"
    } else {
        ""
    };
    let (fea_text, fea_class, fea_key) = match &f.fea {
        Fea::None => ("—", "", ""),
        Fea::Converged { .. } => ("converged", "ok", "1"),
        Fea::Failed => ("FAILED", "bad", "0"),
    };
    let status = f.status.as_str();
    html! {
        tr.(status).flagged[red > 0] {
            td.l { a href=(format!("#study-{}", f.id)) { (f.id) } }
            td.l.(status) { (status) }
            td data-v=(format!("{}", red * 1000 + amber)) class=(if red > 0 { "bad" } else { "" }) {
                @if red > 0 { (red) " ✖ " } @if amber > 0 { span.warning { (amber) " ⚠" } }
            }
            td.problem.error title=(problem) { (truncate(problem, 90)) }
            (cell(cd, 2, ""))
            (cell(f.min_scaled_jacobian, 3, if f.min_scaled_jacobian.is_some_and(|j| j <= 0.0) { "bad" } else { "" }))
            td class=(inv_class) data-v=(f.inverted.map(|n| n.to_string()).unwrap_or_default()) {
                (f.inverted.map(|n| n.to_string()).unwrap_or_else(|| "—".into()))
            }
            (cell(f.ca_volume_mm3, 1, ""))
            (cell(f.annulus_mm, 1, ""))
            td class=(fea_class) data-v=(fea_key) { (fea_text) }
            (cell(f.total_s, 2, ""))
            @for st in &input.stages {
                @let t = f.stages.iter().find(|(s, _, _)| s == st);
                @let class = match t.map(|(_, s, _)| s) { Some(StageState::Failed { .. }) => "bad", _ => "" };
                (cell(t.and_then(|(_, _, d)| *d), 2, class))
            }
        }
    }
}

fn state_text(s: &StageState) -> (&'static str, &'static str, &str) {
    match s {
        StageState::Done { .. } => ("done", "ok", ""),
        StageState::Failed { error } => ("FAILED", "error", error),
        StageState::Skipped { reason } => ("skipped", "warning", reason),
        StageState::Pending { reason } => ("pending", "info", reason),
    }
}

fn study_section(f: &StudyFacts, assets: &mut Assets, lazy: bool) -> Result<Markup, ReportError> {
    let mut pics = Vec::new();
    for (view, path) in &f.pictures {
        pics.push((
            view.clone(),
            assets.put_file(&format!("{}/{view}.png", f.id), path, "image/png")?,
        ));
    }
    let status = f.status.as_str();
    let chamfer = f.chamfer.as_ref().and_then(|c| c.as_ref().ok());
    let flagged = f.flags.iter().any(|g| g.level == Level::Error);
    Ok(html! {
        section.study.(status).flagged[flagged] id=(format!("study-{}", f.id)) {
            h2 { (f.id) " " span.badge.(status) { (status) } }
            p.meta { "CT: " code { (f.ct.display()) } }
            @if let Some(c) = chamfer {
                p.meta {
                    "Chamfer distance to truth: " b { (format!("{:.2} mm", c.mean_mm)) } " ("
                    @for (i, (n, d)) in c.per_component.iter().enumerate() { @if i > 0 { ", " } (n) " " (format!("{d:.2}")) }
                    "); Hausdorff " (format!("{:.2} mm", c.hausdorff_mm))
                }
            }
            @if f.flags.is_empty() { p.ok { "No flags." } } @else {
                ul.flags { @for g in &f.flags { li class=(level_class(g.level)) { (g.text) } } }
            }
            @if !pics.is_empty() {
                div.pics {
                    @for (view, src) in &pics {
                        figure {
                            a href=(src) { img src=(src) alt=(format!("{} {view}", f.id)) width="260" height="260" loading=[lazy.then_some("lazy")]; }
                            figcaption { (view) }
                        }
                    }
                }
            }
            @if !f.abaqus.is_empty() {
                table.abaqus {
                    thead { tr { th.l { "Abaqus analysis" } @for (_, label) in crate::abaqus::METRICS { th { (label.trim_start_matches("Abaqus: ")) } } } }
                    tbody {
                        @for j in &f.abaqus {
                            tr {
                                td.l { @if j.variant.is_empty() { "deck" } @else { (j.variant) } }
                                @for v in &j.values { td { (num(*v, 3).0) } }
                            }
                        }
                    }
                }
            }
            @if let Some(m) = &f.viewer_mesh {
                p.meta { "Viewer mesh (component ids, quality per cell): " code { (m.display()) } }
            }
            table {
                thead { tr { th.l { "stage" } th.l { "status" } th { "time (s)" } th.l { "detail" } } }
                tbody {
                    @for (stage, state, t) in &f.stages {
                        @let (text, class, detail) = state_text(state);
                        tr {
                            td.l { (stage) } td.l.(class) { (text) }
                            td { (num(*t, 2).0) }
                            td.problem.error[class == "error"] { (detail) }
                        }
                    }
                }
            }
        }
    })
}

/// The cardiac-cycle section: per patient, the annulus plot, the link to the ParaView series
/// and the phases' figures.
fn cycles_section(cycles: &[PatientCycle]) -> Markup {
    let f = |v: Option<f64>, p: usize| v.map_or("—".to_owned(), |v| format!("{v:.p$}"));
    html! {
        h2 { "Cardiac cycle" }
        p.meta {
            "Patients scanned at several phases (cohort " code { "patient:" } " and " code { "phase:" } "). "
            "Diameter: the annulus qc measures (circumcircle of the hinges); area: the aortic lumen's cross-section in that plane; "
            "displacement: each node's move from the first phase (the series' point array " code { (crate::cycle::DISPLACEMENT) } ")."
        }
        @for c in cycles {
            section.cycle id=(format!("cycle-{}", c.patient)) {
                h3 { "patient " (c.patient) ": " (c.phases.len()) " phases" }
                @match &c.pvd {
                    Some((href, _)) => p { "ParaView time series: " a href=(href) { (c.patient) ".pvd" } " (open it in ParaView; time = phase in % of R-R)" },
                    None => p.warning { "no ParaView time series" },
                }
                @if !c.problems.is_empty() {
                    ul.flags { @for pr in &c.problems { li.warning { (pr) } } }
                }
                div.plots { img src=(c.plot) alt=(format!("annulus over the cycle, {}", c.patient)) width="520" height="420"; }
                table {
                    thead { tr { th { "phase (%)" } th.l { "study" } th { "annulus (mm)" } th { "area (mm²)" } th { "mean disp. (mm)" } th { "max disp. (mm)" } } }
                    tbody { @for p in &c.phases { tr {
                        td { (p.percent) } td.l { a href=(format!("#study-{}", p.study)) { (p.study) } }
                        td { (f(p.diameter_mm, 2)) } td { (f(p.area_mm2, 1)) }
                        td { (f(p.displacement_mm.map(|d| d.0), 2)) } td { (f(p.displacement_mm.map(|d| d.1), 2)) }
                    } } }
                }
            }
        }
    }
}

/// The whole page as HTML text.
pub fn page(
    input: &CohortInput,
    facts: &[StudyFacts],
    plots: &[Plot],
    cycles: &[PatientCycle],
    assets: &mut Assets,
    embed: bool,
) -> Result<String, ReportError> {
    let lazy = !embed && facts.len() > LAZY_ABOVE;
    let mut sections = Vec::with_capacity(facts.len());
    for f in facts {
        sections.push(study_section(f, assets, lazy)?);
    }
    let n = |s: StudyStatus| facts.iter().filter(|f| f.status == s).count();
    let flagged = facts.iter().filter(|f| f.is_flagged()).count();
    let red = facts
        .iter()
        .filter(|f| f.flags.iter().any(|g| g.level == Level::Error))
        .count();
    let with_truth = facts.iter().filter(|f| f.chamfer.is_some()).count();
    let markup = html! {
        (DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                title { "QC report: " (input.cohort) }
                style { (PreEscaped(CSS)) }
            }
            body {
                div #broken-images {}
                h1 { "QC report: " (input.cohort) }
                p.meta {
                    (facts.len()) " studies: " (n(StudyStatus::Done)) " done, "
                    span.error { (n(StudyStatus::Failed)) " failed" } ", " (n(StudyStatus::Pending)) " pending; "
                    span.error { (flagged) " flagged" } " (" (red) " ✖, " (flagged - red) " ⚠ only)"
                    @if let Some(run) = &input.run { " · run " code.run { (run) } }
                    " · generated " (input.generated) " · work dir " code { (input.work_dir.display()) }
                }
                @for note in &input.notes { p.info { "note: " (note) } }
                h2 { "Cohort" }
                p.meta {
                    "Click a header to sort. CD: mean symmetric Chamfer distance of the predicted heart mesh to the ground truth "
                    "(studies with a truth mesh: " (with_truth) "). min |Jac|, inverted: scaled Jacobian of the heart mesh (qc). "
                    "Times: the attempt that made each stage's current state (blank: cached from a run not recorded, or not run)."
                }
                div.wide { table.sortable #cohort {
                    thead { tr {
                        th.l { "study" } th.l { "status" } th { "flags" } th.l { "problem" } th { "CD (mm)" } th { "min |Jac|" }
                        th { "inverted" } th { "Ca (mm³)" } th { "annulus (mm)" } th { "fea_check" } th { "total (s)" }
                        @for st in &input.stages { th { (st) " (s)" } }
                    } }
                    tbody { @for f in facts { (row(input, f)) } }
                } }
                h2 { "Plots" }
                div.plots {
                    @for p in plots { img src=(p.src) alt=(p.title) title=(p.title) width=(p.width) height=(p.height); }
                }
                @if !cycles.is_empty() { (cycles_section(cycles)) }
                h2 { "Studies" }
                (legend())
                @for s in &sections { (s) }
                script { (PreEscaped(JS)) }
            }
        }
    };
    Ok(markup.into_string())
}
