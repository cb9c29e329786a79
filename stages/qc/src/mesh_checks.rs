//! What the mesh alone says: element quality per component (Verdict metrics), wall thickness
//! against the template, the landmarks and the annulus they span; and the gates on them
//! (validity, thickness, anatomical plausibility of the annulus).

use serde::{Deserialize, Serialize};
use tavr_mesh::quality::{self, QualitySummary};
use tavr_mesh::{ComponentKind, Mesh};

use crate::QcError;
use crate::gate::{QcParams, Verdict};
use tavr_mesh::vec3::{cross, dot, sub};

/// Relative thickness change of a thin component against the template.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ThicknessChange {
    pub component: String,
    /// Mean and max over the component's hexes of the ratio |t − t_template| / t_template
    /// (dimensionless; 0.1 is a 10 % change), `t` the height of one hex layer.
    pub mean: f64,
    pub max: f64,
    /// Mean height of one hex layer (mm) of the mesh and of the template: a wall of `L`
    /// layers is `L` times as thick.
    pub mean_mm: f64,
    pub template_mean_mm: f64,
}

/// Annulus from the three hinges: their circumcircle (the "virtual basal ring").
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Annulus {
    /// World RAS mm.
    pub centre: [f64; 3],
    /// Unit normal, pointing from the LV towards the aorta.
    pub normal: [f64; 3],
    pub diameter_mm: f64,
}

/// Landmarks in world RAS mm.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LandmarkPositions {
    pub commissures: [[f64; 3]; 3],
    pub hinges: [[f64; 3]; 3],
    pub tips: [[f64; 3]; 3],
}

/// The mesh measurements of `qc.json`.
#[derive(Debug, Clone)]
pub struct MeshChecks {
    pub quality: QualitySummary,
    pub thickness: Vec<ThicknessChange>,
    pub annulus: Annulus,
    pub landmarks: LandmarkPositions,
    /// The mesh has the template's element list (thickness is comparable).
    pub same_connectivity: bool,
}

/// Circumcircle of three points (centre, unit normal, diameter).
pub fn circumcircle(p: [[f64; 3]; 3]) -> ([f64; 3], [f64; 3], f64) {
    let (a, b) = (sub(p[1], p[0]), sub(p[2], p[0]));
    let n = cross(a, b);
    let nn = dot(n, n).max(1e-300);
    // Centre = p0 + (|a|²(b × n) + |b|²(n × a)) / (2|n|²).
    let t1 = cross(b, n);
    let t2 = cross(n, a);
    let (aa, bb) = (dot(a, a), dot(b, b));
    let off = [0, 1, 2].map(|i| (aa * t1[i] + bb * t2[i]) / (2.0 * nn));
    let centre = [p[0][0] + off[0], p[0][1] + off[1], p[0][2] + off[2]];
    let r = dot(off, off).sqrt();
    let l = nn.sqrt();
    (centre, [n[0] / l, n[1] / l, n[2] / l], 2.0 * r)
}

/// Measures `mesh` (template connectivity) against `template`.
pub fn measure(
    mesh: &Mesh,
    template: &Mesh,
    lm: &tavr_template::Landmarks,
) -> Result<MeshChecks, QcError> {
    let at = |i: u32| -> Result<[f64; 3], QcError> {
        mesh.nodes
            .get(i as usize)
            .copied()
            .ok_or_else(|| QcError::Landmarks(format!("node index {i} out of range")))
    };
    let pos3 = |ids: [u32; 3]| -> Result<[[f64; 3]; 3], QcError> {
        Ok([at(ids[0])?, at(ids[1])?, at(ids[2])?])
    };
    let landmarks = LandmarkPositions {
        commissures: pos3(lm.commissures)?,
        hinges: pos3(lm.hinges)?,
        tips: pos3(lm.tips)?,
    };
    let (centre, mut normal, diameter_mm) = circumcircle(landmarks.hinges);
    let cc = [0, 1, 2].map(|a| landmarks.commissures.iter().map(|p| p[a]).sum::<f64>() / 3.0);
    if dot(sub(cc, centre), normal) < 0.0 {
        normal = normal.map(|v| -v);
    }
    let q = quality::element_quality(mesh);
    let summary = quality::summarize(mesh, &q);
    let same_connectivity = mesh.elements == template.elements;
    let mut thickness = Vec::new();
    if same_connectivity {
        let qt = quality::element_quality(template);
        for (ci, c) in mesh.components.iter().enumerate() {
            if c.kind != ComponentKind::Thin {
                continue;
            }
            let (mut sum, mut max, mut n, mut tm, mut tt) = (0.0, 0.0f64, 0usize, 0.0, 0.0);
            for e in mesh.component_elements(ci as u16) {
                if let (Some(t), Some(t0)) = (q[e as usize].thickness, qt[e as usize].thickness)
                    && t0 > 0.0
                {
                    let d = (t - t0).abs() / t0;
                    sum += d;
                    max = max.max(d);
                    tm += t;
                    tt += t0;
                    n += 1;
                }
            }
            if n > 0 {
                thickness.push(ThicknessChange {
                    component: c.name.clone(),
                    mean: sum / n as f64,
                    max,
                    mean_mm: tm / n as f64,
                    template_mean_mm: tt / n as f64,
                });
            }
        }
    }
    Ok(MeshChecks {
        quality: summary,
        thickness,
        annulus: Annulus {
            centre,
            normal,
            diameter_mm,
        },
        landmarks,
        same_connectivity,
    })
}

/// The mesh gates: element validity, thickness change, annulus diameter.
pub fn gates(m: &MeshChecks, params: &QcParams, v: &mut Verdict) {
    let all = &m.quality.all;
    if all.n_nonpositive > 0 {
        v.fail(format!(
            "{} element(s) with scaled Jacobian ≤ 0 or degenerate",
            all.n_nonpositive
        ));
    }
    if all.n_nonpositive_volume > 0 {
        v.fail(format!(
            "{} element(s) with non-positive volume",
            all.n_nonpositive_volume
        ));
    }
    if all.n_nonpositive == 0 && all.min_scaled_jacobian <= params.fail_scaled_jacobian {
        v.fail(format!(
            "minimum scaled Jacobian {:.3} ≤ {}",
            all.min_scaled_jacobian, params.fail_scaled_jacobian
        ));
    } else if all.min_scaled_jacobian < params.warn_scaled_jacobian {
        v.warn(format!(
            "minimum scaled Jacobian {:.3} < {}",
            all.min_scaled_jacobian, params.warn_scaled_jacobian
        ));
    }
    for pc in &m.quality.per_component {
        if pc.stats.n_elements > 0 && pc.stats.total_volume <= 0.0 {
            v.fail(format!("{}: zero total volume", pc.name));
        }
    }
    if !m.same_connectivity {
        v.warn("mesh connectivity differs from the template: no thickness comparison");
    }
    for c in &m.thickness {
        let pct = 100.0 * c.mean;
        if c.mean > params.fail_thickness_change {
            v.fail(format!(
                "{}: mean thickness change {pct:.0} % > {:.0} % (the wall was stretched or \
                 crushed: the mesh does not follow the anatomy)",
                c.component,
                100.0 * params.fail_thickness_change
            ));
        } else if c.mean > params.warn_thickness_change {
            v.warn(format!("{}: mean thickness change {pct:.0} %", c.component));
        }
    }
    let [lo, hi] = params.annulus_diameter_mm;
    let d = m.annulus.diameter_mm;
    if !(d >= lo && d <= hi) {
        v.fail(format!(
            "annulus diameter {d:.1} mm outside the plausible {lo}–{hi} mm (the hinges are not \
             on an aortic annulus)"
        ));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tavr_template::{Resolution, procedural};

    #[test]
    fn circumcircle_of_a_right_triangle() {
        let (c, n, d) = circumcircle([[0.0, 0.0, 1.0], [4.0, 0.0, 1.0], [0.0, 3.0, 1.0]]);
        assert!((d - 5.0).abs() < 1e-12);
        assert!(
            (c[0] - 2.0).abs() < 1e-12 && (c[1] - 1.5).abs() < 1e-12 && (c[2] - 1.0).abs() < 1e-12
        );
        assert!((n[2].abs() - 1.0).abs() < 1e-12);
    }

    fn verdict(mesh: &Mesh, t: &procedural::Template) -> Verdict {
        let m = measure(mesh, &t.mesh, &t.landmarks).expect("measure");
        let mut v = Verdict::default();
        gates(&m, &QcParams::default(), &mut v);
        v
    }

    #[test]
    fn template_passes_and_an_inverted_element_fails() {
        let t = procedural::build(Resolution::Coarse);
        let m = measure(&t.mesh, &t.mesh, &t.landmarks).expect("measure");
        assert!(m.thickness.iter().all(|c| c.max < 1e-12));
        // The template's annulus: hinges on a 23 mm ring (radius 11.5 at z = 0).
        assert!(
            (m.annulus.diameter_mm - 23.0).abs() < 1e-6,
            "{}",
            m.annulus.diameter_mm
        );
        let v = verdict(&t.mesh, &t);
        assert!(v.failures.is_empty(), "{:?}", v.failures);
        let mut bad = t.mesh.clone();
        let n = bad.elements[10].nodes_mut();
        n.swap(1, 3);
        let v = verdict(&bad, &t);
        assert!(
            v.failures[0].contains("scaled Jacobian ≤ 0"),
            "{:?}",
            v.failures
        );
    }

    #[test]
    fn an_annulus_of_52_mm_fails() {
        // The template scaled by 52.7 / 23 about its annulus centre: every element stays valid
        // and every thickness scales alike, so only the plausibility gates can object (this
        // is the diameter a phantom-trained model gave on a real CTA, issue 24).
        let t = procedural::build(Resolution::Coarse);
        let mut big = t.mesh.clone();
        let s = 52.7 / 23.0;
        let c = measure(&t.mesh, &t.mesh, &t.landmarks)
            .expect("measure")
            .annulus
            .centre;
        big.map_nodes(|x| [0, 1, 2].map(|a| c[a] + s * (x[a] - c[a])));
        let v = verdict(&big, &t);
        assert!(
            v.failures
                .iter()
                .any(|f| f.contains("annulus diameter 52.7 mm")),
            "{:?}",
            v.failures
        );
    }

    #[test]
    fn a_crushed_wall_fails_on_thickness() {
        // The template stretched radially by 1.45 about the root axis: the annulus stays
        // plausible (33.4 mm) but the aortic wall is 45 % thicker.
        let t = procedural::build(Resolution::Coarse);
        let m0 = measure(&t.mesh, &t.mesh, &t.landmarks).expect("measure");
        let (c, n) = (m0.annulus.centre, m0.annulus.normal);
        let mut warped = t.mesh.clone();
        warped.map_nodes(|x| {
            let d = sub(x, c);
            let h = dot(d, n);
            let r = [0, 1, 2].map(|a| d[a] - h * n[a]);
            [0, 1, 2].map(|a| c[a] + 1.45 * r[a] + h * n[a])
        });
        let v = verdict(&warped, &t);
        assert!(
            v.failures
                .iter()
                .any(|f| f.contains("AORTA: mean thickness change 45 %")),
            "{:?}",
            v.failures
        );
        assert!(
            !v.failures.iter().any(|f| f.contains("annulus")),
            "{:?}",
            v.failures
        );
    }
}
