//! A parametric self-expanding stent frame (diamond cells, a hex mesh) and the crimper (a
//! cylinder of surface elements), in a local frame: axis +z, lowest point of the frame at
//! z = 0.
//!
//! # Construction
//! Unrolled, a diamond-cell frame is a square lattice turned by 45°: with u, v the lattice
//! coordinates, s = (u − v)·c_w/2 along the circumference and z = (u + v)·c_h/2 along the axis,
//! the struts are the bands |u − k| < a and |v − m| < a. A (u, v) grid with breakpoints at
//! k ± a, `width_divisions` equal divisions of each band [k − a, k + a] and
//! `segments_per_strut` divisions in between makes every strut `width_divisions` cells wide
//! and every strut crossing (crown) `width_divisions`² cells. Both lattice directions use the
//! same grid, so where a u-strut runs into a crossing its cells meet the crossing's cells
//! node to node: the quad mesh is conforming. Each quad is extruded through the strut
//! thickness into `thickness_divisions` hexes (layers at equal radial steps, shared by every
//! strut). Going once round the circumference is the shift (u, v) → (u + N, v − N), an
//! integer shift of the grid indices, which glues the seam. A frame `rows` cells long spans
//! u + v ∈ [0, 2·rows]; its crowns at both ends are rhombi whose outer vertex is a single node
//! column, so the lowest point of the frame is exactly the inflow crown tips.
//!
//! This is a generic CoreValve-like frame (Pak et al. 2024 used the vendor's 26 mm CoreValve
//! geometry, which we do not have): a straight 26 mm tube of diamond cells, without the
//! flared outflow.

use std::collections::HashMap;
use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

use crate::geom::V3;

/// Stent frame parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StentParams {
    /// Nominal (stress-free) outer diameter: 26 mm (Pak et al. 2024 §V-F, 26 mm CoreValve).
    pub outer_diameter_mm: f64,
    /// Cells around the circumference: 15, the inflow cell count of the CoreValve frame as
    /// counted on the device photographs in the Medtronic IFU (representative).
    pub cells_around: usize,
    /// Cells along the axis.
    pub rows: usize,
    /// Axial extent of one diamond cell (mm). 4 rows × 10 mm ≈ 40 mm: the inflow + waist of a
    /// 26 mm CoreValve (≈ 55 mm long with its flare, which we omit).
    pub cell_height_mm: f64,
    /// Strut width in the cylinder surface (mm); representative laser-cut Nitinol frames are
    /// 0.2–0.4 mm.
    pub strut_width_mm: f64,
    /// Strut (wall) thickness (mm), radial; same range.
    pub strut_thickness_mm: f64,
    /// Hexes along each strut between crowns: 20. The frame-alone CalculiX check
    /// ([`crate::frame_check`], README "Frame mesh and its convergence") found C3D8R struts
    /// with 5 or 10 hexes along them too stiff: their radial force at the crimped diameter
    /// drops by 28 % from 5 to 10 and by 10 % from 10 to 20 (long, thin hexes, ≈ 1.1 mm by
    /// 0.1 mm at 5, carry part of the struts' bending through hourglass stiffness).
    pub segments_per_strut: usize,
    /// Hexes across the strut width (in the cylinder surface): 3 (issue 25 asks for ≥ 3).
    /// A reduced-integration hex (C3D8R, one integration point) has no stiffness of its own
    /// in pure bending (an hourglass mode, which only the hourglass control resists), so a
    /// strut one element wide bends through hourglass stiffness alone; with n layers the
    /// layers' membrane stretching carries the bending, (1 − 1/n²) of the exact stiffness of
    /// a rectangular section for uniform layers (the layers' Σ A·z² against ∫ z² dA: 89 % at
    /// n = 3, 94 % at n = 4). Getting Started with Abaqus, "Reduced integration", Table 1
    /// (cantilever, C3D8R): tip deflection 1.323 × exact at 2 elements through the depth,
    /// 1.063 at 4. What 3 costs against 4 for this frame is measured by the frame-alone
    /// CalculiX check (README, "Frame mesh and its convergence").
    pub width_divisions: usize,
    /// Hexes through the strut (wall) thickness, radially; same reasoning as
    /// `width_divisions`, for the bending out of the cylinder surface as the frame's
    /// curvature changes on crimping.
    pub thickness_divisions: usize,
}

impl Default for StentParams {
    fn default() -> StentParams {
        StentParams {
            outer_diameter_mm: 26.0,
            cells_around: 15,
            rows: 4,
            cell_height_mm: 10.0,
            strut_width_mm: 0.3,
            strut_thickness_mm: 0.4,
            segments_per_strut: 20,
            width_divisions: 3,
            thickness_divisions: 3,
        }
    }
}

/// Crimper parameters: a cylinder of surface elements (SFM3D4R with `*SURFACE SECTION`) whose
/// nodes are all displacement-driven, so it has no stiffness of its own to store energy and
/// only its surface matters (Abaqus Analysis User's Guide, "Surface elements": elements with
/// no inherent stiffness, used to carry contact surfaces; the Confluent Medical
/// shape-setting deck drives its expansion cylinder the same way). A rigid body cannot
/// crimp: its radius cannot change.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CrimperParams {
    /// Radial gap between the stent's outer surface and the crimper at the start (mm), so the
    /// two do not touch before crimping.
    pub gap_mm: f64,
    /// Axial overhang beyond each end of the stent (mm).
    pub overhang_mm: f64,
    /// Divisions around and along.
    pub n_theta: usize,
    pub n_axial: usize,
}

impl Default for CrimperParams {
    fn default() -> CrimperParams {
        CrimperParams {
            gap_mm: 0.5,
            overhang_mm: 3.0,
            n_theta: 60,
            n_axial: 30,
        }
    }
}

/// A quadrilateral surface mesh in the local stent frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QuadPart {
    pub nodes: Vec<V3>,
    /// Quads, Abaqus SFM3D4R order; the normal (right-hand rule) points radially outwards, so
    /// the face towards the stent is the negative one (SNEG).
    pub quads: Vec<[u32; 4]>,
}

/// A hex mesh in the local stent frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HexPart {
    pub nodes: Vec<V3>,
    /// Hexes, Abaqus C3D8 order, positive volume.
    pub hexes: Vec<[u32; 8]>,
}

/// The generated frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Stent {
    pub part: HexPart,
    /// Nodes at the inflow crown tips (z = 0): held axially during crimping.
    pub inflow: Vec<u32>,
    /// Nodes at the outflow crown tips (highest z): held axially and circumferentially during
    /// release, as the delivery system holds the outflow end of a self-expanding frame.
    pub outflow: Vec<u32>,
    /// Frame length (mm) at the nominal diameter.
    pub length_mm: f64,
}

/// Largest number of divisions along, across or through a strut that [`StentParams::check`]
/// accepts (64 along a strut with 3 × 3 across it is ≈ 1.5·10⁵ hexes for the default frame;
/// 64 along, across and through would be ≈ 10⁸).
pub const MAX_DIVISIONS: usize = 64;

impl StentParams {
    /// Checks the parameters describe a buildable frame.
    pub fn check(&self) -> Result<(), String> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(pos(self.outer_diameter_mm)
            && pos(self.cell_height_mm)
            && pos(self.strut_width_mm)
            && pos(self.strut_thickness_mm))
        {
            return Err("dimensions must be positive".into());
        }
        if self.cells_around < 3 || self.rows < 1 || self.segments_per_strut < 1 {
            return Err("need ≥ 3 cells around, ≥ 1 row, ≥ 1 segment per strut".into());
        }
        for (what, n) in [
            ("segments_per_strut", self.segments_per_strut),
            ("width_divisions", self.width_divisions),
            ("thickness_divisions", self.thickness_divisions),
        ] {
            if !(1..=MAX_DIVISIONS).contains(&n) {
                return Err(format!("{what} = {n}: need 1 to {MAX_DIVISIONS}"));
            }
        }
        if self.strut_thickness_mm * 2.0 >= self.outer_diameter_mm {
            return Err("strut thickness exceeds the radius".into());
        }
        if self.band_half_width() >= 0.25 {
            return Err("struts too wide for the cell size".into());
        }
        Ok(())
    }

    /// Mid-wall radius.
    pub fn r_mid(&self) -> f64 {
        self.outer_diameter_mm / 2.0 - self.strut_thickness_mm / 2.0
    }

    /// Circumferential period of one cell at mid-wall (mm).
    fn cell_width(&self) -> f64 {
        2.0 * PI * self.r_mid() / self.cells_around as f64
    }

    /// Half-width `a` of a strut band in lattice units.
    fn band_half_width(&self) -> f64 {
        let (cw, ch) = (self.cell_width(), self.cell_height_mm);
        // Band |u − k| < a has width 2a·det/|∂v| with det = cw·ch/2 and |∂v| = ½√(cw² + ch²).
        self.strut_width_mm * (cw * cw + ch * ch).sqrt() / 2.0 / (cw * ch)
    }

    /// Predicted frame length when crimped to `outer_diameter_mm` (inextensible struts: each
    /// strut keeps its length while its circumferential projection shrinks with the radius).
    pub fn crimped_length(&self, outer_diameter_mm: f64) -> f64 {
        let (cw, ch) = (self.cell_width(), self.cell_height_mm);
        let r_c = outer_diameter_mm / 2.0 - self.strut_thickness_mm / 2.0;
        let cwc = cw * r_c / self.r_mid();
        let half = ((cw / 2.0).powi(2) + (ch / 2.0).powi(2) - (cwc / 2.0).powi(2)).sqrt();
        let a = self.band_half_width();
        2.0 * self.rows as f64 * half + 2.0 * a * 2.0 * half
    }

    /// Builds the frame.
    pub fn build(&self) -> Result<Stent, String> {
        self.check()?;
        let n = self.cells_around as i64;
        let m = self.segments_per_strut as i64;
        let wd = self.width_divisions as i64;
        let nt = self.thickness_divisions;
        let rows = self.rows as i64;
        let a = self.band_half_width();
        let ch = self.cell_height_mm;
        let p = wd + m; // grid points per lattice unit
        // Offsets of a unit's grid points from its integer k: the band [k − a, k + a) in `wd`
        // equal steps, then the strut between bands [k + a, k + 1 − a) in `m`.
        let off: Vec<f64> = (0..wd)
            .map(|j| -a + 2.0 * a * j as f64 / wd as f64)
            .chain((0..m).map(|j| a + j as f64 * (1.0 - 2.0 * a) / m as f64))
            .collect();
        let val = |i: i64| i.div_euclid(p) as f64 + off[i.rem_euclid(p) as usize];
        let is_band = |i: i64| i.rem_euclid(p) < wd;
        let unit = |i: i64| i.div_euclid(p) as f64;
        let r_out = self.outer_diameter_mm / 2.0;
        let radii: Vec<f64> = (0..=nt)
            .map(|j| r_out - self.strut_thickness_mm * (nt - j) as f64 / nt as f64)
            .collect();
        let mut part = HexPart::default();
        let mut index: HashMap<(i64, i64, usize), u32> = HashMap::new();
        let period = 2 * n * p;
        let mut node = |part: &mut HexPart, iu: i64, iv: i64, layer: usize| -> u32 {
            let key = (iu + iv, (iu - iv).rem_euclid(period), layer);
            *index.entry(key).or_insert_with(|| {
                let (u, v) = (val(iu), val(iv));
                let theta = PI * (u - v) / n as f64;
                let z = (u + v) * ch / 2.0 + a * ch;
                let r = radii[layer];
                part.nodes.push([r * theta.cos(), r * theta.sin(), z]);
                (part.nodes.len() - 1) as u32
            })
        };
        let (lo, hi) = (-(n + 2) * p, (rows + n + 2) * p);
        for iu in lo..hi {
            for iv in lo..hi {
                // One cell of each orbit of the seam shift (iu, iv) → (iu + N·p, iv − N·p),
                // chosen on the integer indices: a test on the cells' (u − v) in floating point
                // would take a crossing's diagonal sub-cells twice or not at all, depending on
                // how u − v rounds at the seam (and so on the diameter).
                if !(0..period).contains(&(iu - iv)) {
                    continue;
                }
                let (uc, vc) = ((val(iu) + val(iu + 1)) / 2.0, (val(iv) + val(iv + 1)) / 2.0);
                let in_u = is_band(iu) && {
                    let k = unit(iu);
                    vc > -k - a && vc < 2.0 * rows as f64 - k + a
                };
                let in_v = is_band(iv) && {
                    let k = unit(iv);
                    uc > -k - a && uc < 2.0 * rows as f64 - k + a
                };
                if !(in_u || in_v) {
                    continue;
                }
                let q = [(iu, iv), (iu + 1, iv), (iu + 1, iv + 1), (iu, iv + 1)];
                for layer in 0..nt {
                    let mut h = [0u32; 8];
                    for (k, &(x, y)) in q.iter().enumerate() {
                        h[k] = node(&mut part, x, y, layer);
                        h[k + 4] = node(&mut part, x, y, layer + 1);
                    }
                    part.hexes.push(h);
                }
            }
        }
        let zmin = part
            .nodes
            .iter()
            .map(|x| x[2])
            .fold(f64::INFINITY, f64::min);
        let zmax = part
            .nodes
            .iter()
            .map(|x| x[2])
            .fold(f64::NEG_INFINITY, f64::max);
        let inflow: Vec<u32> = (0..part.nodes.len() as u32)
            .filter(|&i| part.nodes[i as usize][2] < zmin + 1e-9)
            .collect();
        let outflow: Vec<u32> = (0..part.nodes.len() as u32)
            .filter(|&i| part.nodes[i as usize][2] > zmax - 1e-9)
            .collect();
        // Each crown tip is one node column through the thickness.
        let tips = (nt + 1) * self.cells_around;
        if zmin.abs() > 1e-9 || inflow.len() != tips || outflow.len() != tips {
            return Err(format!(
                "frame construction: lowest z {zmin}, {} inflow and {} outflow tip nodes",
                inflow.len(),
                outflow.len()
            ));
        }
        Ok(Stent {
            part,
            inflow,
            outflow,
            length_mm: zmax - zmin,
        })
    }
}

impl CrimperParams {
    /// Builds the crimper around a stent of outer diameter `d` and length `len`.
    pub fn build(&self, d: f64, len: f64) -> QuadPart {
        let r = self.r_inner(d);
        let (nt, na) = (self.n_theta.max(3), self.n_axial.max(1));
        let z0 = -self.overhang_mm;
        let dz = (len + 2.0 * self.overhang_mm) / na as f64;
        let mut part = QuadPart::default();
        let id = |j: usize, k: usize| ((j % nt) * (na + 1) + k) as u32;
        for j in 0..nt {
            let t = 2.0 * PI * j as f64 / nt as f64;
            for k in 0..=na {
                part.nodes
                    .push([r * t.cos(), r * t.sin(), z0 + k as f64 * dz]);
            }
        }
        for j in 0..nt {
            for k in 0..na {
                part.quads
                    .push([id(j, k), id(j + 1, k), id(j + 1, k + 1), id(j, k + 1)]);
            }
        }
        part
    }

    /// Radius of the crimper before crimping.
    pub fn r_inner(&self, stent_outer_diameter: f64) -> f64 {
        stent_outer_diameter / 2.0 + self.gap_mm
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tavr_mesh::{ComponentKind, Element, Mesh};

    fn as_mesh(p: &HexPart) -> Mesh {
        let mut m = Mesh::new();
        for x in &p.nodes {
            m.add_node(*x);
        }
        let c = m.add_component("S", ComponentKind::Thin);
        for h in &p.hexes {
            m.add_element(c, Element::hex(*h));
        }
        m
    }

    #[test]
    fn frame_is_valid_and_closed_round() {
        let s = StentParams::default();
        let st = s.build().expect("build");
        let m = as_mesh(&st.part);
        let q = tavr_mesh::quality::summary(&m);
        assert_eq!(q.n_nonpositive(), 0);
        assert!(
            q.min_scaled_jacobian() > 0.5,
            "min SJ {}",
            q.min_scaled_jacobian()
        );
        // One connected frame, glued at the seam.
        assert_eq!(m.connected_pieces(|_| true), 1);
        let r_out = st
            .part
            .nodes
            .iter()
            .map(|x| x[0].hypot(x[1]))
            .fold(0.0, f64::max);
        assert!((r_out - 13.0).abs() < 1e-9);
        assert!((st.length_mm - 40.0).abs() < 1.0, "length {}", st.length_mm);
        // Crimped frames get longer, not shorter.
        let lc = s.crimped_length(6.0);
        assert!(lc > st.length_mm && lc < 1.3 * st.length_mm, "crimped {lc}");
    }

    /// Quads of the unrolled frame: per lattice unit cell one crossing (w × w) and two strut
    /// halves (w × m each), 2·N·rows unit cells, plus the N crossings of one end's crowns.
    fn expected_quads(s: &StentParams) -> usize {
        let (w, m) = (s.width_divisions, s.segments_per_strut);
        2 * s.cells_around * s.rows * (w * w + 2 * w * m) + s.cells_around * w * w
    }

    /// The boundary of a conforming hex mesh is a closed, oriented surface: every directed
    /// edge of its outward faces appears once and its reverse once. A hanging node (a face
    /// split on one side only) leaves edges seen once.
    fn assert_closed_boundary(m: &Mesh) {
        let faces = m.boundary_faces(|_| true);
        let mut edges: HashMap<(u32, u32), usize> = HashMap::new();
        for (_, f) in &faces {
            let n = &f.n[..f.len as usize];
            for k in 0..n.len() {
                *edges.entry((n[k], n[(k + 1) % n.len()])).or_default() += 1;
            }
        }
        for (&(a, b), &c) in &edges {
            assert_eq!(c, 1, "edge {a}-{b} used {c} times");
            assert_eq!(edges.get(&(b, a)), Some(&1), "edge {a}-{b} has no twin");
        }
    }

    fn volume(m: &Mesh) -> f64 {
        m.elements
            .iter()
            .map(|e| {
                let x: Vec<[f64; 3]> = e.nodes().iter().map(|&n| m.nodes[n as usize]).collect();
                tavr_mesh::quality::signed_volume(e.kind, &x)
            })
            .sum()
    }

    #[test]
    fn divisions_through_width_and_thickness_keep_the_mesh_conforming() {
        let one = StentParams {
            width_divisions: 1,
            thickness_divisions: 1,
            ..StentParams::default()
        };
        let v1 = volume(&as_mesh(&one.build().expect("1 × 1").part));
        for (w, t, m) in [
            (1, 1, 5),
            (3, 3, 5),
            (4, 4, 5),
            (3, 3, 10),
            (2, 5, 3),
            (3, 3, 20),
        ] {
            let s = StentParams {
                width_divisions: w,
                thickness_divisions: t,
                segments_per_strut: m,
                ..StentParams::default()
            };
            let st = s.build().expect("build");
            assert_eq!(st.part.hexes.len(), t * expected_quads(&s), "{w}×{t}×{m}");
            assert_eq!(st.part.nodes.len() % (t + 1), 0);
            assert_eq!(st.inflow.len(), (t + 1) * s.cells_around);
            let mesh = as_mesh(&st.part);
            let q = tavr_mesh::quality::summary(&mesh);
            assert_eq!(q.n_nonpositive(), 0, "{w}×{t}×{m}");
            assert!(q.min_scaled_jacobian() > 0.5, "{w}×{t}×{m}");
            assert_eq!(mesh.connected_pieces(|_| true), 1, "{w}×{t}×{m}");
            assert_closed_boundary(&mesh);
            // The same frame, only divided more finely (chords round the circumference shorten).
            let v = volume(&mesh);
            assert!(
                (v / v1 - 1.0).abs() < 2e-3,
                "{w}×{t}×{m}: volume {v} vs {v1}"
            );
        }
        // The default: 3 × 3 through width and thickness (issue 25), 20 along each strut.
        let d = StentParams::default();
        assert_eq!(
            (
                d.width_divisions,
                d.thickness_divisions,
                d.segments_per_strut
            ),
            (3, 3, 20)
        );
        assert_eq!(d.build().expect("default").part.hexes.len(), 46_845);
    }

    #[test]
    fn connectivity_does_not_depend_on_the_diameter() {
        // Every device size shares the template deck's frame connectivity (crate::devices).
        for (w, t) in [(1, 1), (3, 3), (4, 4)] {
            let at = |d: f64| {
                StentParams {
                    outer_diameter_mm: d,
                    width_divisions: w,
                    thickness_divisions: t,
                    ..StentParams::default()
                }
                .build()
                .expect("build")
                .part
                .hexes
            };
            let base = at(26.0);
            for d in [20.0, 23.0, 29.0, 34.0] {
                assert!(at(d) == base, "{w} x {t} at {d} mm");
            }
        }
    }

    #[test]
    fn divisions_are_validated() {
        for (w, t) in [(0, 3), (3, 0), (MAX_DIVISIONS + 1, 3)] {
            let s = StentParams {
                width_divisions: w,
                thickness_divisions: t,
                ..StentParams::default()
            };
            assert!(s.check().is_err(), "{w} × {t} accepted");
        }
        // A manifest written before the divisions existed reads as the default 3 × 3.
        let old: StentParams = serde_json::from_str(r#"{"segments_per_strut": 5}"#).expect("json");
        assert_eq!((old.width_divisions, old.thickness_divisions), (3, 3));
    }
}
