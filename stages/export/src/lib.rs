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
//!
//! # Modules
//! [`stage`] is the stage's contract (function, params, version, files, error); [`frame`] places
//! the views ([`ValveFrame`]); [`slice`] draws the CT slices and contours; [`snapshot`] the 3D
//! picture. `slice` imports nothing from the others; `snapshot` only from `slice`.
mod error;
pub mod frame;
pub mod slice;
pub mod snapshot;
pub mod stage;

pub use frame::ValveFrame;
pub use slice::{
    Part, Plane, SCALE_BAR_MM, component_colour, draw_legend_and_scale, parts, plane_contour,
    render_plane,
};
pub use stage::{
    EXPORT_JSON, EXPORT_VERSION, ExportError, ExportParams, ExportSummary, MESH_VTU, export_stage,
};

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::slice::*;
    use image::{Rgb, RgbImage};
    use tavr_mesh::Mesh;
    use tavr_mesh::vec3::{cross, dot, sub};
    use tavr_mesh::{ComponentKind, Element};
    use tavr_volume::Volume;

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
