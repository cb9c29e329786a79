//! The procedural default template: aortic root + ascending aorta (hex wall), three leaflets
//! (one hex layer each, stitched to the wall by shared nodes) and the upper half of an LV
//! myocardium (structured hexes, sharing the aortic wall's bottom ring).
//!
//! # Frames
//! Built in a *local* frame (mm): aortic root axis +z, annulus (plane of the three hinges) at
//! z = 0, LV below. [`Pose`] then rotates it into a typical RAS orientation and translates it so
//! that the mesh's bounding-box centre is the origin, which is where the crop centre goes.
//!
//! # Dimensions
//! Representative adult values, chosen by this project (Pak et al. 2024 use a template made from
//! one patient): annulus Ø 23 mm, sinus Ø ≈ 32 mm with three sinus bulges, STJ Ø 27 mm, ascending
//! aorta 40 mm above the STJ, aortic wall 1.8 mm, leaflets 0.8 mm in a half-open position, LV
//! myocardium 10 mm.
//!
//! # Topology
//! The aortic wall is a periodic (θ, row, layer) grid whose rows are warped so that one row
//! follows the leaflets' attachment curve and the rows above it, at the leaflet's side columns,
//! run up the commissural posts. A leaflet is a (u, v) grid: its base layer on v = 0 (the
//! attachment) and on u = 0, 1 (the posts) *is* the wall's inner node layer, so the leaflets are
//! stitched, not tied. The LV's top ring of through-wall nodes *is* the wall's bottom ring.

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};
use tavr_mesh::{ComponentKind, Element, Mesh};

/// Mesh resolution of the generated template.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Resolution {
    /// ≈ 12k nodes, for tests.
    Coarse,
    /// ≈ 110k nodes, for production.
    Fine,
}

impl std::str::FromStr for Resolution {
    type Err = String;
    fn from_str(s: &str) -> Result<Resolution, String> {
        match s {
            "coarse" => Ok(Resolution::Coarse),
            "fine" => Ok(Resolution::Fine),
            other => Err(format!(
                "unknown resolution `{other}` (expected `coarse` or `fine`)"
            )),
        }
    }
}

impl std::fmt::Display for Resolution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Resolution::Coarse => "coarse",
            Resolution::Fine => "fine",
        })
    }
}

/// Anatomical dimensions (mm) of the template.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Anatomy {
    /// Annulus (and LVOT) inner radius.
    pub r_annulus: f64,
    /// Extra radius of a sinus bulge at its centre, mid-sinus height.
    pub sinus_bulge: f64,
    /// STJ inner radius.
    pub r_stj: f64,
    /// Ascending aorta inner radius.
    pub r_ascending: f64,
    /// STJ height above the annulus.
    pub z_stj: f64,
    /// Commissure height above the annulus.
    pub z_commissure: f64,
    /// Height of the commissural posts (leaflet side attachment).
    pub post_height: f64,
    /// Length of the ascending aorta above the STJ.
    pub ascending_length: f64,
    /// LVOT length below the annulus (where the LV joins).
    pub lvot_length: f64,
    /// Aortic wall thickness.
    pub aortic_wall: f64,
    /// Leaflet thickness.
    pub leaflet: f64,
    /// Free-edge inward reach at the leaflet centre, as a fraction of the local radius
    /// (0 = fully open against the wall, 1 = closed at the axis). Half open ≈ 0.55.
    pub closure: f64,
    /// Free-edge dip at the leaflet centre below the commissure height.
    pub free_edge_dip: f64,
    /// Downward sag of the leaflet belly.
    pub belly_sag: f64,
    /// LV myocardial wall thickness.
    pub lv_wall: f64,
    /// LV cavity radius at its widest.
    pub lv_cavity_radius: f64,
    /// Depth of the LV part below the LV base.
    pub lv_depth: f64,
    /// Bend of the LV long axis away from the aortic axis (degrees).
    pub lv_bend_deg: f64,
}

impl Default for Anatomy {
    fn default() -> Anatomy {
        Anatomy {
            r_annulus: 11.5,
            sinus_bulge: 4.5,
            r_stj: 13.5,
            r_ascending: 14.0,
            z_stj: 20.0,
            z_commissure: 18.0,
            post_height: 3.0,
            ascending_length: 40.0,
            lvot_length: 6.0,
            aortic_wall: 1.8,
            leaflet: 0.8,
            closure: 0.55,
            free_edge_dip: 4.0,
            belly_sag: 3.0,
            lv_wall: 10.0,
            lv_cavity_radius: 24.0,
            lv_depth: 55.0,
            lv_bend_deg: 25.0,
        }
    }
}

impl Anatomy {
    /// Inner (luminal) radius of the aortic wall at angle `theta` (commissure 1 at θ = 0,
    /// sinus centres mid-way between commissures) and height `z`, in the local frame.
    pub fn r_inner(&self, theta: f64, z: f64) -> f64 {
        let a = self;
        if z <= 0.0 {
            a.r_annulus
        } else if z <= a.z_stj {
            let t = z / a.z_stj;
            // First sinus centre at 60°: mid-way between the commissures at 0° and 120°.
            let sinus = (1.0 + (3.0 * (theta - PI / 3.0)).cos()) / 2.0;
            a.r_annulus
                + (a.r_stj - a.r_annulus) * smoothstep(t)
                + a.sinus_bulge * (PI * t).sin().powi(2) * sinus
        } else {
            a.r_stj + (a.r_ascending - a.r_stj) * smoothstep((z - a.z_stj) / 10.0)
        }
    }

    /// Height of the LV base (bottom of the LVOT, where the LV joins the aorta).
    pub fn z_lv_base(&self) -> f64 {
        -self.lvot_length
    }

    /// Top of the ascending aorta in the template.
    pub fn z_top(&self) -> f64 {
        self.z_stj + self.ascending_length
    }

    /// Meridional (r, z) cubic-Bézier control points of the LV endocardium and epicardium,
    /// in the local frame before the LV bend. Both start level at the LV base and descend
    /// monotonically in z.
    pub fn lv_profiles(&self) -> ([[f64; 2]; 4], [[f64; 2]; 4]) {
        let a = self;
        let z0 = a.z_lv_base();
        let z_end = z0 - a.lv_depth;
        let endo = [
            [a.r_annulus, z0],
            [a.r_annulus, z0 - 0.35 * a.lv_depth],
            [a.lv_cavity_radius + 4.0, z0 - 0.5 * a.lv_depth],
            [a.lv_cavity_radius - 3.0, z_end],
        ];
        let epi = [
            [a.r_annulus + a.lv_wall, z0],
            [a.r_annulus + a.lv_wall + 2.0, z0 - 0.3 * a.lv_depth],
            [a.lv_cavity_radius + a.lv_wall + 4.0, z0 - 0.5 * a.lv_depth],
            [a.lv_cavity_radius + a.lv_wall - 3.0, z_end - 3.0],
        ];
        (endo, epi)
    }

    /// Bends a local point below the LV base towards local +x (see [`bend_lv`]).
    pub fn bend(&self, x: [f64; 3]) -> [f64; 3] {
        bend_lv(
            x,
            self.z_lv_base(),
            self.lv_depth,
            self.lv_bend_deg.to_radians(),
        )
    }

    /// Inverse of [`Anatomy::bend`] (fixed-point iteration on the bend angle, which depends
    /// only on the unbent height; converges because the angle varies slowly with depth).
    pub fn unbend(&self, y: [f64; 3]) -> [f64; 3] {
        let z0 = self.z_lv_base();
        let max = self.lv_bend_deg.to_radians();
        let mut x = y;
        for _ in 0..30 {
            let d = (z0 - x[2]).max(0.0);
            let phi = max * smoothstep(d / self.lv_depth);
            let (s, c) = phi.sin_cos();
            let (yx, yz) = (y[0], y[2] - z0);
            // Inverse rotation by φ.
            let nx = [c * yx + s * yz, y[1], -s * yx + c * yz + z0];
            let done = (nx[2] - x[2]).abs() < 1e-12;
            x = nx;
            if done {
                break;
            }
        }
        x
    }
}

/// Grid counts for one resolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Grid {
    /// Columns around the circumference (divisible by 3, columns per sector even).
    pub n_theta: usize,
    /// Columns between a commissure and the first leaflet column (post offset).
    pub post_offset: usize,
    /// Rows from the LVOT bottom to the attachment curve.
    pub n_low: usize,
    /// Rows from the attachment curve to the commissure height (= leaflet v intervals).
    pub n_leaflet: usize,
    /// Rows from the commissures to the top of the ascending aorta.
    pub n_up: usize,
    /// Hex layers through the aortic wall.
    pub aortic_layers: usize,
    /// Meridional intervals of the LV.
    pub lv_rows: usize,
    /// Hex layers through the LV wall beyond the aortic-matching ones.
    pub lv_layers: usize,
}

impl Grid {
    /// Counts for a resolution.
    pub fn for_resolution(r: Resolution) -> Grid {
        match r {
            Resolution::Coarse => Grid {
                n_theta: 72,
                post_offset: 1,
                n_low: 4,
                n_leaflet: 6,
                n_up: 10,
                aortic_layers: 2,
                lv_rows: 14,
                lv_layers: 3,
            },
            Resolution::Fine => Grid {
                n_theta: 180,
                post_offset: 3,
                n_low: 10,
                n_leaflet: 16,
                n_up: 24,
                aortic_layers: 3,
                lv_rows: 40,
                lv_layers: 5,
            },
        }
    }
}

/// Rigid placement of the local frame in RAS.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Direction (RAS) of the aortic root axis (local +z).
    pub aortic_axis: [f64; 3],
    /// Direction (RAS) towards which the LV apex is bent (local +x after projection).
    pub lv_direction: [f64; 3],
}

impl Default for Pose {
    fn default() -> Pose {
        // The aortic root axis points superior, slightly right and posterior; the LV apex lies
        // left, anterior and inferior of the valve (typical CTA anatomy).
        Pose {
            aortic_axis: [0.4, -0.2, 0.9],
            lv_direction: [-0.7, 0.7, 0.0],
        }
    }
}

/// Landmark node indices (0-based) of the template.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Landmarks {
    /// Commissures (top of the inter-leaflet junctions, on the wall), in leaflet order.
    pub commissures: [u32; 3],
    /// Hinges (nadir of each leaflet's attachment; the annulus plane passes through them).
    pub hinges: [u32; 3],
    /// Leaflet tips (centre of each free edge).
    pub tips: [u32; 3],
}

/// Generated template: mesh plus landmarks and the interface node rows.
#[derive(Debug, Clone)]
pub struct Template {
    pub mesh: Mesh,
    pub landmarks: Landmarks,
    pub resolution: Resolution,
    /// Local frame → template frame: `x = rotation · local − shift`.
    pub placement: Placement,
}

/// Rigid map from the local build frame to the template frame (RAS-aligned, centred).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    /// Columns are the local x, y, z axes in RAS.
    pub rotation: [[f64; 3]; 3],
    pub shift: [f64; 3],
}

impl Placement {
    /// Local → template frame.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] - self.shift[i])
    }

    /// Template frame → local.
    pub fn invert(&self, x: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        let y = [
            x[0] + self.shift[0],
            x[1] + self.shift[1],
            x[2] + self.shift[2],
        ];
        [0, 1, 2].map(|j| r[0][j] * y[0] + r[1][j] * y[1] + r[2][j] * y[2])
    }
}

/// Component names (Abaqus element-set names) in the order they are created.
pub const COMPONENTS: [&str; 5] = ["LV", "AORTA", "LEAFLET1", "LEAFLET2", "LEAFLET3"];

pub fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

pub fn cubic_bezier(p: [[f64; 2]; 4], t: f64) -> [f64; 2] {
    let s = 1.0 - t;
    let w = [s * s * s, 3.0 * s * s * t, 3.0 * s * t * t, t * t * t];
    let mut o = [0.0; 2];
    for (k, wk) in w.iter().enumerate() {
        o[0] += wk * p[k][0];
        o[1] += wk * p[k][1];
    }
    o
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn normalize(a: [f64; 3]) -> [f64; 3] {
    let l = dot(a, a).sqrt();
    scale(a, 1.0 / l)
}

/// Builds the template.
pub fn build(res: Resolution) -> Template {
    build_with(
        &Anatomy::default(),
        Grid::for_resolution(res),
        &Pose::default(),
        res,
    )
}

/// Builds a template from explicit dimensions, grid and pose: the aortic wall (`aortic_wall`),
/// the three leaflets (`leaflet`), the LV myocardium (`lv_myocardium`), the interface node sets
/// (`interface_sets`), then the pose (`place`).
pub fn build_with(a: &Anatomy, g: Grid, pose: &Pose, res: Resolution) -> Template {
    assert!(
        g.n_theta.is_multiple_of(3) && (g.n_theta / 3).is_multiple_of(2),
        "columns per sector must be even"
    );
    let l = Layout::new(a, g);

    let mut mesh = Mesh::new();
    let c_lv = mesh.add_component(COMPONENTS[0], ComponentKind::Bulk);
    let c_ao = mesh.add_component(COMPONENTS[1], ComponentKind::Thin);
    let c_lf: Vec<u16> = (0..3)
        .map(|k| mesh.add_component(COMPONENTS[2 + k], ComponentKind::Thin))
        .collect();

    let wall = aortic_wall(&mut mesh, &l, c_ao);
    let mut commissures = [0u32; 3];
    let mut hinges = [0u32; 3];
    let mut tips = [0u32; 3];
    for k in 0..3 {
        (commissures[k], hinges[k], tips[k]) = leaflet(&mut mesh, &l, &wall, k, c_lf[k]);
    }
    let lv_base = lv_myocardium(&mut mesh, &l, &wall, c_lv);
    let landmarks = Landmarks {
        commissures,
        hinges,
        tips,
    };
    interface_sets(&mut mesh, &l, &wall, lv_base, &landmarks);

    let placement = place(&mut mesh, pose);
    Template {
        mesh,
        landmarks,
        resolution: res,
        placement,
    }
}

/// The aortic wall's (θ, row) layout in the local frame, which every part is built on.
struct Layout<'a> {
    a: &'a Anatomy,
    g: Grid,
    /// Columns around the circumference, and the angle between two.
    nt: usize,
    dtheta: f64,
    per_sector: usize,
    /// Columns spanned by a leaflet.
    span: usize,
    z_lvot: f64,
    z_post: f64,
    z_top: f64,
    z_nadir: f64,
    /// Row intervals of the wall, and the rows of the attachment curve and of the commissures.
    n_rows: usize,
    row_a: usize,
    row_p: usize,
    /// Hex layers through the aortic wall.
    la: usize,
}

impl<'a> Layout<'a> {
    fn new(a: &'a Anatomy, g: Grid) -> Self {
        let nt = g.n_theta;
        let per_sector = nt / 3;
        Layout {
            a,
            g,
            nt,
            dtheta: 2.0 * PI / nt as f64,
            per_sector,
            // Commissure k sits at column k·per_sector; leaflet k spans columns
            // [k·per_sector + post_offset, (k+1)·per_sector − post_offset].
            span: per_sector - 2 * g.post_offset,
            z_lvot: -a.lvot_length,
            z_post: a.z_commissure - a.post_height,
            z_top: a.z_stj + a.ascending_length,
            z_nadir: 0.0,
            n_rows: g.n_low + g.n_leaflet + g.n_up, // intervals
            row_a: g.n_low,
            row_p: g.n_low + g.n_leaflet,
            la: g.aortic_layers,
        }
    }

    /// Attachment height at column j (periodic).
    fn z_att(&self, j: usize) -> f64 {
        let (g, nt, per_sector) = (&self.g, self.nt, self.per_sector);
        let jj = j % nt;
        let off = jj % per_sector;
        if off < g.post_offset || off > per_sector - g.post_offset {
            return self.z_post;
        }
        let u = (off - g.post_offset) as f64 / self.span as f64;
        self.z_nadir + (self.z_post - self.z_nadir) * (1.0 + (2.0 * PI * u).cos()) / 2.0
    }

    /// Height of row r at column j.
    fn row_z(&self, j: usize, r: usize) -> f64 {
        let (a, g) = (self.a, &self.g);
        let za = self.z_att(j);
        if r <= self.row_a {
            self.z_lvot + (za - self.z_lvot) * r as f64 / g.n_low as f64
        } else if r <= self.row_p {
            za + (a.z_commissure - za) * (r - self.row_a) as f64 / g.n_leaflet as f64
        } else {
            a.z_commissure + (self.z_top - a.z_commissure) * (r - self.row_p) as f64 / g.n_up as f64
        }
    }

    /// Index of wall node (column j, row r, layer k) in the wall's node list.
    fn widx(&self, j: usize, r: usize, k: usize) -> usize {
        ((j % self.nt) * (self.n_rows + 1) + r) * (self.la + 1) + k
    }
}

/// The aortic wall's nodes, indexed by [`Layout::widx`], and its hexes (component `c_ao`).
fn aortic_wall(mesh: &mut Mesh, l: &Layout<'_>, c_ao: u16) -> Vec<u32> {
    let (a, nt, n_rows, la) = (l.a, l.nt, l.n_rows, l.la);
    let widx = |j: usize, r: usize, k: usize| l.widx(j, r, k);
    let mut wall = vec![0u32; nt * (n_rows + 1) * (la + 1)];
    for j in 0..nt {
        let theta = j as f64 * l.dtheta;
        for r in 0..=n_rows {
            let z = l.row_z(j, r);
            let ri = a.r_inner(theta, z);
            for k in 0..=la {
                let rr = ri + a.aortic_wall * k as f64 / la as f64;
                wall[widx(j, r, k)] = mesh.add_node([rr * theta.cos(), rr * theta.sin(), z]);
            }
        }
    }
    for j in 0..nt {
        for r in 0..n_rows {
            for k in 0..la {
                let b = [
                    widx(j, r, k),
                    widx(j + 1, r, k),
                    widx(j + 1, r + 1, k),
                    widx(j, r + 1, k),
                ];
                let n: Vec<u32> = b
                    .iter()
                    .map(|&i| wall[i])
                    .chain(b.iter().map(|&i| wall[i + 1]))
                    .collect();
                mesh.add_element(c_ao, Element::new(tavr_mesh::ElementKind::Hex8, &n));
            }
        }
    }
    wall
}

/// Leaflet `k` (component `c_lf`): its base layer shares the wall's inner nodes on the
/// attachment and the posts, a new node layer on top. Returns its commissure, hinge and tip
/// nodes.
fn leaflet(mesh: &mut Mesh, l: &Layout<'_>, wall: &[u32], k: usize, c_lf: u16) -> (u32, u32, u32) {
    let (a, g, span, dtheta) = (l.a, &l.g, l.span, l.dtheta);
    let (row_a, row_p) = (l.row_a, l.row_p);
    let widx = |j: usize, r: usize, k: usize| l.widx(j, r, k);
    let nv = g.n_leaflet;
    let j0 = k * l.per_sector + g.post_offset;
    let commissure = wall[widx(k * l.per_sector, row_p, 0)];
    let hinge = wall[widx(j0 + span / 2, row_a, 0)];
    // Base-surface positions and (shared or new) node indices.
    let mut pos = vec![[0.0; 3]; (span + 1) * (nv + 1)];
    let mut ids: Vec<Option<u32>> = vec![None; (span + 1) * (nv + 1)];
    let lidx = |i: usize, q: usize| i * (nv + 1) + q;
    for i in 0..=span {
        let j = j0 + i;
        let theta = j as f64 * dtheta;
        let u = i as f64 / span as f64;
        let er = [theta.cos(), theta.sin(), 0.0];
        let on_post = i == 0 || i == span;
        for q in 0..=nv {
            if on_post || q == 0 {
                let id = wall[widx(j, row_a + q, 0)];
                ids[lidx(i, q)] = Some(id);
                pos[lidx(i, q)] = mesh.nodes[id as usize];
                continue;
            }
            // Quadratic Bézier from the attachment A to the free edge F through a sagging
            // control point K, all in the half-plane at angle θ.
            let att = mesh.nodes[wall[widx(j, row_a, 0)] as usize];
            let s = (PI * u).sin();
            let zf = a.z_commissure - a.free_edge_dip * s;
            let rf = a.r_inner(theta, zf) * (1.0 - a.closure * s);
            let free = [rf * er[0], rf * er[1], zf];
            let mid = scale(add(att, free), 0.5);
            let ctrl = sub(mid, [0.0, 0.0, a.belly_sag * s]);
            let v = q as f64 / nv as f64;
            let w = [(1.0 - v) * (1.0 - v), 2.0 * v * (1.0 - v), v * v];
            pos[lidx(i, q)] = add(add(scale(att, w[0]), scale(ctrl, w[1])), scale(free, w[2]));
        }
    }
    let mut base = vec![0u32; pos.len()];
    for (slot, (p, id)) in base.iter_mut().zip(pos.iter().zip(&ids)) {
        *slot = match id {
            Some(id) => *id,
            None => mesh.add_node(*p),
        };
    }
    let tip = base[lidx(span / 2, nv)];
    // Top layer: offset along the ventricular normal N = −(e_θ × ∂v). Every leaflet column
    // lies in the half-plane θ = const, and so does N: top and bottom nodes share θ, which
    // keeps the hexes unsheared where the attachment curve is steep (a finite-difference
    // ∂u there tilts N sideways and halves the scaled Jacobian).
    let mut top = vec![0u32; pos.len()];
    for i in 0..=span {
        let theta = (j0 + i) as f64 * dtheta;
        let e_theta = [-theta.sin(), theta.cos(), 0.0];
        for q in 0..=nv {
            let dv = sub(
                pos[lidx(i, (q + 1).min(nv))],
                pos[lidx(i, q.saturating_sub(1))],
            );
            let nrm = scale(normalize(cross(e_theta, dv)), -1.0);
            top[lidx(i, q)] = mesh.add_node(add(pos[lidx(i, q)], scale(nrm, a.leaflet)));
        }
    }
    for i in 0..span {
        for q in 0..nv {
            let b = [
                lidx(i, q),
                lidx(i, q + 1),
                lidx(i + 1, q + 1),
                lidx(i + 1, q),
            ];
            let n: Vec<u32> = b
                .iter()
                .map(|&x| base[x])
                .chain(b.iter().map(|&x| top[x]))
                .collect();
            mesh.add_element(c_lf, Element::new(tavr_mesh::ElementKind::Hex8, &n));
        }
    }
    (commissure, hinge, tip)
}

/// The LV myocardium (component `c_lv`), its top ring of through-wall nodes the wall's bottom
/// ring. Returns the nodes of its base (the bottom row, `LV_BASE`), column by column.
fn lv_myocardium(mesh: &mut Mesh, l: &Layout<'_>, wall: &[u32], c_lv: u16) -> Vec<u32> {
    let (a, g, nt, la) = (l.a, &l.g, l.nt, l.la);
    let widx = |j: usize, r: usize, k: usize| l.widx(j, r, k);
    // Meridional profiles (r, z) of the endocardium and epicardium as cubic Béziers starting
    // horizontally level at the LV base (z = z_lvot) and running down with vertical tangents.
    let (endo, epi) = a.lv_profiles();
    let nl = la + g.lv_layers; // LV through-wall intervals
    let wfrac = |k: usize| -> f64 {
        let ta = a.aortic_wall / a.lv_wall;
        if k <= la {
            ta * k as f64 / la as f64
        } else {
            ta + (1.0 - ta) * (k - la) as f64 / g.lv_layers as f64
        }
    };
    let ns = g.lv_rows;
    let mut lv = vec![0u32; nt * (ns + 1) * (nl + 1)];
    let vidx = |j: usize, s: usize, k: usize| ((j % nt) * (ns + 1) + s) * (nl + 1) + k;
    for j in 0..nt {
        let theta = j as f64 * l.dtheta;
        for s in 0..=ns {
            let t = s as f64 / ns as f64;
            let e = cubic_bezier(endo, t);
            let p = cubic_bezier(epi, t);
            for k in 0..=nl {
                if s == 0 && k <= la {
                    lv[vidx(j, s, k)] = wall[widx(j, 0, k)];
                    continue;
                }
                let w = wfrac(k);
                let r = e[0] + w * (p[0] - e[0]);
                let z = e[1] + w * (p[1] - e[1]);
                let x = [r * theta.cos(), r * theta.sin(), z];
                lv[vidx(j, s, k)] = mesh.add_node(a.bend(x));
            }
        }
    }
    for j in 0..nt {
        for s in 0..ns {
            for k in 0..nl {
                let b = [
                    vidx(j, s, k),
                    vidx(j, s + 1, k),
                    vidx(j + 1, s + 1, k),
                    vidx(j + 1, s, k),
                ];
                let n: Vec<u32> = b
                    .iter()
                    .map(|&i| lv[i])
                    .chain(b.iter().map(|&i| lv[i + 1]))
                    .collect();
                mesh.add_element(c_lv, Element::new(tavr_mesh::ElementKind::Hex8, &n));
            }
        }
    }
    (0..nt)
        .flat_map(|j| (0..=nl).map(move |k| (j, k)))
        .map(|(j, k)| lv[vidx(j, ns, k)])
        .collect()
}

/// Interface node rows, for checks and for the deck (boundary conditions), and the landmark
/// sets; every set sorted without repeats.
fn interface_sets(
    mesh: &mut Mesh,
    l: &Layout<'_>,
    wall: &[u32],
    lv_base: Vec<u32>,
    landmarks: &Landmarks,
) {
    let row =
        |r: usize, k: usize| -> Vec<u32> { (0..l.nt).map(|j| wall[l.widx(j, r, k)]).collect() };
    mesh.node_sets.insert("AORTA_LV_RING".into(), row(0, 0));
    mesh.node_sets.insert(
        "AORTA_OUTLET".into(),
        (0..=l.la).flat_map(|k| row(l.n_rows, k)).collect(),
    );
    mesh.node_sets.insert("LV_BASE".into(), lv_base);
    mesh.node_sets
        .insert("COMMISSURES".into(), landmarks.commissures.to_vec());
    mesh.node_sets
        .insert("HINGES".into(), landmarks.hinges.to_vec());
    mesh.node_sets
        .insert("LEAFLET_TIPS".into(), landmarks.tips.to_vec());
    for set in mesh.node_sets.values_mut() {
        set.sort_unstable();
        set.dedup();
    }
}

/// Bends points below the LV base towards local +x: rotation about the y axis through
/// (0, 0, z_base) by an angle that grows smoothly (zero slope at the base) with depth.
fn bend_lv(x: [f64; 3], z_base: f64, depth: f64, max_angle: f64) -> [f64; 3] {
    let d = (z_base - x[2]).max(0.0);
    let phi = max_angle * smoothstep(d / depth);
    let (s, c) = phi.sin_cos();
    // Rotating (x, z − z_base) by φ moves the downward direction towards +x.
    let zr = x[2] - z_base;
    [c * x[0] - s * zr, x[1], s * x[0] + c * zr + z_base]
}

/// Applies the pose rotation, then centres the bounding box on the origin.
fn place(mesh: &mut Mesh, pose: &Pose) -> Placement {
    let ez = normalize(pose.aortic_axis);
    let d = pose.lv_direction;
    let ex = normalize(sub(d, scale(ez, dot(d, ez))));
    let ey = cross(ez, ex);
    mesh.map_nodes(|p| add(add(scale(ex, p[0]), scale(ey, p[1])), scale(ez, p[2])));
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &mesh.nodes {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    // Rounded to 1/1024 mm so the shift is exact in binary and the bundle is reproducible.
    let c = [0, 1, 2].map(|a| ((lo[a] + hi[a]) / 2.0 * 1024.0).round() / 1024.0);
    mesh.map_nodes(|p| sub(p, c));
    let rotation = [0, 1, 2].map(|i| [ex[i], ey[i], ez[i]]);
    Placement { rotation, shift: c }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn min_split_volume(m: &Mesh) -> f64 {
        let (tets, _) = m.tet_split();
        tets.iter()
            .map(|t| {
                let x = t.map(|i| m.nodes[i as usize]);
                dot(sub(x[3], x[0]), cross(sub(x[1], x[0]), sub(x[2], x[0]))) / 6.0
            })
            .fold(f64::INFINITY, f64::min)
    }

    fn check_template(res: Resolution, nodes: std::ops::RangeInclusive<usize>) {
        let t = build(res);
        let m = &t.mesh;
        m.check().expect("consistent mesh");
        let q = tavr_mesh::quality::summary(m);
        eprintln!(
            "{res}: {} nodes, {} elements, SJ min {:.3} mean {:.3}",
            m.nodes.len(),
            m.elements.len(),
            q.min_scaled_jacobian(),
            q.mean_scaled_jacobian()
        );
        for (c, pc) in m.components.iter().zip(&q.per_component) {
            eprintln!("  {}: SJ min {:.3}", c.name, pc.stats.min_scaled_jacobian);
        }
        assert!(nodes.contains(&m.nodes.len()), "{} nodes", m.nodes.len());
        assert_eq!(q.n_nonpositive(), 0);
        assert!(
            q.min_scaled_jacobian() > 0.2,
            "min SJ {}",
            q.min_scaled_jacobian()
        );
        assert!(q.min_volume() > 0.0);
        // Interfaces are stitched by shared nodes: each leaflet shares its whole attachment
        // row and both posts with the aorta, and the aorta shares its bottom rings with the LV.
        let g = Grid::for_resolution(res);
        let shared = |a: &str, b: &str| -> usize {
            let na = m.component_nodes(m.component_index(a).expect("a"));
            let nb: std::collections::HashSet<u32> = m
                .component_nodes(m.component_index(b).expect("b"))
                .into_iter()
                .collect();
            na.iter().filter(|n| nb.contains(n)).count()
        };
        let span = g.n_theta / 3 - 2 * g.post_offset;
        for k in 1..=3 {
            assert_eq!(
                shared(&format!("LEAFLET{k}"), "AORTA"),
                span + 1 + 2 * g.n_leaflet
            );
        }
        assert_eq!(shared("AORTA", "LV"), g.n_theta * (g.aortic_layers + 1));
        assert_eq!(m.node_sets["AORTA_LV_RING"].len(), g.n_theta);
        assert!(min_split_volume(m) > 0.0);
        for c in 0..m.components.len() as u16 {
            assert_eq!(
                m.connected_pieces(|e| m.element_component[e as usize] == c),
                1,
                "component {c}"
            );
        }
        assert_eq!(m.connected_pieces(|_| true), 1);
    }

    #[test]
    fn coarse_template_is_valid_and_connected() {
        check_template(Resolution::Coarse, 10_000..=20_000);
    }

    #[test]
    fn fine_template_is_valid_and_connected() {
        check_template(Resolution::Fine, 100_000..=150_000);
    }
}

#[cfg(test)]
mod frame_tests {
    use super::*;

    #[test]
    fn unbend_inverts_bend() {
        let a = Anatomy::default();
        for p in [
            [30.0, 5.0, -40.0],
            [-20.0, 3.0, -60.0],
            [10.0, -10.0, -7.0],
            [5.0, 5.0, 10.0],
        ] {
            let q = a.unbend(a.bend(p));
            for k in 0..3 {
                assert!((q[k] - p[k]).abs() < 1e-9, "{p:?} -> {q:?}");
            }
        }
    }

    #[test]
    fn placement_inverts() {
        let t = build(Resolution::Coarse);
        let p = [3.0, -4.0, 12.0];
        let q = t.placement.invert(t.placement.apply(p));
        assert!((0..3).all(|k| (q[k] - p[k]).abs() < 1e-12));
    }
}
