//! Image-driven refinement after the net: the aortic wall's lumen surface is pulled onto the
//! scan's contrast edge by a smooth displacement field, which moves every node of the mesh so
//! that connectivity is kept and no element inverts.
//!
//! One iteration:
//! 1. **Edges.** Each node of the aortic wall's lumen surface (the base surface of `AORTA`,
//!    nodes 1–4 of its base hexes) has a normal `n`, the mean thickness direction of its
//!    hexes (out of the lumen). The CT is sampled along `x + s·n`, `s ∈ [−search, +search]`,
//!    every [`PROFILE_STEP_MM`]; the edge is the `s` where the profile falls fastest
//!    (blood → wall), weighted by a Gaussian prior on `|s|` (σ = search / 2) so that a nearer
//!    edge wins over an equally steep farther one. For a step edge blurred by a symmetric
//!    point-spread function the steepest descent is the edge itself (Canny, IEEE TPAMI 1986,
//!    §II: the optimal step detector marks the maximum of the gradient magnitude). The edge
//!    counts only where the scan supports it: ≥ `lumen_min_hu` 1.5 mm inside it and at least
//!    `edge_contrast_hu` darker 1.5 mm outside (the same two facts the `qc` stage's
//!    "wall on the lumen edge" gate tests, there on the final mesh).
//! 2. **Field.** The edge displacements `dᵢ = sᵢ·nᵢ` are spread to every node `x` by a
//!    normalised Gaussian kernel (Nadaraya–Watson regression):
//!    `u(x) = Σᵢ K(x−xᵢ)·dᵢ / (Σᵢ K(x−xᵢ) + κ)`, `K(r) = exp(−|r|²/2σ²)`, σ = `smooth_mm`.
//!    `κ` lets `u` fade to 0 where no edge was found (the LV apex, a stretch of wall against
//!    another bright chamber), so the net's prediction stands there. A field this smooth moves
//!    both faces of the ~2 mm wall and the leaflets' hinges together.
//! 3. **Quality.** The step is applied at full length, or halved (up to 4 times) until no
//!    element's scaled Jacobian falls below `min(min_scaled_jacobian, its value before)`: no
//!    element inverts, and none is pushed under the bound (0.1 by default, above the 0.05 at
//!    which `qc` fails a mesh); if no step qualifies, the iteration is dropped and refinement
//!    stops.
//!
//! Written here rather than taken from a library: it is a 1-D edge search and a kernel sum on
//! ~2,000 surface nodes, and it must respect the template's layered-hex structure.

use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_mesh::quality::scaled_jacobian;
use tavr_mesh::vec3::{add_scaled as add, dist2};
use tavr_volume::{Volume, WorldSampler};

/// Spacing of the samples along a node's normal (mm).
pub const PROFILE_STEP_MM: f64 = 0.25;
/// Distance either side of an edge at which its inside and outside HU are read (mm): past the
/// half-width of a CT point-spread function of ~1 mm FWHM.
const SIDE_MM: f64 = 1.5;

/// Parameters of the refinement (`heart.refine` in a cohort).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineParams {
    /// Run it (default on).
    pub enabled: bool,
    /// Passes of edge search + field (default 3).
    pub iterations: u32,
    /// How far along each normal an edge is looked for, either way (mm; default 3).
    pub search_mm: f64,
    /// Width σ of the smoothing kernel (mm; default 5).
    pub smooth_mm: f64,
    /// Contrast blood at the inner side of an edge (HU; default 150, the `qc` lumen bound).
    pub lumen_min_hu: f64,
    /// Least drop across an edge (HU; default 100, the `qc` edge contrast).
    pub edge_contrast_hu: f64,
    /// No step may push an element's scaled Jacobian below this (or below its value before the
    /// step, if that is lower); default 0.1, above `qc`'s 0.05 failure bound.
    pub min_scaled_jacobian: f64,
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams {
            enabled: true,
            iterations: 3,
            search_mm: 3.0,
            smooth_mm: 5.0,
            lumen_min_hu: 150.0,
            edge_contrast_hu: 100.0,
            min_scaled_jacobian: 0.1,
        }
    }
}

impl RefineParams {
    /// Every bound a run could trip over, named by field.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!(
                    "heart.refine.{name} must be a positive number, got {v}"
                ))
            }
        };
        pos("search_mm", self.search_mm)?;
        pos("smooth_mm", self.smooth_mm)?;
        pos("edge_contrast_hu", self.edge_contrast_hu)?;
        if !(self.min_scaled_jacobian.is_finite() && self.min_scaled_jacobian < 1.0) {
            return Err(format!(
                "heart.refine.min_scaled_jacobian must be a number below 1, got {}",
                self.min_scaled_jacobian
            ));
        }
        if !self.lumen_min_hu.is_finite() {
            return Err("heart.refine.lumen_min_hu must be a number".into());
        }
        if self.iterations > 20 {
            return Err(format!(
                "heart.refine.iterations must be at most 20, got {}",
                self.iterations
            ));
        }
        Ok(())
    }
}

/// What the refinement did (in `heart.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineRecord {
    /// Lumen-surface nodes of the aortic wall.
    pub lumen_nodes: usize,
    /// Per iteration: the fraction of them with an edge the scan supports.
    pub edge_fraction: Vec<f64>,
    /// Per iteration: the step length applied (1, ½, ¼, …; 0 when dropped).
    pub step: Vec<f64>,
    /// Mean and largest total move of a lumen-surface node (mm).
    pub lumen_mean_move_mm: f64,
    pub lumen_max_move_mm: f64,
    /// Largest total move of any node (mm).
    pub max_move_mm: f64,
}

/// Why the refinement could not run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Skip {
    /// The mesh has no `AORTA` component with base hexes.
    NoAorticWall,
    /// The CT's affine is singular.
    SingularAffine,
}

/// Lumen-surface nodes of the aortic wall with their unit normals (out of the lumen).
fn lumen_nodes(mesh: &Mesh) -> Option<Vec<(u32, [f64; 3])>> {
    let aorta = mesh.component_index("AORTA")?;
    let mut acc: std::collections::BTreeMap<u32, [f64; 3]> = Default::default();
    for e in mesh.base_hexes(aorta) {
        let el = &mesh.elements[e as usize];
        let Some(t) = tavr_mesh::hex_thickness(&el.coords(&mesh.nodes)) else {
            continue;
        };
        for &n in &el.nodes()[..4] {
            let a = acc.entry(n).or_insert([0.0; 3]);
            *a = add(*a, t, 1.0);
        }
    }
    let out: Vec<_> = acc
        .into_iter()
        .filter_map(|(n, v)| {
            let l = dist2(v, [0.0; 3]).sqrt();
            (l > 1e-9).then(|| (n, [v[0] / l, v[1] / l, v[2] / l]))
        })
        .collect();
    (!out.is_empty()).then_some(out)
}

/// The edge offset along `n` from `x`, or `None` where the scan shows no blood → wall edge.
fn find_edge(s: &WorldSampler<'_>, x: [f64; 3], n: [f64; 3], p: &RefineParams) -> Option<f64> {
    let steps = (p.search_mm / PROFILE_STEP_MM).round() as i64;
    let sigma = p.search_mm / 2.0;
    let mut best: Option<(f64, f64)> = None;
    for k in -steps..=steps {
        let t = k as f64 * PROFILE_STEP_MM;
        let (Some(a), Some(b)) = (
            s.at(add(x, n, t - PROFILE_STEP_MM)),
            s.at(add(x, n, t + PROFILE_STEP_MM)),
        ) else {
            continue;
        };
        let drop = (a - b) / (2.0 * PROFILE_STEP_MM);
        if drop <= 0.0 {
            continue;
        }
        let score = drop * (-(t * t) / (2.0 * sigma * sigma)).exp();
        if best.is_none_or(|(bs, _)| score > bs) {
            best = Some((score, t));
        }
    }
    let (_, t) = best?;
    let inner = s.at(add(x, n, t - SIDE_MM))?;
    let outer = s.at(add(x, n, t + SIDE_MM))?;
    (inner >= p.lumen_min_hu && inner - outer >= p.edge_contrast_hu).then_some(t)
}

/// Scaled Jacobian of every element (NaN for a degenerate one counts as −1).
fn scaled_jacobians(mesh: &Mesh) -> Vec<f64> {
    mesh.elements
        .iter()
        .map(|el| {
            let x = el.coords(&mesh.nodes);
            let sj = scaled_jacobian(el.kind, &x[..el.nodes().len()]);
            if sj.is_nan() { -1.0 } else { sj }
        })
        .collect()
}

/// Refines `mesh` in place (module docs).
pub fn refine(mesh: &mut Mesh, ct: &Volume, p: &RefineParams) -> Result<RefineRecord, Skip> {
    let sampler = WorldSampler::new(ct).ok_or(Skip::SingularAffine)?;
    let start = mesh.nodes.clone();
    let floor: Vec<f64> = scaled_jacobians(mesh)
        .into_iter()
        .map(|sj| sj.min(p.min_scaled_jacobian))
        .collect();
    let mut rec = RefineRecord {
        lumen_nodes: 0,
        edge_fraction: Vec::new(),
        step: Vec::new(),
        lumen_mean_move_mm: 0.0,
        lumen_max_move_mm: 0.0,
        max_move_mm: 0.0,
    };
    let two_s2 = 2.0 * p.smooth_mm * p.smooth_mm;
    let cutoff2 = (3.0 * p.smooth_mm).powi(2);
    for _ in 0..p.iterations {
        let lumen = lumen_nodes(mesh).ok_or(Skip::NoAorticWall)?;
        rec.lumen_nodes = lumen.len();
        use rayon::prelude::*;
        let edges: Vec<([f64; 3], [f64; 3])> = lumen
            .par_iter()
            .filter_map(|&(i, n)| {
                let x = mesh.nodes[i as usize];
                find_edge(&sampler, x, n, p).map(|t| (x, [t * n[0], t * n[1], t * n[2]]))
            })
            .collect();
        rec.edge_fraction
            .push(edges.len() as f64 / lumen.len() as f64);
        if edges.is_empty() {
            rec.step.push(0.0);
            break;
        }
        // κ: a tenth of the kernel mass one edge point's neighbourhood carries on a surface
        // sampled every ~2 mm, so a lone edge moves its surroundings by at most ~90 % of its
        // own offset and a region with no edge within ~2σ is not moved.
        let kappa = 0.1;
        let field: Vec<[f64; 3]> = mesh
            .nodes
            .par_iter()
            .map(|&x| {
                let (mut w, mut u) = (0.0, [0.0; 3]);
                for &(xi, di) in &edges {
                    let r2 = dist2(x, xi);
                    if r2 > cutoff2 {
                        continue;
                    }
                    let k = (-r2 / two_s2).exp();
                    w += k;
                    u = add(u, di, k);
                }
                let d = w + kappa;
                [u[0] / d, u[1] / d, u[2] / d]
            })
            .collect();
        let before = mesh.nodes.clone();
        let mut step = 1.0;
        let mut accepted = false;
        for _ in 0..5 {
            for (x, (b, u)) in mesh.nodes.iter_mut().zip(before.iter().zip(&field)) {
                *x = add(*b, *u, step);
            }
            let now = scaled_jacobians(mesh);
            if now.iter().zip(&floor).all(|(&sj, &f)| sj >= f) {
                accepted = true;
                break;
            }
            step *= 0.5;
        }
        if !accepted {
            mesh.nodes = before;
            rec.step.push(0.0);
            break;
        }
        rec.step.push(step);
    }
    let moves: Vec<f64> = mesh
        .nodes
        .iter()
        .zip(&start)
        .map(|(a, b)| dist2(*a, *b).sqrt())
        .collect();
    rec.max_move_mm = moves.iter().cloned().fold(0.0, f64::max);
    if let Some(lumen) = lumen_nodes(mesh) {
        let m: Vec<f64> = lumen.iter().map(|&(i, _)| moves[i as usize]).collect();
        rec.lumen_mean_move_mm = m.iter().sum::<f64>() / m.len() as f64;
        rec.lumen_max_move_mm = m.iter().cloned().fold(0.0, f64::max);
    }
    Ok(rec)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tavr_mesh::{ComponentKind, Element};
    use tavr_volume::Affine;

    /// A vertical aortic-wall tube of layered hexes: inner radius `r`, 2 mm thick, 40 mm long,
    /// thickness direction (nodes 1–4 → 5–8) pointing out of the lumen.
    fn tube(r: f64) -> Mesh {
        let (nt, nz) = (48usize, 20usize);
        let mut m = Mesh::new();
        let c = m.add_component("AORTA", ComponentKind::Thin);
        let mut id = vec![0u32; nt * (nz + 1) * 2];
        let at = |t: usize, z: usize, l: usize| (l * (nz + 1) + z) * nt + t % nt;
        for l in 0..2 {
            for z in 0..=nz {
                for t in 0..nt {
                    let a = t as f64 / nt as f64 * std::f64::consts::TAU;
                    let rr = r + 2.0 * l as f64;
                    id[at(t, z, l)] =
                        m.add_node([rr * a.cos(), rr * a.sin(), 2.0 * z as f64 - 20.0]);
                }
            }
        }
        for z in 0..nz {
            for t in 0..nt {
                let q = |l| {
                    [
                        id[at(t, z, l)],
                        id[at(t + 1, z, l)],
                        id[at(t + 1, z + 1, l)],
                        id[at(t, z + 1, l)],
                    ]
                };
                let (b, u) = (q(0), q(1));
                m.add_element(
                    c,
                    Element::hex([b[0], b[1], b[2], b[3], u[0], u[1], u[2], u[3]]),
                );
            }
        }
        m
    }

    /// A 400 HU lumen of radius `lumen` in 40 HU tissue, 0.5 mm voxels, edge blurred over
    /// ~1 mm like a CT point-spread function.
    fn scan(lumen: f64) -> Volume {
        let n = 120usize;
        let h = 0.5;
        let o = -(n as f64 - 1.0) * h / 2.0;
        let mut data = Vec::with_capacity(n * n * n);
        for _k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    let (x, y) = (o + h * i as f64, o + h * j as f64);
                    let d = (x * x + y * y).sqrt() - lumen;
                    let f = 0.5 * (1.0 - (d / 0.5).tanh());
                    data.push((40.0 + 360.0 * f) as f32);
                }
            }
        }
        Volume::new([n; 3], data, Affine::scale_translate([h; 3], [o; 3])).expect("scan")
    }

    fn mean_inner_radius(m: &Mesh) -> f64 {
        let inner = lumen_nodes(m).expect("lumen nodes");
        let s: f64 = inner
            .iter()
            .map(|&(i, _)| {
                let x = m.nodes[i as usize];
                (x[0] * x[0] + x[1] * x[1]).sqrt()
            })
            .sum();
        s / inner.len() as f64
    }

    #[test]
    fn wall_moves_onto_the_lumen_edge_and_stays_valid() {
        // The net put the wall 2 mm inside a 13 mm lumen.
        let mut m = tube(11.0);
        let ct = scan(13.0);
        let rec = refine(&mut m, &ct, &RefineParams::default()).expect("refine");
        let r = mean_inner_radius(&m);
        assert!((r - 13.0).abs() < 0.25, "inner radius {r} (record {rec:?})");
        assert!(rec.edge_fraction[0] > 0.95, "{rec:?}");
        assert!(scaled_jacobians(&m).iter().all(|&sj| sj >= 0.1));
        // Already on the edge: hardly moves.
        let mut m = tube(13.0);
        let rec = refine(&mut m, &ct, &RefineParams::default()).expect("refine");
        assert!(rec.lumen_max_move_mm < 0.25, "{rec:?}");
    }

    #[test]
    fn no_contrast_no_move() {
        // Tissue everywhere: no edge the scan supports, so the net's mesh stands.
        let mut m = tube(11.0);
        let ct = Volume::new([40; 3], vec![40.0; 40 * 40 * 40], {
            Affine::scale_translate([1.0; 3], [-20.0; 3])
        })
        .expect("scan");
        let before = m.nodes.clone();
        let rec = refine(&mut m, &ct, &RefineParams::default()).expect("refine");
        assert_eq!(rec.edge_fraction, vec![0.0]);
        assert_eq!(m.nodes, before);
    }

    #[test]
    fn params_are_validated_by_name() {
        let p = RefineParams {
            smooth_mm: 0.0,
            ..RefineParams::default()
        };
        assert!(
            p.validate()
                .expect_err("refused")
                .contains("heart.refine.smooth_mm")
        );
    }
}
