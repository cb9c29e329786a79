//! The cardiac cycle of a patient scanned at several phases (issue 26, 4D output): per
//! patient a ParaView time series and a plot of the annulus over the R-R interval.
//!
//! A cohort from `pipeline cohort import --phases all` has one study per phase
//! (`<patient>-p<percent>`), each with `patient:` and `phase:` (pipeline/COHORT.md). For each
//! patient with two or more phases whose heart mesh is done, this writes into the page's files
//! folder `cycle/<patient>/`:
//!
//! - `<patient>.pvd`, a VTK collection file (the `Collection` XML type of "VTK File Formats",
//!   VTK User's Guide, Kitware) listing one `DataSet` per phase with `timestep` = the phase in
//!   percent of the R-R interval, which ParaView (and VTK's `vtkXMLCollectionReader`) opens
//!   as one time series;
//! - `<study>.vtu` per phase: its heart mesh with the point array `displacement` (mm, RAS), the
//!   node's move from the first phase listed. That difference only means something because
//!   every phase's mesh has the template's connectivity; a phase whose node count or element
//!   list differs from the first's is refused (no series, the reason on the page).
//!
//! and a plot (`annulus.svg`) of, per phase, the annulus diameter `qc` measured (circumcircle
//! of the hinges, `qc.json` `annulus`) and the annulus area: the aortic lumen's cross-section
//! in that circle's plane, from the heart mesh (rays from the circle's centre at every degree
//! in the plane to the nearest crossing of the aortic wall's surface; the polygon's area).
//!
//! **Why here and not in `export`:** `export` is a per-study stage that writes only into its own
//! output directory, and its cache key covers one study's inputs; a time series joins several
//! studies' outputs, so it belongs to the cohort-level report, which already reads every
//! study's stage outputs and writes files beside its page. With `--embed` (one file) the
//! plot is in the page and the series is not written.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use tavr_mesh::Mesh;
use tavr_mesh::vec3::{cross, dot, sub};

use crate::{Assets, CohortInput, ReportError, StudyInput};

/// One phase of a patient's cycle.
#[derive(Debug, Clone)]
pub struct CyclePhase {
    pub study: String,
    /// Percent of the R-R interval.
    pub percent: f64,
    /// `qc.json` `annulus.diameter_mm`.
    pub diameter_mm: Option<f64>,
    /// Lumen cross-section in the annulus plane (mm²).
    pub area_mm2: Option<f64>,
    /// Mean and largest node displacement from the first phase (mm).
    pub displacement_mm: Option<(f64, f64)>,
}

/// One patient's cycle, as the page shows it.
#[derive(Debug, Clone)]
pub struct PatientCycle {
    pub patient: String,
    /// In phase order.
    pub phases: Vec<CyclePhase>,
    /// `src` of the annulus plot.
    pub plot: String,
    /// `href` of the `.pvd` and its path on disk, when written.
    pub pvd: Option<(String, PathBuf)>,
    /// Why no series was written, or which phases it leaves out.
    pub problems: Vec<String>,
}

/// Displacement array name in the series' `.vtu` files.
pub const DISPLACEMENT: &str = "displacement";

/// The annulus circle of a `qc.json`: centre, unit normal, diameter.
fn qc_annulus(dir: &Path) -> Option<([f64; 3], [f64; 3], f64)> {
    let bytes = std::fs::read(dir.join("qc.json")).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    let a = &v["annulus"];
    let vec3 = |x: &serde_json::Value| -> Option<[f64; 3]> {
        let arr = x.as_array()?;
        Some([
            arr.first()?.as_f64()?,
            arr.get(1)?.as_f64()?,
            arr.get(2)?.as_f64()?,
        ])
    };
    Some((
        vec3(&a["centre"])?,
        vec3(&a["normal"])?,
        a["diameter_mm"].as_f64()?,
    ))
}

/// Area (mm²) of the lumen of component `AORTA` in the plane through `centre` with unit
/// `normal`: the polygon of the nearest wall crossings of 360 in-plane rays from `centre`;
/// `None` when a ray meets no wall (the plane misses the root).
pub fn lumen_area_mm2(mesh: &Mesh, centre: [f64; 3], normal: [f64; 3]) -> Option<f64> {
    let comp = mesh.component_index("AORTA")?;
    let segs = tavr_export::slice::plane_contour(mesh, Some(comp), centre, normal);
    // In-plane orthonormal axes.
    let helper = if normal[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let e1 = {
        let c = cross(normal, helper);
        let l = dot(c, c).sqrt();
        c.map(|v| v / l)
    };
    let e2 = cross(normal, e1);
    let flat: Vec<[[f64; 2]; 2]> = segs
        .iter()
        .map(|s| {
            s.map(|p| {
                let d = sub(p, centre);
                [dot(d, e1), dot(d, e2)]
            })
        })
        .collect();
    const RAYS: usize = 360;
    let dtheta = std::f64::consts::TAU / RAYS as f64;
    let mut area = 0.0;
    for k in 0..RAYS {
        let (s, c) = (k as f64 * dtheta).sin_cos();
        let mut best = f64::INFINITY;
        for seg in &flat {
            let (a, b) = (seg[0], seg[1]);
            // a + u (b − a) = t (c, s), t > 0, 0 ≤ u ≤ 1.
            let d = [b[0] - a[0], b[1] - a[1]];
            let den = d[0] * s - d[1] * c;
            if den.abs() < 1e-12 {
                continue;
            }
            let u = (a[1] * c - a[0] * s) / den;
            if !(0.0..=1.0).contains(&u) {
                continue;
            }
            let t = (a[0] + u * d[0]) * c + (a[1] + u * d[1]) * s;
            if t > 0.0 {
                best = best.min(t);
            }
        }
        if !best.is_finite() {
            return None;
        }
        // The triangle between this ray and the next at the same radius: ½ r² sin Δθ.
        area += 0.5 * best * best * dtheta.sin();
    }
    Some(area)
}

/// The `.pvd` text listing `(timestep, file)` pairs.
fn pvd_text(sets: &[(f64, String)]) -> String {
    let mut s = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  <Collection>\n",
    );
    for (t, f) in sets {
        // File names are study ids: letters, digits, `-`, `_`, `.` (no markup to escape).
        s.push_str(&format!(
            "    <DataSet timestep=\"{t}\" group=\"\" part=\"0\" file=\"{f}\"/>\n"
        ));
    }
    s.push_str("  </Collection>\n</VTKFile>\n");
    s
}

/// The patients of `input` with two or more phases, each with its studies in phase order
/// (patients in the order of their first study).
fn patients(input: &CohortInput) -> Vec<(String, Vec<&StudyInput>)> {
    let mut order: Vec<String> = Vec::new();
    let mut by: BTreeMap<String, Vec<&StudyInput>> = BTreeMap::new();
    for s in &input.studies {
        if let (Some(p), Some(_)) = (&s.patient, s.phase) {
            if !by.contains_key(p) {
                order.push(p.clone());
            }
            by.entry(p.clone()).or_default().push(s);
        }
    }
    order
        .into_iter()
        .filter_map(|p| {
            let mut v = by.remove(&p)?;
            v.sort_by(|a, b| a.phase.unwrap_or(0.0).total_cmp(&b.phase.unwrap_or(0.0)));
            (v.len() >= 2).then_some((p, v))
        })
        .collect()
}

/// One phase's heart mesh, annulus and area.
struct Loaded {
    phase: CyclePhase,
    mesh: Option<Mesh>,
}

fn load(s: &StudyInput, problems: &mut Vec<String>) -> Loaded {
    let percent = s.phase.unwrap_or(0.0);
    let ann = s.done_dir("qc").and_then(qc_annulus);
    let mesh = match s.done_dir("heart") {
        None => {
            problems.push(format!(
                "{} ({percent} %): no heart mesh (the heart stage is not done)",
                s.id
            ));
            None
        }
        Some(d) => match tavr_mesh::vtu::read_vtu(&d.join("heart.vtu")) {
            Ok(m) => Some(m),
            Err(e) => {
                problems.push(format!("{} ({percent} %): {e}", s.id));
                None
            }
        },
    };
    let area_mm2 = match (&mesh, ann) {
        (Some(m), Some((c, n, _))) => lumen_area_mm2(m, c, n),
        _ => None,
    };
    Loaded {
        phase: CyclePhase {
            study: s.id.clone(),
            percent,
            diameter_mm: ann.map(|a| a.2),
            area_mm2,
            displacement_mm: None,
        },
        mesh,
    }
}

/// Writes the series of one patient into `dir`; `Err` says why it was refused.
fn write_series(
    patient: &str,
    loaded: &mut [Loaded],
    dir: &Path,
) -> Result<Result<PathBuf, String>, ReportError> {
    let with_mesh: Vec<usize> = (0..loaded.len())
        .filter(|&i| loaded[i].mesh.is_some())
        .collect();
    if with_mesh.len() < 2 {
        return Ok(Err(format!(
            "no time series: {} of {} phases have a heart mesh",
            with_mesh.len(),
            loaded.len()
        )));
    }
    let first = with_mesh[0];
    let (first_nodes, first_elements, first_id) = {
        let m = loaded[first]
            .mesh
            .as_ref()
            .map_or((Vec::new(), Vec::new()), |m| {
                (m.nodes.clone(), m.elements.clone())
            });
        (m.0, m.1, loaded[first].phase.study.clone())
    };
    for &i in &with_mesh[1..] {
        let Some(m) = loaded[i].mesh.as_ref() else {
            continue;
        };
        if m.nodes.len() != first_nodes.len() || m.elements != first_elements {
            return Ok(Err(format!(
                "no time series: {}'s heart mesh ({} nodes, {} elements) does not have the connectivity of {}'s ({} nodes, {} elements); node displacements need the same nodes and elements in every phase",
                loaded[i].phase.study,
                m.nodes.len(),
                m.elements.len(),
                first_id,
                first_nodes.len(),
                first_elements.len()
            )));
        }
    }
    std::fs::create_dir_all(dir).map_err(|err| ReportError::Write {
        path: dir.to_path_buf(),
        err,
    })?;
    let mut sets = Vec::new();
    for &i in &with_mesh {
        let l = &mut loaded[i];
        let Some(m) = l.mesh.as_ref() else { continue };
        let disp: Vec<[f64; 3]> = m
            .nodes
            .iter()
            .zip(&first_nodes)
            .map(|(p, q)| sub(*p, *q))
            .collect();
        let mags: Vec<f64> = disp.iter().map(|d| dot(*d, *d).sqrt()).collect();
        let mean = mags.iter().sum::<f64>() / mags.len().max(1) as f64;
        let max = mags.iter().copied().fold(0.0, f64::max);
        l.phase.displacement_mm = Some((mean, max));
        let name = format!("{}.vtu", l.phase.study);
        let path = dir.join(&name);
        tavr_mesh::vtu::write_vtu_with(m, &path, &[], &[(DISPLACEMENT, &disp)]).map_err(|err| {
            ReportError::WriteMesh {
                path: path.clone(),
                err,
            }
        })?;
        sets.push((l.phase.percent, name));
    }
    let pvd = dir.join(format!("{patient}.pvd"));
    crate::write_file(&pvd, pvd_text(&sets).as_bytes())?;
    Ok(Ok(pvd))
}

/// Annulus diameter and area over the cycle as SVG text (two panels).
pub fn annulus_svg(patient: &str, phases: &[CyclePhase]) -> Result<String, String> {
    const W: u32 = 520;
    const H: u32 = 420;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (W, H)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let panels = root.split_evenly((2, 1));
        type Get = fn(&CyclePhase) -> Option<f64>;
        let series: [(&str, &str, Get); 2] = [
            ("annulus diameter (mm, qc)", "mm", |p| p.diameter_mm),
            ("annulus area (mm², lumen)", "mm²", |p| p.area_mm2),
        ];
        for (panel, (title, unit, get)) in panels.iter().zip(series) {
            let pts: Vec<(f64, f64)> = phases
                .iter()
                .filter_map(|p| get(p).filter(|v| v.is_finite()).map(|v| (p.percent, v)))
                .collect();
            let caption = format!("{patient}: {title}");
            if pts.is_empty() {
                panel
                    .draw(&Text::new(
                        format!("{caption}: no data"),
                        (20, (H / 4) as i32),
                        ("sans-serif", 15).into_font(),
                    ))
                    .map_err(|e| e.to_string())?;
                continue;
            }
            let lo = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
            let hi = pts.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
            let pad = ((hi - lo) * 0.15).max(0.01 * hi.abs()).max(1e-3);
            let mut chart = ChartBuilder::on(panel)
                .caption(caption, ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(32)
                .y_label_area_size(56)
                .build_cartesian_2d(0f64..100f64, (lo - pad)..(hi + pad))
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .light_line_style(WHITE)
                .x_desc("phase (% of R-R)")
                .y_desc(unit)
                .x_labels(11)
                .x_label_formatter(&|x| format!("{x:.0}"))
                .y_labels(5)
                .draw()
                .map_err(|e| e.to_string())?;
            let colour = RGBColor(70, 110, 180);
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), colour.stroke_width(2)))
                .map_err(|e| e.to_string())?;
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                .map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// Every patient's cycle: the series written under `<files>/cycle/<patient>/` (unless
/// embedding) and the plot placed through `assets`.
pub(crate) fn patient_cycles(
    input: &CohortInput,
    assets: &mut Assets,
) -> Result<Vec<PatientCycle>, ReportError> {
    let mut out = Vec::new();
    for (patient, studies) in patients(input) {
        let mut problems = Vec::new();
        let mut loaded: Vec<Loaded> = {
            use rayon::prelude::*;
            let per: Vec<(Loaded, Vec<String>)> = studies
                .par_iter()
                .map(|s| {
                    let mut p = Vec::new();
                    (load(s, &mut p), p)
                })
                .collect();
            per.into_iter()
                .map(|(l, p)| {
                    problems.extend(p);
                    l
                })
                .collect()
        };
        let rel = format!("cycle/{patient}");
        let pvd = match &assets.beside {
            None => {
                problems.push(
                    "no time series with --embed (the page is one file; without --embed the .pvd is written beside it)"
                        .to_owned(),
                );
                None
            }
            Some((dir, name)) => match write_series(&patient, &mut loaded, &dir.join(&rel))? {
                Ok(path) => Some((format!("{name}/{rel}/{patient}.pvd"), path)),
                Err(why) => {
                    problems.push(why);
                    None
                }
            },
        };
        let phases: Vec<CyclePhase> = loaded.into_iter().map(|l| l.phase).collect();
        let svg = annulus_svg(&patient, &phases).map_err(|message| ReportError::Plot {
            name: format!("{rel}/annulus.svg"),
            message,
        })?;
        let plot = assets.put_bytes(
            &format!("{rel}/annulus.svg"),
            svg.as_bytes(),
            "image/svg+xml",
        )?;
        out.push(PatientCycle {
            patient,
            phases,
            plot,
            pvd,
            problems,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::StageState;

    #[test]
    fn the_lumen_area_of_the_template_annulus_is_that_of_its_23_mm_ring() {
        // The coarse template: annulus plane z = 0 in the local frame, inner radius 11.5 mm.
        let t = tavr_template::procedural::build(tavr_template::Resolution::Coarse);
        let h = t.landmarks.hinges.map(|i| t.mesh.nodes[i as usize]);
        let n = cross(sub(h[1], h[0]), sub(h[2], h[0]));
        let l = dot(n, n).sqrt();
        let c = [0, 1, 2].map(|a| (h[0][a] + h[1][a] + h[2][a]) / 3.0);
        let area = lumen_area_mm2(&t.mesh, c, n.map(|v| v / l)).expect("area");
        let circle = std::f64::consts::PI * 11.5 * 11.5;
        eprintln!("lumen {area:.1} mm², circle {circle:.1} mm²");
        // The hinges lie on the 23 mm ring; the lumen between them is the mesh's faceted
        // wall, sampled at every degree: within 3 % of the ring's area (measured: +1 %).
        assert!((area / circle - 1.0).abs() < 0.03, "{area} vs {circle}");
    }

    /// A cohort of one patient at `meshes.len()` phases (0, 50, … %), each with its heart mesh
    /// and a `qc.json` whose annulus is the mesh's hinge circle.
    fn cohort(root: &Path, meshes: &[Mesh], hinges: [u32; 3]) -> CohortInput {
        let studies = meshes
            .iter()
            .enumerate()
            .map(|(k, m)| {
                let id = format!("P-p{}", 50 * k);
                let dir = root.join(&id);
                std::fs::create_dir_all(dir.join("heart")).expect("mkdir");
                std::fs::create_dir_all(dir.join("qc")).expect("mkdir");
                tavr_mesh::vtu::write_vtu(m, &dir.join("heart/heart.vtu"), &[]).expect("vtu");
                let h = hinges.map(|i| m.nodes[i as usize]);
                let n = cross(sub(h[1], h[0]), sub(h[2], h[0]));
                let l = dot(n, n).sqrt();
                let c = [0, 1, 2].map(|a| (h[0][a] + h[1][a] + h[2][a]) / 3.0);
                let qc = serde_json::json!({ "annulus": { "centre": c, "normal": n.map(|v| v / l), "diameter_mm": 23.0 + k as f64 } });
                std::fs::write(dir.join("qc/qc.json"), qc.to_string()).expect("qc");
                let done = |s: &str| crate::StageInput {
                    stage: s.into(),
                    state: StageState::Done { dir: dir.join(s) },
                    duration_s: None,
                };
                StudyInput {
                    id,
                    ct: root.join("ct"),
                    truth: None,
                    patient: Some("P".into()),
                    phase: Some(50.0 * k as f64),
                    stages: vec![done("heart"), done("qc")],
                }
            })
            .collect();
        CohortInput {
            cohort: "cycle".into(),
            generated: "2026-01-01T00:00:00Z".into(),
            run: None,
            work_dir: root.to_path_buf(),
            stages: vec!["heart".into(), "qc".into()],
            notes: vec![],
            studies,
        }
    }

    #[test]
    fn a_patient_s_phases_make_a_series_with_displacement_or_are_refused_with_the_reason() {
        let d = tempfile::tempdir().expect("tmp");
        let t = tavr_template::procedural::build(tavr_template::Resolution::Coarse);
        let mut moved = t.mesh.clone();
        moved.map_nodes(|p| [p[0] + 0.5, p[1], p[2]]);
        let input = cohort(
            &d.path().join("same"),
            &[t.mesh.clone(), moved],
            t.landmarks.hinges,
        );
        let out = d.path().join("run/report.html");
        let r =
            crate::write_report(&input, &out, &crate::ReportOptions::default()).expect("report");
        let (patient, pvd, problems) = &r.cycles[0];
        assert_eq!(patient, "P");
        assert!(problems.is_empty(), "{problems:?}");
        let pvd = pvd.as_ref().expect("a series");
        let text = std::fs::read_to_string(pvd).expect("pvd");
        assert!(
            text.contains(r#"timestep="50" group="" part="0" file="P-p50.vtu""#),
            "{text}"
        );
        let vtu = std::fs::read_to_string(pvd.with_file_name("P-p50.vtu")).expect("vtu");
        assert!(vtu.contains(r#"Name="displacement" NumberOfComponents="3""#));
        let html = std::fs::read_to_string(&out).expect("page");
        assert!(
            html.contains(r#"href="report_files/cycle/P/P.pvd""#),
            "the page links it"
        );
        assert!(html.contains(r#"src="report_files/cycle/P/annulus.svg""#));
        // Every node moved 0.5 mm: the table's mean and max displacement.
        assert!(html.contains("<td>0.50</td><td>0.50</td>"), "{html}");

        // A phase with other connectivity (one element dropped): refused, saying which.
        let mut other = t.mesh.clone();
        other.elements.pop();
        other.element_ids.pop();
        other.element_component.pop();
        let input = cohort(
            &d.path().join("other"),
            &[t.mesh.clone(), other],
            t.landmarks.hinges,
        );
        let r =
            crate::write_report(&input, &out, &crate::ReportOptions::default()).expect("report");
        let (_, pvd, problems) = &r.cycles[0];
        assert!(pvd.is_none());
        assert!(
            problems.iter().any(|p| p.contains("P-p50's heart mesh")
                && p.contains("does not have the connectivity of P-p0's")),
            "{problems:?}"
        );
        assert!(!d.path().join("run/report_files/cycle/P/P.pvd").exists());
        // Embedded: the plot is in the page, no series is written.
        let one = d.path().join("one.html");
        let opts = crate::ReportOptions {
            embed: true,
            ..Default::default()
        };
        let r = crate::write_report(&input, &one, &opts).expect("report");
        assert!(r.cycles[0].1.is_none() && r.files_dir.is_none());
        assert!(r.cycles[0].2.iter().any(|p| p.contains("--embed")));
    }

    #[test]
    fn pvd_lists_every_phase_with_its_timestep() {
        let t = pvd_text(&[(0.0, "P-p0.vtu".into()), (33.3, "P-p33.3.vtu".into())]);
        assert!(t.contains(r#"<VTKFile type="Collection""#));
        assert!(t.contains(r#"<DataSet timestep="0" group="" part="0" file="P-p0.vtu"/>"#));
        assert!(t.contains(r#"timestep="33.3""#));
    }
}
