//! What the CT says about the mesh: is the predicted aortic lumen contrast blood, does the
//! aortic wall sit on the lumen's edge, is the LV myocardium at myocardial HU.
//!
//! A mesh can be valid, of plausible size and still lie on the wrong structure (a model that
//! has only seen phantoms put the template over the LV and left atrium of a real CTA, issue
//! 24). These checks sample the scan, in world RAS mm, where the mesh says the anatomy is:
//!
//! - **Lumen points**: one per hex of the aortic wall's lumen layer (the base surface, whose
//!   thickness direction points out of the lumen), [`LUMEN_DEPTH_MM`] inside the lumen
//!   surface, from the centre of the hex's bottom face.
//! - **Outside points**: the same hexes, [`OUTSIDE_DISTANCE_MM`] outside the lumen surface,
//!   i.e. past a wall of up to ~2 mm (adult aortic-root wall thickness is 1.5–2.5 mm) into the
//!   tissue around the root.
//! - **Wall points**: the centroid of every aortic wall element.
//! - **Myocardium points**: the centroid of every LV element.
//!
//! An aortic wall "sits on the lumen edge" at a hex when its lumen point is contrast-bright
//! (≥ `lumen_min_hu`) and brighter than its outside point by at least `edge_contrast_hu`: the
//! wall separates opacified blood from darker tissue there. Around the real root the outside
//! is not dark everywhere (the left atrium behind it, a contrast-filled RVOT in front, the
//! coronary ostia), so the gate asks for a fraction of the hexes, not all.
//!
//! A wall point "lies in a bright region" when it is brighter than the lumen's median by
//! `bright_wall_factor`: the wall runs through a vessel or chamber of denser contrast than the
//! root (the superior vena cava), or through calcium. The edge gate does not see this where
//! the rest of the wall fits: on realistic phantoms whose wall crossed the superior vena cava
//! 3–11 mm from the true wall, 69–83 % of the wall still sat on the lumen edge.

use serde::{Deserialize, Serialize};
use tavr_mesh::{Mesh, hex_thickness};
use tavr_volume::{Volume, WorldSampler};

use crate::gate::{QcParams, Verdict};

/// How far inside the lumen surface the lumen points are (mm): past the partial-volume blur of
/// the wall (a CT point-spread function of ~0.6–1 mm FWHM) but well inside a lumen of ≥ 16 mm.
pub const LUMEN_DEPTH_MM: f64 = 1.5;
/// How far outside the lumen surface the outside points are (mm): a ~2 mm wall plus 1.5 mm.
pub const OUTSIDE_DISTANCE_MM: f64 = 3.5;

/// The image measurements of `qc.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageChecks {
    /// Lumen points inside the scan (module docs).
    pub lumen_samples: usize,
    /// Median HU of the lumen points.
    pub lumen_median_hu: f64,
    /// Median HU of the outside points.
    pub outside_median_hu: f64,
    /// Fraction (0–1) of the lumen-layer hexes where the wall sits on the lumen edge.
    pub wall_on_edge_fraction: f64,
    /// Fraction (0–1) of the aortic wall's elements inside the scan whose centroid lies in a
    /// region brighter than the lumen (module docs; absent in qc.json before qc version 3).
    #[serde(default)]
    pub wall_in_bright_fraction: f64,
    /// LV element centroids inside the scan.
    pub myocardium_samples: usize,
    /// Median HU at the LV element centroids.
    pub myocardium_median_hu: f64,
    /// Fraction (0–1) of all sample points that fall inside the scan.
    pub inside_scan_fraction: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn centroid(mesh: &Mesh, e: u32) -> [f64; 3] {
    let n = mesh.elements[e as usize].nodes();
    let k = n.len() as f64;
    [0, 1, 2].map(|a| n.iter().map(|&i| mesh.nodes[i as usize][a]).sum::<f64>() / k)
}

/// Samples `ct` where `mesh` (world RAS mm) puts the aortic lumen, wall and LV myocardium.
/// `None` when the mesh has no `AORTA` component or the CT's affine is singular.
pub fn measure(mesh: &Mesh, ct: &Volume, params: &QcParams) -> Option<ImageChecks> {
    let sampler = WorldSampler::new(ct)?;
    let aorta = mesh.component_index("AORTA")?;
    let (mut lumen, mut outside) = (Vec::new(), Vec::new());
    let (mut total, mut inside, mut on_edge, mut pairs) = (0usize, 0usize, 0usize, 0usize);
    for e in mesh.base_hexes(aorta) {
        let el = &mesh.elements[e as usize];
        let x = el.coords(&mesh.nodes);
        let Some(t) = hex_thickness(&x) else {
            continue;
        };
        let b = [0, 1, 2].map(|a| (x[0][a] + x[1][a] + x[2][a] + x[3][a]) / 4.0);
        let p_in = [0, 1, 2].map(|a| b[a] - LUMEN_DEPTH_MM * t[a]);
        let p_out = [0, 1, 2].map(|a| b[a] + OUTSIDE_DISTANCE_MM * t[a]);
        let (hin, hout) = (sampler.at(p_in), sampler.at(p_out));
        total += 2;
        inside += hin.is_some() as usize + hout.is_some() as usize;
        if let Some(h) = hin {
            lumen.push(h);
        }
        if let Some(h) = hout {
            outside.push(h);
        }
        if let (Some(i), Some(o)) = (hin, hout) {
            pairs += 1;
            on_edge += (i >= params.lumen_min_hu && i - o >= params.edge_contrast_hu) as usize;
        }
    }
    let mut wall = Vec::new();
    for e in mesh.component_elements(aorta) {
        total += 1;
        if let Some(h) = sampler.at(centroid(mesh, e)) {
            inside += 1;
            wall.push(h);
        }
    }
    let mut myo = Vec::new();
    if let Some(lv) = mesh.component_index("LV") {
        for e in mesh.component_elements(lv) {
            total += 1;
            if let Some(h) = sampler.at(centroid(mesh, e)) {
                inside += 1;
                myo.push(h);
            }
        }
    }
    let lumen_samples = lumen.len();
    let lumen_median_hu = median(lumen);
    let bright = params.bright_wall_factor * lumen_median_hu;
    Some(ImageChecks {
        lumen_samples,
        lumen_median_hu,
        outside_median_hu: median(outside),
        wall_on_edge_fraction: if pairs > 0 {
            on_edge as f64 / pairs as f64
        } else {
            0.0
        },
        wall_in_bright_fraction: if wall.is_empty() || !bright.is_finite() {
            0.0
        } else {
            wall.iter().filter(|&&h| h > bright).count() as f64 / wall.len() as f64
        },
        myocardium_samples: myo.len(),
        myocardium_median_hu: median(myo),
        inside_scan_fraction: if total > 0 {
            inside as f64 / total as f64
        } else {
            0.0
        },
    })
}

/// The image-consistency gates.
pub fn gates(m: &ImageChecks, params: &QcParams, v: &mut Verdict) {
    if m.inside_scan_fraction < params.min_inside_scan {
        v.fail(format!(
            "{:.0} % of the mesh's sample points lie outside the scan (at least {:.0} % must \
             be inside)",
            100.0 * (1.0 - m.inside_scan_fraction),
            100.0 * params.min_inside_scan
        ));
    }
    if m.lumen_samples == 0 {
        v.fail("no point of the predicted aortic lumen lies inside the scan");
        return;
    }
    // A NaN median (no finite sample) fails too.
    if m.lumen_median_hu.is_nan() || m.lumen_median_hu < params.lumen_min_hu {
        v.fail(format!(
            "predicted aortic lumen is not contrast blood: median {:.0} HU < {} HU",
            m.lumen_median_hu, params.lumen_min_hu
        ));
    }
    if m.wall_on_edge_fraction.is_nan() || m.wall_on_edge_fraction < params.min_wall_on_edge {
        v.fail(format!(
            "aortic wall is not on the lumen's edge: {:.0} % of its lumen surface separates \
             contrast blood from darker tissue (at least {:.0} % must; median HU inside {:.0}, \
             outside {:.0})",
            100.0 * m.wall_on_edge_fraction,
            100.0 * params.min_wall_on_edge,
            m.lumen_median_hu,
            m.outside_median_hu
        ));
    }
    let bright = format!(
        "{:.1} % of the aortic wall's elements lie in a region brighter than the lumen \
         (> {:.0} HU, {} × its median)",
        100.0 * m.wall_in_bright_fraction,
        params.bright_wall_factor * m.lumen_median_hu,
        params.bright_wall_factor
    );
    // Only against a contrast-filled lumen (the lumen gate above refuses the rest): "brighter
    // than unenhanced blood" says nothing about a neighbour.
    let contrast = m.lumen_median_hu >= params.lumen_min_hu;
    if contrast && m.wall_in_bright_fraction > params.max_wall_in_bright {
        v.fail(format!(
            "{bright}: the wall runs through a contrast-filled vessel or chamber beside the root \
             (at most {:.0} % may, as calcium)",
            100.0 * params.max_wall_in_bright
        ));
    } else if contrast && m.wall_in_bright_fraction > params.warn_wall_in_bright {
        v.warn(format!(
            "{bright}: calcium, or the wall crossing a neighbouring vessel; check the mesh there"
        ));
    }
    let [lo, hi] = params.myocardium_median_hu;
    if m.myocardium_samples > 0 && !(m.myocardium_median_hu >= lo && m.myocardium_median_hu <= hi) {
        v.fail(format!(
            "LV myocardium is not at myocardial HU: median {:.0} HU outside {lo}–{hi} HU",
            m.myocardium_median_hu
        ));
    }
}
