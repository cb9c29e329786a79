//! The reviewed template deck of a bundle (`fea_templates/<bundle>/tavr/`): an Abaqus/Explicit
//! TAVR deployment deck for the template heart, after Pak et al., IEEE TMI 2024, §V-F:
//!
//! 1. a self-expanding Nitinol frame ([`crate::stent`]), coaxial with the aortic root, its lowest
//!    point 5 mm below the annulus plane (the plane through the three hinges);
//! 2. step `CRIMP`: a crimper (a cylinder of SFM3D4R surface elements with `*SURFACE
//!    SECTION`, every node displacement-driven, so it stores no energy) moves radially inwards
//!    and crimps the frame to 6 mm outer diameter; the inflow crown tips are held axially, so
//!    the lowest point stays put; general contact: frame–crimper and frame self-contact;
//! 3. step `RELEASE`: the crimper is pulled axially towards the ascending aorta while the
//!    outflow crown tips are held axially and circumferentially (the delivery system's hold on
//!    the outflow end), so the frame expands from its inflow end; general contact adds
//!    stent–tissue contact with friction 0.1, leaflet–wall contact, and calcium–tissue contact
//!    with the pairs that share nodes (stitched calcification) excluded;
//!
//! with the distal aortic ring and the LV base ring free to move radially only (cylindrical
//! `*TRANSFORM`, θ and axial dofs fixed). Outputs per step (`outputs` in [`generate`]): field
//! U, S, LE, the frame's SDV (the superelastic state variables), the general-contact
//! stresses CSTRESS and nodal forces CFORCE; history ALLKE, ALLIE, ALLAE, ALLWK, ETOTAL and DMASS (`*ENERGY
//! OUTPUT`: a quasi-static run keeps ALLKE a few % of ALLIE, and DMASS shows what the mass
//! scaling added) and the total contact force CFN, CFS on the annulus (`ANNULUS_S`) and LVOT
//! (`LVOT_S`) regions; `*RESTART, WRITE` so an interrupted job can be recovered.
//!
//! # What the deck stage changes
//! The template is a complete, valid deck for the template heart. The deck stage
//! ([`crate::deck`]) rewrites only (a) `*NODE` data lines (heart, stent and crimper
//! coordinates, ids kept, never renumbered), (b) `*TRANSFORM` data lines (axis
//! points, numbers only), (c) the `*HEADING` text line, (e) the crimper's travel in its two
//! `*BOUNDARY` data lines `CRIMPER_NODES, 1, 1, …` and `CRIMPER_NODES, 3, 3, …` (numbers only:
//! the chosen device size's, [`crate::devices`]), and (d) the `** @TAVR-DECK …` marker
//! comments, where it inserts the calcification nodes, C3D4 tets, surfaces, section and its
//! contact inclusion and exclusions. Every
//! keyword line of a study deck is therefore a keyword line of this reviewed template or one of
//! the fixed calcification keyword lines.
//!
//! Flat deck (no `*PART`/`*INSTANCE`), names from the generator only, no `*INCLUDE` or
//! `*PARAMETER` (`*INCLUDE` opens any path and Abaqus evaluates `*PARAMETER` values as Python:
//! Abaqus Keywords Reference, *INCLUDE and *PARAMETER). The deck cannot be run here (no Abaqus
//! licence); before first production use run `abaqus datacheck` on one study deck.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tavr_mesh::{ElementKind, Mesh};
use tavr_template::bundle::Bundle;

use crate::ccx::{RADIAL_RINGS, axis_line, ring_axis, write_mesh_blocks};
use crate::error::DeckError;
use crate::geom::{RootFrame, V3, add, scale};
use crate::materials::{self, TissueMaterials};
use crate::stent::{CrimperParams, QuadPart, StentParams};
use crate::study::{self, CA_ELSET, Split};
use crate::text::{DeckWriter, check_deck, check_unique, num};

/// Folder of the template deck inside a bundle.
pub const DIR: &str = "tavr";
/// Template deck file.
pub const DECK_FILE: &str = "tavr_template.inp";
/// Template manifest file (written last: a folder with a manifest is complete).
pub const MANIFEST_FILE: &str = "template.json";
/// Manifest format version.
/// 2: the crimper (SFM3D4R surface elements) replaces the C3D8R sheath.
/// 3: the frame has several hexes through each strut's width and thickness
/// (`stent.width_divisions`, `stent.thickness_divisions`).
pub const FORMAT: u32 = 3;

/// First id of the device blocks. Heart and calcification ids must stay below it; the fine
/// template has 107,769 nodes, so there is room for 99× that.
pub const STENT_ID0: u64 = 10_000_000;
pub const CRIMPER_ID0: u64 = 11_000_000;
/// Element type of the frame's hexes: reduced integration, with enhanced hourglass control
/// (`CONTROLS=HG_ENH` on its section), several through each strut's width and thickness
/// ([`StentParams::width_divisions`], [`StentParams::thickness_divisions`]).
pub const STENT_ELEMENT_TYPE: &str = "C3D8R";

/// The Abaqus element type the template deck writes for a heart element kind.
pub fn abaqus_type(kind: ElementKind) -> &'static str {
    match kind {
        ElementKind::Hex8 => "C3D8R",
        ElementKind::Tet4 => "C3D4",
        ElementKind::Wedge6 => "C3D6",
        ElementKind::Pyramid5 => "C3D5",
    }
}

/// Ids at or above this are reserved for the device.
pub const RESERVED_FROM: u64 = STENT_ID0 + 1;

/// Marker comments the deck stage replaces.
pub const MARK_CA_NODES: &str = "** @TAVR-DECK CA NODES";
pub const MARK_CA_ELEMENTS: &str = "** @TAVR-DECK CA ELEMENTS";
pub const MARK_CA_SURFACE: &str = "** @TAVR-DECK CA SURFACE";
pub const MARK_CA_SECTION: &str = "** @TAVR-DECK CA SECTION";
/// In the `RELEASE` step's `*CONTACT INCLUSIONS`: calcium–tissue inclusion and the exclusions
/// of the components the calcification shares nodes with.
pub const MARK_CA_CONTACT: &str = "** @TAVR-DECK CA CONTACT";
/// Every marker, in template order.
pub const MARKERS: [&str; 5] = [
    MARK_CA_NODES,
    MARK_CA_ELEMENTS,
    MARK_CA_SURFACE,
    MARK_CA_SECTION,
    MARK_CA_CONTACT,
];
/// Element-based surface of the calcification (inserted by the deck stage).
pub const CA_SURFACE: &str = "CA_S";

/// Template deck heading text. A study deck's heading names its study instead
/// ([`crate::deck::Provenance::heading`]): study ids are checked to be 1–64 ASCII letters,
/// digits, `-`, `_` or `.` there, which can neither end the line nor start a keyword (Abaqus
/// reads a line starting with `*` as a keyword and `**` as a comment). Keeping patient
/// identifiers out of decks is the cohort author's part: pipeline/COHORT.md asks for
/// pseudonymous study ids.
pub const HEADING_TEMPLATE: &str =
    "TAVR deployment, Abaqus/Explicit: template heart (tavr-deck template deck)";

/// Step and contact settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StepParams {
    /// Crimped outer diameter: 6 mm (Pak et al. 2024 §V-F, after their ref. [12]).
    pub crimp_outer_diameter_mm: f64,
    /// Stent–tissue friction 0.1 (Pak et al. 2024 §V-F, after their ref. [54]).
    pub friction: f64,
    /// Step times (s). Quasi-static explicit runs keep kinetic energy a few % of internal
    /// energy; 20 ms + 30 ms at the mass-scaled increment below is 5·10⁴ increments.
    pub crimp_time_s: f64,
    pub release_time_s: f64,
    /// `*FIXED MASS SCALING, DT=…, TYPE=BELOW MIN` target increment (s).
    pub mass_scaling_dt_s: f64,
    /// Field output frames per step.
    pub field_intervals: u32,
    /// History output points per step (energies, contact forces).
    pub history_intervals: u32,
    /// Restart frames per step.
    pub restart_intervals: u32,
    /// Extra axial pull of the crimper beyond its own length (mm).
    pub pull_margin_mm: f64,
}

impl Default for StepParams {
    fn default() -> StepParams {
        StepParams {
            crimp_outer_diameter_mm: 6.0,
            friction: 0.1,
            crimp_time_s: 0.02,
            release_time_s: 0.03,
            mass_scaling_dt_s: 1e-6,
            field_intervals: 20,
            history_intervals: 200,
            restart_intervals: 2,
            pull_margin_mm: 5.0,
        }
    }
}

/// Everything the template deck is generated from (recorded in its manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TemplateDeckParams {
    pub stent: StentParams,
    pub crimper: CrimperParams,
    pub steps: StepParams,
    pub tissue: TissueMaterials,
    /// Depth of the stent's lowest point below the annulus in the template deck (the deck stage
    /// places it again per study with its own parameter).
    pub depth_below_annulus_mm: f64,
}

impl Default for TemplateDeckParams {
    fn default() -> TemplateDeckParams {
        TemplateDeckParams {
            stent: StentParams::default(),
            crimper: CrimperParams::default(),
            steps: StepParams::default(),
            tissue: TissueMaterials::default(),
            depth_below_annulus_mm: 5.0,
        }
    }
}

/// `fea_templates/<bundle>/tavr/template.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TemplateManifest {
    pub format: u32,
    pub generator: String,
    pub bundle_name: String,
    /// Digest of the bundle the deck was made from (a changed bundle makes the deck stale).
    pub bundle_digest: String,
    pub deck_file: String,
    /// blake3 of the deck file.
    pub deck_digest: String,
    pub params: TemplateDeckParams,
    pub n_heart_nodes: usize,
    pub n_heart_elements: usize,
    pub n_stent_nodes: usize,
    pub n_stent_elements: usize,
    pub n_crimper_nodes: usize,
    pub n_crimper_elements: usize,
    /// Keyword lines in the deck (the deck stage checks its output against this).
    pub n_keyword_lines: usize,
}

/// Device geometry in the local root frame of a heart.
pub struct Device {
    pub stent: crate::stent::Stent,
    pub crimper: QuadPart,
}

impl TemplateDeckParams {
    /// Builds the stent and crimper.
    pub fn device(&self) -> Result<Device, DeckError> {
        let stent = self.stent.build().map_err(|reason| DeckError::Param {
            field: "stent",
            reason,
        })?;
        let crimper = self
            .crimper
            .build(self.stent.outer_diameter_mm, stent.length_mm);
        Ok(Device { stent, crimper })
    }

    /// Radial displacement of the crimper in `CRIMP` (negative: inwards) so its surface ends
    /// at the crimped stent's outer radius.
    pub fn crimper_crimp_mm(&self) -> f64 {
        self.steps.crimp_outer_diameter_mm / 2.0
            - self.crimper.r_inner(self.stent.outer_diameter_mm)
    }

    /// Axial pull of the crimper in `RELEASE`: its length plus a margin, so it clears the frame.
    pub fn crimper_pull_mm(&self, stent_length: f64) -> f64 {
        stent_length + 2.0 * self.crimper.overhang_mm + self.steps.pull_margin_mm
    }
}

/// World coordinates of a local device part: the local z axis along the root axis, local
/// z = 0 at `depth` below the annulus plane.
pub fn place(frame: &RootFrame, nodes: &[V3], depth: f64) -> Vec<V3> {
    nodes
        .iter()
        .map(|p| frame.to_world([p[0], p[1], p[2] - depth]))
        .collect()
}

/// Axis points (a, b) of the device's cylindrical system: a at the annulus centre, b 10 mm up
/// the root axis (dof 3 positive towards the aorta).
pub fn device_axis(frame: &RootFrame) -> (V3, V3) {
    (frame.origin, add(frame.origin, scale(frame.axis, 10.0)))
}

/// A node set's name and its transform axis points (a, b), as [`device_axis`] gives them.
pub type SetAxis = (String, (V3, V3));

/// Transform axes per node set for a heart.
pub fn transform_axes(
    split: &Split,
    bundle: &Bundle,
    frame: &RootFrame,
) -> Result<Vec<SetAxis>, DeckError> {
    let mut out = Vec::new();
    for ring in RADIAL_RINGS {
        out.push((
            ring.to_string(),
            ring_axis(&split.heart_nodes, study::template_set(bundle, ring)?, ring)?,
        ));
    }
    for set in ["STENT_INFLOW", "STENT_OUTFLOW", "CRIMPER_NODES"] {
        out.push((set.to_string(), device_axis(frame)));
    }
    Ok(out)
}

/// Half height of the annulus region (mm): aortic-wall and leaflet elements whose centroid
/// lies within this distance of the annulus plane (the plane through the hinges) make up
/// `ANNULUS`, where the frame's contact force on the annulus is measured.
pub const ANNULUS_HALF_HEIGHT_MM: f64 = 3.0;
/// Depth of the LVOT region (mm): LV elements whose centroid lies between the annulus plane
/// and this depth below it make up `LVOT`.
pub const LVOT_DEPTH_MM: f64 = 10.0;

/// Element ids of the annulus and LVOT regions of the template (heights in `frame`).
fn regions(bundle: &Bundle, frame: &RootFrame) -> (Vec<u64>, Vec<u64>) {
    let t = &bundle.mesh;
    let (mut annulus, mut lvot) = (Vec::new(), Vec::new());
    for (k, e) in t.elements.iter().enumerate() {
        let n = e.nodes();
        let c = n.iter().fold([0.0; 3], |a, &i| add(a, t.nodes[i as usize]));
        let h = frame.height(scale(c, 1.0 / n.len() as f64));
        let comp = t.components[t.element_component[k] as usize]
            .name
            .to_ascii_uppercase();
        if (comp == "AORTA" || comp.starts_with("LEAFLET")) && h.abs() <= ANNULUS_HALF_HEIGHT_MM {
            annulus.push(t.element_ids[k]);
        } else if comp == "LV" && (-LVOT_DEPTH_MM..=0.0).contains(&h) {
            lvot.push(t.element_ids[k]);
        }
    }
    (annulus, lvot)
}

/// Element-based surface of a template component (contact exclusions name it).
pub fn component_surface(name: &str) -> String {
    format!("{}_S", name.to_ascii_uppercase())
}

/// Abaqus material name of a template component.
fn tissue_material(name: &str) -> &'static str {
    let up = name.to_ascii_uppercase();
    if up.starts_with("LEAFLET") {
        "LEAFLET_TISSUE"
    } else if up == "AORTA" {
        "AORTIC_WALL"
    } else {
        "MYOCARDIUM"
    }
}

/// Generates the template deck text and manifest for a bundle.
pub fn generate(
    bundle: &Bundle,
    p: &TemplateDeckParams,
) -> Result<(String, TemplateManifest), DeckError> {
    let t = &bundle.mesh;
    let split = Split {
        heart_nodes: t.nodes.clone(),
        ca: Default::default(),
    };
    let frame = study::root_frame(&split, bundle)?;
    let dev = p.device()?;
    let names = template_names(bundle)?;

    let mut w = DeckWriter::with_capacity(t.nodes.len() * 75 + t.elements.len() * 80 + (1 << 20));
    write_heading_and_mesh(&mut w, bundle, &split, &frame, &dev, p)?;
    write_regions_and_surfaces(&mut w, bundle, &frame, &names)?;
    write_materials(&mut w, t, p)?;
    write_axes_and_amplitudes(&mut w, bundle, &split, &frame, p)?;
    write_steps(&mut w, p, &dev, names.aorta)?;
    self_check(&w, t, &dev)?;
    let manifest = TemplateManifest {
        format: FORMAT,
        generator: "pipeline template deck <bundle dir>".into(),
        bundle_name: bundle.manifest.name.clone(),
        bundle_digest: bundle.digest.clone(),
        deck_file: DECK_FILE.into(),
        deck_digest: blake3::hash(w.out.as_bytes()).to_hex().to_string(),
        params: p.clone(),
        n_heart_nodes: t.nodes.len(),
        n_heart_elements: t.elements.len(),
        n_stent_nodes: dev.stent.part.nodes.len(),
        n_stent_elements: dev.stent.part.hexes.len(),
        n_crimper_nodes: dev.crimper.nodes.len(),
        n_crimper_elements: dev.crimper.quads.len(),
        n_keyword_lines: w.keyword_count(),
    };
    Ok((w.out, manifest))
}

/// The names the template's components give the deck: one element-based surface per
/// component, the leaflet components and the aorta component.
struct TemplateNames<'a> {
    comp_surfaces: Vec<String>,
    leaflets: Vec<&'a str>,
    aorta: &'a str,
}

/// Checks the template's ids stay below the device id range and its names are unique among
/// the deck's fixed names and valid, and finds its leaflet and aorta components.
fn template_names(bundle: &Bundle) -> Result<TemplateNames<'_>, DeckError> {
    let t = &bundle.mesh;
    if t.node_ids
        .iter()
        .chain(&t.element_ids)
        .any(|&id| id >= RESERVED_FROM)
    {
        return Err(DeckError::IdCollision {
            what: "template",
            id: RESERVED_FROM,
            other: "the device id range",
        });
    }
    let names_fixed = [
        "STENT",
        "CRIMPER",
        "STENT_NODES",
        "CRIMPER_NODES",
        "STENT_INFLOW",
        "STENT_OUTFLOW",
        "TISSUE_S",
        "STENT_S",
        "CRIMPER_S",
        "LEAFLETS_S",
        "ANNULUS",
        "LVOT",
        "ANNULUS_S",
        "LVOT_S",
        CA_SURFACE,
        "AORTIC_WALL",
        "LEAFLET_TISSUE",
        "MYOCARDIUM",
        "CALCIUM",
        materials::NITINOL_MATERIAL,
        "FRIC_TISSUE",
        "FRICTIONLESS",
        "CRIMP_RAMP",
        "RELEASE_RAMP",
        "HG_ENH",
        "CRIMP",
        "RELEASE",
        CA_ELSET,
    ];
    check_unique(
        "deck",
        t.components
            .iter()
            .map(|c| c.name.as_str())
            .chain(t.node_sets.keys().map(String::as_str))
            .chain(names_fixed),
    )?;
    // One element-based surface per component (contact exclusions name them), `<NAME>_S`.
    let comp_surfaces: Vec<String> = t
        .components
        .iter()
        .map(|c| component_surface(&c.name))
        .collect();
    check_unique(
        "deck",
        comp_surfaces
            .iter()
            .map(String::as_str)
            .chain(names_fixed)
            .chain(t.components.iter().map(|c| c.name.as_str()))
            .chain(t.node_sets.keys().map(String::as_str)),
    )?;
    for s in &comp_surfaces {
        crate::text::check_name("surface", s)?;
    }
    let leaflets: Vec<&str> = t
        .components
        .iter()
        .map(|c| c.name.as_str())
        .filter(|n| n.to_ascii_uppercase().starts_with("LEAFLET"))
        .collect();
    let aorta = t
        .components
        .iter()
        .find(|c| c.name.eq_ignore_ascii_case("AORTA"))
        .ok_or_else(|| DeckError::Template {
            path: bundle.dir.clone(),
            reason: "template has no AORTA component".into(),
        })?;
    if leaflets.is_empty() {
        return Err(DeckError::Template {
            path: bundle.dir.clone(),
            reason: "template has no LEAFLET components".into(),
        });
    }
    Ok(TemplateNames {
        comp_surfaces,
        leaflets,
        aorta: &aorta.name,
    })
}

/// Writes the heading and its comments, the heart and device nodes and elements (with the
/// calcification node and element markers) and the device node sets.
fn write_heading_and_mesh(
    w: &mut DeckWriter,
    bundle: &Bundle,
    split: &Split,
    frame: &RootFrame,
    dev: &Device,
    p: &TemplateDeckParams,
) -> Result<(), DeckError> {
    w.keyword("*HEADING");
    w.data(HEADING_TEMPLATE);
    w.comment("Generated by tavr-deck (template_deck.rs); units mm, N, s, tonne, MPa. Do not edit by hand.");
    w.comment("Protocol: Pak et al. 2024 (DeepCarve) section V-F; sources of every constant in tavr-deck materials.rs.");
    w.comment("The deck stage rewrites only *NODE and *TRANSFORM data lines, the heading text and the @TAVR-DECK markers.");
    w.comment("nodes: heart (template ids), then stent from 10000001, crimper from 11000001; coordinates replaced per study");
    let stent_ids: Vec<u64> = (1..=dev.stent.part.nodes.len() as u64)
        .map(|i| STENT_ID0 + i)
        .collect();
    let crimper_ids: Vec<u64> = (1..=dev.crimper.nodes.len() as u64)
        .map(|i| CRIMPER_ID0 + i)
        .collect();
    let device_nodes: Vec<(u64, V3)> = stent_ids
        .iter()
        .copied()
        .zip(place(
            frame,
            &dev.stent.part.nodes,
            p.depth_below_annulus_mm,
        ))
        .chain(crimper_ids.iter().copied().zip(place(
            frame,
            &dev.crimper.nodes,
            p.depth_below_annulus_mm,
        )))
        .collect();
    write_mesh_blocks(w, bundle, split, &device_nodes, Some(MARK_CA_NODES), &|k| {
        Ok(abaqus_type(k))
    })?;
    w.out.push_str(MARK_CA_ELEMENTS);
    w.out.push('\n');
    w.comment(&format!(
        "stent frame: superelastic Nitinol, {STENT_ELEMENT_TYPE}, {} x {} through each strut's width x thickness, {} along it",
        p.stent.width_divisions, p.stent.thickness_divisions, p.stent.segments_per_strut
    ));
    w.keyword(&format!("*ELEMENT, TYPE={STENT_ELEMENT_TYPE}, ELSET=STENT"));
    for (k, h) in dev.stent.part.hexes.iter().enumerate() {
        w.element_line(
            STENT_ID0 + 1 + k as u64,
            h.iter().map(|&n| stent_ids[n as usize]),
        );
    }
    w.comment("crimper: displacement-driven cylinder of surface elements (no stiffness), normals outwards");
    w.keyword(crate::text::CRIMPER_ELEMENT_LINE);
    for (k, q) in dev.crimper.quads.iter().enumerate() {
        w.element_line(
            CRIMPER_ID0 + 1 + k as u64,
            q.iter().map(|&n| crimper_ids[n as usize]),
        );
    }
    w.keyword("*NSET, NSET=STENT_NODES, GENERATE");
    w.data(&format!(
        "{}, {}, 1",
        stent_ids[0],
        stent_ids[stent_ids.len() - 1]
    ));
    w.keyword("*NSET, NSET=CRIMPER_NODES, GENERATE");
    w.data(&format!(
        "{}, {}, 1",
        crimper_ids[0],
        crimper_ids[crimper_ids.len() - 1]
    ));
    w.comment("inflow crown tips: held axially while crimping, so the lowest point stays 5 mm below the annulus");
    w.keyword("*NSET, NSET=STENT_INFLOW");
    w.list(dev.stent.inflow.iter().map(|&n| stent_ids[n as usize]));
    w.comment("outflow crown tips: held axially and circumferentially during release (the delivery system's hold)");
    w.keyword("*NSET, NSET=STENT_OUTFLOW");
    w.list(dev.stent.outflow.iter().map(|&n| stent_ids[n as usize]));
    Ok(())
}

/// Writes the annulus and LVOT element sets (the contact-force output regions) and the
/// contact surfaces (with the calcification surface marker).
fn write_regions_and_surfaces(
    w: &mut DeckWriter,
    bundle: &Bundle,
    frame: &RootFrame,
    names: &TemplateNames,
) -> Result<(), DeckError> {
    let t = &bundle.mesh;
    let (annulus, lvot) = regions(bundle, frame);
    if annulus.is_empty() || lvot.is_empty() {
        return Err(DeckError::Template {
            path: bundle.dir.clone(),
            reason: format!(
                "{} annulus and {} LVOT elements: no region for the contact-force output",
                annulus.len(),
                lvot.len()
            ),
        });
    }
    w.comment(&format!(
        "annulus region: aortic wall and leaflet elements within {ANNULUS_HALF_HEIGHT_MM} mm of the annulus plane"
    ));
    w.keyword("*ELSET, ELSET=ANNULUS");
    w.list(annulus.iter().copied());
    w.comment(&format!(
        "LVOT region: LV elements up to {LVOT_DEPTH_MM} mm below the annulus plane"
    ));
    w.keyword("*ELSET, ELSET=LVOT");
    w.list(lvot.iter().copied());

    w.comment("contact surfaces: all exterior faces of each element set");
    w.keyword("*SURFACE, NAME=TISSUE_S, TYPE=ELEMENT");
    for c in &t.components {
        w.data(&format!("{},", c.name));
    }
    w.out.push_str(MARK_CA_SURFACE);
    w.out.push('\n');
    w.keyword("*SURFACE, NAME=STENT_S, TYPE=ELEMENT");
    w.data("STENT,");
    w.comment("the crimper's inner face (its normals point outwards)");
    w.keyword("*SURFACE, NAME=CRIMPER_S, TYPE=ELEMENT");
    w.data("CRIMPER, SNEG");
    for (name, set) in [("ANNULUS_S", "ANNULUS"), ("LVOT_S", "LVOT")] {
        w.keyword(&format!("*SURFACE, NAME={name}, TYPE=ELEMENT"));
        w.data(&format!("{set},"));
    }
    w.keyword("*SURFACE, NAME=LEAFLETS_S, TYPE=ELEMENT");
    for l in &names.leaflets {
        w.data(&format!("{l},"));
    }
    for (c, sname) in t.components.iter().zip(&names.comp_surfaces) {
        w.keyword(&format!("*SURFACE, NAME={sname}, TYPE=ELEMENT"));
        w.data(&format!("{},", c.name));
    }
    Ok(())
}

/// Writes the hourglass control, the tissue, calcium and Nitinol materials and sections
/// (with the calcification section marker), the crimper's surface section and the contact
/// properties.
fn write_materials(w: &mut DeckWriter, t: &Mesh, p: &TemplateDeckParams) -> Result<(), DeckError> {
    w.comment("enhanced hourglass control for the reduced-integration hexes");
    w.keyword("*SECTION CONTROLS, NAME=HG_ENH, HOURGLASS=ENHANCED");
    let m = &p.tissue;
    for (name, lin, what) in [
        ("AORTIC_WALL", m.aorta, "aortic wall"),
        ("LEAFLET_TISSUE", m.leaflet, "leaflets"),
        ("MYOCARDIUM", m.lv, "LV myocardium"),
    ] {
        let (c10, d1) = lin.neo_hooke();
        w.comment(&format!(
            "{what}: neo-Hookean with the small-strain response of E = {} MPa, nu = {} (materials.rs)",
            lin.e_mpa, lin.nu
        ));
        w.keyword(&format!("*MATERIAL, NAME={name}"));
        w.keyword("*DENSITY");
        w.data(&format!("{},", num("density", materials::TISSUE_DENSITY)?));
        w.keyword("*HYPERELASTIC, NEO HOOKE");
        w.data(&format!("{}, {}", num("C10", c10)?, num("D1", d1)?));
    }
    for c in &t.components {
        w.keyword(&format!(
            "*SOLID SECTION, ELSET={}, MATERIAL={}, CONTROLS=HG_ENH",
            c.name,
            tissue_material(&c.name)
        ));
        w.data(",");
    }
    w.comment("calcification: linear elastic E = 12.6 MPa, nu = 0.3 (Wang, Sirois & Sun 2012)");
    w.keyword("*MATERIAL, NAME=CALCIUM");
    w.keyword("*DENSITY");
    w.data(&format!("{},", num("density", materials::CALCIUM_DENSITY)?));
    w.keyword("*ELASTIC");
    w.data(&format!(
        "{}, {}",
        num("E", m.calcium.e_mpa)?,
        num("nu", m.calcium.nu)?
    ));
    w.out.push_str(MARK_CA_SECTION);
    w.out.push('\n');
    w.comment("Nitinol: Abaqus' built-in superelastic user material (Auricchio-Taylor); constants: Morganti et al. 2014 (materials.rs)");
    w.comment("E_A, nu_A, E_M, nu_M, eps_L, (dsig/dT)_L, sig_tL_S, sig_tL_E / T0, (dsig/dT)_U, sig_tU_S, sig_tU_E, sig_cL_S, eps_VL, NA");
    w.keyword(&format!("*MATERIAL, NAME={}", materials::NITINOL_MATERIAL));
    w.keyword("*DENSITY");
    w.data(&format!("{},", num("density", materials::NITINOL_DENSITY)?));
    w.keyword("*DEPVAR");
    w.data(&format!("{},", materials::NITINOL_DEPVAR));
    let ni: Vec<String> = materials::NITINOL
        .iter()
        .map(|&v| num("nitinol", v))
        .chain(std::iter::once(Ok(format!(
            "{}.",
            materials::NITINOL_ANNEALINGS
        ))))
        .collect::<Result<_, _>>()?;
    w.keyword(&format!("*USER MATERIAL, CONSTANTS={}", ni.len()));
    for line in ni.chunks(8) {
        w.data(&line.join(", "));
    }
    w.keyword(&format!(
        "*SOLID SECTION, ELSET=STENT, MATERIAL={}, CONTROLS=HG_ENH",
        materials::NITINOL_MATERIAL
    ));
    w.data(",");
    w.comment("crimper: surface section with a mass per area only (materials.rs)");
    w.keyword(&format!(
        "*SURFACE SECTION, ELSET=CRIMPER, DENSITY={}",
        num("crimper areal density", materials::CRIMPER_AREAL_DENSITY)?
    ));

    w.comment("contact properties: stent-tissue friction 0.1 (Pak et al. 2024 V-F); stent-crimper frictionless (assumption)");
    w.keyword("*SURFACE INTERACTION, NAME=FRIC_TISSUE");
    w.keyword("*FRICTION");
    w.data(&num("friction", p.steps.friction)?);
    w.keyword("*SURFACE INTERACTION, NAME=FRICTIONLESS");
    w.keyword("*FRICTION");
    w.data(&num("friction", 0.0)?);
    Ok(())
}

/// Writes the cylindrical systems of the radially free rings, the frame's initial
/// temperature, the two ramps and the rings' boundary conditions.
fn write_axes_and_amplitudes(
    w: &mut DeckWriter,
    bundle: &Bundle,
    split: &Split,
    frame: &RootFrame,
    p: &TemplateDeckParams,
) -> Result<(), DeckError> {
    w.comment("cylindrical systems (1 = r, 2 = theta, 3 = axial from a to b); axis points replaced per study");
    for (set, (a, b)) in transform_axes(split, bundle, frame)? {
        w.keyword(&format!("*TRANSFORM, NSET={set}, TYPE=C"));
        w.data(&axis_line(a, b)?);
    }
    w.comment(&format!(
        "frame at body temperature, {} C: the transformation stresses are given at T0 = {} C",
        materials::BODY_TEMPERATURE_C,
        materials::NITINOL[8]
    ));
    w.keyword("*INITIAL CONDITIONS, TYPE=TEMPERATURE");
    w.data(&format!(
        "STENT_NODES, {}",
        num("temperature", materials::BODY_TEMPERATURE_C)?
    ));
    let st = &p.steps;
    w.keyword("*AMPLITUDE, NAME=CRIMP_RAMP, DEFINITION=SMOOTH STEP");
    w.data(&format!(
        "0., 0., {}, 1.",
        num("crimp_time_s", st.crimp_time_s)?
    ));
    w.keyword("*AMPLITUDE, NAME=RELEASE_RAMP, DEFINITION=SMOOTH STEP");
    w.data(&format!(
        "0., 0., {}, 1.",
        num("release_time_s", st.release_time_s)?
    ));
    w.comment("distal aorta and LV base: radial motion only (Pak et al. 2024 V-F)");
    w.keyword("*BOUNDARY");
    for ring in RADIAL_RINGS {
        w.data(&format!("{ring}, 2, 3"));
    }
    Ok(())
}

/// Writes step `CRIMP` and step `RELEASE` (their boundary conditions, general contact and
/// outputs, with the calcification contact marker).
fn write_steps(
    w: &mut DeckWriter,
    p: &TemplateDeckParams,
    dev: &Device,
    aorta: &str,
) -> Result<(), DeckError> {
    let st = &p.steps;
    let dr = num("crimper crimp", p.crimper_crimp_mm())?;
    let pull = num("crimper pull", p.crimper_pull_mm(dev.stent.length_mm))?;
    w.comment(&format!(
        "step 1: crimp to {} mm outer diameter",
        st.crimp_outer_diameter_mm
    ));
    w.keyword("*STEP, NAME=CRIMP, NLGEOM=YES");
    w.keyword("*DYNAMIC, EXPLICIT");
    w.data(&format!(", {}", num("crimp_time_s", st.crimp_time_s)?));
    w.keyword(&format!(
        "*FIXED MASS SCALING, DT={}, TYPE=BELOW MIN",
        num("mass_scaling_dt_s", st.mass_scaling_dt_s)?
    ));
    w.keyword("*BOUNDARY, OP=NEW, AMPLITUDE=CRIMP_RAMP");
    w.data(&format!("CRIMPER_NODES, 1, 1, {dr}"));
    w.keyword("*BOUNDARY, OP=NEW");
    for ring in RADIAL_RINGS {
        w.data(&format!("{ring}, 2, 3"));
    }
    w.data("CRIMPER_NODES, 2, 3");
    w.data("STENT_INFLOW, 2, 3");
    w.comment("general contact: frame-crimper, frame self-contact (a blank second surface)");
    w.keyword("*CONTACT, OP=NEW");
    w.keyword("*CONTACT INCLUSIONS");
    w.data("STENT_S, CRIMPER_S");
    w.data("STENT_S,");
    w.keyword("*CONTACT PROPERTY ASSIGNMENT");
    w.data("STENT_S, CRIMPER_S, FRICTIONLESS");
    write_step_outputs(w, st);
    w.keyword("*END STEP");
    w.comment("step 2: release by pulling the crimper towards the aorta, outflow tips held; tissue contact on");
    w.keyword("*STEP, NAME=RELEASE, NLGEOM=YES");
    w.keyword("*DYNAMIC, EXPLICIT");
    w.data(&format!(", {}", num("release_time_s", st.release_time_s)?));
    w.keyword(&format!(
        "*FIXED MASS SCALING, DT={}, TYPE=BELOW MIN",
        num("mass_scaling_dt_s", st.mass_scaling_dt_s)?
    ));
    w.keyword("*BOUNDARY, OP=NEW, AMPLITUDE=RELEASE_RAMP");
    w.data(&format!("CRIMPER_NODES, 3, 3, {pull}"));
    w.keyword("*BOUNDARY, OP=NEW");
    for ring in RADIAL_RINGS {
        w.data(&format!("{ring}, 2, 3"));
    }
    w.data(&format!("CRIMPER_NODES, 1, 1, {dr}"));
    w.data("CRIMPER_NODES, 2, 2");
    w.data("STENT_OUTFLOW, 2, 3");
    w.comment("general contact: frame-crimper, frame self-contact, frame-tissue, leaflet-wall; calcium-tissue per study");
    w.keyword("*CONTACT, OP=NEW");
    w.keyword("*CONTACT INCLUSIONS");
    w.data("STENT_S, CRIMPER_S");
    w.data("STENT_S,");
    w.data("STENT_S, TISSUE_S");
    w.data(&format!("LEAFLETS_S, {}", component_surface(aorta)));
    w.out.push_str(MARK_CA_CONTACT);
    w.out.push('\n');
    w.keyword("*CONTACT PROPERTY ASSIGNMENT");
    w.data("STENT_S, CRIMPER_S, FRICTIONLESS");
    w.data("STENT_S, TISSUE_S, FRIC_TISSUE");
    write_step_outputs(w, st);
    w.keyword("*END STEP");
    Ok(())
}

/// Writes a step's field, history and restart output requests.
fn write_step_outputs(w: &mut DeckWriter, st: &StepParams) {
    w.keyword(&format!(
        "*OUTPUT, FIELD, NUMBER INTERVAL={}",
        st.field_intervals.max(1)
    ));
    w.keyword("*NODE OUTPUT");
    w.data("U,");
    w.keyword("*ELEMENT OUTPUT");
    w.data("S, LE");
    w.keyword("*ELEMENT OUTPUT, ELSET=STENT");
    w.data("SDV,");
    w.keyword("*CONTACT OUTPUT, GENERAL CONTACT");
    // CFORCE: the nodal contact normal forces CNORMF, from which the metric script
    // (workflows/abaqus/extract_odb.py) sums the frame's radial force.
    w.data("CSTRESS, CFORCE");
    w.keyword(&format!(
        "*OUTPUT, HISTORY, NUMBER INTERVAL={}",
        st.history_intervals.max(1)
    ));
    w.keyword("*ENERGY OUTPUT");
    w.data("ALLKE, ALLIE, ALLAE, ALLWK, ETOTAL, DMASS");
    for surface in ["ANNULUS_S", "LVOT_S"] {
        w.keyword(&format!(
            "*CONTACT OUTPUT, GENERAL CONTACT, SURFACE={surface}"
        ));
        w.data("CFN, CFS");
    }
    w.keyword(&format!(
        "*RESTART, WRITE, NUMBER INTERVAL={}",
        st.restart_intervals.max(1)
    ));
}

/// Checks the written deck: the deck rules, the Abaqus Keywords Reference, and that it reads
/// back with our strict reader with every node and element written.
fn self_check(w: &DeckWriter, t: &Mesh, dev: &Device) -> Result<(), DeckError> {
    check_deck(&w.out, w.keyword_count())?;
    // The strict check against the Abaqus Keywords Reference (crate::keywords).
    if let Err(v) = crate::keywords::check(&w.out, crate::keywords::Product::Explicit) {
        let first = &v[0];
        return Err(DeckError::DeckRule {
            line: first.line,
            rule: "keyword reference (crate::keywords)",
            text: format!("{} ({} violation(s))", first.what, v.len()),
        });
    }
    // Rule 7: the deck reads back with our strict reader.
    // (the crimper's surface elements are counted separately: the reader knows solids only)
    let (solids, n_surface) = crate::text::without_surface_elements(&w.out);
    let parsed = tavr_mesh::inp::parse_inp(&solids)?;
    if n_surface != dev.crimper.quads.len()
        || parsed.mesh.elements.len() + n_surface
            != t.elements.len() + dev.stent.part.hexes.len() + dev.crimper.quads.len()
    {
        return Err(DeckError::SelfCheck {
            reason: format!(
                "{} solid and {n_surface} surface elements read back",
                parsed.mesh.elements.len()
            ),
        });
    }
    let n_nodes = t.nodes.len() + dev.stent.part.nodes.len() + dev.crimper.nodes.len();
    if parsed.mesh.nodes.len() != n_nodes {
        return Err(DeckError::SelfCheck {
            reason: format!(
                "{} nodes read back, {n_nodes} written",
                parsed.mesh.nodes.len()
            ),
        });
    }
    Ok(())
}

/// Generates and writes `<bundle dir>/tavr/` (deck first, manifest last, both atomic).
pub fn write(bundle: &Bundle, p: &TemplateDeckParams) -> Result<TemplateManifest, DeckError> {
    let (text, manifest) = generate(bundle, p)?;
    let dir = bundle.dir.join(DIR);
    std::fs::create_dir_all(&dir).map_err(|source| DeckError::Write {
        path: dir.clone(),
        source,
    })?;
    let wr = |path: PathBuf, bytes: &[u8]| {
        tavr_mesh::fsutil::atomic_write(&path, bytes)
            .map_err(|source| DeckError::Write { path, source })
    };
    wr(dir.join(DECK_FILE), text.as_bytes())?;
    let path = dir.join(MANIFEST_FILE);
    let mut json = serde_json::to_string_pretty(&manifest).map_err(|source| DeckError::Json {
        path: path.clone(),
        source,
    })?;
    json.push('\n');
    wr(path, json.as_bytes())?;
    Ok(manifest)
}

/// Whether `<bundle dir>/tavr/` is byte for byte what [`write`] would write now.
pub fn is_current(bundle: &Bundle, p: &TemplateDeckParams) -> Result<bool, DeckError> {
    let (text, manifest) = generate(bundle, p)?;
    let dir = bundle.dir.join(DIR);
    let json = serde_json::to_string_pretty(&manifest).map_err(|source| DeckError::Json {
        path: dir.join(MANIFEST_FILE),
        source,
    })? + "\n";
    Ok(
        std::fs::read(dir.join(DECK_FILE)).ok().as_deref() == Some(text.as_bytes())
            && std::fs::read(dir.join(MANIFEST_FILE)).ok().as_deref() == Some(json.as_bytes()),
    )
}

/// A loaded, verified template deck.
pub struct TemplateDeck {
    pub text: String,
    pub manifest: TemplateManifest,
    pub path: PathBuf,
}

/// Loads `<bundle dir>/tavr/` and checks it belongs to `bundle` and is unmodified.
pub fn load(bundle: &Bundle) -> Result<TemplateDeck, DeckError> {
    let dir: &Path = &bundle.dir;
    let mpath = dir.join(DIR).join(MANIFEST_FILE);
    let bytes = std::fs::read(&mpath).map_err(|source| DeckError::Read {
        path: mpath.clone(),
        source,
    })?;
    let manifest: TemplateManifest =
        serde_json::from_slice(&bytes).map_err(|e| DeckError::Template {
            path: mpath.clone(),
            reason: e.to_string(),
        })?;
    if manifest.format != FORMAT {
        return Err(DeckError::Template {
            path: mpath,
            reason: format!("format {} (expected {FORMAT})", manifest.format),
        });
    }
    if manifest.bundle_digest != bundle.digest {
        return Err(DeckError::Template {
            path: mpath,
            reason: "made from a different bundle (digest differs): stale".into(),
        });
    }
    let path = dir.join(DIR).join(&manifest.deck_file);
    if manifest.deck_file.contains('/') || manifest.deck_file.contains("..") {
        return Err(DeckError::Template {
            path: mpath,
            reason: "deck_file must be a plain file name".into(),
        });
    }
    let bytes = std::fs::read(&path).map_err(|source| DeckError::Read {
        path: path.clone(),
        source,
    })?;
    if blake3::hash(&bytes).to_hex().to_string() != manifest.deck_digest {
        return Err(DeckError::Template {
            path,
            reason: "digest does not match its manifest (edited by hand?)".into(),
        });
    }
    let text = String::from_utf8(bytes).map_err(|e| DeckError::Template {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    Ok(TemplateDeck {
        text,
        manifest,
        path,
    })
}
