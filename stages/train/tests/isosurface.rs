//! Marching cubes against scikit-image's `measure.marching_cubes` (golden values and the script
//! that made them: `fixtures/isosurface/`), and a label map's surface in world millimetres.

use tavr_train::isosurface::{TriSurface, marching_cubes};

struct Case {
    name: String,
    dims: [usize; 3],
    values: Vec<f32>,
    vertices: Vec<[f64; 3]>,
    area: f64,
}

fn golden() -> Vec<Case> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/isosurface/golden.json");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p).expect("golden.json")).expect("json");
    v["cases"]
        .as_array()
        .expect("cases")
        .iter()
        .map(|c| Case {
            name: c["name"].as_str().expect("name").to_string(),
            dims: serde_json::from_value(c["dims"].clone()).expect("dims"),
            values: serde_json::from_value(c["values"].clone()).expect("values"),
            vertices: serde_json::from_value(c["vertices"].clone()).expect("vertices"),
            area: c["area"].as_f64().expect("area"),
        })
        .collect()
}

fn area(s: &TriSurface) -> f64 {
    s.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| s.vertices[i as usize]);
            tavr_train::geometry::tri_area(a, b, c)
        })
        .sum()
}

fn sorted(mut v: Vec<[f64; 3]>) -> Vec<[f64; 3]> {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    v
}

#[test]
fn vertices_and_area_match_scikit_image() {
    for c in golden() {
        let [_, ny, nz] = c.dims;
        let value =
            |i: i64, j: i64, k: i64| c.values[(i as usize * ny + j as usize) * nz + k as usize];
        let hi = c.dims.map(|d| d as i64 - 1);
        let s = marching_cubes([0; 3], hi, 0.5, &value);
        // The same edge crossings: every vertex of one is a vertex of the other.
        let (ours, theirs) = (sorted(s.vertices.clone()), sorted(c.vertices.clone()));
        eprintln!(
            "{}: {} vertices (scikit-image {})",
            c.name,
            ours.len(),
            theirs.len()
        );
        assert_eq!(ours.len(), theirs.len(), "{}: vertex count", c.name);
        for (a, b) in ours.iter().zip(&theirs) {
            assert!(
                (0..3).all(|k| (a[k] - b[k]).abs() < 1e-5),
                "{}: {a:?} vs {b:?}",
                c.name
            );
        }
        let a = area(&s);
        eprintln!(
            "{}: {} vertices, area {a:.6} (scikit-image {:.6})",
            c.name,
            ours.len(),
            c.area
        );
        // The vertices are the same; the area depends on how each cube's polygon is split into
        // triangles. A non-planar polygon's diagonals give different areas (the smooth case:
        // 4·10⁻⁴), and a binary mask has ambiguous faces (diagonal neighbours, where the
        // bilinear interpolant is exactly the level at the face centre): Lewiner's asymptotic
        // decider joins them there, our face rule keeps them apart (the mask case: 1.7 %).
        let tol = if c.name == "smooth" { 1e-3 } else { 2.5e-2 };
        assert!(
            (a - c.area).abs() < tol * c.area,
            "{}: area {a} vs {}",
            c.name,
            c.area
        );
    }
}
