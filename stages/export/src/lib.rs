//! Pictures a reviewer opens first: CT slices through the aortic root with each mesh component's
//! cross-section drawn as a coloured contour, a shaded 3D snapshot of the mesh, and the `.vtu`
//! files for ParaView / 3D Slicer.
//!
//! Views (all through the valve centre = centroid of the three hinges):
//! - `annulus`: the plane of the three hinges (normal = root axis);
//! - `commissural`: the plane spanned by the root axis and the first commissure;
//! - `axial`, `coronal`, `sagittal`: the RAS planes;
//! - `calcium` (only with calcification): parallel to `annulus`, at the height of the largest
//!   calcium piece;
//! - `snapshot3d`: the mesh's outer surfaces seen face-on to the commissural plane, the half in
//!   front of that plane cut away so the leaflets and calcification inside the root show
//!   ([`snapshot`]).
//!
//! # Frames
//! Everything is in world RAS mm; pixels are sampled from the CT by trilinear interpolation of
//! its voxel→RAS affine, so files in any orientation give the same picture.
//!
//! Contours are the intersections of each component's outer surface triangles with the plane,
//! drawn with anti-aliased line segments (imageproc), `line_px` wide; the calcification (`CA`)
//! is drawn last, with a dark outline so it reads over the bright calcium it surrounds. Every
//! picture has a legend (one colour swatch per non-empty component, in mesh order, top left;
//! no text, so no font: the names are in `export.json` and the report) and a 10 mm scale bar
//! (bottom left).

pub mod snapshot;

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_volume::Volume;

/// Errors of the export stage.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("failed to read `{path}`")]
    Read {
        path: PathBuf,
        #[source]
        err: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("failed to write `{path}`")]
    Write {
        path: PathBuf,
        #[source]
        err: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("mesh has no usable landmarks: {0}")]
    Landmarks(String),
}

impl ExportError {
    /// The failure class ([`tavr_mesh::ErrorClass`]), over every variant.
    pub fn class(&self) -> tavr_mesh::ErrorClass {
        match self {
            ExportError::Read { .. } | ExportError::Write { .. } => tavr_mesh::ErrorClass::External,
            ExportError::Landmarks(_) => tavr_mesh::ErrorClass::Input,
        }
    }
}

/// Picture options (hashed into the export stage's cache key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExportParams {
    /// HU window mapped to black…white.
    pub window: [f64; 2],
    /// Field of view of each picture (mm, square).
    pub fov_mm: f64,
    /// Pixel size (mm); 0.1 mm over 80 mm gives 800 px, fit for a paper figure (about 7 cm
    /// wide at 300 dpi). The 3D snapshot has as many pixels, fitted to the mesh.
    pub pixel_mm: f64,
    /// Contour width in pixels.
    pub line_px: u32,
}

impl Default for ExportParams {
    fn default() -> ExportParams {
        ExportParams {
            window: [-200.0, 800.0],
            fov_mm: 80.0,
            pixel_mm: 0.1,
            line_px: 2,
        }
    }
}

impl ExportParams {
    /// Pixels per side of every picture.
    pub fn size_px(&self) -> u32 {
        (self.fov_mm / self.pixel_mm).round().clamp(16.0, 8192.0) as u32
    }
}

/// Length of the scale bar drawn on every picture (mm).
pub const SCALE_BAR_MM: f64 = 10.0;

/// A plane: origin and two orthonormal in-plane directions (image right, image up).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Plane {
    pub origin: [f64; 3],
    pub right: [f64; 3],
    pub up: [f64; 3],
}

impl Plane {
    fn normal(&self) -> [f64; 3] {
        normalize(cross(self.right, self.up))
    }
}

/// Contour colours by component name (RGB). Ca is saturated yellow: apart from the bone-window
/// gray (its blue channel is 0) and, with the dark outline the slices give it, from the white
/// calcium it surrounds.
pub fn component_colour(name: &str) -> Rgb<u8> {
    match name.to_ascii_uppercase().as_str() {
        "LV" => Rgb([230, 60, 60]),
        "AORTA" => Rgb([60, 200, 80]),
        "LEAFLET1" => Rgb([60, 140, 255]),
        "LEAFLET2" => Rgb([255, 160, 30]),
        "LEAFLET3" => Rgb([220, 80, 230]),
        "CA" => Rgb([255, 225, 0]),
        _ => Rgb([0, 230, 230]),
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn normalize(a: [f64; 3]) -> [f64; 3] {
    let l = dot(a, a).sqrt().max(1e-300);
    [a[0] / l, a[1] / l, a[2] / l]
}

/// Landmark positions of a mesh with the template's connectivity.
#[derive(Debug, Clone, Copy)]
pub struct ValveFrame {
    /// Centroid of the hinges.
    pub centre: [f64; 3],
    /// Root axis: normal of the hinge plane, pointing towards the commissures.
    pub axis: [f64; 3],
    /// First commissure.
    pub commissure: [f64; 3],
}

impl ValveFrame {
    /// From landmark node indices.
    pub fn from_landmarks(
        mesh: &Mesh,
        lm: &tavr_template::Landmarks,
    ) -> Result<ValveFrame, ExportError> {
        let at = |i: u32| -> Result<[f64; 3], ExportError> {
            mesh.nodes
                .get(i as usize)
                .copied()
                .ok_or_else(|| ExportError::Landmarks(format!("node index {i} out of range")))
        };
        let h = [at(lm.hinges[0])?, at(lm.hinges[1])?, at(lm.hinges[2])?];
        let c = [
            at(lm.commissures[0])?,
            at(lm.commissures[1])?,
            at(lm.commissures[2])?,
        ];
        let centre = [0, 1, 2].map(|a| (h[0][a] + h[1][a] + h[2][a]) / 3.0);
        let mut axis = normalize(cross(sub(h[1], h[0]), sub(h[2], h[0])));
        let cc = [0, 1, 2].map(|a| (c[0][a] + c[1][a] + c[2][a]) / 3.0);
        if dot(sub(cc, centre), axis) < 0.0 {
            axis = [-axis[0], -axis[1], -axis[2]];
        }
        Ok(ValveFrame {
            centre,
            axis,
            commissure: c[0],
        })
    }

    /// The in-plane direction towards the first commissure (orthogonal to the axis).
    fn commissural_direction(&self) -> [f64; 3] {
        let n = self.axis;
        let u = sub(self.commissure, self.centre);
        let k = dot(u, n);
        normalize(sub(u, [n[0] * k, n[1] * k, n[2] * k]))
    }

    /// The 3D snapshot's camera: face-on to the commissural plane, oriented as the commissural
    /// slice (commissure right, root axis up), the near half cut away at that plane.
    pub fn snapshot_view(&self) -> snapshot::View {
        snapshot::View {
            centre: self.centre,
            right: self.commissural_direction(),
            up: self.axis,
            cut: true,
        }
    }

    /// A short-axis plane at the height of the largest calcification piece (most elements;
    /// pieces are Ca elements joined through shared nodes; height of the mean of its nodes), centred on the root axis and
    /// oriented as the annulus view, so one slice surely cuts calcium; `None` without any.
    /// (The five standard views go through the valve centre and often miss every nodule.)
    pub fn calcium_view(&self, mesh: &Mesh) -> Option<Plane> {
        let ca = mesh.component_index("CA")?;
        let elems: Vec<u32> = mesh.component_elements(ca).collect();
        // Union-find over the Ca elements through their nodes.
        let mut parent: Vec<usize> = (0..elems.len()).collect();
        fn find(p: &mut [usize], mut i: usize) -> usize {
            while p[i] != i {
                p[i] = p[p[i]];
                i = p[i];
            }
            i
        }
        let mut owner: std::collections::HashMap<u32, usize> = std::collections::HashMap::new();
        for (k, &e) in elems.iter().enumerate() {
            for &v in mesh.elements[e as usize].nodes() {
                if let Some(&o) = owner.get(&v) {
                    let (a, b) = (find(&mut parent, o), find(&mut parent, k));
                    parent[a] = b;
                } else {
                    owner.insert(v, k);
                }
            }
        }
        let mut size = vec![0usize; elems.len()];
        for k in 0..elems.len() {
            let r = find(&mut parent, k);
            size[r] += 1;
        }
        let root = (0..elems.len()).max_by_key(|&k| (size[k], std::cmp::Reverse(k)))?;
        // Mean of the piece's nodes.
        let mut nodes: Vec<u32> = Vec::new();
        for (k, &e) in elems.iter().enumerate() {
            if find(&mut parent, k) == root {
                nodes.extend_from_slice(mesh.elements[e as usize].nodes());
            }
        }
        nodes.sort_unstable();
        nodes.dedup();
        let n = nodes.len() as f64;
        let c = [0, 1, 2].map(|a| {
            nodes
                .iter()
                .map(|&v| mesh.nodes[v as usize][a])
                .sum::<f64>()
                / n
        });
        let h = dot(sub(c, self.centre), self.axis);
        let u = self.commissural_direction();
        Some(Plane {
            origin: [0, 1, 2].map(|a| self.centre[a] + h * self.axis[a]),
            right: u,
            up: cross(self.axis, u),
        })
    }

    /// The five standard views, by name.
    pub fn views(&self) -> Vec<(&'static str, Plane)> {
        let n = self.axis;
        let u = self.commissural_direction();
        let v = cross(n, u);
        let o = self.centre;
        // Annulus view slightly above the hinges shows the leaflets' bellies.
        let above = [o[0] + 4.0 * n[0], o[1] + 4.0 * n[1], o[2] + 4.0 * n[2]];
        vec![
            (
                "annulus",
                Plane {
                    origin: above,
                    right: u,
                    up: v,
                },
            ),
            (
                "commissural",
                Plane {
                    origin: o,
                    right: u,
                    up: n,
                },
            ),
            // Radiological convention: patient left on the image right.
            (
                "axial",
                Plane {
                    origin: o,
                    right: [-1.0, 0.0, 0.0],
                    up: [0.0, 1.0, 0.0],
                },
            ),
            (
                "coronal",
                Plane {
                    origin: o,
                    right: [-1.0, 0.0, 0.0],
                    up: [0.0, 0.0, 1.0],
                },
            ),
            (
                "sagittal",
                Plane {
                    origin: o,
                    right: [0.0, 1.0, 0.0],
                    up: [0.0, 0.0, 1.0],
                },
            ),
        ]
    }
}

/// One non-empty component's outer surface, computed once for every picture.
#[derive(Debug, Clone)]
pub struct Part {
    /// Component name.
    pub name: String,
    /// [`component_colour`] of the name.
    pub colour: Rgb<u8>,
    /// Outward triangles (node indices of the mesh).
    pub tris: Vec<[u32; 3]>,
}

/// Whether a component is the calcification.
fn is_ca(name: &str) -> bool {
    name.eq_ignore_ascii_case("CA")
}

/// The outer surface of every component that has elements, in mesh order with the
/// calcification last (drawn over the heart; also the legend's order). An empty `CA` component
/// (no calcium found) is left out.
pub fn parts(mesh: &Mesh) -> Vec<Part> {
    let mut v: Vec<Part> = (0..mesh.components.len())
        .map(|ci| {
            let name = mesh.components[ci].name.clone();
            Part {
                colour: component_colour(&name),
                tris: mesh.outer_surface(Some(ci as u16)),
                name,
            }
        })
        .filter(|p| !p.tris.is_empty())
        .collect();
    v.sort_by_key(|p| is_ca(&p.name)); // stable
    v
}

/// Renders one plane: the CT in the HU window with every part's contour, the legend and the
/// scale bar.
pub fn render_plane(
    vol: &Volume,
    mesh: &Mesh,
    parts: &[Part],
    plane: &Plane,
    p: &ExportParams,
) -> RgbImage {
    use rayon::prelude::*;
    let n = p.size_px();
    let sampler = tavr_volume::WorldSampler::new(vol);
    let half = n as f64 / 2.0;
    let to_world = |x: f64, y: f64| -> [f64; 3] {
        let (u, v) = ((x - half + 0.5) * p.pixel_mm, (half - y - 0.5) * p.pixel_mm);
        [0, 1, 2].map(|a| plane.origin[a] + u * plane.right[a] + v * plane.up[a])
    };
    let rows: Vec<Vec<u8>> = (0..n)
        .into_par_iter()
        .map(|y| {
            (0..n)
                .map(|x| {
                    let hu = sampler
                        .and_then(|s| s.at(to_world(x as f64, y as f64)))
                        .unwrap_or(p.window[0]);
                    (((hu - p.window[0]) / (p.window[1] - p.window[0])).clamp(0.0, 1.0) * 255.0)
                        .round() as u8
                })
                .collect()
        })
        .collect();
    let mut img = RgbImage::new(n, n);
    for (y, row) in rows.iter().enumerate() {
        for (x, &g) in row.iter().enumerate() {
            img.put_pixel(x as u32, y as u32, Rgb([g, g, g]));
        }
    }
    let normal = plane.normal();
    let to_pixel = |w: [f64; 3]| -> (f32, f32) {
        let r = sub(w, plane.origin);
        let (u, v) = (dot(r, plane.right), dot(r, plane.up));
        (
            (u / p.pixel_mm + half - 0.5) as f32,
            (half - v / p.pixel_mm - 0.5) as f32,
        )
    };
    for part in parts {
        let segs = tri_contour(&mesh.nodes, &part.tris, plane.origin, normal);
        if is_ca(&part.name) {
            for seg in &segs {
                draw_thick_segment(
                    &mut img,
                    to_pixel(seg[0]),
                    to_pixel(seg[1]),
                    p.line_px + 2,
                    OUTLINE,
                );
            }
        }
        for seg in &segs {
            draw_thick_segment(
                &mut img,
                to_pixel(seg[0]),
                to_pixel(seg[1]),
                p.line_px,
                part.colour,
            );
        }
    }
    let colours: Vec<Rgb<u8>> = parts.iter().map(|p| p.colour).collect();
    draw_legend_and_scale(&mut img, &colours, p.pixel_mm);
    img
}

/// Outline of the calcification contour and backing of the legend and scale bar.
const OUTLINE: Rgb<u8> = Rgb([0, 0, 0]);

/// A segment `width` pixels wide: `width` one-pixel lines side by side, offset across the
/// segment's major axis, drawn solid over anti-aliased ones at the two outer offsets (so the core
/// is the exact colour and the edges are smooth).
fn draw_thick_segment(
    img: &mut RgbImage,
    a: (f32, f32),
    b: (f32, f32),
    width: u32,
    colour: Rgb<u8>,
) {
    let far = 4.0 * (img.width() + img.height()) as f32;
    if ![a.0, a.1, b.0, b.1]
        .iter()
        .all(|c| c.is_finite() && c.abs() < far)
    {
        return;
    }
    let (a, b) = (
        (a.0.round() as i32, a.1.round() as i32),
        (b.0.round() as i32, b.1.round() as i32),
    );
    let horizontal = (b.0 - a.0).abs() >= (b.1 - a.1).abs();
    let w = width.max(1) as i32;
    let first = -(w - 1) / 2;
    let shift = |o: i32| if horizontal { (0, o) } else { (o, 0) };
    for o in [first, first + w - 1] {
        let (dx, dy) = shift(o);
        imageproc::drawing::draw_antialiased_line_segment_mut(
            img,
            (a.0 + dx, a.1 + dy),
            (b.0 + dx, b.1 + dy),
            colour,
            imageproc::pixelops::interpolate,
        );
    }
    for o in first..first + w {
        let (dx, dy) = shift(o);
        imageproc::drawing::draw_line_segment_mut(
            img,
            ((a.0 + dx) as f32, (a.1 + dy) as f32),
            ((b.0 + dx) as f32, (b.1 + dy) as f32),
            colour,
        );
    }
}

/// Side of a legend swatch and the gap around it (pixels) on a picture `n` pixels across.
pub(crate) fn swatch_size(n: u32) -> (u32, u32) {
    let s = (n / 50).max(6);
    (s, (s / 3).max(2))
}

/// The legend (one swatch per colour, left to right, on a dark strip, top left) and a
/// [`SCALE_BAR_MM`] bar (white on dark, bottom left) for pictures of `pixel_mm` pixels.
pub fn draw_legend_and_scale(img: &mut RgbImage, colours: &[Rgb<u8>], pixel_mm: f64) {
    use imageproc::drawing::draw_filled_rect_mut;
    use imageproc::rect::Rect;
    let (w, h) = img.dimensions();
    let n = w.min(h);
    let (s, gap) = swatch_size(n);
    let k = colours.len() as u32;
    if k > 0 && 3 * gap + k * (s + gap) < w {
        draw_filled_rect_mut(
            img,
            Rect::at(gap as i32, gap as i32).of_size(gap + k * (s + gap), s + 2 * gap),
            OUTLINE,
        );
        for (i, c) in colours.iter().enumerate() {
            let x = 2 * gap + i as u32 * (s + gap);
            draw_filled_rect_mut(img, Rect::at(x as i32, 2 * gap as i32).of_size(s, s), *c);
        }
    }
    let len = (SCALE_BAR_MM / pixel_mm).round();
    let t = (n / 200).max(2);
    if len >= 4.0 && len < f64::from(w.saturating_sub(4 * gap)) && h > 4 * gap + t {
        let len = len as u32;
        draw_filled_rect_mut(
            img,
            Rect::at(gap as i32, (h - 3 * gap - t) as i32).of_size(len + 2 * gap, t + 2 * gap),
            OUTLINE,
        );
        draw_filled_rect_mut(
            img,
            Rect::at(2 * gap as i32, (h - 2 * gap - t) as i32).of_size(len, t),
            Rgb([255, 255, 255]),
        );
    }
}

/// Segments where the outer surface of component `comp` (or the whole mesh) crosses the plane
/// through `origin` with normal `normal` (world mm).
pub fn plane_contour(
    mesh: &Mesh,
    comp: Option<u16>,
    origin: [f64; 3],
    normal: [f64; 3],
) -> Vec<[[f64; 3]; 2]> {
    tri_contour(&mesh.nodes, &mesh.outer_surface(comp), origin, normal)
}

/// Segments where triangles `tris` over `nodes` cross a plane.
fn tri_contour(
    nodes: &[[f64; 3]],
    tris: &[[u32; 3]],
    origin: [f64; 3],
    normal: [f64; 3],
) -> Vec<[[f64; 3]; 2]> {
    let mut out = Vec::new();
    for t in tris {
        let x = t.map(|i| nodes[i as usize]);
        let d = x.map(|p| dot(sub(p, origin), normal));
        let mut pts = Vec::with_capacity(2);
        for k in 0..3 {
            let (i, j) = (k, (k + 1) % 3);
            if (d[i] < 0.0) != (d[j] < 0.0) {
                let s = d[i] / (d[i] - d[j]);
                pts.push([0, 1, 2].map(|a| x[i][a] + s * (x[j][a] - x[i][a])));
            }
        }
        if pts.len() == 2 {
            out.push([pts[0], pts[1]]);
        }
    }
    out
}

/// What the export stage wrote.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExportSummary {
    pub record_format: u32,
    /// PNG file names, by view (the five slices, `calcium` when there is calcification, then
    /// `snapshot3d`).
    pub pictures: Vec<(String, String)>,
    /// The legend's swatches, left to right: component name and RGB colour.
    pub legend: Vec<(String, [u8; 3])>,
    /// Length of the scale bar on every picture (mm).
    pub scale_bar_mm: f64,
    /// Pixel size of `snapshot3d.png` (mm; the slices use `params.pixel_mm`).
    pub snapshot_pixel_mm: f64,
    /// Calcification elements drawn (0: no calcium, or none found).
    pub ca_elements: usize,
    /// Viewer mesh file.
    pub mesh: String,
    pub params: ExportParams,
}

/// PNG bytes of a picture. `image`'s default is its fast level, which leaves CT noise at about
/// twice the size; the default zlib level halves the files for a few tens of ms each.
fn encode_png(img: &RgbImage) -> Result<Vec<u8>, image::ImageError> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut buf = Vec::new();
    let enc =
        PngEncoder::new_with_quality(&mut buf, CompressionType::Default, FilterType::Adaptive);
    img.write_with_encoder(enc)?;
    Ok(buf)
}

/// Version of the export stage (part of its jobs' cache key with the params).
// 2: Ca contours, 0.1 mm pixels, thick contours, legend and scale bar, `snapshot3d.png`.
pub const EXPORT_VERSION: u32 = 2;
/// `export` writes: the mesh with component ids and quality per cell, for ParaView / Slicer.
pub const MESH_VTU: &str = "mesh.vtu";
/// `export` writes: its summary ([`ExportSummary`]).
pub const EXPORT_JSON: &str = "export.json";

/// The export stage: `out_dir/{annulus,commissural,axial,coronal,sagittal,snapshot3d}.png`
/// (and `calcium.png`, [`ValveFrame::calcium_view`], when there is calcification),
/// `mesh.vtu` (component ids and quality per cell) and `export.json`. `mesh` has the template's
/// node indices for `landmarks` (the heart mesh, or `ca_mesh`'s merged mesh with a `CA`
/// component, which may be empty).
pub fn export_stage(
    ct: &Volume,
    mesh: &Mesh,
    landmarks: &tavr_template::Landmarks,
    params: &ExportParams,
    out_dir: &Path,
) -> Result<ExportSummary, ExportError> {
    let werr = |path: &Path| {
        let path = path.to_path_buf();
        move |err: Box<dyn std::error::Error + Send + Sync>| ExportError::Write { path, err }
    };
    std::fs::create_dir_all(out_dir).map_err(|e| werr(out_dir)(Box::new(e)))?;
    let frame = ValveFrame::from_landmarks(mesh, landmarks)?;
    let parts = parts(mesh);
    // The slices' rows are parallel already; the snapshot and the PNG encoding are serial each,
    // so the pictures go in parallel too.
    use rayon::prelude::*;
    let (mut images, shot) = rayon::join(
        || {
            frame
                .views()
                .into_iter()
                .chain(frame.calcium_view(mesh).map(|p| ("calcium", p)))
                .collect::<Vec<_>>()
                .into_par_iter()
                .map(|(name, plane)| (name, render_plane(ct, mesh, &parts, &plane, params)))
                .collect::<Vec<(&str, RgbImage)>>()
        },
        || snapshot::render(mesh, &parts, &frame.snapshot_view(), params.size_px()),
    );
    images.push(("snapshot3d", shot.image));
    let encoded: Vec<(&str, Result<Vec<u8>, image::ImageError>)> = images
        .par_iter()
        .map(|(name, img)| (*name, encode_png(img)))
        .collect();
    let mut pictures = Vec::new();
    for (name, buf) in encoded {
        let file = format!("{name}.png");
        let path = out_dir.join(&file);
        let buf = buf.map_err(|e| werr(&path)(Box::new(e)))?;
        tavr_mesh::fsutil::atomic_write(&path, &buf).map_err(|e| werr(&path)(Box::new(e)))?;
        pictures.push((name.to_string(), file));
    }
    let vtu = out_dir.join(MESH_VTU);
    tavr_mesh::vtu::write_vtu(mesh, &vtu, &[]).map_err(|e| werr(&vtu)(Box::new(e)))?;
    let ca_elements = mesh
        .component_index("CA")
        .map_or(0, |c| mesh.component_elements(c).count());
    let summary = ExportSummary {
        record_format: 2,
        pictures,
        legend: parts.iter().map(|p| (p.name.clone(), p.colour.0)).collect(),
        scale_bar_mm: SCALE_BAR_MM,
        snapshot_pixel_mm: shot.pixel_mm,
        ca_elements,
        mesh: MESH_VTU.into(),
        params: params.clone(),
    };
    let json = out_dir.join(EXPORT_JSON);
    let text = serde_json::to_vec_pretty(&summary).map_err(|e| werr(&json)(Box::new(e)))?;
    tavr_mesh::fsutil::atomic_write(&json, &text).map_err(|e| werr(&json)(Box::new(e)))?;
    Ok(summary)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use tavr_mesh::{ComponentKind, Element};

    /// An axis-aligned cube `[lo, lo + side]³` as one hex (`tets: false`) or six tets.
    pub(crate) fn add_cube(m: &mut Mesh, name: &str, lo: [f64; 3], side: f64, tets: bool) {
        let base = m.nodes.len() as u32;
        for z in 0..2 {
            for (x, y) in [(0., 0.), (1., 0.), (1., 1.), (0., 1.)] {
                m.add_node([lo[0] + x * side, lo[1] + y * side, lo[2] + z as f64 * side]);
            }
        }
        let kind = if tets {
            ComponentKind::Bulk
        } else {
            ComponentKind::Thin
        };
        let c = m
            .component_index(name)
            .unwrap_or_else(|| m.add_component(name, kind));
        if !tets {
            m.add_element(c, Element::hex([0, 1, 2, 3, 4, 5, 6, 7].map(|i| base + i)));
            return;
        }
        // Six tets around the diagonal 0–6, each positively oriented.
        for path in [[1, 2], [2, 3], [3, 7], [7, 4], [4, 5], [5, 1]] {
            let mut t = [0, path[0], path[1], 6].map(|i| base + i);
            let p = t.map(|i| m.nodes[i as usize]);
            if dot(cross(sub(p[1], p[0]), sub(p[2], p[0])), sub(p[3], p[0])) < 0.0 {
                t.swap(1, 2);
            }
            m.add_element(c, Element::tet(t));
        }
    }

    /// A uniform 100 HU volume of 1 mm voxels around the origin.
    fn flat_ct() -> Volume {
        let n = 40;
        let aff = tavr_volume::Affine::scale_translate([1.0; 3], [-20.0; 3]);
        Volume::new([n; 3], vec![100.0; n * n * n], aff).expect("volume")
    }

    fn count(img: &RgbImage, c: Rgb<u8>, below_y: u32) -> usize {
        img.enumerate_pixels()
            .filter(|(_, y, p)| *y >= below_y && **p == c)
            .count()
    }

    #[test]
    fn a_ca_cube_crossing_the_plane_is_drawn_in_the_ca_colour_with_an_outline() {
        let mut m = Mesh::new();
        add_cube(&mut m, "AORTA", [-8.0, -8.0, -8.0], 4.0, false);
        add_cube(&mut m, "CA", [-3.0, -3.0, -3.0], 6.0, true);
        let ps = parts(&m);
        let plane = Plane {
            origin: [0.0; 3],
            right: [1.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
        };
        let p = ExportParams {
            fov_mm: 20.0,
            ..ExportParams::default()
        };
        let img = render_plane(&flat_ct(), &m, &ps, &plane, &p);
        assert_eq!(img.dimensions(), (200, 200));
        let ca = component_colour("CA");
        // A 6 mm square at 0.1 mm: 4 × 60 px, two pixels wide (anti-aliased corners aside).
        let n = count(&img, ca, 30);
        assert!((400..=520).contains(&n), "{n} Ca contour pixels");
        // All of them inside the square's band, and the dark outline next to them.
        for (x, y, px) in img.enumerate_pixels() {
            if y >= 30 && *px == ca {
                let (u, v) = (
                    (x as f64 + 0.5 - 100.0) * 0.1,
                    (100.0 - y as f64 - 0.5) * 0.1,
                );
                assert!(
                    ((u.abs().max(v.abs())) - 3.0).abs() < 0.35,
                    "Ca pixel at {x},{y}"
                );
            }
        }
        assert!(count(&img, OUTLINE, 30) > 300);
        // The aorta cube at z ∈ [−8, −4] does not cross z = 0; it sits on z = −6.
        assert_eq!(count(&img, component_colour("AORTA"), 30), 0);
        let low = Plane {
            origin: [0.0, 0.0, -6.0],
            ..plane
        };
        let img = render_plane(&flat_ct(), &m, &ps, &low, &p);
        assert!(count(&img, component_colour("AORTA"), 30) > 200);
        assert_eq!(count(&img, ca, 30), 0);
    }

    #[test]
    fn an_empty_ca_component_draws_no_ca_and_has_no_ca_swatch() {
        let mut m = Mesh::new();
        add_cube(&mut m, "AORTA", [-3.0, -3.0, -3.0], 6.0, false);
        m.add_component("CA", ComponentKind::Bulk);
        let ps = parts(&m);
        assert_eq!(ps.len(), 1);
        let plane = Plane {
            origin: [0.0; 3],
            right: [1.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
        };
        let p = ExportParams {
            fov_mm: 20.0,
            ..ExportParams::default()
        };
        let img = render_plane(&flat_ct(), &m, &ps, &plane, &p);
        assert_eq!(count(&img, component_colour("CA"), 0), 0);
        assert!(count(&img, component_colour("AORTA"), 30) > 400);
        // The one swatch, top left; the 10 mm scale bar (100 px) white, bottom left.
        assert_eq!(*img.get_pixel(8, 8), component_colour("AORTA"));
        let white = img
            .enumerate_pixels()
            .filter(|(_, y, q)| *y > 180 && **q == Rgb([255, 255, 255]))
            .count();
        assert_eq!(white, 100 * 2);
    }

    #[test]
    fn the_calcium_view_cuts_the_largest_piece_at_its_height() {
        let mut m = Mesh::new();
        // Valve frame: centre at the origin, axis +z, commissure along +x.
        for x in [
            [10.0, 0.0, 0.0],
            [-5.0, 8.66, 0.0],
            [-5.0, -8.66, 0.0],
            [10.0, 0.0, 15.0],
        ] {
            m.add_node(x);
        }
        let lm = tavr_template::Landmarks {
            hinges: [0, 1, 2],
            commissures: [3, 3, 3],
            tips: [0, 0, 0],
        };
        let frame = ValveFrame::from_landmarks(&m, &lm).expect("frame");
        assert!(frame.calcium_view(&m).is_none(), "no CA component");
        m.add_component("CA", ComponentKind::Bulk);
        assert!(frame.calcium_view(&m).is_none(), "empty CA component");
        // A small piece at z ≈ 1, a large one (two cubes sharing a face) centred at z = 6.
        add_cube(&mut m, "CA", [4.0, 4.0, 0.5], 1.0, true);
        add_cube(&mut m, "CA", [-8.0, 0.0, 4.0], 2.0, true);
        let n = m.nodes.len() as u32;
        // The second cube of the large piece reuses the top face of the first.
        let top = [n - 4, n - 3, n - 2, n - 1];
        for (x, y) in [(0., 0.), (1., 0.), (1., 1.), (0., 1.)] {
            m.add_node([-8.0 + 2.0 * x, 2.0 * y, 8.0]);
        }
        let ca = m.component_index("CA").expect("ca");
        m.add_element(
            ca,
            Element::hex([top[0], top[1], top[2], top[3], n, n + 1, n + 2, n + 3]),
        );
        let plane = frame.calcium_view(&m).expect("a calcium view");
        assert!(
            plane
                .origin
                .iter()
                .zip([0.0, 0.0, 6.0])
                .all(|(a, b)| (a - b).abs() < 0.3),
            "{:?}",
            plane.origin
        );
        assert!((plane.normal()[2].abs() - 1.0).abs() < 1e-9);
        let ps = parts(&m);
        let img = render_plane(
            &flat_ct(),
            &m,
            &ps,
            &plane,
            &ExportParams {
                fov_mm: 30.0,
                ..ExportParams::default()
            },
        );
        assert!(count(&img, component_colour("CA"), 40) > 100);
    }

    #[test]
    fn calcification_is_drawn_last() {
        let mut m = Mesh::new();
        add_cube(&mut m, "CA", [0.0; 3], 1.0, true);
        add_cube(&mut m, "LV", [2.0; 3], 1.0, false);
        let names: Vec<String> = parts(&m).into_iter().map(|p| p.name).collect();
        assert_eq!(names, ["LV", "CA"]);
    }

    #[test]
    fn contour_of_a_cube_is_a_square() {
        let mut m = Mesh::new();
        for z in 0..2 {
            for (x, y) in [(0., 0.), (1., 0.), (1., 1.), (0., 1.)] {
                m.add_node([x, y, z as f64]);
            }
        }
        let c = m.add_component("AORTA", tavr_mesh::ComponentKind::Thin);
        m.add_element(c, tavr_mesh::Element::hex([0, 1, 2, 3, 4, 5, 6, 7]));
        let segs = plane_contour(&m, None, [0.0, 0.0, 0.5], [0.0, 0.0, 1.0]);
        // Four side faces, two triangles each; each triangle crossing gives one segment.
        assert_eq!(segs.len(), 8);
        let len: f64 = segs
            .iter()
            .map(|s| dot(sub(s[1], s[0]), sub(s[1], s[0])).sqrt())
            .sum();
        assert!((len - 4.0).abs() < 1e-9, "perimeter {len}");
        for s in &segs {
            assert!(s.iter().all(|p| (p[2] - 0.5).abs() < 1e-12));
        }
    }
}
