//! The template as training sees it: vertices in crop voxels, the surfaces the Chamfer term
//! compares per component, fixed area-uniform samples on them, and the tets of the hex split
//! with their rest shapes and thickness directions (for ARAP and ASqrt).
//!
//! # Frames
//! Template nodes are RAS mm relative to the crop centre (bundle frame). A crop of `n³` voxels at
//! spacing `s` puts template node `x` at crop voxel `x / s + n / 2` (as the heart stage does);
//! losses work in *crop millimetres*, `q = s · voxel` (world RAS mm minus the crop corner).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tavr_mesh::{ComponentKind, Mesh};

/// Which surface of a component the Chamfer term compares (paper §IV-C): the outer surface of
/// bulk parts (LV), the base surface of thin layered parts (aortic wall, leaflets).
pub fn chamfer_surface(mesh: &Mesh, comp: u16) -> Vec<[u32; 3]> {
    match mesh.components[comp as usize].kind {
        ComponentKind::Bulk => mesh.outer_surface(Some(comp)),
        ComponentKind::Thin => mesh.base_surface(comp),
    }
}

/// Triangles of one component's surface (node index triples).
pub type Tris = Vec<[u32; 3]>;

/// Fixed samples on one component's surface: (triangle index, barycentric weights).
pub type Samples = Vec<(u32, [f32; 3])>;

/// Which surfaces of a component a truth point cloud lies on, and so which predicted surfaces
/// the Chamfer term compares it with.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TruthSurface {
    /// [`chamfer_surface`]: outer surface of bulk parts, base face of thin parts (truth meshes,
    /// the paper's choice).
    #[default]
    Chamfer,
    /// The whole boundary of every component ([`boundary_surface`]): label-map truth, whose
    /// masks are solids (see [`crate::labels`]).
    Boundary,
}

/// The whole boundary of a component (both faces and the rims of a thin part; for a bulk part
/// the same surface as [`chamfer_surface`]).
pub fn boundary_surface(mesh: &Mesh, comp: u16) -> Vec<[u32; 3]> {
    mesh.outer_surface(Some(comp))
}

/// The surface of `comp` that truth of kind `s` lies on.
pub fn surface_of(mesh: &Mesh, comp: u16, s: TruthSurface) -> Vec<[u32; 3]> {
    match s {
        TruthSurface::Chamfer => chamfer_surface(mesh, comp),
        TruthSurface::Boundary => boundary_surface(mesh, comp),
    }
}

/// Area of a triangle.
pub fn tri_area(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let w = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    0.5 * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt()
}

/// Total area of `tris` over `nodes`.
pub fn surface_area(nodes: &[[f64; 3]], tris: &[[u32; 3]]) -> f64 {
    tris.iter()
        .map(|t| {
            tri_area(
                nodes[t[0] as usize],
                nodes[t[1] as usize],
                nodes[t[2] as usize],
            )
        })
        .sum()
}

/// `count` samples uniform by area: (triangle index, barycentric weights).
pub fn sample_surface(
    nodes: &[[f64; 3]],
    tris: &[[u32; 3]],
    count: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<(u32, [f32; 3])> {
    let mut cum = Vec::with_capacity(tris.len());
    let mut acc = 0.0;
    for t in tris {
        acc += tri_area(
            nodes[t[0] as usize],
            nodes[t[1] as usize],
            nodes[t[2] as usize],
        );
        cum.push(acc);
    }
    if tris.is_empty() || acc <= 0.0 {
        return Vec::new();
    }
    (0..count)
        .map(|_| {
            let r = rng.random::<f64>() * acc;
            let i = cum.partition_point(|&c| c < r).min(tris.len() - 1);
            // Uniform point in a triangle: (1 − √u, √u (1 − v), √u v).
            let (u, v) = (rng.random::<f64>().sqrt(), rng.random::<f64>());
            (
                i as u32,
                [(1.0 - u) as f32, (u * (1.0 - v)) as f32, (u * v) as f32],
            )
        })
        .collect()
}

/// Positions of samples on `tris` over `nodes`.
pub fn sample_points(
    nodes: &[[f64; 3]],
    tris: &[[u32; 3]],
    samples: &[(u32, [f32; 3])],
) -> Vec<[f32; 3]> {
    samples
        .iter()
        .map(|&(t, b)| {
            let tri = tris[t as usize];
            let mut p = [0f32; 3];
            for (k, &vi) in tri.iter().enumerate() {
                let x = nodes[vi as usize];
                for a in 0..3 {
                    p[a] += b[k] * x[a] as f32;
                }
            }
            p
        })
        .collect()
}

/// Points per component of the Chamfer term: `density · area`, clamped to `[min, max]` (the
/// cap wins when `min > max`).
pub fn point_count(area_mm2: f64, density: f64, min: usize, max: usize) -> usize {
    ((area_mm2 * density).round() as usize).max(min).min(max)
}

/// Tets of the hex split with everything the mesh-quality energies need.
#[derive(Clone, Debug)]
pub struct TetSet {
    pub tets: Vec<[u32; 4]>,
    /// Inverse rest edge matrix `Dm⁻¹` (row-major), `Dm = [X1−X0, X2−X0, X3−X0]` as columns.
    pub dm_inv: Vec<[f64; 9]>,
    /// Thickness direction of the parent hex (thin parts), `None` in bulk parts.
    pub dir: Vec<Option<[f64; 3]>>,
    /// Whether the parent element is in a thin component.
    pub thin: Vec<bool>,
}

/// Inverse of a 3×3 row-major matrix, `None` when singular.
pub fn inv3(m: &[f64; 9]) -> Option<[f64; 9]> {
    let det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6])
        + m[2] * (m[3] * m[7] - m[4] * m[6]);
    if det.abs() < 1e-300 {
        return None;
    }
    let id = 1.0 / det;
    Some([
        (m[4] * m[8] - m[5] * m[7]) * id,
        (m[2] * m[7] - m[1] * m[8]) * id,
        (m[1] * m[5] - m[2] * m[4]) * id,
        (m[5] * m[6] - m[3] * m[8]) * id,
        (m[0] * m[8] - m[2] * m[6]) * id,
        (m[2] * m[3] - m[0] * m[5]) * id,
        (m[3] * m[7] - m[4] * m[6]) * id,
        (m[1] * m[6] - m[0] * m[7]) * id,
        (m[0] * m[4] - m[1] * m[3]) * id,
    ])
}

/// Edge matrix `[x1−x0, x2−x0, x3−x0]` as columns (row-major storage).
pub fn edge_matrix(x: [[f64; 3]; 4]) -> [f64; 9] {
    let mut m = [0f64; 9];
    for k in 0..3 {
        for i in 0..3 {
            m[i * 3 + k] = x[k + 1][i] - x[0][i];
        }
    }
    m
}

impl TetSet {
    /// The hex split of `mesh` at rest (`mesh.nodes`, any frame in mm).
    pub fn new(mesh: &Mesh) -> TetSet {
        let (tets, parent) = mesh.tet_split();
        let mut dirs: Vec<Option<[f64; 3]>> = vec![None; mesh.elements.len()];
        let mut thin_el = vec![false; mesh.elements.len()];
        for (c, comp) in mesh.components.iter().enumerate() {
            if comp.kind == ComponentKind::Thin {
                for (e, d) in mesh.thickness_directions(c as u16) {
                    dirs[e as usize] = d;
                    thin_el[e as usize] = true;
                }
            }
        }
        let mut out = TetSet {
            tets: Vec::new(),
            dm_inv: Vec::new(),
            dir: Vec::new(),
            thin: Vec::new(),
        };
        for (t, p) in tets.into_iter().zip(parent) {
            let x = t.map(|i| mesh.nodes[i as usize]);
            // Degenerate rest tets (none in our templates) would make F undefined; skip them.
            let Some(inv) = inv3(&edge_matrix(x)) else {
                continue;
            };
            out.tets.push(t);
            out.dm_inv.push(inv);
            out.dir.push(dirs[p as usize]);
            out.thin.push(thin_el[p as usize]);
        }
        out
    }
}

/// Deterministic RNG for a (seed, stream) pair.
pub fn rng_for(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Centre of the axis-aligned bounding box of `nodes` (the template frame's origin; the origin
/// for no nodes).
pub fn bbox_centre(nodes: &[[f64; 3]]) -> [f64; 3] {
    tavr_mesh::bbox(nodes).map_or([0.0; 3], |(lo, hi)| {
        [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]))
    })
}
