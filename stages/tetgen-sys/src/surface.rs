//! Input and output types, and the pre-checks that can be done without TetGen (closed,
//! manifold, consistently oriented, no degenerate or coplanar input): bad surfaces crash or
//! silently empty TetGen 1.5, see [`crate`].

use std::collections::HashMap;

/// A closed triangulated surface (the piecewise linear complex TetGen meshes with `p`).
///
/// # Frames
/// Any right-handed frame; the calcification stage passes RAS millimetres.
///
/// # Ids
/// Triangles index `points` (0-based). TetGen keeps the input points as the first
/// `points.len()` output points, unchanged (observed with TetGen 1.5.0 in every case we ran,
/// CLI and library), which is what makes node stitching stable.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TetInput {
    pub points: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// Optional facet marker per triangle (returned on the output boundary faces).
    pub markers: Option<Vec<i32>>,
    /// One point inside each hole region (volume left empty).
    pub holes: Vec<[f64; 3]>,
}

/// TetGen's output.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TetMesh {
    /// Output points; the first `n_input_points` are the input points, unchanged.
    pub points: Vec<[f64; 3]>,
    /// Tets, positively oriented in the Abaqus C3D4 sense (TetGen 1.5.0 `.ele` output; we found
    /// no negative tet in 84,097).
    pub tets: Vec<[u32; 4]>,
    /// Boundary triangles (with `d`: the intersecting input faces).
    pub faces: Vec<[u32; 3]>,
    /// Marker of each boundary triangle (0 if none were given).
    pub face_markers: Vec<i32>,
    pub n_input_points: usize,
}

/// Facts found by [`check_surface`].
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceReport {
    pub n_points: usize,
    pub n_triangles: usize,
    /// Edges used by exactly one triangle.
    pub open_edges: usize,
    /// Edges used by more than two triangles, or twice in the same direction.
    pub nonmanifold_edges: usize,
    /// Triangles with a repeated index or (near) zero area.
    pub degenerate_triangles: usize,
    /// Points referenced by no triangle.
    pub unused_points: usize,
    /// Signed enclosed volume (positive for outward orientation).
    pub volume: f64,
    /// True when every point lies (within 1e-9 of the bounding-box diagonal) on one plane.
    pub coplanar: bool,
}

impl SurfaceReport {
    /// Closed, manifold, consistently oriented, non-degenerate and not flat.
    pub fn is_valid(&self) -> bool {
        self.open_edges == 0
            && self.nonmanifold_edges == 0
            && self.degenerate_triangles == 0
            && !self.coplanar
            && self.n_triangles >= 4
    }
}

/// Checks a surface without calling TetGen.
pub fn check_surface(input: &TetInput) -> SurfaceReport {
    let n = input.points.len();
    let mut used = vec![false; n];
    let mut edges: HashMap<(u32, u32), (u32, u32)> = HashMap::new(); // (min,max) -> (fwd, bwd)
    let mut degenerate = 0;
    let mut volume = 0.0;
    let (lo, hi) = bbox(&input.points);
    let diag = norm(sub(hi, lo)).max(1e-300);
    for t in &input.triangles {
        if t.iter().any(|&i| i as usize >= n) {
            degenerate += 1;
            continue;
        }
        for &i in t {
            used[i as usize] = true;
        }
        let [a, b, c] = t.map(|i| input.points[i as usize]);
        let area2 = norm(cross(sub(b, a), sub(c, a)));
        if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] || area2 <= 1e-14 * diag * diag {
            degenerate += 1;
        }
        volume += dot(a, cross(b, c)) / 6.0;
        for k in 0..3 {
            let (u, v) = (t[k], t[(k + 1) % 3]);
            let e = edges.entry((u.min(v), u.max(v))).or_insert((0, 0));
            if u < v {
                e.0 += 1;
            } else {
                e.1 += 1;
            }
        }
    }
    let mut open = 0;
    let mut nonmanifold = 0;
    for &(f, b) in edges.values() {
        match (f, b) {
            (1, 1) => {}
            (1, 0) | (0, 1) => open += 1,
            _ => nonmanifold += 1,
        }
    }
    SurfaceReport {
        n_points: n,
        n_triangles: input.triangles.len(),
        open_edges: open,
        nonmanifold_edges: nonmanifold,
        degenerate_triangles: degenerate,
        unused_points: used.iter().filter(|u| !**u).count(),
        volume,
        coplanar: is_coplanar(&input.points, diag),
    }
}

fn is_coplanar(p: &[[f64; 3]], diag: f64) -> bool {
    if p.len() < 4 {
        return true;
    }
    // Plane through the first point and the two points giving the largest triangle with it.
    let a = p[0];
    let Some(b) = p
        .iter()
        .copied()
        .max_by(|x, y| norm(sub(*x, a)).total_cmp(&norm(sub(*y, a))))
    else {
        return true;
    };
    let ab = sub(b, a);
    let Some(c) = p
        .iter()
        .copied()
        .max_by(|x, y| norm(cross(ab, sub(*x, a))).total_cmp(&norm(cross(ab, sub(*y, a)))))
    else {
        return true;
    };
    let nrm = cross(ab, sub(c, a));
    let ln = norm(nrm);
    if ln <= 1e-300 {
        return true;
    }
    let nrm = [nrm[0] / ln, nrm[1] / ln, nrm[2] / ln];
    p.iter().all(|x| dot(sub(*x, a), nrm).abs() <= 1e-9 * diag)
}

fn bbox(p: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for x in p {
        for a in 0..3 {
            lo[a] = lo[a].min(x[a]);
            hi[a] = hi[a].max(x[a]);
        }
    }
    if p.is_empty() {
        ([0.0; 3], [0.0; 3])
    } else {
        (lo, hi)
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
fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// A closed, outward cube `[lo, hi]` (8 points, 12 triangles): handy for tests and examples.
pub fn cube(lo: [f64; 3], hi: [f64; 3]) -> TetInput {
    let mut points = Vec::with_capacity(8);
    for k in 0..8 {
        points.push([
            if k & 1 == 0 { lo[0] } else { hi[0] },
            if k & 2 == 0 { lo[1] } else { hi[1] },
            if k & 4 == 0 { lo[2] } else { hi[2] },
        ]);
    }
    // Quads as (a, b, c, d) counter-clockwise seen from outside.
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let mut triangles = Vec::with_capacity(12);
    for q in quads {
        triangles.push([q[0], q[1], q[2]]);
        triangles.push([q[0], q[2], q[3]]);
    }
    TetInput {
        points,
        triangles,
        markers: None,
        holes: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_surface_works() {
        let c = cube([0.0; 3], [1.0, 2.0, 3.0]);
        let r = check_surface(&c);
        assert!(r.is_valid(), "{r:?}");
        assert!((r.volume - 6.0).abs() < 1e-12);
    }

    #[test]
    fn check_surface_captures_some_errors() {
        let mut c = cube([0.0; 3], [1.0; 3]);
        c.triangles.pop();
        let r = check_surface(&c);
        assert_eq!(r.open_edges, 3);
        assert!(!r.is_valid());
        let mut c = cube([0.0; 3], [1.0; 3]);
        c.triangles[0].swap(0, 1);
        assert!(check_surface(&c).nonmanifold_edges > 0);
        let flat = TetInput {
            points: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]],
            triangles: vec![[0, 1, 2], [1, 3, 2], [0, 2, 1], [1, 2, 3]],
            ..TetInput::default()
        };
        assert!(check_surface(&flat).coplanar);
    }
}
