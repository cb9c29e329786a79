//! Image-driven refinement after the net: the aortic wall's lumen surface is pulled onto the
//! scan's contrast edge by a smooth displacement field, which moves every node of the mesh so
//! that connectivity is kept and no element inverts.
//!
//! First, once, a **pre-alignment** (`align_mm`, 0 turns it off): the whole mesh is moved by
//! the similarity `x ↦ c + s·(x − c) + t` (`c` the lumen surface's centroid, a uniform scale `s`
//! within `1 ± align_scale`, a translation `t` within `±align_mm` per axis) under which its
//! aortic lumen surface best matches the scan's contrast edge. The score of `(t, s)` is the mean
//! over lumen-surface nodes `x` (normal `n`, which a uniform scale keeps) of
//! `½·clamp((I(y−1.5n) − I(y+3.5n)) / c, 0, 1) + ½·clamp((I(y−0.75n) − I(y+0.75n)) / c, 0, 1)`,
//! `y` the moved node, `c = edge_contrast_hu`, counted only where the inner sample is contrast
//! blood (≥ `lumen_min_hu`): the first term is a soft form of the `qc` stage's "wall on the
//! lumen edge" fraction, sampled at the same depths (1.5 mm in, 3.5 mm out), which is flat
//! within ~1.5 mm of the edge; the second, sampled across the surface itself, peaks on it. It
//! is searched coarse to fine (3 mm and 0.05 steps over the whole range, scoring at most
//! [`COARSE_SEARCH_POINTS`] of the nodes, then 1 mm and 0.025, then 0.5 mm and 0.0125 about
//! the best, scoring all), with a small cost per mm moved and per unit of
//! |ln s| ([`ALIGN_COST_PER_MM`], [`ALIGN_COST_PER_LOG_SCALE`]) so that a flat score keeps the
//! net's placement; the move is applied only when it raises the score by at least
//! [`ALIGN_MIN_GAIN`]. The aortic wall and leaflets take the similarity, which changes no
//! element's shape (scaled Jacobians are scale invariant); the LV takes it only near the root
//! and otherwise the translation it gives the LV–aorta junction ([`apply_alignment`]), and the
//! move is dropped if that blend pushes an element under the quality floor of step 3. It
//! exists because a net trained on phantoms can place a sound but oversized mesh beside the
//! root of a real scan (on the public cardiac CTA of the TotalSegmentator test data,
//! a ~40 mm aortic ring beside a ~27 mm aorta, leaning on the undiluted contrast of the superior
//! vena cava), further than the per-node search below reaches.
//!
//! Then, once, the **LV fit** (`align_lv`): the aortic edge says nothing about the LV, which
//! the pre-alignment only carries along. The LV is moved by its own similarity (about the
//! centroid of its elements, in the same ranges and by the same search), blended to nothing at
//! the nodes it shares with the root (weight `1 − exp(−d²/2σ²)`, `d` the distance to the
//! nearest non-LV node, σ = [`ALIGN_LV_BLEND_MM`]), so that most of its element centroids lie
//! at myocardial HU (`myocardium_hu`, the `qc` stage's bounds; the score counts 1 inside them,
//! falling to 0 at [`MYO_RAMP_HU`] outside). Applied, like the pre-alignment, only on a gain
//! (here [`ALIGN_LV_MIN_GAIN`]) and when no element falls under the quality floor.
//!
//! Then `iterations` passes for the aortic wall (steps 1–3 below), and after them as many for
//! the **LV** (`lv_edges`): each node of the LV's own endocardium (the base surface of `LV`,
//! normal out of the cavity) looks, by the same steepest-descent search, for the cavity's
//! blood → myocardium edge (the aortic lumen's conditions: contrast blood 1.5 mm inside, at
//! least `edge_contrast_hu` darker 1.5 mm outside), and each node of its epicardium (the top
//! surface, normal out of the heart) for the myocardium → epicardial fat edge (myocardial HU,
//! `myocardium_hu`, inside; `edge_contrast_hu` darker outside: fat is about −120 to −80 HU,
//! Kalender, *Computed Tomography*, 3rd ed., 2011). Their field (step 2) moves the LV's own
//! nodes only, by a weight `1 − exp(−d²/2σ²)` (`d` the distance to the nearest node of another
//! component, σ = `smooth_mm`), so that the root the passes before placed stays where it is;
//! its step is checked like the wall's (step 3). The LV is done last and apart because its
//! field, spread over the LVOT, would otherwise move the root's wall off its edge (on the
//! public real CTA of issue 24 one field for both took the wall on the lumen edge from 83 to
//! 74 %). On the held-out phantoms this took the LV's Chamfer distance from 1.25 to 0.78 mm
//! (old generator, 20) and from 1.86 to 1.36 mm (realistic generator, 8; MODEL.md).
//!
//! Last, `leaflet_passes` passes for the **leaflets** (`leaflet_valleys`). A leaflet (0.6–1 mm)
//! is thinner than a CTA voxel plus its point-spread function, so it has no edge pair to
//! find; but in the contrast blood it is a thin *dark sheet* (the "Mercedes sign" of a closed
//! valve), darker than the blood either side of it by partial volume. Each mid-point of a
//! leaflet's thickness edges (base node → top node; those of the hinge, which the wall's
//! passes move, excepted) looks along that edge's direction, within ±`search_mm`, for the
//! deepest **valley** of the profile: the point most darker than the mean of the HU
//! `SIDE_MM` either side of it, both of which must be the root's blood (contrast, not a
//! brighter neighbour's), at least `leaflet_valley_hu` deep (above the 10–60 HU noise of a
//! cardiac CTA), weighted towards the node as the edges are. The offsets are spread by the
//! kernel of step 2 (σ = `leaflet_smooth_mm`) to that leaflet's own nodes only (the three
//! leaflets meet at the coaptation, nearer than a wider kernel reaches), each times
//! [`root_blend`] over the same σ of its distance to the hinge, so the hinge stays on the
//! wall. No leaflet pass may push an element under `leaflet_min_scaled_jacobian` (0.2, the
//! `qc` stage's warning bound; the floor of step 3 otherwise): with the refinement's 0.1 the
//! leaflets fitted a little closer (realistic held-out CD 0.93 against 0.98 mm) but 5.5 %
//! of their elements ended under 0.2, where the truth meshes have none. The passes are
//! many (10) because a leaflet the net left open in a closed valve lies further off than one
//! search reaches. On the held-out phantoms this took the whole mesh's Chamfer distance from
//! 0.94 to 0.54 mm (old generator, 20) and from 1.38 to 0.98 mm (realistic generator, 20;
//! MODEL.md); on the public real CTA, at 1.5 mm voxels, 8 % of the points find a valley and
//! the first step is dropped (it would push poor elements under the floor), so its leaflets
//! stay where the passes before put them.
//!
//! Each pass of the aortic wall:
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
//!    **Bright neighbours** (`bright_factor`, 0 turns this off): a region brighter than
//!    `bright_factor` times the lumen's median HU (1.5 mm inside the lumen-surface nodes) holds
//!    a neighbour's denser contrast, not the root's blood: the superior vena cava beside the
//!    ascending aorta carries the arm vein's undiluted contrast (median 1,334 HU beside a
//!    466 HU root on the public real CTA of issue 24; the `qc` stage's bright-wall gate). An
//!    edge whose inner side is that bright is not taken. A node that lies inside such a
//!    region (at the node and `bright_depth_mm` further out, so a vessel rather than a
//!    calcium nodule) is where the net ran the wall through the neighbour; the search
//!    (±`search_mm`) cannot leave it, so it looks inward instead, up to `bright_reach_mm`,
//!    for the nearest point where the root's blood (contrast, not that bright) lies 1.5 mm
//!    inside and tissue `edge_contrast_hu` darker 1.5 mm outside. On the 8 held-out
//!    realistic phantoms this took the aortic wall's Chamfer distance from 1.105 to 0.797 mm
//!    (phantoms whose wall crossed the vena cava: 0.80/1.54/1.42 → 0.45/0.52/0.50; MODEL.md).
//! 2. **Field.** The edge displacements `dᵢ = sᵢ·nᵢ` are spread to every node `x` by a
//!    normalised Gaussian kernel (Nadaraya–Watson regression):
//!    `u(x) = Σᵢ K(x−xᵢ)·dᵢ / (Σᵢ K(x−xᵢ) + κ)`, `K(r) = exp(−|r|²/2σ²)`, σ = `smooth_mm`.
//!    `κ` lets `u` fade to 0 where no edge was found (the LV apex, a stretch of wall against
//!    another bright chamber), so the net's prediction stands there. A field this smooth moves
//!    both faces of the ~2 mm wall and the leaflets' hinges together.
//! 3. **Quality.** The step is applied at full length, or halved (up to 4 times) until no
//!    element's scaled Jacobian falls below `min(min_scaled_jacobian, its value before)`: no
//!    element inverts, and none is pushed under the bound (0.1 by default, above the 0.05 at
//!    which `qc` fails a mesh). If no halving qualifies (an element already under the bound
//!    may not fall at all, so a single one can block every step), the full step is damped
//!    about the elements it pushes under their floor: each node's move is multiplied by
//!    `1 − exp(−d²/2σ²)`, `d` its distance to the nearest node of such an element (which
//!    therefore stays put), σ = `smooth_mm`, and up to [`MASK_ROUNDS`] times the elements the
//!    damped step still pushes under are added; the rest of the mesh moves as the scan says.
//!    If that fails too, the iteration is dropped and refinement stops (`heart.json` records
//!    the damped elements per pass, and the heart stage warns of them).
//!
//! Written here rather than taken from a library: it is a 1-D edge search and a kernel sum on
//! ~2,000 surface nodes, and it must respect the template's layered-hex structure.

use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_mesh::quality::scaled_jacobian;
use tavr_mesh::vec3::{add_scaled as add, dist2, sub};
use tavr_volume::{Volume, WorldSampler};

/// Pre-alignment and LV fit: score lost per mm of translation, so that among near-equal scores the
/// smallest move wins (a 10 mm move must gain 2 % of the lumen surface to beat staying put).
pub const ALIGN_COST_PER_MM: f64 = 0.002;
/// Pre-alignment and LV fit: score lost per unit of |ln s| (a 0.7× scale costs as much as a 9 mm move).
pub const ALIGN_COST_PER_LOG_SCALE: f64 = 0.05;
/// LV fit: how far outside `myocardium_hu` a centroid's score falls from 1 to 0 (HU).
const MYO_RAMP_HU: f64 = 50.0;
/// Pre-alignment: least rise of the score (0–1) for the move to be applied.
pub const ALIGN_MIN_GAIN: f64 = 0.05;
/// LV fit: the same for the share of LV element centroids at myocardial HU. Lower than the
/// pre-alignment's: the LV's edge passes follow and correct it locally. With 0.05 the fit was
/// applied on 1 of the 8 held-out realistic phantoms and 2 of the 20 default ones; with 0.02
/// on 6 and 10, and the LV's CD after the edge passes went from 1.362 to 1.315 mm (default
/// phantoms 0.784 → 0.781; MODEL.md).
pub const ALIGN_LV_MIN_GAIN: f64 = 0.02;
/// Pre-alignment sample depths inside and outside the lumen surface (mm): those of the `qc`
/// stage's image gate (its `LUMEN_DEPTH_MM`, `OUTSIDE_DISTANCE_MM`).
const ALIGN_IN_MM: f64 = 1.5;
const ALIGN_OUT_MM: f64 = 3.5;
/// Pre-alignment: half the gap of the sample pair across the surface itself (mm).
const ALIGN_NARROW_MM: f64 = 0.75;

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
    /// Half-width of the pre-alignment's translation search on each axis (mm; default 12; 0
    /// turns the pre-alignment off).
    pub align_mm: f64,
    /// Largest relative scale change the pre-alignment may apply (default 0.3: 0.7–1.3×; 0 for
    /// a translation only).
    pub align_scale: f64,
    /// After the pre-alignment, fit the LV on its own (default on; module docs).
    pub align_lv: bool,
    /// HU range of LV myocardium the LV fit aims its element centroids at (default 0–250, the
    /// `qc` stage's myocardium bounds and their source).
    pub myocardium_hu: [f64; 2],
    /// Pull the LV's endocardium and epicardium onto the scan's edges too, in passes after
    /// the aortic wall's (default on; module docs).
    pub lv_edges: bool,
    /// Pull each leaflet onto the thin dark sheet it casts in the contrast blood, in passes
    /// after the LV's (module docs).
    pub leaflet_valleys: bool,
    /// Passes of the leaflets' valley search + field (default 10: each moves a leaflet at most
    /// `search_mm`, and a leaflet the net left open in a closed valve lies further off).
    pub leaflet_passes: u32,
    /// No leaflet pass may push an element's scaled Jacobian below this (or below its value
    /// before the refinement, if that is lower); default 0.2, the `qc` stage's warning bound.
    pub leaflet_min_scaled_jacobian: f64,
    /// Least depth of a leaflet's valley: how much darker the sheet is than the mean of the
    /// blood `SIDE_MM` either side of it (HU).
    pub leaflet_valley_hu: f64,
    /// Width σ of the leaflets' smoothing kernel and of their blend to the hinge (mm).
    pub leaflet_smooth_mm: f64,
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
    /// A region brighter than this factor times the lumen's median HU is a neighbour's denser
    /// contrast, not the root's blood (default 1.3, the `qc` stage's `bright_wall_factor` and
    /// its source; 0 turns the rule off): its edges are not taken for the root's, and a node
    /// inside it looks inward for the root's edge (module docs, step 1).
    pub bright_factor: f64,
    /// How far inward a node inside a bright region looks for the root's edge (mm; default
    /// 12: on realistic phantoms the wall crossed the superior vena cava 3–11 mm from the
    /// true wall).
    pub bright_reach_mm: f64,
    /// A node counts as inside a bright region only if the scan is bright this far outward
    /// too (mm; default 3): inside a vessel, not on a calcium nodule of a few mm.
    pub bright_depth_mm: f64,
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams {
            enabled: true,
            align_mm: 12.0,
            align_scale: 0.3,
            align_lv: true,
            myocardium_hu: [0.0, 250.0],
            lv_edges: true,
            leaflet_valleys: true,
            leaflet_passes: 10,
            leaflet_min_scaled_jacobian: 0.2,
            leaflet_valley_hu: 80.0,
            leaflet_smooth_mm: 2.0,
            iterations: 3,
            search_mm: 3.0,
            smooth_mm: 5.0,
            lumen_min_hu: 150.0,
            edge_contrast_hu: 100.0,
            min_scaled_jacobian: 0.1,
            bright_factor: 1.3,
            bright_reach_mm: 12.0,
            bright_depth_mm: 3.0,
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
        pos("leaflet_valley_hu", self.leaflet_valley_hu)?;
        pos("leaflet_smooth_mm", self.leaflet_smooth_mm)?;
        for (name, v) in [
            ("min_scaled_jacobian", self.min_scaled_jacobian),
            (
                "leaflet_min_scaled_jacobian",
                self.leaflet_min_scaled_jacobian,
            ),
        ] {
            if !(v.is_finite() && v < 1.0) {
                return Err(format!(
                    "heart.refine.{name} must be a number below 1, got {v}"
                ));
            }
        }
        if !(self.align_mm.is_finite() && (0.0..=30.0).contains(&self.align_mm)) {
            return Err(format!(
                "heart.refine.align_mm must be a number from 0 to 30, got {}",
                self.align_mm
            ));
        }
        if !(self.align_scale.is_finite() && (0.0..=0.5).contains(&self.align_scale)) {
            return Err(format!(
                "heart.refine.align_scale must be a number from 0 to 0.5, got {}",
                self.align_scale
            ));
        }
        let [lo, hi] = self.myocardium_hu;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(format!(
                "heart.refine.myocardium_hu must be [low, high] with low < high, got [{lo}, {hi}]"
            ));
        }
        if !self.lumen_min_hu.is_finite() {
            return Err("heart.refine.lumen_min_hu must be a number".into());
        }
        if !(self.bright_factor == 0.0
            || (self.bright_factor.is_finite() && self.bright_factor >= 1.0))
        {
            return Err(format!(
                "heart.refine.bright_factor must be 0 (off) or a number ≥ 1, got {}",
                self.bright_factor
            ));
        }
        for (name, v) in [
            ("bright_reach_mm", self.bright_reach_mm),
            ("bright_depth_mm", self.bright_depth_mm),
        ] {
            if !(v.is_finite() && (0.0..=30.0).contains(&v)) {
                return Err(format!(
                    "heart.refine.{name} must be a number from 0 to 30, got {v}"
                ));
            }
        }
        for (name, v) in [
            ("iterations", self.iterations),
            ("leaflet_passes", self.leaflet_passes),
        ] {
            if v > 20 {
                return Err(format!("heart.refine.{name} must be at most 20, got {v}"));
            }
        }
        Ok(())
    }
}

/// What the pre-alignment or the LV fit found (in `heart.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlignRecord {
    /// Score (0–1, module docs) where the mesh was.
    pub score_before: f64,
    /// Score at the best similarity found.
    pub score_best: f64,
    /// The centre `c` of the similarity: the lumen surface's centroid (world mm).
    pub centre_mm: [f64; 3],
    /// Its translation `t` (world mm).
    pub shift_mm: [f64; 3],
    /// Its scale `s` (1 when `align_scale` is 0).
    pub scale: f64,
    /// Whether it was applied (the score rose by at least [`ALIGN_MIN_GAIN`], for the LV fit
    /// [`ALIGN_LV_MIN_GAIN`], and no element fell under the quality floor).
    pub applied: bool,
}

/// What the refinement did (in `heart.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineRecord {
    /// The pre-alignment; absent when `align_mm` is 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub align: Option<AlignRecord>,
    /// The LV fit (its score: the share of LV element centroids at myocardial HU); absent when
    /// off or the mesh has no LV.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lv_fit: Option<AlignRecord>,
    /// Lumen-surface nodes of the aortic wall.
    pub lumen_nodes: usize,
    /// Per iteration: the fraction of them with an edge the scan supports.
    pub edge_fraction: Vec<f64>,
    /// Per iteration: how many of those edges a node inside a bright region found by looking
    /// inward (module docs, step 1; absent in records before heart stage version 4).
    #[serde(default)]
    pub inward_edges: Vec<usize>,
    /// Per iteration: the step length applied (1, ½, ¼, …; 0 when dropped).
    pub step: Vec<f64>,
    /// Per iteration: the elements about which a full step was damped because no halving kept
    /// every element above its floor (module docs, step 3; 0 when not damped).
    #[serde(default)]
    pub masked_elements: Vec<usize>,
    /// Nodes of the LV's endocardium and epicardium searched for edges (0 with `lv_edges`
    /// off or no LV; absent in records before heart stage version 5).
    #[serde(default)]
    pub lv_nodes: usize,
    /// Per LV pass: the fraction of them with an edge the scan supports.
    #[serde(default)]
    pub lv_edge_fraction: Vec<f64>,
    /// Per LV pass: the step length applied to the LV edges' field (1, ½, …; 0 when
    /// dropped).
    #[serde(default)]
    pub lv_step: Vec<f64>,
    /// Per LV pass: as `masked_elements`.
    #[serde(default)]
    pub lv_masked_elements: Vec<usize>,
    /// Mid-surface points of the leaflets searched for their valley (0 with
    /// `leaflet_valleys` off; absent in records before heart stage version 6).
    #[serde(default)]
    pub leaflet_points: usize,
    /// Per leaflet pass: the fraction of them on a valley the scan supports.
    #[serde(default)]
    pub leaflet_valley_fraction: Vec<f64>,
    /// Per leaflet pass: the step applied (as `step`).
    #[serde(default)]
    pub leaflet_step: Vec<f64>,
    /// Per leaflet pass: as `masked_elements`.
    #[serde(default)]
    pub leaflet_masked_elements: Vec<usize>,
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
    let out = layer_nodes(mesh, &mesh.base_hexes(aorta), 0);
    (!out.is_empty()).then_some(out)
}

/// The nodes `first..first + 4` of the hexes `hexes` (their bottom or top face) with unit
/// normals: the mean thickness direction (nodes 1–4 → 5–8) of the hexes they belong to.
fn layer_nodes(mesh: &Mesh, hexes: &[u32], first: usize) -> Vec<(u32, [f64; 3])> {
    let mut acc: std::collections::BTreeMap<u32, [f64; 3]> = Default::default();
    for &e in hexes {
        let el = &mesh.elements[e as usize];
        let Some(t) = tavr_mesh::hex_thickness(&el.coords(&mesh.nodes)) else {
            continue;
        };
        for &n in &el.nodes()[first..first + 4] {
            let a = acc.entry(n).or_insert([0.0; 3]);
            *a = add(*a, t, 1.0);
        }
    }
    acc.into_iter()
        .filter_map(|(n, v)| {
            let l = dist2(v, [0.0; 3]).sqrt();
            (l > 1e-9).then(|| (n, [v[0] / l, v[1] / l, v[2] / l]))
        })
        .collect()
}

/// Which face of the LV wall a node lies on (module docs, the LV's passes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum LvFace {
    /// The cavity side: contrast blood inside, myocardium outside.
    Endocardium,
    /// The outer side: myocardium inside, epicardial fat outside.
    Epicardium,
}

/// The LV's surfaces: the hexes carrying its endocardium (bottom faces) and epicardium (top
/// faces). The topology does not change, so they are found once.
struct LvSurfaces {
    endo_hexes: Vec<u32>,
    epi_hexes: Vec<u32>,
}

impl LvSurfaces {
    fn of(mesh: &Mesh, lv: u16) -> LvSurfaces {
        LvSurfaces {
            endo_hexes: mesh.base_hexes(lv),
            epi_hexes: mesh.top_hexes(lv),
        }
    }

    /// The LV's own endocardial and epicardial nodes (`lv_only`; not those it shares with the
    /// aortic root, which the lumen search moves), each with its normal where the mesh is now:
    /// out of the cavity / out of the heart.
    fn nodes(&self, mesh: &Mesh, lv_only: &[bool]) -> Vec<(u32, [f64; 3], LvFace)> {
        let endo = layer_nodes(mesh, &self.endo_hexes, 0)
            .into_iter()
            .map(|(i, n)| (i, n, LvFace::Endocardium));
        let epi = layer_nodes(mesh, &self.epi_hexes, 4)
            .into_iter()
            .map(|(i, n)| (i, n, LvFace::Epicardium));
        endo.chain(epi)
            .filter(|&(i, _, _)| lv_only[i as usize])
            .collect()
    }
}

/// The leaflets (module docs, the leaflets' passes): the single-layer thin parts with a free
/// top ([`crate::topology`], the parts the thickness step keeps; the three leaflets of the
/// shipped templates).
/// The topology does not change, so they are found once.
struct Leaflets {
    /// Per leaflet: the (base, top) node pairs of its thickness edges whose base it owns (not
    /// those on its hinge, which the wall's passes move).
    sheets: Vec<Vec<(u32, u32)>>,
    /// Per leaflet: the nodes it owns, each with the weight by which it takes the leaflet's
    /// field: [`root_blend`] over `sigma` of its distance to the hinge (the nodes it shares
    /// with the wall), 1 for a leaflet without one.
    own: Vec<Vec<(u32, f64)>>,
}

impl Leaflets {
    fn of(mesh: &Mesh, sigma: f64) -> Leaflets {
        let owners = crate::topology::node_owners(mesh);
        let (mut sheets, mut own) = (Vec::new(), Vec::new());
        for (c, comp) in mesh.components.iter().enumerate() {
            let c = c as u16;
            if comp.kind != tavr_mesh::ComponentKind::Thin {
                continue;
            }
            let Some(pairs) = crate::topology::free_top_pairs(mesh, c, &owners) else {
                continue;
            };
            let nodes = mesh.component_nodes(c);
            let hinge: Vec<[f64; 3]> = nodes
                .iter()
                .filter(|&&n| owners[n as usize] != c)
                .map(|&n| mesh.nodes[n as usize])
                .collect();
            own.push(
                nodes
                    .iter()
                    .filter(|&&n| owners[n as usize] == c)
                    .map(|&n| {
                        let x = mesh.nodes[n as usize];
                        let d2 = hinge
                            .iter()
                            .map(|&h| dist2(x, h))
                            .fold(f64::INFINITY, f64::min);
                        (n, root_blend(d2.sqrt(), sigma))
                    })
                    .collect(),
            );
            sheets.push(
                pairs
                    .into_iter()
                    .filter(|&(b, _)| owners[b as usize] == c)
                    .collect(),
            );
        }
        Leaflets { sheets, own }
    }

    /// Mid-surface points searched per pass.
    fn points(&self) -> usize {
        self.sheets.iter().map(Vec::len).sum()
    }

    /// One pass's field (module docs, the leaflets' passes): each leaflet's mid-surface points
    /// look for their valley along the thickness direction; the offsets are spread by the
    /// kernel of step 2 (σ = `sigma`) to that leaflet's own nodes only, times their weight.
    /// Returns the field (zero off the leaflets) and how many points found a valley.
    fn field(&self, mesh: &Mesh, probe: &Probe<'_>, sigma: f64) -> (Vec<[f64; 3]>, usize) {
        use rayon::prelude::*;
        let mut field = vec![[0.0; 3]; mesh.nodes.len()];
        let mut found = 0;
        for (sheet, own) in self.sheets.iter().zip(&self.own) {
            let valleys: Vec<([f64; 3], [f64; 3])> = sheet
                .par_iter()
                .filter_map(|&(b, t)| {
                    let (xb, xt) = (mesh.nodes[b as usize], mesh.nodes[t as usize]);
                    let d = sub(xt, xb);
                    let l = dist2(d, [0.0; 3]).sqrt();
                    if l <= 1e-9 {
                        return None;
                    }
                    let n = d.map(|v| v / l);
                    let m = add(xb, d, 0.5);
                    let s = probe.valley(m, n)?;
                    Some((m, n.map(|v| v * s)))
                })
                .collect();
            found += valleys.len();
            if valleys.is_empty() {
                continue;
            }
            let at: Vec<[f64; 3]> = own.iter().map(|&(n, _)| mesh.nodes[n as usize]).collect();
            for (&(n, w), u) in own.iter().zip(edge_field(&at, &valleys, sigma)) {
                field[n as usize] = u.map(|v| v * w);
            }
        }
        (field, found)
    }
}

/// The HU above which a region is brighter than the root's blood: `bright_factor` times the
/// median over lumen-surface nodes of the HU 1.5 mm inside them, where that is contrast blood
/// (≥ `lumen_min_hu`); infinite when the rule is off or no node has blood inside.
fn bright_hu(
    s: &WorldSampler<'_>,
    mesh: &Mesh,
    lumen: &[(u32, [f64; 3])],
    p: &RefineParams,
) -> f64 {
    if p.bright_factor <= 0.0 {
        return f64::INFINITY;
    }
    let mut v: Vec<f64> = lumen
        .iter()
        .filter_map(|&(i, n)| s.at(add(mesh.nodes[i as usize], n, -SIDE_MM)))
        .filter(|&h| h >= p.lumen_min_hu)
        .collect();
    v.sort_unstable_by(f64::total_cmp);
    v.get(v.len() / 2)
        .map_or(f64::INFINITY, |m| p.bright_factor * m)
}

/// The edge searches of one iteration: the scan, the parameters and the HU above which a
/// region is a brighter neighbour's ([`bright_hu`]).
struct Probe<'a> {
    s: &'a WorldSampler<'a>,
    p: &'a RefineParams,
    bright: f64,
}

impl<'a> Probe<'a> {
    /// The searches for `mesh` as it is, whose lumen-surface nodes are `lumen`.
    fn of(
        s: &'a WorldSampler<'a>,
        mesh: &Mesh,
        lumen: &[(u32, [f64; 3])],
        p: &'a RefineParams,
    ) -> Probe<'a> {
        Probe {
            s,
            p,
            bright: bright_hu(s, mesh, lumen, p),
        }
    }

    /// The searches of the LV's and the leaflets' passes, after the wall's (which moved the
    /// lumen surface those passes leave alone).
    fn after_wall(
        s: &'a WorldSampler<'a>,
        mesh: &Mesh,
        p: &'a RefineParams,
    ) -> Result<Probe<'a>, Skip> {
        let lumen = lumen_nodes(mesh).ok_or(Skip::NoAorticWall)?;
        Ok(Probe::of(s, mesh, &lumen, p))
    }
}

impl Probe<'_> {
    /// The HU `d` mm along `n` from `x`.
    fn at(&self, x: [f64; 3], n: [f64; 3], d: f64) -> Option<f64> {
        self.s.at(add(x, n, d))
    }

    /// Whether `inner` → `outer` (HU 1.5 mm either side) is the root's blood → wall edge:
    /// contrast blood, not brighter than a neighbour's, over tissue `edge_contrast_hu` darker.
    fn root_edge(&self, inner: f64, outer: f64) -> bool {
        inner >= self.p.lumen_min_hu
            && inner <= self.bright
            && inner - outer >= self.p.edge_contrast_hu
    }

    /// The edge offset along `n` for the lumen-surface node `x`, and whether it was looked for
    /// inward from inside a bright region (module docs, step 1); `None` where the scan shows
    /// no edge of the root.
    fn edge(&self, x: [f64; 3], n: [f64; 3]) -> Option<(f64, bool)> {
        let bright_at = |d: f64| self.at(x, n, d).is_some_and(|h| h > self.bright);
        if self.p.bright_reach_mm > 0.0 && bright_at(0.0) && bright_at(self.p.bright_depth_mm) {
            self.inward_edge(x, n).map(|t| (t, true))
        } else {
            self.steepest_edge(x, n, |i, o| self.root_edge(i, o))
                .map(|t| (t, false))
        }
    }

    /// Whether `inner` → `outer` is the LV's myocardium → epicardial fat edge: myocardial HU
    /// (`myocardium_hu`) over tissue `edge_contrast_hu` darker.
    fn epicardial_edge(&self, inner: f64, outer: f64) -> bool {
        let [lo, hi] = self.p.myocardium_hu;
        (lo..=hi).contains(&inner) && inner - outer >= self.p.edge_contrast_hu
    }

    /// The edge offset along `n` for an LV surface node (module docs, the LV's passes): the
    /// cavity's blood → myocardium edge on the endocardium, myocardium → fat on the epicardium.
    fn lv_edge(&self, x: [f64; 3], n: [f64; 3], face: LvFace) -> Option<f64> {
        match face {
            LvFace::Endocardium => self.steepest_edge(x, n, |i, o| self.root_edge(i, o)),
            LvFace::Epicardium => self.steepest_edge(x, n, |i, o| self.epicardial_edge(i, o)),
        }
    }

    /// The offset within ±`search_mm` along `n` (a leaflet's thickness direction) of the
    /// deepest valley of the profile, weighted towards `x` as the edges are: the darkest
    /// point against the mean of the HU `SIDE_MM` either side, which must both be the root's
    /// blood (contrast, not a brighter neighbour's), at least `leaflet_valley_hu` deep.
    fn valley(&self, x: [f64; 3], n: [f64; 3]) -> Option<f64> {
        let search = self.p.search_mm;
        let steps = (search / PROFILE_STEP_MM).round() as i64;
        let sigma = search / 2.0;
        let blood = |h: f64| h >= self.p.lumen_min_hu && h <= self.bright;
        let mut best: Option<(f64, f64)> = None;
        for k in -steps..=steps {
            let t = k as f64 * PROFILE_STEP_MM;
            let (Some(c), Some(a), Some(b)) = (
                self.at(x, n, t),
                self.at(x, n, t - SIDE_MM),
                self.at(x, n, t + SIDE_MM),
            ) else {
                continue;
            };
            let depth = 0.5 * (a + b) - c;
            if !(blood(a) && blood(b) && depth >= self.p.leaflet_valley_hu) {
                continue;
            }
            let score = depth * (-(t * t) / (2.0 * sigma * sigma)).exp();
            if best.is_none_or(|(bs, _)| score > bs) {
                best = Some((score, t));
            }
        }
        best.map(|(_, t)| t)
    }

    /// For a node inside a bright region: the nearest offset inward (≤ 0, up to
    /// `bright_reach_mm`) at which the root's edge lies.
    fn inward_edge(&self, x: [f64; 3], n: [f64; 3]) -> Option<f64> {
        let steps = (self.p.bright_reach_mm / PROFILE_STEP_MM).round() as i64;
        (0..=steps)
            .map(|k| -(k as f64) * PROFILE_STEP_MM)
            .find(
                |&t| match (self.at(x, n, t - SIDE_MM), self.at(x, n, t + SIDE_MM)) {
                    (Some(i), Some(o)) => self.root_edge(i, o),
                    _ => false,
                },
            )
    }

    /// The offset within ±`search_mm` where the profile falls fastest, weighted towards the
    /// node (module docs, step 1), if the HU either side of it (`inner`, `outer`) is the edge
    /// `accept` looks for.
    fn steepest_edge(
        &self,
        x: [f64; 3],
        n: [f64; 3],
        accept: impl Fn(f64, f64) -> bool,
    ) -> Option<f64> {
        let search = self.p.search_mm;
        let steps = (search / PROFILE_STEP_MM).round() as i64;
        let sigma = search / 2.0;
        let mut best: Option<(f64, f64)> = None;
        for k in -steps..=steps {
            let t = k as f64 * PROFILE_STEP_MM;
            let (Some(a), Some(b)) = (
                self.at(x, n, t - PROFILE_STEP_MM),
                self.at(x, n, t + PROFILE_STEP_MM),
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
        let inner = self.at(x, n, t - SIDE_MM)?;
        let outer = self.at(x, n, t + SIDE_MM)?;
        accept(inner, outer).then_some(t)
    }
}

/// The pre-alignment (module docs): the best similarity `x ↦ c + s·(x − c) + t` (`c` the lumen
/// surface's centroid) of the lumen surface onto the scan's contrast edge. `lumen` are the
/// lumen-surface nodes' positions and normals (a uniform scale keeps the normals).
fn align(s: &WorldSampler<'_>, lumen: &[([f64; 3], [f64; 3])], p: &RefineParams) -> AlignRecord {
    let n = lumen.len().max(1) as f64;
    let c = lumen
        .iter()
        .fold([0.0; 3], |c, &(x, _)| add(c, x, 1.0))
        .map(|v| v / n);
    let soft = |i: Option<f64>, o: Option<f64>| match (i, o) {
        (Some(i), Some(o)) if i >= p.lumen_min_hu => ((i - o) / p.edge_contrast_hu).clamp(0.0, 1.0),
        _ => 0.0,
    };
    let score = |(t, k): ([f64; 3], f64), stride: usize| -> f64 {
        let used = lumen.len().div_ceil(stride).max(1) as f64;
        let sum: f64 = lumen
            .iter()
            .step_by(stride)
            .map(|&(x, nrm)| {
                let x = add(add(c, sub(x, c), k), t, 1.0);
                let at = |d: f64| s.at(add(x, nrm, d));
                0.5 * soft(at(-ALIGN_IN_MM), at(ALIGN_OUT_MM))
                    + 0.5 * soft(at(-ALIGN_NARROW_MM), at(ALIGN_NARROW_MM))
            })
            .sum();
        sum / used
    };
    search_similarity(c, &score, lumen.len(), p, ALIGN_MIN_GAIN)
}

/// The coarse stage of a similarity search scores every k-th of its points, at most this many:
/// a 3 mm grid does not need more to rank its moves, and on the fine template (~15,000
/// lumen-surface nodes, ~60,000 LV elements) the searches took most of the refinement's time.
/// The coarse template has fewer, so its searches are unchanged.
pub const COARSE_SEARCH_POINTS: usize = 8000;

/// The best similarity `(t, s)` for `score` (module docs: coarse to fine, with the costs per mm
/// and per |ln s|), as a record about `centre`, to be applied if it raises the score by at
/// least `min_gain`.
fn search_similarity(
    centre: [f64; 3],
    score: &(dyn Fn(([f64; 3], f64), usize) -> f64 + Sync),
    points: usize,
    p: &RefineParams,
    min_gain: f64,
) -> AlignRecord {
    use rayon::prelude::*;
    let objective = |(t, k): ([f64; 3], f64), sc: f64| {
        sc - ALIGN_COST_PER_MM * dist2(t, [0.0; 3]).sqrt() - ALIGN_COST_PER_LOG_SCALE * k.ln().abs()
    };
    let (k_lo, k_hi) = (1.0 - p.align_scale, 1.0 + p.align_scale);
    // Every (t, s) of a grid about `at`: translations `±half` in `step`s, scales `±dk` in
    // `kstep`s, kept inside the allowed scale range.
    let search = |at: ([f64; 3], f64), half: f64, step: f64, dk: f64, kstep: f64, stride: usize| {
        let m = (half / step).round() as i64;
        let mk = if kstep > 0.0 {
            (dk / kstep).round() as i64
        } else {
            0
        };
        let grid: Vec<([f64; 3], f64)> = (-m..=m)
            .flat_map(|i| (-m..=m).flat_map(move |j| (-m..=m).map(move |l| [i, j, l])))
            .flat_map(|[i, j, l]| {
                (-mk..=mk).map(move |q| {
                    let t = [
                        at.0[0] + i as f64 * step,
                        at.0[1] + j as f64 * step,
                        at.0[2] + l as f64 * step,
                    ];
                    (t, (at.1 + q as f64 * kstep).clamp(k_lo, k_hi))
                })
            })
            .collect();
        grid.into_par_iter()
            .map(|g| (g, score(g, stride)))
            .max_by(|a, b| objective(a.0, a.1).total_cmp(&objective(b.0, b.1)))
            .expect("a search grid has its centre")
    };
    let none = ([0.0; 3], 1.0);
    let before = score(none, 1);
    // The coarse stage (four fifths of the grid points) scores every k-th point only, at most
    // COARSE_SEARCH_POINTS of them; the finer stages score all.
    let coarse_stride = points.div_ceil(COARSE_SEARCH_POINTS).max(1);
    let (coarse, _) = search(none, p.align_mm, 3.0, p.align_scale, 0.05, coarse_stride);
    let (mid, _) = search(coarse, 3.0, 1.0, 0.05, 0.025, 1);
    let (best, best_score) = search(mid, 1.0, 0.5, 0.025, 0.0125, 1);
    let ((shift_mm, scale), score_best) = if objective(best, best_score) > before {
        (best, best_score)
    } else {
        (none, before)
    };
    AlignRecord {
        score_before: before,
        score_best,
        centre_mm: centre,
        shift_mm,
        scale,
        applied: score_best - before >= min_gain,
    }
}

/// How each node stands to the LV (for the blends of [`apply_alignment`] and the LV fit).
struct LvRoles {
    /// The node belongs to LV elements only.
    lv_only: Vec<bool>,
    /// Distance to the nearest node of another component (0 for those; infinite when the mesh
    /// has no other component).
    dist_to_other: Vec<f64>,
    /// Centroid of the nodes the LV shares with other components (the LV–aorta junction).
    junction: Option<[f64; 3]>,
}

fn lv_roles(mesh: &Mesh) -> LvRoles {
    use rayon::prelude::*;
    let lv = mesh.component_index("LV");
    let mut in_lv = vec![false; mesh.nodes.len()];
    let mut in_other = vec![false; mesh.nodes.len()];
    for (e, el) in mesh.elements.iter().enumerate() {
        let flag = if Some(mesh.element_component[e]) == lv {
            &mut in_lv
        } else {
            &mut in_other
        };
        for &n in el.nodes() {
            flag[n as usize] = true;
        }
    }
    let other: Vec<[f64; 3]> = (0..mesh.nodes.len())
        .filter(|&i| in_other[i])
        .map(|i| mesh.nodes[i])
        .collect();
    let dist_to_other = mesh
        .nodes
        .par_iter()
        .enumerate()
        .map(|(i, &x)| {
            if in_other[i] {
                0.0
            } else {
                other
                    .iter()
                    .map(|&o| dist2(x, o))
                    .fold(f64::INFINITY, f64::min)
                    .sqrt()
            }
        })
        .collect();
    let shared: Vec<[f64; 3]> = (0..mesh.nodes.len())
        .filter(|&i| in_lv[i] && in_other[i])
        .map(|i| mesh.nodes[i])
        .collect();
    let junction = (!shared.is_empty()).then(|| {
        shared
            .iter()
            .fold([0.0; 3], |c, &x| add(c, x, 1.0))
            .map(|v| v / shared.len() as f64)
    });
    let lv_only = in_lv
        .iter()
        .zip(&in_other)
        .map(|(&a, &b)| a && !b)
        .collect();
    LvRoles {
        lv_only,
        dist_to_other,
        junction,
    }
}

/// The weight by which an LV node at distance `d` from the aortic root takes a move meant for
/// the LV alone: 0 where it meets the root (which that move must not tear), rising to 1 over
/// ~`sigma`: `1 − exp(−d²/2σ²)`.
fn root_blend(d: f64, sigma: f64) -> f64 {
    1.0 - (-d * d / (2.0 * sigma * sigma)).exp()
}

/// [`root_blend`] for the LV fit (σ = [`ALIGN_LV_BLEND_MM`]).
fn lv_fit_weight(d: f64) -> f64 {
    root_blend(d, ALIGN_LV_BLEND_MM)
}

/// The LV fit (module docs): the similarity of the LV, blended to nothing at the root, that
/// puts most LV element centroids at myocardial HU (`myocardium_hu`). `None` without an LV.
fn align_lv(
    s: &WorldSampler<'_>,
    mesh: &Mesh,
    roles: &LvRoles,
    p: &RefineParams,
) -> Option<AlignRecord> {
    let lv = mesh.component_index("LV")?;
    let d = &roles.dist_to_other;
    let cells: Vec<([f64; 3], f64)> = mesh
        .component_elements(lv)
        .map(|e| {
            let el = &mesh.elements[e as usize];
            let nodes = el.nodes();
            let x = nodes
                .iter()
                .fold([0.0; 3], |c, &n| add(c, mesh.nodes[n as usize], 1.0))
                .map(|v| v / nodes.len() as f64);
            let w = nodes
                .iter()
                .map(|&n| lv_fit_weight(d[n as usize]))
                .sum::<f64>()
                / nodes.len() as f64;
            (x, w)
        })
        .collect();
    if cells.is_empty() {
        return None;
    }
    let n = cells.len() as f64;
    let c = cells
        .iter()
        .fold([0.0; 3], |c, &(x, _)| add(c, x, 1.0))
        .map(|v| v / n);
    let [lo, hi] = p.myocardium_hu;
    let soft = |h: Option<f64>| match h {
        Some(h) if (lo..=hi).contains(&h) => 1.0,
        Some(h) => (1.0 - (lo - h).max(h - hi) / MYO_RAMP_HU).max(0.0),
        None => 0.0,
    };
    let score = |(t, k): ([f64; 3], f64), stride: usize| -> f64 {
        let used = cells.len().div_ceil(stride) as f64;
        let sum: f64 = cells
            .iter()
            .step_by(stride)
            .map(|&(x, w)| {
                let y = add(add(c, sub(x, c), k), t, 1.0);
                soft(s.at(add(x, sub(y, x), w)))
            })
            .sum();
        sum / used
    };
    Some(search_similarity(
        c,
        &score,
        cells.len(),
        p,
        ALIGN_LV_MIN_GAIN,
    ))
}

/// Applies the LV fit `a`: every LV-only node moves by [`lv_fit_weight`] of the similarity.
fn apply_lv_fit(mesh: &mut Mesh, roles: &LvRoles, a: &AlignRecord) {
    let d = &roles.dist_to_other;
    for (i, x) in mesh.nodes.iter_mut().enumerate() {
        if roles.lv_only[i] {
            let y = add(
                add(a.centre_mm, sub(*x, a.centre_mm), a.scale),
                a.shift_mm,
                1.0,
            );
            *x = add(*x, sub(y, *x), lv_fit_weight(d[i]));
        }
    }
}

/// Width σ (mm) of the blend by which the LV, away from the aortic root, follows the
/// pre-alignment's translation of the root rather than its scale (module docs).
pub const ALIGN_LV_BLEND_MM: f64 = 20.0;

/// Applies the pre-alignment `a` to `mesh`: the similarity to every node of the aortic wall and
/// leaflets; the LV's own nodes are blended, by `w = exp(−d²/2σ²)` (`d` the distance to the
/// nearest other node, σ = [`ALIGN_LV_BLEND_MM`]), from the similarity (`w = 1`, at the root)
/// to the translation the similarity gives the LV–aorta junction's centroid (`w → 0`): the
/// aortic edge says nothing about the LV's size, so the LV is carried along, not rescaled.
fn apply_alignment(mesh: &mut Mesh, a: &AlignRecord) {
    use rayon::prelude::*;
    let sim = |x: [f64; 3]| {
        add(
            add(a.centre_mm, sub(x, a.centre_mm), a.scale),
            a.shift_mm,
            1.0,
        )
    };
    let roles = lv_roles(mesh);
    let carry = roles.junction.map(|j| sub(sim(j), j));
    let moved: Vec<[f64; 3]> = mesh
        .nodes
        .par_iter()
        .enumerate()
        .map(|(i, &x)| match carry {
            Some(t) if roles.lv_only[i] => {
                let w = 1.0 - lv_fit_weight(roles.dist_to_other[i]);
                add(add(x, t, 1.0 - w), sub(sim(x), x), w)
            }
            _ => sim(x),
        })
        .collect();
    mesh.nodes = moved;
}

/// Rounding allowance of the quality floor: a similarity leaves every scaled Jacobian the same
/// up to floating-point error, which must not count as pushing an element under its floor.
pub(crate) const SJ_TOL: f64 = 1e-9;

/// Whether every element's scaled Jacobian is at or above its floor (up to [`SJ_TOL`]).
fn above_floor(mesh: &Mesh, floor: &[f64]) -> bool {
    under_floor(mesh, floor).is_empty()
}

/// Applies `moved` to `mesh` and keeps it only if no element falls under its floor; returns
/// whether it was kept.
fn apply_checked(mesh: &mut Mesh, floor: &[f64], moved: impl FnOnce(&mut Mesh)) -> bool {
    let before = mesh.nodes.clone();
    moved(mesh);
    let kept = above_floor(mesh, floor);
    if !kept {
        mesh.nodes = before;
    }
    kept
}

/// Scaled Jacobian of every element (NaN for a degenerate one counts as −1).
fn scaled_jacobians(mesh: &Mesh) -> Vec<f64> {
    (0..mesh.elements.len() as u32)
        .map(|e| element_scaled_jacobian(mesh, e))
        .collect()
}

/// Scaled Jacobian of element `e` (NaN for a degenerate one counts as −1): the quantity the
/// quality floor of this module and of [`crate::thickness`] bounds.
pub(crate) fn element_scaled_jacobian(mesh: &Mesh, e: u32) -> f64 {
    let el = &mesh.elements[e as usize];
    let x = el.coords(&mesh.nodes);
    let sj = scaled_jacobian(el.kind, &x[..el.nodes().len()]);
    if sj.is_nan() { -1.0 } else { sj }
}

/// The smooth displacement field of step 2 (module docs): the edge displacements `d` found at
/// the points `x` spread to every node by a normalised Gaussian kernel of width `sigma`.
fn edge_field(nodes: &[[f64; 3]], edges: &[([f64; 3], [f64; 3])], sigma: f64) -> Vec<[f64; 3]> {
    use rayon::prelude::*;
    let two_s2 = 2.0 * sigma * sigma;
    let cutoff2 = (3.0 * sigma).powi(2);
    // κ: a tenth of the kernel mass one edge point's neighbourhood carries on a surface
    // sampled every ~2 mm, so a lone edge moves its surroundings by at most ~90 % of its
    // own offset and a region with no edge within ~2σ is not moved.
    let kappa = 0.1;
    nodes
        .par_iter()
        .map(|&x| {
            let (mut w, mut u) = (0.0, [0.0; 3]);
            for &(xi, di) in edges {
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
        .collect()
}

/// What one pass's step did: its length (1, ½, …; 0 when dropped) and how many elements the
/// field was damped around ([`step_checked`]).
struct Stepped {
    step: f64,
    masked: usize,
}

impl Stepped {
    /// No step taken.
    const DROPPED: Stepped = Stepped {
        step: 0.0,
        masked: 0,
    };
}

/// Rounds of the damped step (module docs, step 3): each damps the field about the elements the
/// last one pushed under their floor as well.
const MASK_ROUNDS: usize = 4;

/// Steps 2 and 3 (module docs): moves `mesh` by the field of `edges` (times `weight` per node,
/// if given) as [`step_field`] does; the mesh is left unmoved (step 0) when there is no edge.
fn step_checked(
    mesh: &mut Mesh,
    edges: &[([f64; 3], [f64; 3])],
    weight: Option<&[f64]>,
    sigma: f64,
    floor: &[f64],
) -> Stepped {
    if edges.is_empty() {
        return Stepped::DROPPED;
    }
    let mut field = edge_field(&mesh.nodes, edges, sigma);
    if let Some(w) = weight {
        for (u, &w) in field.iter_mut().zip(w) {
            *u = u.map(|v| v * w);
        }
    }
    step_field(mesh, &field, sigma, floor)
}

/// Step 3 (module docs): moves `mesh` by `field` (one displacement per node) at full length
/// or halved up to 4 times until no element falls under its floor; if none of those
/// qualifies, at full length with the field damped (over ~`sigma`) about the elements that
/// fall under it. The mesh is left unmoved (step 0) when nothing qualifies. Only elements
/// with a node the field moves are checked: the others keep their shape.
fn step_field(mesh: &mut Mesh, field: &[[f64; 3]], sigma: f64, floor: &[f64]) -> Stepped {
    let moving: Vec<bool> = field.iter().map(|u| u.iter().any(|&v| v != 0.0)).collect();
    let affected: Vec<usize> = (0..mesh.elements.len())
        .filter(|&e| mesh.elements[e].nodes().iter().any(|&n| moving[n as usize]))
        .collect();
    let under = |mesh: &Mesh| under_floor_of(mesh, floor, &affected);
    let before = mesh.nodes.clone();
    let mut step = 1.0;
    // The elements the full-length step pushes under their floor.
    let mut bad = Vec::new();
    for halvings in 0..5 {
        for (x, (b, u)) in mesh.nodes.iter_mut().zip(before.iter().zip(field)) {
            *x = add(*b, *u, step);
        }
        let now = under(mesh);
        if now.is_empty() {
            return Stepped { step, masked: 0 };
        }
        if halvings == 0 {
            bad = now;
        }
        step *= 0.5;
    }
    // The damped step: every node's move times `1 − exp(−d²/2σ²)`, `d` its distance (before
    // the step) to the nearest node of an element the full step pushed under its floor, so
    // those elements do not move and their surroundings move more the further they lie.
    let two_s2 = 2.0 * sigma * sigma;
    for _ in 0..MASK_ROUNDS {
        let mut blocked: Vec<[f64; 3]> = bad
            .iter()
            .flat_map(|&e| mesh.elements[e].nodes())
            .map(|&n| before[n as usize])
            .collect();
        blocked.sort_unstable_by(|a, b| a.partial_cmp(b).expect("finite coordinates"));
        blocked.dedup();
        for (i, (x, (b, u))) in mesh
            .nodes
            .iter_mut()
            .zip(before.iter().zip(field))
            .enumerate()
        {
            if !moving[i] {
                continue;
            }
            let d2 = blocked
                .iter()
                .map(|&c| dist2(*b, c))
                .fold(f64::INFINITY, f64::min);
            *x = add(*b, *u, 1.0 - (-d2 / two_s2).exp());
        }
        let now = under(mesh);
        if now.is_empty() {
            return Stepped {
                step: 1.0,
                masked: bad.len(),
            };
        }
        bad.extend(now);
        bad.sort_unstable();
        bad.dedup();
    }
    mesh.nodes = before;
    Stepped::DROPPED
}

/// The elements among `elements` whose scaled Jacobian is under their floor (up to
/// [`SJ_TOL`]).
fn under_floor_of(mesh: &Mesh, floor: &[f64], elements: &[usize]) -> Vec<usize> {
    use rayon::prelude::*;
    elements
        .par_iter()
        .copied()
        .filter(|&e| element_scaled_jacobian(mesh, e as u32) < floor[e] - SJ_TOL)
        .collect()
}

/// Elements whose scaled Jacobian is under their floor (up to [`SJ_TOL`]).
fn under_floor(mesh: &Mesh, floor: &[f64]) -> Vec<usize> {
    scaled_jacobians(mesh)
        .iter()
        .zip(floor)
        .enumerate()
        .filter(|(_, (sj, f))| **sj < **f - SJ_TOL)
        .map(|(e, _)| e)
        .collect()
}

/// Refines `mesh` in place (module docs).
pub fn refine(mesh: &mut Mesh, ct: &Volume, p: &RefineParams) -> Result<RefineRecord, Skip> {
    let sampler = WorldSampler::new(ct).ok_or(Skip::SingularAffine)?;
    let start = mesh.nodes.clone();
    let sj0 = scaled_jacobians(mesh);
    let floor: Vec<f64> = sj0.iter().map(|sj| sj.min(p.min_scaled_jacobian)).collect();
    let leaflet_floor: Vec<f64> = sj0
        .iter()
        .map(|sj| sj.min(p.leaflet_min_scaled_jacobian))
        .collect();
    let mut rec = RefineRecord {
        align: None,
        lv_fit: None,
        lumen_nodes: 0,
        edge_fraction: Vec::new(),
        lv_nodes: 0,
        lv_edge_fraction: Vec::new(),
        lv_step: Vec::new(),
        lv_masked_elements: Vec::new(),
        leaflet_points: 0,
        leaflet_valley_fraction: Vec::new(),
        leaflet_step: Vec::new(),
        leaflet_masked_elements: Vec::new(),
        inward_edges: Vec::new(),
        step: Vec::new(),
        masked_elements: Vec::new(),
        lumen_mean_move_mm: 0.0,
        lumen_max_move_mm: 0.0,
        max_move_mm: 0.0,
    };
    if p.align_mm > 0.0 {
        let lumen = lumen_nodes(mesh).ok_or(Skip::NoAorticWall)?;
        let at: Vec<_> = lumen
            .iter()
            .map(|&(i, n)| (mesh.nodes[i as usize], n))
            .collect();
        let mut a = align(&sampler, &at, p);
        if a.applied {
            a.applied = apply_checked(mesh, &floor, |m| apply_alignment(m, &a));
        }
        rec.align = Some(a);
        if p.align_lv {
            // One look at the topology and distances for the fit's score and its application
            // (the mesh does not move in between).
            let roles = lv_roles(mesh);
            if let Some(mut a) = align_lv(&sampler, mesh, &roles, p) {
                if a.applied {
                    a.applied = apply_checked(mesh, &floor, |m| apply_lv_fit(m, &roles, &a));
                }
                rec.lv_fit = Some(a);
            }
        }
    }
    // The LV's passes: its surfaces, which nodes are its own, and the weight by which they take
    // the LV edges' field ([`root_blend`] over ~`smooth_mm` of their distance to the root, whose
    // wall the lumen passes place; distances as the pre-alignment and LV fit left the mesh).
    let lv_pass = match mesh.component_index("LV") {
        Some(lv) if p.lv_edges && p.iterations > 0 => {
            let roles = lv_roles(mesh);
            let weight: Vec<f64> = (0..mesh.nodes.len())
                .map(|i| {
                    if roles.lv_only[i] {
                        root_blend(roles.dist_to_other[i], p.smooth_mm)
                    } else {
                        0.0
                    }
                })
                .collect();
            Some((LvSurfaces::of(mesh, lv), roles.lv_only, weight))
        }
        _ => None,
    };
    use rayon::prelude::*;
    for _ in 0..p.iterations {
        let lumen = lumen_nodes(mesh).ok_or(Skip::NoAorticWall)?;
        rec.lumen_nodes = lumen.len();
        let probe = Probe::of(&sampler, mesh, &lumen, p);
        // (position, edge displacement, found by the inward search)
        let edges: Vec<([f64; 3], [f64; 3], bool)> = lumen
            .par_iter()
            .filter_map(|&(i, n)| {
                let x = mesh.nodes[i as usize];
                let (t, inward) = probe.edge(x, n)?;
                Some((x, [t * n[0], t * n[1], t * n[2]], inward))
            })
            .collect();
        rec.inward_edges.push(edges.iter().filter(|e| e.2).count());
        rec.edge_fraction
            .push(edges.len() as f64 / lumen.len() as f64);
        let points: Vec<_> = edges.iter().map(|&(x, d, _)| (x, d)).collect();
        let Stepped { step, masked } = step_checked(mesh, &points, None, p.smooth_mm, &floor);
        rec.step.push(step);
        rec.masked_elements.push(masked);
        if step == 0.0 {
            break;
        }
    }
    if let Some((surfaces, lv_only, lv_weight)) = &lv_pass {
        let probe = Probe::after_wall(&sampler, mesh, p)?;
        for _ in 0..p.iterations {
            let lv = surfaces.nodes(mesh, lv_only);
            let points: Vec<([f64; 3], [f64; 3])> = lv
                .par_iter()
                .filter_map(|&(i, n, face)| {
                    let x = mesh.nodes[i as usize];
                    let t = probe.lv_edge(x, n, face)?;
                    Some((x, [t * n[0], t * n[1], t * n[2]]))
                })
                .collect();
            rec.lv_nodes = lv.len();
            rec.lv_edge_fraction
                .push(points.len() as f64 / lv.len().max(1) as f64);
            let Stepped { step, masked } =
                step_checked(mesh, &points, Some(lv_weight), p.smooth_mm, &floor);
            rec.lv_step.push(step);
            rec.lv_masked_elements.push(masked);
            if step == 0.0 {
                break;
            }
        }
    }
    if p.leaflet_valleys && p.leaflet_passes > 0 {
        let leaflets = Leaflets::of(mesh, p.leaflet_smooth_mm);
        rec.leaflet_points = leaflets.points();
        if rec.leaflet_points > 0 {
            let probe = Probe::after_wall(&sampler, mesh, p)?;
            for _ in 0..p.leaflet_passes {
                let (field, found) = leaflets.field(mesh, &probe, p.leaflet_smooth_mm);
                rec.leaflet_valley_fraction
                    .push(found as f64 / rec.leaflet_points as f64);
                let Stepped { step, masked } = if found == 0 {
                    Stepped::DROPPED
                } else {
                    step_field(mesh, &field, p.leaflet_smooth_mm, &leaflet_floor)
                };
                rec.leaflet_step.push(step);
                rec.leaflet_masked_elements.push(masked);
                if step == 0.0 {
                    break;
                }
            }
        }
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
        let mut m = Mesh::new();
        shell(&mut m, "AORTA", ComponentKind::Thin, [r, r + 2.0], 1, -20.0);
        m
    }

    /// Adds component `name`: a vertical cylindrical shell of `layers` hex layers from radius
    /// `r[0]` to `r[1]`, 40 mm long from height `z0`, thickness direction (nodes 1–4 → 5–8)
    /// pointing outward.
    fn shell(m: &mut Mesh, name: &str, kind: ComponentKind, r: [f64; 2], layers: usize, z0: f64) {
        let (nt, nz) = (48usize, 20usize);
        let c = m.add_component(name, kind);
        let mut id = vec![0u32; nt * (nz + 1) * (layers + 1)];
        let at = |t: usize, z: usize, l: usize| (l * (nz + 1) + z) * nt + t % nt;
        for l in 0..=layers {
            for z in 0..=nz {
                for t in 0..nt {
                    let a = t as f64 / nt as f64 * std::f64::consts::TAU;
                    let rr = r[0] + (r[1] - r[0]) * l as f64 / layers as f64;
                    id[at(t, z, l)] = m.add_node([rr * a.cos(), rr * a.sin(), z0 + 2.0 * z as f64]);
                }
            }
        }
        for l in 0..layers {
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
                    let (b, u) = (q(l), q(l + 1));
                    m.add_element(
                        c,
                        Element::hex([b[0], b[1], b[2], b[3], u[0], u[1], u[2], u[3]]),
                    );
                }
            }
        }
    }

    /// Mean distance from the z axis of the nodes `ids`.
    fn mean_radius(m: &Mesh, ids: impl Iterator<Item = u32>) -> f64 {
        let r: Vec<f64> = ids
            .map(|i| {
                let x = m.nodes[i as usize];
                (x[0] * x[0] + x[1] * x[1]).sqrt()
            })
            .collect();
        r.iter().sum::<f64>() / r.len() as f64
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
    fn a_wall_run_through_a_brighter_vessel_comes_back_to_the_root() {
        // A 13 mm lumen at 400 HU, and beside it a vessel of undiluted contrast (1,200 HU,
        // beyond x = 16.5 mm: 3.5 mm of tissue between). The net ran a stretch of the wall
        // 6 mm out, into the vessel (a radial bump about +x, σ 0.8 rad).
        let mut ct = scan(13.0);
        let dims = ct.dims;
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = ct.voxel_to_world([i as f64, j as f64, k as f64]);
                    if p[0] >= 16.5 {
                        let n = ct.index(i, j, k);
                        ct.data[n] = 1200.0;
                    }
                }
            }
        }
        let bumped = || {
            let mut m = tube(13.0);
            for x in &mut m.nodes {
                let a = x[1].atan2(x[0]);
                let r = x[0].hypot(x[1]);
                let s = (r + 6.0 * (-a * a / (2.0 * 0.8 * 0.8)).exp()) / r;
                x[0] *= s;
                x[1] *= s;
            }
            m
        };
        // The lumen node straight out on +x (the bump's top), and its radius.
        let top = |m: &Mesh| {
            lumen_nodes(m)
                .expect("lumen nodes")
                .iter()
                .map(|&(i, _)| m.nodes[i as usize])
                .filter(|x| x[1].abs() < 0.5 && x[0] > 0.0)
                .map(|x| x[0])
                .fold(0.0, f64::max)
        };
        // One iteration: the flanks' edges alone pull the top back by 2 mm (19 → 17); the
        // nodes inside the vessel, looking inward, take it twice as far.
        let once = |bright_factor| {
            let mut m = bumped();
            let p = RefineParams {
                bright_factor,
                align_mm: 0.0,
                iterations: 1,
                ..RefineParams::default()
            };
            let rec = refine(&mut m, &ct, &p).expect("refine");
            (top(&m), rec)
        };
        let (without, _) = once(0.0);
        let (with, rec) = once(1.3);
        assert!(rec.inward_edges[0] > 0, "{rec:?}");
        assert!(
            with < without - 1.5,
            "top at {with} mm with the rule, {without} without"
        );
        // The default three iterations put it on the root's edge.
        let mut m = bumped();
        let p = RefineParams {
            align_mm: 0.0,
            ..RefineParams::default()
        };
        let rec = refine(&mut m, &ct, &p).expect("refine");
        assert!(
            (top(&m) - 13.0).abs() < 0.5,
            "top at {} mm, root at 13 ({rec:?})",
            top(&m)
        );
        assert!(scaled_jacobians(&m).iter().all(|&sj| sj > 0.0));
    }

    #[test]
    fn a_mesh_beside_the_lumen_is_translated_onto_it() {
        // The net put a sound wall 7.2 mm beside a 13 mm lumen: too far for the per-node
        // search (3 mm), found by the rigid pre-alignment.
        let mut m = tube(13.0);
        for x in &mut m.nodes {
            x[0] += 6.0;
            x[1] -= 4.0;
        }
        let sj_before = scaled_jacobians(&m);
        let ct = scan(13.0);
        let p = RefineParams {
            iterations: 0,
            ..RefineParams::default()
        };
        let rec = refine(&mut m, &ct, &p).expect("refine");
        let a = rec.align.expect("aligned");
        assert!(a.applied, "{a:?}");
        assert!(a.score_best > 0.9 && a.score_before < 0.6, "{a:?}");
        let inner = lumen_nodes(&m).expect("lumen nodes");
        let c = inner
            .iter()
            .fold([0.0; 3], |c, &(i, _)| add(c, m.nodes[i as usize], 1.0));
        let c = c.map(|v| v / inner.len() as f64);
        assert!(
            c[0].hypot(c[1]) < 0.75 && c[2].abs() < 0.5,
            "centre {c:?} ({a:?})"
        );
        // A translation: every element keeps its shape.
        for (a, b) in scaled_jacobians(&m).iter().zip(&sj_before) {
            assert!((a - b).abs() < 1e-9);
        }
        // Off: not moved.
        let mut m = tube(13.0);
        m.nodes.iter_mut().for_each(|x| x[0] += 6.0);
        let before = m.nodes.clone();
        let p = RefineParams {
            align_mm: 0.0,
            iterations: 0,
            ..RefineParams::default()
        };
        let rec = refine(&mut m, &ct, &p).expect("refine");
        assert!(rec.align.is_none());
        assert_eq!(m.nodes, before);
    }

    #[test]
    fn an_oversized_mesh_is_scaled_onto_the_lumen() {
        // A 17 mm ring in a 13 mm lumen: beyond the 3 mm edge search, within the scale range.
        // The pre-alignment's score is flat within ~1 mm of the edge (both sample pairs see the
        // whole 360 HU step), so it lands within 1 mm; the edge search then puts it on the edge.
        let ct = scan(13.0);
        let mut m = tube(17.0);
        let p = RefineParams {
            iterations: 0,
            ..RefineParams::default()
        };
        let rec = refine(&mut m, &ct, &p).expect("refine");
        let a = rec.align.expect("aligned");
        assert!(a.applied && a.scale < 0.85, "{a:?}");
        let r = mean_inner_radius(&m);
        assert!((r - 13.0).abs() < 1.0, "inner radius {r} ({a:?})");
        let mut m = tube(17.0);
        let rec = refine(&mut m, &ct, &RefineParams::default()).expect("refine");
        let r = mean_inner_radius(&m);
        assert!((r - 13.0).abs() < 0.25, "inner radius {r} ({rec:?})");
    }

    /// One aortic hex (z 0–1) on a 60 mm column of LV hexes sharing its bottom face; returns
    /// the mesh, the aortic hex's top nodes and the column's bottom nodes.
    fn lv_column() -> (Mesh, [u32; 4], [u32; 4]) {
        let mut m = Mesh::new();
        let aorta = m.add_component("AORTA", ComponentKind::Thin);
        let lv = m.add_component("LV", ComponentKind::Bulk);
        let layer = |m: &mut Mesh, z: f64| {
            [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]].map(|[x, y]| m.add_node([x, y, z]))
        };
        let mut below = layer(&mut m, 0.0);
        let top = layer(&mut m, 1.0);
        m.add_element(
            aorta,
            Element::hex([
                below[0], below[1], below[2], below[3], top[0], top[1], top[2], top[3],
            ]),
        );
        for k in 1..=60 {
            let next = layer(&mut m, -(k as f64));
            m.add_element(
                lv,
                Element::hex([
                    next[0], next[1], next[2], next[3], below[0], below[1], below[2], below[3],
                ]),
            );
            below = next;
        }
        (m, top, below)
    }

    #[test]
    fn the_lv_is_carried_by_the_root_not_rescaled() {
        let (mut m, top, below) = lv_column();
        let start = m.nodes.clone();
        let a = AlignRecord {
            score_before: 0.0,
            score_best: 1.0,
            centre_mm: [0.0; 3],
            shift_mm: [2.0, 0.0, 0.0],
            scale: 0.5,
            applied: true,
        };
        apply_alignment(&mut m, &a);
        // The aortic wall takes the similarity exactly.
        for &n in &top {
            let x = start[n as usize];
            let want = [0.5 * x[0] + 2.0, 0.5 * x[1], 0.5 * x[2]];
            assert!(dist2(m.nodes[n as usize], want) < 1e-18);
        }
        // The LV's far end is translated by the junction's move, (0.5,0.5,0) → (2.25,0.25,0),
        // not pulled 30 mm up by the scale (its weight at 60 mm: exp(−60²/2·20²) ≈ 0.011).
        for &n in &below {
            let d = sub(m.nodes[n as usize], start[n as usize]);
            assert!(dist2(d, [1.75, -0.25, 0.0]).sqrt() < 0.5, "moved {d:?}");
        }
    }

    #[test]
    fn the_lv_is_fitted_onto_myocardium_away_from_the_root() {
        // Contrast blood (400 HU) everywhere but a slab of myocardium (120 HU) at x 3–7 mm:
        // the LV column (x 0–1) is moved onto it, except where it meets the aortic hex.
        let (mut m, _, below) = lv_column();
        let n = [30usize, 30, 90];
        let mut data = Vec::with_capacity(n[0] * n[1] * n[2]);
        for _k in 0..n[2] {
            for _j in 0..n[1] {
                for i in 0..n[0] {
                    let x = -10.0 + i as f64;
                    data.push(if (3.0..=7.0).contains(&x) {
                        120.0
                    } else {
                        400.0
                    });
                }
            }
        }
        let ct = Volume::new(
            n,
            data,
            Affine::scale_translate([1.0; 3], [-10.0, -10.0, -80.0]),
        )
        .expect("scan");
        let start = m.nodes.clone();
        let p = RefineParams::default();
        let roles = lv_roles(&m);
        let a = align_lv(&WorldSampler::new(&ct).expect("sampler"), &m, &roles, &p).expect("an LV");
        assert!(
            a.applied && a.score_before < 0.01 && a.score_best > 0.6,
            "{a:?}"
        );
        apply_lv_fit(&mut m, &roles, &a);
        // (The blend's weight is < 1 near the root, so the search moves further than 3 mm to
        // bring more of the column in; the far end lands on the slab's far half.)
        for &i in &below {
            let dx = m.nodes[i as usize][0] - start[i as usize][0];
            assert!((2.5..=7.5).contains(&dx), "far end moved {dx} mm ({a:?})");
        }
        // The junction (z = 0) stays on the aortic hex.
        for (x, y) in m.nodes.iter().zip(&start) {
            if y[2] == 0.0 {
                assert_eq!(x, y);
            }
        }
    }

    #[test]
    fn the_lv_walls_move_onto_the_cavity_and_fat_edges() {
        // Radial bands, 0.5 mm voxels blurred over ~1 mm: contrast blood to r = 16 mm, LV
        // myocardium (120 HU) to 26 mm, epicardial fat (−100 HU) to 31 mm, tissue beyond. The
        // net's LV is too thick (r 14–28 mm: endocardium 2 mm in the cavity, epicardium 2 mm in
        // the fat); it lies 20 mm below an aortic tube in blood, which has no edge to go to.
        let mut mesh = tube(11.0);
        shell(&mut mesh, "LV", ComponentKind::Bulk, [14.0, 28.0], 3, -80.0);
        let band = |r: f64| {
            let step = |edge: f64, d: f64| d * 0.5 * (1.0 - ((r - edge) / 0.5).tanh());
            40.0 + step(31.0, -140.0) + step(26.0, 220.0) + step(16.0, 280.0)
        };
        let (n, h) = ([140usize, 140, 220], 0.5);
        let o = [-34.75, -34.75, -85.0];
        let mut data = Vec::with_capacity(n[0] * n[1] * n[2]);
        for _k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    let (x, y) = (o[0] + h * i as f64, o[1] + h * j as f64);
                    data.push(band((x * x + y * y).sqrt()) as f32);
                }
            }
        }
        let ct = Volume::new(n, data, Affine::scale_translate([h; 3], o)).expect("scan");
        let lv = mesh.component_index("LV").expect("LV");
        let endo = |m: &Mesh| {
            mean_radius(
                m,
                layer_nodes(m, &m.base_hexes(lv), 0)
                    .into_iter()
                    .map(|x| x.0),
            )
        };
        let epi = |m: &Mesh| {
            mean_radius(
                m,
                layer_nodes(m, &m.top_hexes(lv), 4).into_iter().map(|x| x.0),
            )
        };
        let p = RefineParams {
            align_mm: 0.0,
            ..RefineParams::default()
        };
        let mut off = mesh.clone();
        let rec = refine(
            &mut off,
            &ct,
            &RefineParams {
                lv_edges: false,
                ..p.clone()
            },
        )
        .expect("refine");
        assert_eq!(off.nodes, mesh.nodes, "{rec:?}");
        let rec = refine(&mut mesh, &ct, &p).expect("refine");
        assert_eq!(rec.step, vec![0.0], "the aortic tube has no edge: {rec:?}");
        assert!(rec.lv_edge_fraction[0] > 0.95, "{rec:?}");
        let (e, o) = (endo(&mesh), epi(&mesh));
        assert!((e - 16.0).abs() < 0.5, "endocardium at r {e} ({rec:?})");
        assert!((o - 26.0).abs() < 0.5, "epicardium at r {o} ({rec:?})");
        assert!(scaled_jacobians(&mesh).iter().all(|&sj| sj >= 0.1));
        // The aortic tube is not pulled along.
        assert!((mean_inner_radius(&mesh) - 11.0).abs() < 1e-9);
    }

    #[test]
    fn a_step_one_element_blocks_is_damped_about_it_not_dropped() {
        // A row of 20 unit cubes along x; one edge at its middle pulls +y, which shears every
        // cube a little. Cube 0 may not lose any quality (its floor is its scaled Jacobian, 1,
        // as for an element already under the bound), so every halving fails; the damped step
        // leaves cube 0's nodes where they are and moves the rest, more the further they lie.
        let mut m = Mesh::new();
        let c = m.add_component("AORTA", ComponentKind::Thin);
        let ring = |m: &mut Mesh, x: f64| {
            [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]].map(|[y, z]| m.add_node([x, y, z]))
        };
        let mut left = ring(&mut m, 0.0);
        for i in 1..=20 {
            let right = ring(&mut m, i as f64);
            m.add_element(
                c,
                Element::hex([
                    left[0], left[1], left[2], left[3], right[0], right[1], right[2], right[3],
                ]),
            );
            left = right;
        }
        assert!(
            scaled_jacobians(&m)
                .iter()
                .all(|&sj| (sj - 1.0).abs() < 1e-9)
        );
        let mut floor = vec![0.1; m.elements.len()];
        floor[0] = 1.0;
        let edges = [([10.0, 0.5, 0.5], [0.0, 1.0, 0.0])];
        let start = m.nodes.clone();
        let field = edge_field(&m.nodes, &edges, 5.0);
        let out = step_checked(&mut m, &edges, None, 5.0, &floor);
        assert_eq!((out.step, out.masked), (1.0, 1));
        for &n in m.elements[0].nodes() {
            assert_eq!(m.nodes[n as usize], start[n as usize]);
        }
        // The damping is `1 − exp(−d²/2σ²)` of the distance to cube 0's nodes: 0.8 at the
        // middle (9 mm), 1 at the far end (19 mm).
        for i in 0..m.nodes.len() {
            let (moved, u) = (m.nodes[i][1] - start[i][1], field[i][1]);
            if start[i][0] == 10.0 {
                assert!(
                    (moved - 0.80 * u).abs() < 0.01 && u > 0.8,
                    "moved {moved} of {u}"
                );
            }
            if start[i][0] == 20.0 {
                assert!((moved - u).abs() < 1e-3 && u > 0.3, "moved {moved} of {u}");
            }
        }
        assert!(above_floor(&m, &floor));
    }

    /// A 12 × 12 mm leaflet sheet (one layer of 1 mm hexes, 0.8 mm thick along +z, base at
    /// z = 0) hinged at x = −6 mm to a row of aortic-wall hexes that share its base nodes
    /// there; returns the mesh and the leaflet's (base, top) node pairs.
    fn hinged_leaflet() -> (Mesh, Vec<(u32, u32)>) {
        let mut m = Mesh::new();
        let aorta = m.add_component("AORTA", ComponentKind::Thin);
        let leaflet = m.add_component("LEAFLET1", ComponentKind::Thin);
        let k = 13usize;
        let at = |i: usize, j: usize| [i as f64 - 6.0, j as f64 - 6.0];
        let mut base = vec![0u32; k * k];
        let mut top = vec![0u32; k * k];
        for j in 0..k {
            for i in 0..k {
                let [x, y] = at(i, j);
                base[j * k + i] = m.add_node([x, y, 0.0]);
                top[j * k + i] = m.add_node([x, y, 0.8]);
            }
        }
        for j in 0..k - 1 {
            for i in 0..k - 1 {
                let q = |v: &[u32]| {
                    [
                        v[j * k + i],
                        v[j * k + i + 1],
                        v[(j + 1) * k + i + 1],
                        v[(j + 1) * k + i],
                    ]
                };
                let (b, t) = (q(&base), q(&top));
                m.add_element(
                    leaflet,
                    Element::hex([b[0], b[1], b[2], b[3], t[0], t[1], t[2], t[3]]),
                );
            }
            // The wall's hex beside the hinge: its top face holds two of the leaflet's base
            // nodes (x = −6).
            let (y0, y1) = (j as f64 - 6.0, j as f64 - 5.0);
            let n = |m: &mut Mesh, x: f64, y: f64, z: f64| m.add_node([x, y, z]);
            let b = [
                n(&mut m, -7.0, y0, -1.0),
                n(&mut m, -6.0, y0, -1.0),
                n(&mut m, -6.0, y1, -1.0),
                n(&mut m, -7.0, y1, -1.0),
            ];
            let t = [
                n(&mut m, -7.0, y0, 0.0),
                base[j * k],
                base[(j + 1) * k],
                n(&mut m, -7.0, y1, 0.0),
            ];
            m.add_element(
                aorta,
                Element::hex([b[0], b[1], b[2], b[3], t[0], t[1], t[2], t[3]]),
            );
        }
        (m, base.into_iter().zip(top).collect())
    }

    /// 400 HU blood with, if `sheet_z` is given, a leaflet's 0.8 mm sheet of 100 HU tissue
    /// centred there (z), its faces blurred over ~1 mm; 0.5 mm voxels.
    fn blood_with_sheet(sheet_z: Option<f64>) -> Volume {
        let (n, h) = ([48usize, 48, 32], 0.5);
        let o = [-12.0, -12.0, -6.0];
        let mut data = Vec::with_capacity(n[0] * n[1] * n[2]);
        for k in 0..n[2] {
            let z = o[2] + h * k as f64;
            let f = sheet_z.map_or(0.0, |c| {
                0.5 * (((z - c + 0.4) / 0.5).tanh() - ((z - c - 0.4) / 0.5).tanh())
            });
            for _ in 0..n[0] * n[1] {
                data.push((400.0 - 300.0 * f) as f32);
            }
        }
        Volume::new(n, data, Affine::scale_translate([h; 3], o)).expect("scan")
    }

    #[test]
    fn a_leaflet_moves_onto_its_dark_sheet_and_its_hinge_stays() {
        // The net put the leaflet's mid-surface at z = 0.4; the scan's sheet is at z = 2.0,
        // within the 3 mm search. The wall's own passes are off (no edge here).
        let (mut m, pairs) = hinged_leaflet();
        let start = m.nodes.clone();
        let sj_before = scaled_jacobians(&m);
        let p = RefineParams {
            align_mm: 0.0,
            iterations: 0,
            ..RefineParams::default()
        };
        let ct = blood_with_sheet(Some(2.0));
        let rec = refine(&mut m, &ct, &p).expect("refine");
        assert_eq!(
            rec.leaflet_points,
            pairs.len() - 13,
            "the hinge's pairs are not searched"
        );
        assert!(rec.leaflet_valley_fraction[0] > 0.95, "{rec:?}");
        for &(b, t) in &pairs {
            let (xb, xt) = (m.nodes[b as usize], m.nodes[t as usize]);
            let x0 = start[b as usize][0];
            if x0 == -6.0 {
                assert_eq!(xb, start[b as usize], "a hinge node moved");
            } else if x0 >= 0.0 {
                // 6 mm and more from the hinge: on the sheet.
                let mid = 0.5 * (xb[2] + xt[2]);
                assert!(
                    (mid - 2.0).abs() < 0.3,
                    "mid-surface at z {mid} (x {x0}; {rec:?})"
                );
            }
        }
        for (sj, before) in scaled_jacobians(&m).iter().zip(&sj_before) {
            assert!(*sj >= before.min(0.2) - 1e-9, "scaled Jacobian {sj}");
        }
        // Off, or blood without a sheet: nothing moves.
        let (mut off, _) = hinged_leaflet();
        let rec = refine(
            &mut off,
            &ct,
            &RefineParams {
                leaflet_valleys: false,
                ..p.clone()
            },
        )
        .expect("refine");
        assert_eq!(off.nodes, start, "{rec:?}");
        let (mut plain, _) = hinged_leaflet();
        let rec = refine(&mut plain, &blood_with_sheet(None), &p).expect("refine");
        assert_eq!(plain.nodes, start, "{rec:?}");
        assert_eq!(rec.leaflet_step, vec![0.0], "{rec:?}");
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
        assert!(!rec.align.expect("searched").applied);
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
        let p = RefineParams {
            bright_factor: 0.5,
            ..RefineParams::default()
        };
        assert!(p.validate().expect_err("refused").contains("bright_factor"));
        let p = RefineParams {
            bright_reach_mm: -1.0,
            ..RefineParams::default()
        };
        assert!(
            p.validate()
                .expect_err("refused")
                .contains("bright_reach_mm")
        );
        for (p, name) in [
            (
                RefineParams {
                    leaflet_passes: 21,
                    ..RefineParams::default()
                },
                "heart.refine.leaflet_passes",
            ),
            (
                RefineParams {
                    leaflet_smooth_mm: 0.0,
                    ..RefineParams::default()
                },
                "heart.refine.leaflet_smooth_mm",
            ),
            (
                RefineParams {
                    leaflet_min_scaled_jacobian: 1.0,
                    ..RefineParams::default()
                },
                "heart.refine.leaflet_min_scaled_jacobian",
            ),
        ] {
            assert!(p.validate().expect_err("refused").contains(name), "{name}");
        }
    }
}
