//! Marching cubes (Lorensen & Cline, "Marching cubes: a high resolution 3D surface construction
//! algorithm", SIGGRAPH 1987): the iso-surface of a sampled scalar field as triangles, used to
//! turn label maps into the truth surfaces of training ([`crate::labels`]).
//!
//! # Why our own
//! The Rust crates that offer marching cubes either polygonise one cell at a time with no
//! vertex sharing or sample a normalised unit-cube source, and none is maintained; the
//! algorithm itself is short. Instead of typing in the 256-case triangle table of the paper,
//! the table is *derived* at first use from two rules, which also removes the paper's holes in
//! ambiguous configurations (Dürst, "Letters: additional reference to marching cubes", Computer
//! Graphics 1988):
//! - on each cube face the sign changes are joined by segments; on an ambiguous face (inside
//!   and outside corners alternating) each *inside* corner is cut off on its own, so inside
//!   voxels are joined only through faces (6-connectivity of the foreground). Both cubes that
//!   share a face see the same segments, so the surface is closed wherever the field is.
//! - the segments of the six faces chain into closed loops, each triangulated as a fan and
//!   oriented so that its normal points from the inside (value > iso) to the outside.
//!
//! Vertices sit on cube edges at the linear interpolation of the iso-value, exactly as in the
//! paper (and in scikit-image's `measure.marching_cubes`, Lewiner et al. 2003, against which
//! `tests/isosurface.rs` checks the vertices and area: golden values made by
//! `tests/fixtures/isosurface/make_golden.py`). Triangulations differ between variants only
//! inside ambiguous cubes.

use std::collections::HashMap;
use std::sync::OnceLock;
use tavr_mesh::vec3::{cross, dot, sub};

/// Offsets of the 8 cube corners: corner `c` is at `(c & 1, c >> 1 & 1, c >> 2 & 1)`.
fn corner(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// The 12 cube edges as (lower corner, axis): the edge runs from `lower` to `lower | 1 << axis`.
fn edges() -> [(usize, usize); 12] {
    let mut out = [(0, 0); 12];
    let mut n = 0;
    for axis in 0..3 {
        for c in 0..8 {
            if c >> axis & 1 == 0 {
                out[n] = (c, axis);
                n += 1;
            }
        }
    }
    out
}

fn edge_between(a: usize, b: usize) -> usize {
    let (lo, hi) = (a.min(b), a.max(b));
    let axis = (hi ^ lo).trailing_zeros() as usize;
    edges()
        .iter()
        .position(|&(c, ax)| c == lo && ax == axis)
        .expect("adjacent corners")
}

/// Triangles (as edge triples) of every corner configuration; bit `c` of the index is set when
/// corner `c` is inside.
fn table() -> &'static [Vec<[u8; 3]>; 256] {
    static TABLE: OnceLock<[Vec<[u8; 3]>; 256]> = OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(case_triangles))
}

fn case_triangles(case: usize) -> Vec<[u8; 3]> {
    let inside = |c: usize| case >> c & 1 == 1;
    // Segments between crossing edges, face by face.
    let mut segs: Vec<(usize, usize)> = Vec::new();
    for axis in 0..3 {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        for side in 0..2 {
            let base = side << axis;
            let ring = [base, base | 1 << u, base | 1 << u | 1 << v, base | 1 << v];
            let crossing: Vec<usize> = (0..4)
                .filter(|&k| inside(ring[k]) != inside(ring[(k + 1) % 4]))
                .collect();
            match crossing.len() {
                2 => segs.push((
                    edge_between(ring[crossing[0]], ring[(crossing[0] + 1) % 4]),
                    edge_between(ring[crossing[1]], ring[(crossing[1] + 1) % 4]),
                )),
                4 => {
                    for k in (0..4).filter(|&k| inside(ring[k])) {
                        segs.push((
                            edge_between(ring[(k + 3) % 4], ring[k]),
                            edge_between(ring[k], ring[(k + 1) % 4]),
                        ));
                    }
                }
                _ => {}
            }
        }
    }
    // Every crossing edge lies on two faces, so it is in two segments: the segments form loops.
    let mut nb: [Vec<usize>; 12] = Default::default();
    for &(a, b) in &segs {
        nb[a].push(b);
        nb[b].push(a);
    }
    let e = edges();
    let mid = |edge: usize| {
        let (c, axis) = e[edge];
        let mut p = corner(c).map(|x| x as f64);
        p[axis] += 0.5;
        p
    };
    let mut seen = [false; 12];
    let mut tris = Vec::new();
    for start in (0..12).filter(|&e| !nb[e].is_empty()) {
        if seen[start] {
            continue;
        }
        let mut ring = vec![start];
        seen[start] = true;
        let mut prev = start;
        let mut cur = nb[start][0];
        while cur != start {
            ring.push(cur);
            seen[cur] = true;
            let next = if nb[cur][0] == prev {
                nb[cur][1]
            } else {
                nb[cur][0]
            };
            prev = cur;
            cur = next;
        }
        // Orientation: the loop's vector area against the inside → outside direction of its
        // edges.
        let mut area = [0.0; 3];
        let p0 = mid(ring[0]);
        for w in 1..ring.len() - 1 {
            let (a, b) = (mid(ring[w]), mid(ring[w + 1]));
            let x = cross(sub(a, p0), sub(b, p0));
            (0..3).for_each(|i| area[i] += x[i]);
        }
        let mut out = [0.0; 3];
        for &edge in &ring {
            let (c, axis) = e[edge];
            let s = if inside(c) { 1.0 } else { -1.0 };
            out[axis] += s;
        }
        if dot(area, out) < 0.0 {
            ring.reverse();
        }
        for w in 1..ring.len() - 1 {
            tris.push([ring[0] as u8, ring[w] as u8, ring[w + 1] as u8]);
        }
    }
    tris
}

/// A triangle surface: vertices and index triples.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriSurface {
    pub vertices: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

/// The iso-surface `value = iso` of the field `value(i, j, k)` sampled at the integer points of
/// the box `lo..=hi` (inclusive; any integers, so a caller can pad a grid by answering for
/// points outside it). A point is inside where `value > iso`. Vertices are in index
/// coordinates; shared edge crossings are one vertex. Triangles are oriented with their normal
/// pointing outwards (towards lower values).
pub fn marching_cubes(
    lo: [i64; 3],
    hi: [i64; 3],
    iso: f32,
    value: &dyn Fn(i64, i64, i64) -> f32,
) -> TriSurface {
    let table = table();
    let e = edges();
    let mut out = TriSurface::default();
    let mut index: HashMap<(i64, i64, i64, usize), u32> = HashMap::new();
    // One z-slab of samples at a time (two live slabs).
    let nx = (hi[0] - lo[0] + 1).max(0) as usize;
    let ny = (hi[1] - lo[1] + 1).max(0) as usize;
    let slab = |k: i64| -> Vec<f32> {
        let mut s = Vec::with_capacity(nx * ny);
        for j in lo[1]..=hi[1] {
            for i in lo[0]..=hi[0] {
                s.push(value(i, j, k));
            }
        }
        s
    };
    if nx < 2 || ny < 2 || hi[2] <= lo[2] {
        return out;
    }
    let mut below = slab(lo[2]);
    for k in lo[2]..hi[2] {
        let above = slab(k + 1);
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let at = |c: usize| {
                    let [di, dj, dk] = corner(c);
                    let s = if dk == 0 { &below } else { &above };
                    s[(j + dj) * nx + i + di]
                };
                let vals: [f32; 8] = std::array::from_fn(at);
                let case = (0..8).fold(0usize, |m, c| m | usize::from(vals[c] > iso) << c);
                if case == 0 || case == 255 {
                    continue;
                }
                let origin = [lo[0] + i as i64, lo[1] + j as i64, k];
                let mut vert = |edge: usize| -> u32 {
                    let (c, axis) = e[edge];
                    let d = corner(c);
                    let key = (
                        origin[0] + d[0] as i64,
                        origin[1] + d[1] as i64,
                        origin[2] + d[2] as i64,
                        axis,
                    );
                    *index.entry(key).or_insert_with(|| {
                        let (va, vb) = (vals[c] as f64, vals[c | 1 << axis] as f64);
                        let t = (iso as f64 - va) / (vb - va);
                        let mut p = [key.0 as f64, key.1 as f64, key.2 as f64];
                        p[axis] += t;
                        out.vertices.push(p);
                        (out.vertices.len() - 1) as u32
                    })
                };
                for t in &table[case] {
                    let tri = t.map(|edge| vert(edge as usize));
                    out.triangles.push(tri);
                }
            }
        }
        below = above;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every edge of a closed, consistently oriented surface is used once in each direction.
    fn closed_and_oriented(s: &TriSurface) -> bool {
        let mut half: HashMap<(u32, u32), i32> = HashMap::new();
        for t in &s.triangles {
            for k in 0..3 {
                *half.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
            }
        }
        half.iter()
            .all(|(&(a, b), &n)| n == 1 && half.get(&(b, a)) == Some(&1))
    }

    #[test]
    fn every_case_gives_a_closed_oriented_surface_around_its_corners() {
        // Each of the 256 configurations in a 2³ block padded by outside samples.
        for case in 1..255usize {
            let v = |i: i64, j: i64, k: i64| -> f32 {
                if (0..2).contains(&i) && (0..2).contains(&j) && (0..2).contains(&k) {
                    let c = (i + 2 * j + 4 * k) as usize;
                    (case >> c & 1) as f32
                } else {
                    0.0
                }
            };
            let s = marching_cubes([-1; 3], [2; 3], 0.5, &v);
            assert!(closed_and_oriented(&s), "case {case:#010b}");
            // Outward: the signed volume (divergence theorem) is positive.
            let vol: f64 = s
                .triangles
                .iter()
                .map(|t| {
                    let [a, b, c] = t.map(|i| s.vertices[i as usize]);
                    dot(a, cross(b, c)) / 6.0
                })
                .sum();
            assert!(vol > 0.0, "case {case:#010b}: volume {vol}");
        }
    }

    #[test]
    fn a_single_voxel_is_an_octahedron() {
        let v = |i: i64, j: i64, k: i64| f32::from(i == 0 && j == 0 && k == 0);
        let s = marching_cubes([-1; 3], [1; 3], 0.5, &v);
        assert_eq!(s.vertices.len(), 6);
        assert_eq!(s.triangles.len(), 8);
    }
}
