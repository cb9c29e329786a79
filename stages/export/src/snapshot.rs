//! `snapshot3d.png`: the outer surface of every component, in its contour colour, shaded, seen
//! along a fixed direction in an orthographic view, optionally cut open at a plane through the
//! valve centre (the heart in front of it removed) so the leaflets inside the root show. The
//! calcification is never cut: nodules on the removed half stay where they are.
//!
//! No crate in the workspace's dependency tree rasterises shaded 3D triangles with a depth
//! buffer (imageproc fills 2-D polygons without depth; plotters' 3-D charts sort whole
//! polygons, which fails for parts that pass through each other and for a cut-away), so this is
//! a short z-buffer rasteriser of its own: orthographic projection, a depth test per sample,
//! flat Lambert shading (faces seen from behind, i.e. the inside of a cut part, darker), 2×2
//! supersampling averaged down with `image`'s `thumbnail` (area average; its Triangle resize
//! took 0.3 s).

use image::{Rgb, RgbImage};

use tavr_mesh::vec3::{cross, dot, sub};

use crate::slice::{Part, draw_legend_and_scale, normalize};
use tavr_mesh::Mesh;

/// Background of the snapshot (dark, so the light Ca colour reads).
pub const BACKGROUND: Rgb<u8> = Rgb([24, 24, 28]);

/// An orthographic camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Point the cut plane goes through (world mm).
    pub centre: [f64; 3],
    /// Image right (world direction).
    pub right: [f64; 3],
    /// Image up (made orthogonal to `right`).
    pub up: [f64; 3],
    /// Remove everything but the calcification on the viewer's side of the plane through
    /// `centre` facing the viewer.
    pub cut: bool,
}

/// A rendered snapshot.
#[derive(Debug, Clone)]
pub struct Snapshot {
    pub image: RgbImage,
    /// Pixel size (mm): the view is fitted to the mesh's projected extent.
    pub pixel_mm: f64,
}

/// Supersampling factor per axis.
const SS: u32 = 2;

/// Renders `parts` of `mesh` into a `size`×`size` picture with the legend and scale bar.
pub fn render(mesh: &Mesh, parts: &[Part], view: &View, size: u32) -> Snapshot {
    let size = size.max(16);
    let right = normalize(view.right);
    let k = dot(view.up, right);
    let up = normalize(sub(view.up, [right[0] * k, right[1] * k, right[2] * k]));
    let toward = cross(right, up); // from the scene towards the viewer
    let project = |x: [f64; 3]| {
        let r = sub(x, view.centre);
        [dot(r, right), dot(r, up), dot(r, toward)]
    };
    // Fit the projected extent of every node used, with a margin.
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for t in parts.iter().flat_map(|p| &p.tris) {
        for &i in t {
            let q = project(mesh.nodes[i as usize]);
            for a in 0..2 {
                lo[a] = lo[a].min(q[a]);
                hi[a] = hi[a].max(q[a]);
            }
        }
    }
    let extent = if lo[0].is_finite() {
        (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1.0) * 1.08
    } else {
        100.0
    };
    let mid = if lo[0].is_finite() {
        [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0]
    } else {
        [0.0; 2]
    };
    let pixel_mm = extent / f64::from(size);
    let n = size * SS;
    let px = pixel_mm / f64::from(SS);
    let half = f64::from(n) / 2.0;
    let light = normalize([0, 1, 2].map(|a| toward[a] + 0.5 * up[a] - 0.35 * right[a]));

    let len = (n as usize) * (n as usize);
    let mut depth = vec![f64::NEG_INFINITY; len];
    let mut buf = RgbImage::from_pixel(n, n, BACKGROUND);
    for part in parts {
        let cut = view.cut && !crate::slice::is_ca(&part.name);
        let c = part.colour.0.map(f64::from);
        for t in &part.tris {
            let x = t.map(|i| mesh.nodes[i as usize]);
            let q = x.map(project);
            if cut && q.iter().all(|p| p[2] > 0.0) {
                continue;
            }
            let nrm = normalize(cross(sub(x[1], x[0]), sub(x[2], x[0])));
            let facing = dot(nrm, toward);
            let (lit, back) = if facing >= 0.0 {
                (dot(nrm, light), false)
            } else {
                (-dot(nrm, light), true)
            };
            let shade = (0.22 + 0.78 * lit.max(0.0)) * if back { 0.6 } else { 1.0 };
            let colour = Rgb(c.map(|v| (v * shade).round().clamp(0.0, 255.0) as u8));
            // Screen coordinates (pixel units, y down) and depth.
            let s = q.map(|p| {
                [
                    (p[0] - mid[0]) / px + half,
                    half - (p[1] - mid[1]) / px,
                    p[2],
                ]
            });
            let area = (s[1][0] - s[0][0]) * (s[2][1] - s[0][1])
                - (s[2][0] - s[0][0]) * (s[1][1] - s[0][1]);
            if area.abs() < 1e-12 {
                continue;
            }
            let bx = |a: usize, f: fn(f64, f64) -> f64| s.iter().map(|p| p[a]).fold(s[0][a], f);
            let x0 = bx(0, f64::min).floor().max(0.0) as u32;
            let y0 = bx(1, f64::min).floor().max(0.0) as u32;
            let x1 = (bx(0, f64::max).ceil().min(f64::from(n)) as u32).min(n);
            let y1 = (bx(1, f64::max).ceil().min(f64::from(n)) as u32).min(n);
            for yy in y0..y1 {
                for xx in x0..x1 {
                    let (sx, sy) = (f64::from(xx) + 0.5, f64::from(yy) + 0.5);
                    let edge = |a: [f64; 3], b: [f64; 3]| {
                        ((b[0] - a[0]) * (sy - a[1]) - (sx - a[0]) * (b[1] - a[1])) / area
                    };
                    let (l0, l1, l2) = (edge(s[1], s[2]), edge(s[2], s[0]), edge(s[0], s[1]));
                    if l0 < 0.0 || l1 < 0.0 || l2 < 0.0 {
                        continue;
                    }
                    let w = l0 * s[0][2] + l1 * s[1][2] + l2 * s[2][2];
                    if cut && w > 0.0 {
                        continue;
                    }
                    let at = (yy * n + xx) as usize;
                    if w > depth[at] {
                        depth[at] = w;
                        buf.put_pixel(xx, yy, colour);
                    }
                }
            }
        }
    }
    let mut image = image::imageops::thumbnail(&buf, size, size);
    let colours: Vec<Rgb<u8>> = parts.iter().map(|p| p.colour).collect();
    draw_legend_and_scale(&mut image, &colours, pixel_mm);
    Snapshot { image, pixel_mm }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tests::add_cube;
    use crate::{component_colour, parts};

    /// Whether `p` is `c` scaled by some shade (what flat shading of colour `c` gives).
    fn shaded(p: Rgb<u8>, c: Rgb<u8>) -> bool {
        let (pm, cm) = (
            f64::from(*p.0.iter().max().unwrap_or(&0)),
            f64::from(*c.0.iter().max().unwrap_or(&1)),
        );
        let s = pm / cm;
        s > 0.1 && (0..3).all(|a| (f64::from(p.0[a]) - s * f64::from(c.0[a])).abs() <= 3.0)
    }

    fn looking_down_y(cut: bool) -> View {
        // right = +x, up = +z, so the viewer sits at −y looking towards +y.
        View {
            centre: [0.0, 0.0, 0.0],
            right: [1.0, 0.0, 0.0],
            up: [0.0, 0.0, 1.0],
            cut,
        }
    }

    #[test]
    fn snapshot_shows_each_component_in_its_colour() {
        let mut m = Mesh::new();
        add_cube(&mut m, "AORTA", [-10.0, -2.0, -2.0], 4.0, false);
        add_cube(&mut m, "CA", [6.0, -2.0, -2.0], 4.0, true);
        let ps = parts(&m);
        assert_eq!(
            ps.iter().map(|p| p.name.as_str()).collect::<Vec<_>>(),
            ["AORTA", "CA"]
        );
        let shot = render(&m, &ps, &looking_down_y(false), 200);
        let img = &shot.image;
        assert_eq!(img.dimensions(), (200, 200));
        // 20 mm wide, plus margin.
        assert!(
            (shot.pixel_mm - 20.0 * 1.08 / 200.0).abs() < 1e-9,
            "{}",
            shot.pixel_mm
        );
        // Away from the legend strip (top) and the scale bar (bottom).
        let (mut aorta, mut ca, mut other) = (0, 0, 0);
        for (x, y, p) in img.enumerate_pixels() {
            if !(30..170).contains(&y) || *p == BACKGROUND {
                continue;
            }
            if x < 100 && shaded(*p, component_colour("AORTA")) {
                aorta += 1;
            } else if x >= 100 && shaded(*p, component_colour("CA")) {
                ca += 1;
            } else {
                other += 1;
            }
        }
        // Each cube is 4 mm ≈ 37 px wide: about 1,400 px each; only anti-aliased edges differ.
        assert!(aorta > 1000 && ca > 1000, "aorta {aorta}, ca {ca}");
        assert!(other < (aorta + ca) / 5, "{other} pixels of neither colour");
        // The legend: one swatch per component, left to right, in mesh order.
        let (s, gap) = crate::slice::swatch_size(200);
        assert_eq!(
            *img.get_pixel(2 * gap + s / 2, 2 * gap + s / 2),
            component_colour("AORTA")
        );
        assert_eq!(
            *img.get_pixel(2 * gap + s + gap + s / 2, 2 * gap + s / 2),
            component_colour("CA")
        );
    }

    #[test]
    fn nearer_faces_hide_farther_ones_and_the_cut_opens_the_heart_only() {
        let mut m = Mesh::new();
        // A far aorta cube (y in [4, 8]) behind a near Ca cube (y in [-6, -2]); the viewer is at −y.
        add_cube(&mut m, "AORTA", [-2.0, 4.0, -2.0], 4.0, false);
        add_cube(&mut m, "CA", [-2.0, -6.0, -2.0], 4.0, true);
        let centre = |m: &Mesh, cut| {
            *render(m, &parts(m), &looking_down_y(cut), 100)
                .image
                .get_pixel(50, 50)
        };
        assert!(
            shaded(centre(&m, false), component_colour("CA")),
            "{:?}",
            centre(&m, false)
        );
        // Cut at y = 0: the Ca cube in front of the plane stays (calcification is never cut).
        assert!(
            shaded(centre(&m, true), component_colour("CA")),
            "{:?}",
            centre(&m, true)
        );
        // The same near cube as heart: it goes, and the far one shows.
        let mut m = Mesh::new();
        add_cube(&mut m, "AORTA", [-2.0, 4.0, -2.0], 4.0, false);
        add_cube(&mut m, "LV", [-2.0, -6.0, -2.0], 4.0, false);
        assert!(
            shaded(centre(&m, false), component_colour("LV")),
            "{:?}",
            centre(&m, false)
        );
        assert!(
            shaded(centre(&m, true), component_colour("AORTA")),
            "{:?}",
            centre(&m, true)
        );
        // A cube straddling the plane is cut open: its inside (back faces) shows, darker.
        let mut m = Mesh::new();
        add_cube(&mut m, "AORTA", [-2.0, -2.0, -2.0], 4.0, false);
        let ps = parts(&m);
        let closed = *render(&m, &ps, &looking_down_y(false), 100)
            .image
            .get_pixel(50, 50);
        let open = *render(&m, &ps, &looking_down_y(true), 100)
            .image
            .get_pixel(50, 50);
        assert!(
            shaded(closed, component_colour("AORTA")) && shaded(open, component_colour("AORTA"))
        );
        assert!(
            open.0[1] < closed.0[1],
            "inside {open:?} not darker than outside {closed:?}"
        );
    }

    #[test]
    fn an_empty_mesh_gives_a_background_picture() {
        let shot = render(&Mesh::new(), &[], &looking_down_y(true), 64);
        assert!(
            shot.image.pixels().filter(|p| **p != BACKGROUND).count() < 64 * 8,
            "only the scale bar"
        );
    }
}
