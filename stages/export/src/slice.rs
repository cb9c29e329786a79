//! CT slices with each component's cross-section drawn on them: the planes, the components'
//! outer surfaces and their intersections with a plane, the contours, legend and scale bar.
//! Imports nothing from the other modules of this crate.

use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_mesh::vec3::{cross, dot, sub};
use tavr_volume::Volume;

/// `a / |a|` (a zero vector stays finite).
pub(crate) fn normalize(a: [f64; 3]) -> [f64; 3] {
    let l = dot(a, a).sqrt().max(1e-300);
    [a[0] / l, a[1] / l, a[2] / l]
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
    pub(crate) fn normal(&self) -> [f64; 3] {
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
pub(crate) fn is_ca(name: &str) -> bool {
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
pub(crate) const OUTLINE: Rgb<u8> = Rgb([0, 0, 0]);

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

/// PNG bytes of a picture. `image`'s default is its fast level, which leaves CT noise at about
/// twice the size; the default zlib level halves the files for a few tens of ms each.
pub(crate) fn encode_png(img: &RgbImage) -> Result<Vec<u8>, image::ImageError> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut buf = Vec::new();
    let enc =
        PngEncoder::new_with_quality(&mut buf, CompressionType::Default, FilterType::Adaptive);
    img.write_with_encoder(enc)?;
    Ok(buf)
}
