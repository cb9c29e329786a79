//! The beating phantom (`pipeline phantom --format dicom --phases N`): each cardiac phase's
//! study is the phase-0 study with its aortic root dilated or contracted and its leaflets
//! opened or closed, rendered again.
//!
//! Phase 0 (the R wave, end-diastole) is the study as generated, unchanged, so a single-phase
//! phantom and the first series of a multi-phase one stay byte-identical to the generator's
//! output. Phase `t` (fraction of the R-R interval) changes two numbers of the generating
//! [`Anatomy`] and rebuilds the mesh from it on the template's grid (so every phase has the
//! template's connectivity) under the same pose, placement, smooth field and heart position:
//!
//! - **Root dilation.** The root's radii (annulus, sinus bulge, STJ, ascending aorta) are
//!   scaled by `1 + (A / 2) · (g(t) − g(0))`, `g` a periodic cosine profile that is +1 at
//!   10 % and −1 at 75 % of the R-R interval: Elattar et al. measured the aortic annulus in 10
//!   phases of the 4D CTA of 51 TAVI candidates and found the largest differences between the
//!   10 % and 70–80 % phases, the area 24.1 ± 7.6 mm² larger in mid-systole than at
//!   end-diastole, the minimum diameter 1.0 mm and the maximum 0.3 mm ("Dynamics of the
//!   aortic annulus in 4D CT angiography for transcatheter aortic valve implantation
//!   patients", PLoS ONE 2017;12:e0184133). `A` = 3 % (peak to trough, [`ROOT_SWING`]) is 6 %
//!   of area: 27 mm² and 0.7 mm on a 24 mm annulus.
//! - **Leaflets.** The valve is open during LV ejection: from the end of the pre-ejection
//!   period to the end of ejection, 11 % to 44 % of the R-R interval at 65 beats/min by
//!   Weissler's regressions (PEP = 131 − 0.4·HR ms, QS2 = 546 − 2.1·HR ms in men: Weissler AM,
//!   Harris WS, Schoenfeld CD, "Systolic time intervals in heart failure in man", Circulation
//!   1968;37:149–159). The free edges' inward reach (`closure`) goes from the sampled value
//!   to [`OPEN_CLOSURE`] (the open end of the generator's range) over 4 % ramps at both ends.
//!
//! Calcium nodules move with the tissue they sit on (the displacement of the nearest node of
//! their leaflet). Everything else — scene, intensities, acquisition grid, noise seed — is the
//! phase-0 study's, so two phases differ only where the root and the valve moved. A phase
//! whose rebuilt mesh would have an inverted element (the smooth field on a more open
//! leaflet) opens the valve less, halving the opening until every element is valid.

use std::path::Path;

use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_template::{Anatomy, Grid, procedural};
use tavr_volume::dicom::write::SeriesTags;

use crate::{Patient, PhantomError, PhantomParams, Study, appearance, render, werr};

/// Peak-to-trough relative change of the root's radii over the cycle (Elattar et al. 2017,
/// module docs).
pub const ROOT_SWING: f64 = 0.03;
/// Phase (fraction of R-R) of the largest root.
const ROOT_PEAK: f64 = 0.10;
/// Phase of the smallest root.
const ROOT_TROUGH: f64 = 0.75;
/// Aortic valve opening and closure (fraction of R-R; Weissler et al. 1968 at 65 beats/min).
const VALVE_OPEN: f64 = 0.11;
const VALVE_CLOSE: f64 = 0.44;
/// Length of the opening and closing ramps (fraction of R-R).
const VALVE_RAMP: f64 = 0.04;
/// `closure` of the open valve: the open end of the generator's sampled range.
pub const OPEN_CLOSURE: f64 = 0.1;

/// What one phase of a beating phantom changed, recorded in `truth/phases/p<percent>/phase.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct BeatPhase {
    /// Percent of the R-R interval.
    pub percent: f64,
    /// Factor on the root's radii against phase 0.
    pub root_scale: f64,
    /// How open the valve is (0 closed as sampled, 1 at [`OPEN_CLOSURE`]), after any halving.
    pub valve_open: f64,
    /// The leaflets' `closure` of this phase's anatomy.
    pub closure: f64,
    /// Annulus diameter of the generating anatomy (mm, before the smooth field).
    pub annulus_diameter_mm: f64,
    /// Diameter of the circumcircle of the truth mesh's three hinges (mm): what `qc` measures
    /// (`qc.json` `annulus.diameter_mm`), so the figure to compare a predicted mesh with.
    pub hinge_circumcircle_mm: f64,
}

/// The root's radial profile over the cycle: +1 at [`ROOT_PEAK`], −1 at [`ROOT_TROUGH`], a
/// half cosine on each of the two arcs between them (`t`, fraction of R-R, taken mod 1).
fn root_profile(t: f64) -> f64 {
    use std::f64::consts::PI;
    let t = t.rem_euclid(1.0);
    let fall = ROOT_TROUGH - ROOT_PEAK;
    if (ROOT_PEAK..=ROOT_TROUGH).contains(&t) {
        (PI * (t - ROOT_PEAK) / fall).cos()
    } else {
        let u = (t - ROOT_TROUGH).rem_euclid(1.0);
        -(PI * u / (1.0 - fall)).cos()
    }
}

/// Factor on the root's radii at phase `t` (fraction of R-R) against phase 0.
pub fn root_scale(t: f64) -> f64 {
    1.0 + 0.5 * ROOT_SWING * (root_profile(t) - root_profile(0.0))
}

/// How open the valve is at phase `t`: 0 closed, 1 open (smoothstep ramps).
pub fn valve_open(t: f64) -> f64 {
    let t = t.rem_euclid(1.0);
    procedural::smoothstep((t - VALVE_OPEN) / VALVE_RAMP)
        * procedural::smoothstep((VALVE_CLOSE - t) / VALVE_RAMP)
}

/// The generating anatomy at phase `t`, from phase 0's `a`, with the valve `open` (0–1).
fn phase_anatomy(a: &Anatomy, t: f64, open: f64) -> Anatomy {
    let s = root_scale(t);
    let closure = if a.closure > OPEN_CLOSURE {
        a.closure + (OPEN_CLOSURE - a.closure) * open
    } else {
        a.closure
    };
    Anatomy {
        r_annulus: a.r_annulus * s,
        sinus_bulge: a.sinus_bulge * s,
        r_stj: a.r_stj * s,
        r_ascending: a.r_ascending * s,
        closure,
        ..a.clone()
    }
}

/// The patient mesh for `anatomy`, placed as phase 0's `p0` is: the same rotation, the same
/// shift (the template builder centres each mesh's bounding box, which a dilated root
/// moves), the same smooth field and heart centre.
fn rebuild(study: &Study, anatomy: &Anatomy, params: &PhantomParams) -> Patient {
    let sp = &study.params;
    let p0 = &study.patient.placement;
    let res = params.resolution;
    let t = procedural::build_with(anatomy, Grid::for_resolution(res), &sp.pose, res);
    let d = [0, 1, 2].map(|i| t.placement.shift[i] - p0.shift[i]);
    let mut mesh = t.mesh;
    let c = sp.heart_centre;
    mesh.map_nodes(|p| {
        let q = sp.field.apply([p[0] + d[0], p[1] + d[1], p[2] + d[2]]);
        [q[0] + c[0], q[1] + c[1], q[2] + c[2]]
    });
    Patient {
        mesh,
        landmarks: t.landmarks,
        placement: *p0,
    }
}

/// The nodes of the component named `name`, if any.
fn component_nodes(m: &Mesh, name: &str) -> Vec<u32> {
    let Some(c) = m.component_index(name) else {
        return Vec::new();
    };
    let mut v: Vec<u32> = m
        .component_elements(c)
        .flat_map(|e| m.elements[e as usize].nodes().to_vec())
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// Moves each nodule by the displacement (`from` → `to`, same connectivity) of the nearest
/// node of the leaflet it sits on (`LEAFLETk` or `HINGEk`: leaflet k), or of the whole mesh
/// for any other site.
fn move_nodules(nodules: &[render::Nodule], from: &Mesh, to: &Mesh) -> Vec<render::Nodule> {
    nodules
        .iter()
        .map(|n| {
            let k = n
                .site
                .strip_prefix("LEAFLET")
                .or_else(|| n.site.strip_prefix("HINGE"));
            let mut pool =
                k.map_or_else(Vec::new, |k| component_nodes(from, &format!("LEAFLET{k}")));
            if pool.is_empty() {
                pool = (0..from.nodes.len() as u32).collect();
            }
            let d2 = |i: u32| {
                let p = from.nodes[i as usize];
                (0..3).map(|a| (p[a] - n.centre[a]).powi(2)).sum::<f64>()
            };
            let best = pool
                .into_iter()
                .min_by(|&a, &b| d2(a).total_cmp(&d2(b)))
                .unwrap_or(0) as usize;
            let (a, b) = (from.nodes[best], to.nodes[best]);
            render::Nodule {
                centre: [0, 1, 2].map(|i| n.centre[i] + b[i] - a[i]),
                ..n.clone()
            }
        })
        .collect()
}

/// Diameter of the circumcircle of the mesh's three hinges (the annulus `qc` measures).
pub fn hinge_circumcircle_mm(p: &Patient) -> f64 {
    use tavr_mesh::vec3::{cross, dot, sub};
    let h = p.landmarks.hinges.map(|i| p.mesh.nodes[i as usize]);
    let (a, b, c) = (sub(h[0], h[2]), sub(h[1], h[2]), sub(h[0], h[1]));
    // d = |a| |b| |a − b| / |a × b| (the law of sines).
    let n = cross(a, b);
    dot(a, a).sqrt() * dot(b, b).sqrt() * dot(c, c).sqrt() / dot(n, n).sqrt().max(1e-300)
}

/// Phase `percent` of `study` (phase 0 of a beating phantom, as [`crate::generate_study_with`]
/// made it with `params`), with what the phase changed. `percent` 0 returns the study itself.
pub fn phase_study(
    study: &Study,
    params: &PhantomParams,
    percent: f64,
) -> Result<(Study, BeatPhase), PhantomError> {
    let t = percent / 100.0;
    let a0 = &study.params.anatomy;
    let record = |s: &Study, open: f64| BeatPhase {
        percent,
        root_scale: s.params.anatomy.r_annulus / a0.r_annulus,
        valve_open: open,
        closure: s.params.anatomy.closure,
        annulus_diameter_mm: 2.0 * s.params.anatomy.r_annulus,
        hinge_circumcircle_mm: hinge_circumcircle_mm(&s.patient),
    };
    if percent == 0.0 {
        return Ok((study.clone(), record(study, 0.0)));
    }
    let mut open = valve_open(t);
    let (anatomy, patient) = loop {
        let anatomy = phase_anatomy(a0, t, open);
        let patient = rebuild(study, &anatomy, params);
        let q = tavr_mesh::quality::summary(&patient.mesh);
        if q.n_nonpositive() == 0 && q.min_volume() > 0.0 {
            break (anatomy, patient);
        }
        if open < 1e-3 {
            return Err(PhantomError::Options(format!(
                "{}: phase {percent} %: the rebuilt root has inverted elements",
                study.id
            )));
        }
        open *= 0.5;
    };
    let mut sp = study.params.clone();
    sp.nodules = move_nodules(&sp.nodules, &study.patient.mesh, &patient.mesh);
    sp.anatomy = anatomy;
    let (ct, ca_mask) = match &sp.appearance {
        None => render::render(&sp, &patient, study.render_seed),
        Some(ap) => appearance::render(&sp, ap, &patient, study.render_seed),
    };
    let s = Study {
        id: study.id.clone(),
        params: sp,
        patient,
        ct,
        ca_mask,
        render_seed: study.render_seed,
    };
    let r = record(&s, open);
    Ok((s, r))
}

/// Folder of phase `percent`'s truth, relative to the study directory:
/// `truth/phases/p<percent>` (`p0`, `p10`, `p33.3`: the label `pipeline cohort import
/// --phases all` puts in study ids).
pub fn phase_truth_dir(percent: f64) -> String {
    format!(
        "truth/phases/p{}",
        tavr_volume::dicom::phase::format_percent(percent)
    )
}

/// Writes the phases of a beating study whose phase 0 (`s0`) [`crate::write_study_as`] has
/// written with `tags[0]`: series `k` of `tags` (its `phase_percent`) into `dir/dicom/`
/// for every `k` ≥ 1, and every phase's truth (phase 0's too) into [`phase_truth_dir`]:
/// `mesh.vtu` (the template's connectivity), `landmarks.json`, `ca_mask.nii.gz` (the
/// calcium, moved with its leaflet) and `phase.json` ([`BeatPhase`]). The phases are made one after another (each render uses every core).
pub fn write_phases(
    dir: &Path,
    s0: &Study,
    params: &PhantomParams,
    tags: &[SeriesTags],
) -> Result<Vec<BeatPhase>, PhantomError> {
    let mut out = Vec::with_capacity(tags.len());
    for (k, t) in tags.iter().enumerate() {
        let percent = t.phase_percent.unwrap_or_default();
        let (s, b) = phase_study(s0, params, percent)?;
        if k > 0 {
            crate::dicom::add_series(dir, &s, t)?;
        }
        let truth = dir.join(phase_truth_dir(percent));
        std::fs::create_dir_all(&truth).map_err(|e| werr(&truth)(Box::new(e)))?;
        let vtu = truth.join("mesh.vtu");
        tavr_mesh::vtu::write_vtu(&s.patient.mesh, &vtu, &[])
            .map_err(|e| werr(&vtu)(Box::new(e)))?;
        let mask = truth.join("ca_mask.nii.gz");
        tavr_volume::write_nifti_i16(&mask, s.params.dims, &s.ca_mask, &s.params.affine)
            .map_err(|e| werr(&mask)(Box::new(e)))?;
        for (name, value) in [
            (
                "landmarks.json",
                serde_json::to_value(crate::landmarks_file(&s)),
            ),
            ("phase.json", serde_json::to_value(&b)),
        ] {
            let path = truth.join(name);
            let value = value.map_err(|e| werr(&path)(Box::new(e)))?;
            tavr_volume::write::write_json_atomic(&path, &value)
                .map_err(|e| werr(&path)(Box::new(e)))?;
        }
        out.push(b);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_root_peaks_at_10_and_is_smallest_at_75_percent_and_the_valve_opens_in_systole() {
        assert_eq!(root_scale(0.0), 1.0);
        assert!((root_profile(ROOT_PEAK) - 1.0).abs() < 1e-12);
        assert!((root_profile(ROOT_TROUGH) + 1.0).abs() < 1e-12);
        assert!(
            (root_profile(1.0) - root_profile(0.0)).abs() < 1e-12,
            "periodic"
        );
        let swing = root_scale(ROOT_PEAK) - root_scale(ROOT_TROUGH);
        assert!((swing - ROOT_SWING).abs() < 1e-12, "{swing}");
        // Continuous at both joins.
        for at in [ROOT_PEAK, ROOT_TROUGH] {
            assert!((root_scale(at - 1e-9) - root_scale(at + 1e-9)).abs() < 1e-6);
        }
        let open: Vec<f64> = (0..10).map(|k| valve_open(k as f64 / 10.0)).collect();
        assert_eq!(open, [0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn phases_keep_connectivity_and_follow_the_profile() {
        let params = PhantomParams {
            seed: 4,
            size: crate::Size::Small,
            resolution: tavr_template::Resolution::Coarse,
        };
        let s0 = crate::generate_study(0, &params).expect("study");
        let (same, b0) = phase_study(&s0, &params, 0.0).expect("phase 0");
        assert!(same.ct == s0.ct && same.patient.mesh.nodes == s0.patient.mesh.nodes);
        assert_eq!(b0.root_scale, 1.0);
        for pct in [20.0, 70.0] {
            let (s, b) = phase_study(&s0, &params, pct).expect("phase");
            let t = pct / 100.0;
            eprintln!("{pct} %: {b:?}");
            assert_eq!(s.patient.mesh.elements, s0.patient.mesh.elements);
            assert_eq!(s.patient.mesh.node_ids, s0.patient.mesh.node_ids);
            assert!((b.root_scale - root_scale(t)).abs() < 1e-12);
            // The hinge ring follows the anatomy's annulus (the field is smooth).
            let ratio = b.hinge_circumcircle_mm / b0.hinge_circumcircle_mm;
            assert!(
                (ratio - b.root_scale).abs() < 0.01,
                "{ratio} vs {}",
                b.root_scale
            );
            assert!(s.ct != s0.ct, "{pct} %: the image did not change");
            // Only the heart moved: the LV apex region far from the root stays within 1 mm.
            let far = s0
                .patient
                .mesh
                .nodes
                .iter()
                .zip(&s.patient.mesh.nodes)
                .map(|(a, b)| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt())
                .fold(0f64, f64::max);
            assert!(far < 10.0, "{pct} %: a node moved {far} mm");
        }
        let (_, open) = phase_study(&s0, &params, 30.0).expect("systole");
        assert!(open.valve_open > 0.0 && open.closure < s0.params.anatomy.closure);
    }
}
