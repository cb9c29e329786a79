//! The frame-alone check (issue 25, item 2): the radial force of the stent frame on its own,
//! crimped in a CalculiX nonlinear static analysis, to show that the frame mesh of the template
//! deck ([`crate::stent`]) has converged (the mesh-convergence note in stages/deck/README.md).
//!
//! # The model
//! - The frame of [`StentParams`] (C3D8R, as in the Abaqus deck; C3D8I as a reference,
//!   [`FrameCheckParams::element`]), nothing else.
//! - **Material: the austenite elasticity of the deck's Nitinol** (E_A, ν_A of
//!   [`crate::materials::NITINOL`], `*ELASTIC`), not the superelastic model: none of the
//!   built-in materials of the CalculiX 2.20 User's Manual is superelastic, and a
//!   linear elastic frame shows the mesh's bending stiffness without a transformation plateau
//!   that would hide it. The forces are therefore those of an elastic frame, higher than a
//!   superelastic one's beyond its transformation strain (≈ 1.3 % at σ_tL^S = 698 MPa and
//!   E_A = 51.7 GPa): a mesh measure, not the device's radial force.
//! - **Loading: the crimper as a prescribed radial displacement.** Every node of the frame's
//!   outer surface (the crimper's side) moves radially inwards, in a cylindrical system about
//!   the frame axis (`*TRANSFORM, TYPE=C`; dof 1 radial, 2 circumferential, 3 axial), free
//!   circumferentially and axially: a frictionless, bilateral crimper. The inflow crown tips
//!   are held circumferentially and axially, as in the deck's `CRIMP` step, which removes the
//!   rigid rotation and axial translation. One `*STEP, NLGEOM` per outer diameter of
//!   [`FrameCheckParams::diameters_mm`] (25 mm, 1 mm below the nominal, then 6 mm), each
//!   continuing from the last, in fixed increments.
//! - **Radial force** at a diameter: the sum over the outer-surface nodes of the radial
//!   component of the reaction forces (`*NODE PRINT` RF, global components, projected on each
//!   node's radial unit vector; the local system of `*TRANSFORM` is fixed to the undeformed
//!   positions, so that is the direction the constraint acts along), with the sign flipped, so
//!   that the force with which the frame pushes outwards against the crimper is positive.
//!
//! The nodal displacements are prescribed in the local system taken at the undeformed
//! positions: a node that also moves circumferentially by `t` ends at radius √(r² + t²)
//! instead of r. In a diamond lattice crimped uniformly the crossings and strut midpoints keep
//! their angle by symmetry, so `t` is the small departure of the bent struts from straight
//! lines between them; the achieved diameter is recorded per node set as the mean outer
//! radius (`FrameForce::achieved_outer_diameter_mm`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::ccx::{FeaCheckParams, run_ccx};
use crate::error::DeckError;
use crate::materials::NITINOL;
use crate::stent::StentParams;
use crate::text::{DeckWriter, num};

/// Parameters of the frame-alone check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FrameCheckParams {
    pub stent: StentParams,
    /// Outer diameters (mm) the frame is crimped to, one step each, decreasing from the
    /// nominal: 1 mm below the nominal (the force at the nominal diameter, issue 25: "small
    /// crimp, e.g. 1 mm"), then down to the template deck's crimped diameter, 6 mm
    /// ([`crate::template_deck::StepParams`]).
    pub diameters_mm: Vec<f64>,
    /// Hex formulation: `C3D8R`, as in the Abaqus deck (default), or `C3D8I` (incompatible
    /// modes: bending-accurate without hourglass modes, CalculiX 2.20 User's Manual §6.2), as
    /// a reference the C3D8R mesh should approach.
    pub element: FrameElement,
    /// Largest radial displacement per increment (mm): each step uses fixed increments of at
    /// most this (one increment for the 0.5 mm of the first step, 8 for the 9.5 mm from 25 to
    /// 6 mm); ccx halves an increment that does not converge.
    pub max_radial_increment_mm: f64,
    /// ccx executable, threads and wall-clock limit.
    pub ccx: String,
    pub threads: usize,
    pub timeout_s: u64,
}

impl Default for FrameCheckParams {
    fn default() -> FrameCheckParams {
        FrameCheckParams {
            stent: StentParams::default(),
            diameters_mm: vec![25.0, 6.0],
            element: FrameElement::C3D8R,
            max_radial_increment_mm: 1.25,
            ccx: "ccx".into(),
            threads: 2,
            timeout_s: 3600,
        }
    }
}

/// Hex formulation of the frame-alone check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FrameElement {
    C3D8R,
    C3D8I,
}

impl FrameElement {
    pub fn name(self) -> &'static str {
        match self {
            FrameElement::C3D8R => "C3D8R",
            FrameElement::C3D8I => "C3D8I",
        }
    }
}

/// Radial force at one diameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameForce {
    /// Outer diameter the step prescribed (mm).
    pub outer_diameter_mm: f64,
    /// Mean outer radius of the outer-surface nodes at the end of the step, doubled (mm).
    pub achieved_outer_diameter_mm: f64,
    /// Radial force (N): −Σ RF·e_r over the outer-surface nodes, positive outwards.
    pub radial_force_n: f64,
}

/// Result of one frame-alone run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameCheckResult {
    pub element: FrameElement,
    pub width_divisions: usize,
    pub thickness_divisions: usize,
    pub segments_per_strut: usize,
    pub n_nodes: usize,
    pub n_elements: usize,
    pub forces: Vec<FrameForce>,
    pub wall_time_s: f64,
}

/// Job name of the ccx run.
pub const JOB: &str = "frame";

/// Relative tolerance on the radius for a node to count as on the outer surface.
const OUTER_TOL: f64 = 1e-9;

impl FrameCheckParams {
    fn check(&self) -> Result<(), DeckError> {
        let bad = |reason: String| DeckError::Param {
            field: "frame_check",
            reason,
        };
        let mut last = self.stent.outer_diameter_mm;
        if self.diameters_mm.is_empty() {
            return Err(bad("no diameters".into()));
        }
        for &d in &self.diameters_mm {
            if !(d.is_finite() && d > 2.0 * self.stent.strut_thickness_mm && d < last) {
                return Err(bad(format!(
                    "diameter {d} mm: the diameters must decrease from the nominal {} mm and stay above twice the strut thickness",
                    self.stent.outer_diameter_mm
                )));
            }
            last = d;
        }
        if !(self.max_radial_increment_mm.is_finite() && self.max_radial_increment_mm > 0.0) {
            return Err(bad("max_radial_increment_mm must be positive".into()));
        }
        Ok(())
    }
}

/// The frame, its outer-surface nodes (indices) and the ccx deck.
pub struct FrameDeck {
    pub text: String,
    pub nodes: Vec<[f64; 3]>,
    pub outer: Vec<u32>,
    pub n_elements: usize,
}

/// Writes the frame-alone deck (node ids are indices + 1, element ids likewise).
pub fn frame_deck(p: &FrameCheckParams) -> Result<FrameDeck, DeckError> {
    p.check()?;
    let st = p.stent.build().map_err(|reason| DeckError::Param {
        field: "stent",
        reason,
    })?;
    let r_out = p.stent.outer_diameter_mm / 2.0;
    let outer: Vec<u32> = (0..st.part.nodes.len() as u32)
        .filter(|&i| {
            let x = st.part.nodes[i as usize];
            (x[0].hypot(x[1]) - r_out).abs() <= OUTER_TOL * r_out
        })
        .collect();
    let mut w = DeckWriter::with_capacity(st.part.hexes.len() * 80 + st.part.nodes.len() * 70);
    w.keyword("*HEADING");
    w.data("tavr-deck frame-alone check: crimped frame, austenite elasticity, NLGEOM");
    w.comment(&format!(
        "frame: {} x {} hexes through width x thickness, {} along each strut",
        p.stent.width_divisions, p.stent.thickness_divisions, p.stent.segments_per_strut
    ));
    w.keyword("*NODE, NSET=NALL");
    let ids: Vec<u64> = (1..=st.part.nodes.len() as u64).collect();
    w.node_lines("frame node", &ids, &st.part.nodes)?;
    w.keyword(&format!("*ELEMENT, TYPE={}, ELSET=FRAME", p.element.name()));
    for (k, h) in st.part.hexes.iter().enumerate() {
        w.element_line(k as u64 + 1, h.iter().map(|&n| n as u64 + 1));
    }
    w.keyword("*NSET, NSET=OUTER");
    w.list(outer.iter().map(|&n| n as u64 + 1));
    w.keyword("*NSET, NSET=INFLOW");
    w.list(st.inflow.iter().map(|&n| n as u64 + 1));
    w.comment("austenite elasticity of the deck's Nitinol (E_A, nu_A), not the superelastic model");
    w.keyword("*MATERIAL, NAME=NITINOL_A");
    w.keyword("*ELASTIC");
    w.data(&format!(
        "{}, {}",
        num("E_A", NITINOL[0])?,
        num("nu_A", NITINOL[1])?
    ));
    w.keyword("*SOLID SECTION, ELSET=FRAME, MATERIAL=NITINOL_A");
    w.comment("cylindrical system about the frame axis: dof 1 radial, 2 circumferential, 3 axial");
    w.keyword("*TRANSFORM, NSET=NALL, TYPE=C");
    w.data("0.0, 0.0, 0.0, 0.0, 0.0, 1.0");
    w.keyword("*BOUNDARY");
    w.data("INFLOW, 2, 3");
    let mut last = p.stent.outer_diameter_mm;
    for &d in &p.diameters_mm {
        let n_inc = ((last - d) / 2.0 / p.max_radial_increment_mm)
            .ceil()
            .max(1.0);
        last = d;
        w.comment(&format!("crimp to {d} mm outer diameter"));
        w.keyword("*STEP, NLGEOM, INC=10000");
        w.keyword("*STATIC");
        let inc = num("increment", 1.0 / n_inc)?;
        w.data(&format!("{inc}, 1.0, 1e-8, {inc}"));
        w.keyword("*BOUNDARY");
        w.data(&format!(
            "OUTER, 1, 1, {}",
            num("radial displacement", d / 2.0 - r_out)?
        ));
        // Printed at the step's last increment only (FREQUENCY counts increments; a large one
        // prints the last increment, which ccx always prints).
        w.keyword("*NODE PRINT, NSET=OUTER, GLOBAL=YES, FREQUENCY=10000");
        w.data("RF, U");
        // The same in the `.frd` results file, which the Abaqus metric code's tests read
        // (workflows/abaqus/test_tavr_metrics.py): another output route of the same solve.
        w.keyword("*NODE FILE, NSET=OUTER, GLOBAL=YES, FREQUENCY=10000");
        w.data("RF, U");
        w.keyword("*END STEP");
    }
    Ok(FrameDeck {
        text: w.out,
        nodes: st.part.nodes,
        outer,
        n_elements: st.part.hexes.len(),
    })
}

/// One printed block of a ccx `.dat` file: its variable header line and its rows.
struct DatBlock {
    what: String,
    time: f64,
    rows: Vec<(u64, [f64; 3])>,
}

fn dat_blocks(dat: &str) -> Vec<DatBlock> {
    let mut out: Vec<DatBlock> = Vec::new();
    let mut cur: Option<DatBlock> = None;
    for line in dat.lines() {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        if let Some((head, time)) = t.split_once(" and time ") {
            if let Some(b) = cur.take() {
                out.push(b);
            }
            cur = time.trim().parse::<f64>().ok().map(|time| DatBlock {
                what: head.to_string(),
                time,
                rows: Vec::new(),
            });
            continue;
        }
        let Some(b) = cur.as_mut() else { continue };
        let f: Vec<&str> = t.split_whitespace().collect();
        let (Some(id), Some(v)) = (
            f.first().and_then(|s| s.parse::<u64>().ok()),
            f.get(1..4).and_then(|v| {
                let v: Vec<f64> = v.iter().filter_map(|s| s.parse().ok()).collect();
                (v.len() == 3).then(|| [v[0], v[1], v[2]])
            }),
        ) else {
            continue;
        };
        b.rows.push((id, v));
    }
    out.extend(cur);
    out
}

/// Radial forces and achieved diameters per step from the `.dat` text of [`frame_deck`]'s
/// run: the last `forces` and `displacements` blocks of each step (step k ends at total time
/// k, the step periods being 1).
pub fn forces_from_dat(
    dat: &str,
    deck: &FrameDeck,
    diameters_mm: &[f64],
) -> Result<Vec<FrameForce>, String> {
    let blocks = dat_blocks(dat);
    let mut out = Vec::new();
    for (k, &d) in diameters_mm.iter().enumerate() {
        let t_end = (k + 1) as f64;
        let find = |prefix: &str| {
            blocks
                .iter()
                .rev()
                .find(|b| b.what.starts_with(prefix) && (b.time - t_end).abs() < 1e-6)
                .ok_or_else(|| format!("no `{prefix}` block at the end of step {}", k + 1))
        };
        let rf = find("forces")?;
        let u = find("displacements")?;
        if rf.rows.len() != deck.outer.len() || u.rows.len() != deck.outer.len() {
            return Err(format!(
                "step {}: {} forces and {} displacements for {} outer nodes",
                k + 1,
                rf.rows.len(),
                u.rows.len(),
                deck.outer.len()
            ));
        }
        let mut force = 0.0;
        for (id, f) in &rf.rows {
            let x = deck
                .nodes
                .get((*id as usize).wrapping_sub(1))
                .ok_or_else(|| format!("unknown node {id}"))?;
            let r = x[0].hypot(x[1]);
            force -= (f[0] * x[0] + f[1] * x[1]) / r;
        }
        let mut r_sum = 0.0;
        for (id, v) in &u.rows {
            let x = deck
                .nodes
                .get((*id as usize).wrapping_sub(1))
                .ok_or_else(|| format!("unknown node {id}"))?;
            r_sum += (x[0] + v[0]).hypot(x[1] + v[1]);
        }
        out.push(FrameForce {
            outer_diameter_mm: d,
            achieved_outer_diameter_mm: 2.0 * r_sum / u.rows.len() as f64,
            radial_force_n: force,
        });
    }
    Ok(out)
}

/// Writes the deck into `dir`, runs ccx there and reads the radial forces.
pub fn run(p: &FrameCheckParams, dir: &Path) -> Result<FrameCheckResult, DeckError> {
    let deck = frame_deck(p)?;
    let inp = dir.join(format!("{JOB}.inp"));
    std::fs::write(&inp, &deck.text).map_err(|source| DeckError::Write { path: inp, source })?;
    let cp = FeaCheckParams {
        ccx: p.ccx.clone(),
        threads: p.threads,
        timeout_s: p.timeout_s,
        ..FeaCheckParams::default()
    };
    let ran = run_ccx(dir, JOB, &cp)?;
    let fail = |reason: String| DeckError::NotConverged {
        dir: dir.to_path_buf(),
        reasons: vec![reason],
    };
    if ran.timed_out {
        return Err(fail(format!("ccx timed out after {} s", p.timeout_s)));
    }
    if ran.exit_code != Some(0) || !ran.stdout.contains("Job finished") {
        let tail: Vec<&str> = ran.stdout.lines().rev().take(5).collect();
        return Err(fail(format!(
            "ccx exit {:?}: {}",
            ran.exit_code,
            tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
        )));
    }
    if ran.stdout.contains("*ERROR") || ran.stdout.contains("parameter not recognized") {
        return Err(fail("ccx reported an error or skipped a card".into()));
    }
    let dat_path = dir.join(format!("{JOB}.dat"));
    let dat = std::fs::read_to_string(&dat_path).map_err(|source| DeckError::Read {
        path: dat_path,
        source,
    })?;
    let forces = forces_from_dat(&dat, &deck, &p.diameters_mm).map_err(fail)?;
    Ok(FrameCheckResult {
        element: p.element,
        width_divisions: p.stent.width_divisions,
        thickness_divisions: p.stent.thickness_divisions,
        segments_per_strut: p.stent.segments_per_strut,
        n_nodes: deck.nodes.len(),
        n_elements: deck.n_elements,
        forces,
        wall_time_s: ran.wall_time_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deck_prescribes_the_outer_surface_per_step() {
        let p = FrameCheckParams::default();
        let d = frame_deck(&p).expect("deck");
        let st = p.stent.build().expect("frame");
        // Outer surface: one of the thickness_divisions + 1 node layers.
        assert_eq!(
            d.outer.len() * (p.stent.thickness_divisions + 1),
            st.part.nodes.len()
        );
        assert_eq!(
            d.text.matches("*STEP, NLGEOM").count(),
            p.diameters_mm.len()
        );
        assert!(
            d.text.contains("OUTER, 1, 1, -5.000000000e-1\n"),
            "25 mm: 0.5 mm inwards"
        );
        assert!(
            d.text.contains("OUTER, 1, 1, -1.000000000e1\n"),
            "6 mm: 10 mm inwards"
        );
        assert!(d.text.contains("*ELASTIC\n5.170000000e4, 3.000000000e-1\n"));
        let bad = FrameCheckParams {
            diameters_mm: vec![20.0, 22.0],
            ..FrameCheckParams::default()
        };
        assert!(frame_deck(&bad).is_err());
    }

    #[test]
    fn radial_force_is_the_outward_sum_of_radial_reactions() {
        // Two outer nodes on the x and y axes, reactions pointing inwards (the crimper pushes
        // the frame in): 3 N + 4 N outward force; the tangential parts do not count.
        let deck = FrameDeck {
            text: String::new(),
            nodes: vec![[10.0, 0.0, 0.0], [0.0, 10.0, 0.0]],
            outer: vec![0, 1],
            n_elements: 0,
        };
        let dat = "\n forces (fx,fy,fz) for set OUTER and time  0.1000000E+01\n\n         1 -3.0E+00  5.0E-01  0.0E+00\n         2  2.0E+00 -4.0E+00  0.0E+00\n\n displacements (vx,vy,vz) for set OUTER and time  0.1000000E+01\n\n         1 -1.0E+00  0.0E+00  0.0E+00\n         2  0.0E+00 -1.0E+00  0.0E+00\n";
        let f = forces_from_dat(dat, &deck, &[18.0]).expect("forces");
        assert_eq!(f.len(), 1);
        assert!((f[0].radial_force_n - 7.0).abs() < 1e-12);
        assert!((f[0].achieved_outer_diameter_mm - 18.0).abs() < 1e-12);
        assert!(forces_from_dat(dat, &deck, &[18.0, 12.0]).is_err());
    }
}
