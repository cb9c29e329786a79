//! Removal of boundary slivers from a tet mesh.
//!
//! TetGen with `Y` (surface kept, so stitched nodes stay heart nodes) cannot split a sliver
//! whose four nodes are all surface nodes: the Steiner point that would fix it lies on the
//! boundary. Most such slivers sit *on* the surface: two of their faces are boundary faces and
//! the tet fills the tiny wedge between the surface triangles `abc`, `abd` and the chord `cd`
//! (a gently curved surface is not a 3-D Delaunay triangulation of its own nodes). Deleting the
//! tet is an edge flip on the surface (`ab` → `cd`) that moves the surface by less than the
//! sliver's height. A tet with three boundary faces is a cap over a surface node of valence 3:
//! deleting it drops that node (never a protected one) and replaces three triangles by one.
//!
//! Both keep the boundary a closed 2-manifold: a flip is refused when `cd` is already a
//! boundary edge, a cap removal when the face below it is a boundary face too. Removal
//! repeats, because a deleted sliver may expose another one.

use std::collections::HashMap;

use crate::geom::{P, tet_volume};

/// What [`remove_boundary_slivers`] did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SliverReport {
    /// Tets deleted (two boundary faces: surface edge flips).
    pub flipped: usize,
    /// Tets deleted (three boundary faces: a valence-3 surface node removed).
    pub capped: usize,
    /// Total volume removed (mm³).
    pub removed_volume_mm3: f64,
    /// Largest height of a removed tet over the plane of its other boundary face(s) (mm): about
    /// how far the surface moved.
    pub max_surface_shift_mm: f64,
    /// Node moves of [`optimise_nodes`] (set by the caller).
    pub node_moves: usize,
    /// Node moves out of the heart after TetGen (set by the caller, [`push_out_of`]).
    pub push_out_moves: usize,
    /// Tets still below the threshold afterwards, by their number of boundary faces (0–4).
    pub remaining_by_boundary_faces: [usize; 5],
}

/// Orientation-independent scaled Jacobian (Verdict) of a tet.
pub fn abs_scaled_jacobian(x: [P; 4]) -> f64 {
    let x = if tet_volume(x[0], x[1], x[2], x[3]) < 0.0 {
        [x[1], x[0], x[2], x[3]]
    } else {
        x
    };
    tavr_mesh::quality::tet_scaled_jacobian(&x)
}

/// Face `k` of a tet: the three nodes other than node `k`, sorted (a map key).
fn face_key(t: &[u32; 4], k: usize) -> [u32; 3] {
    let mut f = [0u32; 3];
    let mut n = 0;
    for (i, &v) in t.iter().enumerate() {
        if i != k {
            f[n] = v;
            n += 1;
        }
    }
    f.sort_unstable();
    f
}

fn edge_key(a: u32, b: u32) -> (u32, u32) {
    if a < b { (a, b) } else { (b, a) }
}

/// Height of point `p` over the plane through `a`, `b`, `c`.
fn height(p: P, a: P, b: P, c: P) -> f64 {
    let n = crate::geom::tri_normal(a, b, c);
    let l = crate::geom::norm(n);
    if l == 0.0 {
        return 0.0;
    }
    crate::geom::dot(crate::geom::sub(p, a), n).abs() / l
}

/// Deletes tets with scaled Jacobian below `sj_min` that have two or three boundary faces,
/// while the boundary stays a closed 2-manifold; nodes flagged in `protected` are never
/// dropped. `tets` is edited in place; nodes that lose their last tet are left in `points`
/// (the caller compacts).
pub fn remove_boundary_slivers(
    points: &[P],
    tets: &mut Vec<[u32; 4]>,
    protected: &[bool],
    sj_min: f64,
) -> SliverReport {
    let mut rep = SliverReport::default();
    let sj = |t: &[u32; 4]| abs_scaled_jacobian(t.map(|v| points[v as usize]));
    loop {
        let mut face_count: HashMap<[u32; 3], u32> = HashMap::with_capacity(tets.len() * 4);
        for t in tets.iter() {
            for k in 0..4 {
                *face_count.entry(face_key(t, k)).or_insert(0) += 1;
            }
        }
        let mut bedge: HashMap<(u32, u32), u32> = HashMap::new();
        for (f, &c) in &face_count {
            if c == 1 {
                for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[0], f[2])] {
                    *bedge.entry(edge_key(a, b)).or_insert(0) += 1;
                }
            }
        }
        let mut node_tets = vec![0u32; points.len()];
        for t in tets.iter() {
            for &v in t {
                node_tets[v as usize] += 1;
            }
        }
        let mut bad: Vec<(f64, usize)> = tets
            .iter()
            .enumerate()
            .map(|(i, t)| (sj(t), i))
            .filter(|(q, _)| *q < sj_min)
            .collect();
        bad.sort_by(|a, b| a.0.total_cmp(&b.0));
        // One removal per node per round keeps the maps above valid for every decision.
        let mut touched = vec![false; points.len()];
        let mut remove = vec![false; tets.len()];
        let mut any = false;
        for &(_, i) in &bad {
            let t = tets[i];
            if t.iter().any(|&v| touched[v as usize]) {
                continue;
            }
            let on_b: Vec<usize> = (0..4)
                .filter(|&k| face_count[&face_key(&t, k)] == 1)
                .collect();
            let x = t.map(|v| points[v as usize]);
            let ok = match on_b.len() {
                2 => {
                    // Boundary faces opposite nodes c and d; they share edge ab. After the
                    // deletion cd is a boundary edge: it must not be one already.
                    let (c, d) = (t[on_b[0]], t[on_b[1]]);
                    let others: Vec<usize> = (0..4).filter(|k| !on_b.contains(k)).collect();
                    let (a, b) = (t[others[0]], t[others[1]]);
                    let shift = height(x[on_b[0]], x[others[0]], x[others[1]], x[on_b[1]])
                        .min(height(x[on_b[1]], x[others[0]], x[others[1]], x[on_b[0]]));
                    let ok = !bedge.contains_key(&edge_key(c, d))
                        && bedge.get(&edge_key(a, b)) == Some(&2);
                    if ok {
                        rep.flipped += 1;
                        rep.max_surface_shift_mm = rep.max_surface_shift_mm.max(shift);
                    }
                    ok
                }
                3 => {
                    // Apex: the node shared by the three boundary faces (opposite the
                    // interior face); it must be free and in no other tet.
                    let k_in = (0..4)
                        .find(|k| !on_b.contains(k))
                        .expect("one interior face");
                    let apex = t[k_in];
                    let base: Vec<usize> = (0..4).filter(|&k| k != k_in).collect();
                    let ok = !protected.get(apex as usize).copied().unwrap_or(false)
                        && node_tets[apex as usize] == 1;
                    if ok {
                        rep.capped += 1;
                        rep.max_surface_shift_mm = rep
                            .max_surface_shift_mm
                            .max(height(x[k_in], x[base[0]], x[base[1]], x[base[2]]));
                    }
                    ok
                }
                _ => false,
            };
            if ok {
                remove[i] = true;
                any = true;
                rep.removed_volume_mm3 += tet_volume(x[0], x[1], x[2], x[3]).abs();
                for &v in &t {
                    touched[v as usize] = true;
                }
                // The neighbours across the exposed faces change their boundary count:
                // their nodes are all in `t`'s star, so touching `t`'s nodes covers them.
            }
        }
        if !any {
            for &(_, i) in &bad {
                let t = tets[i];
                let nb = (0..4)
                    .filter(|&k| face_count[&face_key(&t, k)] == 1)
                    .count();
                rep.remaining_by_boundary_faces[nb] += 1;
            }
            return rep;
        }
        let mut i = 0;
        tets.retain(|_| {
            let keep = !remove[i];
            i += 1;
            keep
        });
    }
}

/// Tets around each node, and each tet's orientation sign (so a move that inverts a tet shows
/// as a sign change).
fn stars_and_orientation(points: &[P], tets: &[[u32; 4]]) -> (Vec<Vec<u32>>, Vec<f64>) {
    let mut star: Vec<Vec<u32>> = vec![Vec::new(); points.len()];
    for (i, t) in tets.iter().enumerate() {
        for &v in t {
            star[v as usize].push(i as u32);
        }
    }
    let orient = tets
        .iter()
        .map(|t| {
            let x = t.map(|v| points[v as usize]);
            tet_volume(x[0], x[1], x[2], x[3]).signum()
        })
        .collect();
    (star, orient)
}

/// How a node may move in [`optimise_nodes`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeFreedom {
    /// Never moves (stitched heart nodes).
    Fixed,
    /// Interior (TetGen Steiner) node: moves freely inside its star.
    Interior,
    /// Surface node: slides on the reference surface.
    Surface,
}

/// Moves nodes of tets below `target` (scaled Jacobian) to raise the smallest scaled Jacobian
/// of their star: a pattern search with shrinking steps, interior nodes in 3-D, surface nodes
/// in their tangent plane and projected back onto `reference` (the surface given to TetGen,
/// so the shape is kept). A move is accepted only when the star's minimum rises and no tet of
/// the star inverts. Returns the number of accepted moves.
pub fn optimise_nodes(
    points: &mut [P],
    tets: &[[u32; 4]],
    freedom: &[NodeFreedom],
    reference: &crate::bvh::Bvh,
    target: f64,
    sweeps: usize,
) -> usize {
    use crate::geom::{add, cross, dist, normalize, scale};
    let (star, orient) = stars_and_orientation(points, tets);
    let quality = |pts: &[P], v: usize, x: P| -> f64 {
        let mut q = f64::INFINITY;
        for &ti in &star[v] {
            let t = tets[ti as usize];
            let mut y = t.map(|u| pts[u as usize]);
            for (k, &u) in t.iter().enumerate() {
                if u as usize == v {
                    y[k] = x;
                }
            }
            if orient[ti as usize] < 0.0 {
                y.swap(0, 1);
            }
            let sj = tavr_mesh::quality::tet_scaled_jacobian(&y);
            q = q.min(if sj >= 1e29 { -1.0 } else { sj });
        }
        q
    };
    let mut moves = 0;
    for _ in 0..sweeps {
        let mut cand: Vec<usize> = Vec::new();
        for t in tets {
            let x = t.map(|v| points[v as usize]);
            if abs_scaled_jacobian(x) < target {
                cand.extend(t.iter().map(|&v| v as usize));
            }
        }
        cand.sort_unstable();
        cand.dedup();
        cand.retain(|&v| {
            freedom.get(v).copied().unwrap_or(NodeFreedom::Fixed) != NodeFreedom::Fixed
        });
        if cand.is_empty() {
            break;
        }
        let mut moved_this_sweep = 0;
        for &v in &cand {
            // Mean edge length of the star sets the step.
            let mut h = 0.0;
            let mut n = 0.0;
            for &ti in &star[v] {
                for &u in &tets[ti as usize] {
                    if u as usize != v {
                        h += dist(points[u as usize], points[v]);
                        n += 1.0;
                    }
                }
            }
            if n == 0.0 {
                continue;
            }
            let h = h / n;
            let mut q0 = quality(points, v, points[v]);
            let surface = freedom[v] == NodeFreedom::Surface;
            for step in [0.2, 0.1, 0.05, 0.02] {
                loop {
                    let x0 = points[v];
                    let dirs: Vec<P> = if surface {
                        let Some((tri, _, _)) = reference.closest(x0, h) else {
                            break;
                        };
                        let tr = reference.tris[tri as usize].map(|u| reference.points[u as usize]);
                        let nrm = normalize(crate::geom::tri_normal(tr[0], tr[1], tr[2]));
                        let a = if nrm[0].abs() < 0.9 {
                            [1.0, 0.0, 0.0]
                        } else {
                            [0.0, 1.0, 0.0]
                        };
                        let t1 = normalize(cross(nrm, a));
                        let t2 = cross(nrm, t1);
                        let r = std::f64::consts::FRAC_1_SQRT_2;
                        vec![
                            t1,
                            scale(t1, -1.0),
                            t2,
                            scale(t2, -1.0),
                            normalize(add(t1, t2)),
                            scale(normalize(add(t1, t2)), -1.0),
                            add(scale(t1, r), scale(t2, -r)),
                            add(scale(t1, -r), scale(t2, r)),
                        ]
                    } else {
                        let mut d = Vec::with_capacity(14);
                        for a in 0..3 {
                            for sg in [1.0, -1.0] {
                                let mut e = [0.0; 3];
                                e[a] = sg;
                                d.push(e);
                            }
                        }
                        for c in 0..8 {
                            d.push(normalize(
                                [0, 1, 2].map(|a| if c >> a & 1 == 1 { 1.0 } else { -1.0 }),
                            ));
                        }
                        d
                    };
                    let mut best = (q0, x0);
                    for d in dirs {
                        let mut x = add(x0, scale(d, step * h));
                        if surface {
                            match reference.closest(x, h) {
                                Some((_, y, _)) => x = y,
                                None => continue,
                            }
                        }
                        let q = quality(points, v, x);
                        if q > best.0 + 1e-4 {
                            best = (q, x);
                        }
                    }
                    if best.0 > q0 {
                        points[v] = best.1;
                        q0 = best.0;
                        moves += 1;
                        moved_this_sweep += 1;
                    } else {
                        break;
                    }
                    if q0 >= 0.5 {
                        break;
                    }
                }
            }
        }
        if moved_this_sweep == 0 {
            break;
        }
    }
    moves
}

/// Pushes free nodes of tets whose centroid lies inside another body (`inside`) out of it:
/// a node inside moves to the nearest outside point (`outward(x)` → surface point and outward
/// unit normal) plus a small gap, a node outside moves further along the normal, in steps up to
/// `max_push` mm; a move is kept when it frees that tet's centroid, inverts nothing and keeps
/// every tet of the node's star at scaled Jacobian ≥ `sj_floor`. Returns (moves, tets still
/// colliding).
pub fn push_out_of(
    points: &mut [P],
    tets: &[[u32; 4]],
    fixed: &[bool],
    inside: impl Fn(P) -> bool,
    outward: impl Fn(P) -> Option<(P, P)>,
    max_push: f64,
    sj_floor: f64,
) -> (usize, usize) {
    use crate::geom::{add, scale};
    let (star, orient) = stars_and_orientation(points, tets);
    let centroid = |pts: &[P], t: &[u32; 4]| -> P {
        let mut c = [0.0; 3];
        for &v in t {
            c = add(c, pts[v as usize]);
        }
        scale(c, 0.25)
    };
    let star_ok = |pts: &[P], v: usize| -> bool {
        star[v].iter().all(|&ti| {
            let t = tets[ti as usize];
            let mut y = t.map(|u| pts[u as usize]);
            if orient[ti as usize] < 0.0 {
                y.swap(0, 1);
            }
            let sj = tavr_mesh::quality::tet_scaled_jacobian(&y);
            sj > sj_floor && sj < 1e29
        })
    };
    let mut moves = 0;
    for _ in 0..6 {
        let hits: Vec<usize> = (0..tets.len())
            .filter(|&i| inside(centroid(points, &tets[i])))
            .collect();
        if hits.is_empty() {
            return (moves, 0);
        }
        let mut progress = false;
        for &i in &hits {
            let t = tets[i];
            if !inside(centroid(points, &t)) {
                continue; // freed by an earlier move
            }
            'node: for &v in &t {
                let v = v as usize;
                if fixed.get(v).copied().unwrap_or(true) {
                    continue;
                }
                let x0 = points[v];
                let Some((q, n)) = outward(x0) else {
                    continue;
                };
                let base = if inside(x0) { q } else { x0 };
                let mut d = 0.05;
                while d <= max_push + 1e-9 {
                    points[v] = add(base, scale(n, d));
                    if !inside(points[v]) && !inside(centroid(points, &t)) && star_ok(points, v) {
                        moves += 1;
                        progress = true;
                        break 'node;
                    }
                    d *= 2.0;
                }
                points[v] = x0;
            }
        }
        if !progress {
            break;
        }
    }
    let left = (0..tets.len())
        .filter(|&i| inside(centroid(points, &tets[i])))
        .count();
    (moves, left)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn min_sj(p: &[P], tets: &[[u32; 4]]) -> f64 {
        tets.iter()
            .map(|t| abs_scaled_jacobian(t.map(|v| p[v as usize])))
            .fold(f64::INFINITY, f64::min)
    }

    /// Boundary faces (count 1) of a tet set, as sorted keys.
    fn boundary(tets: &[[u32; 4]]) -> HashMap<[u32; 3], u32> {
        let mut m = HashMap::new();
        for t in tets {
            for k in 0..4 {
                *m.entry(face_key(t, k)).or_insert(0) += 1;
            }
        }
        m.retain(|_, c| *c == 1);
        m
    }

    /// Closed 2-manifold: every boundary edge in exactly two boundary faces.
    fn manifold(tets: &[[u32; 4]]) -> bool {
        let mut e: HashMap<(u32, u32), u32> = HashMap::new();
        for f in boundary(tets).keys() {
            for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[0], f[2])] {
                *e.entry(edge_key(a, b)).or_insert(0) += 1;
            }
        }
        e.values().all(|&c| c == 2)
    }

    /// A flat square pyramid apex nearly in the base plane: the square's two triangles plus
    /// the flat tet between them and their flipped diagonal sit on top of a good tet pair.
    fn roof_case() -> (Vec<P>, Vec<[u32; 4]>) {
        // Square a b c d in z = 0 (slightly bent along the diagonal b–d: a and c are raised),
        // apex e below.
        let pts = vec![
            [0.0, 0.0, 0.02], // 0 a
            [1.0, 0.0, 0.0],  // 1 b
            [1.0, 1.0, 0.02], // 2 c
            [0.0, 1.0, 0.0],  // 3 d
            [0.5, 0.5, -0.8], // 4 e
        ];
        // Upper surface triangulated along a–c: triangles (a, b, c) and (a, c, d); the solid
        // below is split along b–d: tets (a, b, d, e), (b, c, d, e) and the sliver
        // (a, b, c, d) between the two diagonals.
        let tets = vec![[0, 1, 3, 4], [1, 2, 3, 4], [0, 1, 2, 3]];
        (pts, tets)
    }

    #[test]
    fn flat_roof_sliver_is_flipped_away() {
        let (pts, mut tets) = roof_case();
        let sliver = abs_scaled_jacobian([pts[0], pts[1], pts[2], pts[3]]);
        assert!(sliver < 0.05, "{sliver}");
        assert!(manifold(&tets));
        let v0: f64 = tets
            .iter()
            .map(|t| {
                tet_volume(
                    pts[t[0] as usize],
                    pts[t[1] as usize],
                    pts[t[2] as usize],
                    pts[t[3] as usize],
                )
                .abs()
            })
            .sum();
        let rep = remove_boundary_slivers(&pts, &mut tets, &[false; 5], 0.1);
        assert_eq!(rep.flipped, 1, "{rep:?}");
        assert_eq!(tets.len(), 2);
        assert!(manifold(&tets));
        assert!(rep.removed_volume_mm3 < 0.05 * v0, "{rep:?}");
        assert!(rep.max_surface_shift_mm <= 0.05, "{rep:?}");
        assert!(min_sj(&pts, &tets) > 0.1);
        assert_eq!(rep.remaining_by_boundary_faces, [0; 5]);
    }

    #[test]
    fn cap_over_protected_node_is_kept() {
        // Tet (0, 1, 2, 3) on top of the good tet (0, 1, 2, 4): node 3 almost in the plane of
        // 0 1 2, a cap with three boundary faces.
        let pts = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.5, 0.9, 0.0],
            [0.5, 0.3, 0.01],
            [0.5, 0.3, -0.8],
        ];
        let mut tets = vec![[0, 1, 2, 3], [0, 1, 2, 4]];
        let mut protected = vec![false; 5];
        protected[3] = true;
        let rep = remove_boundary_slivers(&pts, &mut tets, &protected, 0.1);
        assert_eq!(rep.capped, 0);
        assert_eq!(tets.len(), 2);
        assert_eq!(rep.remaining_by_boundary_faces[3], 1);
        let rep = remove_boundary_slivers(&pts, &mut tets, &[false; 5], 0.1);
        assert_eq!(rep.capped, 1, "{rep:?}");
        assert_eq!(tets, vec![[0, 1, 2, 4]]);
        assert!(manifold(&tets));
    }

    #[test]
    fn lone_sliver_is_reported_not_removed() {
        // A lone flat tet: all four faces are boundary faces, and deleting it would delete
        // the whole piece, so it stays (and is reported).
        let pts = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.01],
            [0.0, 1.0, 0.0],
        ];
        let mut tets = vec![[0, 1, 2, 3]];
        let rep = remove_boundary_slivers(&pts, &mut tets, &[false; 4], 0.1);
        assert_eq!(tets.len(), 1);
        assert_eq!(rep.remaining_by_boundary_faces[4], 1);
    }

    #[test]
    fn interior_node_near_a_face_is_moved_inside() {
        // A regular tet split at an interior node that sits almost on one face: the three tets
        // on that face are slivers until the node moves back towards the centre.
        let pts0 = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.5, 0.866, 0.0],
            [0.5, 0.289, 0.816],
            [0.5, 0.289, 0.01], // interior node just above face 0 1 2
        ];
        let mut pts = pts0.clone();
        let tets = vec![[0, 1, 2, 4], [0, 1, 4, 3], [1, 2, 4, 3], [2, 0, 4, 3]];
        let min_sj = |p: &[P]| min_sj(p, &tets);
        assert!(min_sj(&pts) < 0.05);
        let faces: Vec<[u32; 3]> = vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]];
        let reference = crate::bvh::Bvh::new(pts0[..4].to_vec(), faces);
        let mut freedom = vec![NodeFreedom::Fixed; 5];
        freedom[4] = NodeFreedom::Interior;
        let moves = optimise_nodes(&mut pts, &tets, &freedom, &reference, 0.3, 10);
        assert!(moves > 0);
        assert!(min_sj(&pts) > 0.3, "{}", min_sj(&pts));
        assert_eq!(&pts[..4], &pts0[..4], "fixed nodes stay");
    }

    #[test]
    fn surface_node_slides_on_the_surface() {
        // Flat slab top z = 1 with a surface node crowded against a fixed neighbour: it
        // slides in the plane (z stays 1) and the worst tet improves.
        let pts0 = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.95, 0.02, 1.0], // surface node on z = 1, next to node 5
            [1.0, 0.0, 1.0],
        ];
        let mut pts = pts0.clone();
        let tets = vec![[0, 1, 2, 4], [0, 2, 3, 4], [0, 1, 4, 5]];
        let q = |p: &[P]| min_sj(p, &tets);
        let before = q(&pts);
        let top = crate::bvh::Bvh::new(
            vec![[-5.0, -5.0, 1.0], [5.0, -5.0, 1.0], [0.0, 5.0, 1.0]],
            vec![[0, 1, 2]],
        );
        let mut freedom = vec![NodeFreedom::Fixed; 6];
        freedom[4] = NodeFreedom::Surface;
        optimise_nodes(&mut pts, &tets, &freedom, &top, 0.5, 10);
        assert!((pts[4][2] - 1.0).abs() < 1e-12, "{:?}", pts[4]);
        assert!(q(&pts) > before + 0.05, "{before} -> {}", q(&pts));
    }

    #[test]
    fn tet_poking_into_a_half_space_is_pushed_out() {
        // The "other body" is z < 0. A tet with a fixed base at z = 0.05 and a free apex at
        // z = -0.6 has its centroid inside; the apex is pushed to z > 0 and nothing inverts.
        let mut pts = vec![
            [0.0, 0.0, 0.05],
            [1.0, 0.0, 0.05],
            [0.5, 0.9, 0.05],
            [0.5, 0.3, -0.6],
            [0.5, 0.3, 0.9], // a second tet on top shares the base
        ];
        let tets = vec![[0, 1, 2, 3], [0, 2, 1, 4]];
        let fixed = [true, true, true, false, false];
        let inside = |p: P| p[2] < 0.0;
        let outward = |p: P| Some(([p[0], p[1], 0.0], [0.0, 0.0, 1.0]));
        // The apex cannot cross the base plane without inverting its tet: nothing moves.
        let (m, left) = push_out_of(&mut pts, &tets, &fixed, inside, outward, 0.4, 0.0);
        assert_eq!((m, left), (0, 1));
        // With a base below the apex's exit point it works.
        for p in &mut pts[..3] {
            p[2] = 0.6;
        }
        pts[4][2] = 1.5;
        pts[3][2] = -2.5; // centroid z = (3 * 0.6 - 2.5) / 4 < 0
        let tets = vec![[0, 2, 1, 3], [0, 1, 2, 4]];
        let (m, left) = push_out_of(&mut pts, &tets, &fixed, inside, outward, 0.4, 0.0);
        assert!(m >= 1 && left == 0, "{m} {left} {:?}", pts[3]);
        assert!(pts[3][2] > 0.0 && pts[3][2] < 0.6);
        assert!(min_sj(&pts, &tets) > 0.0);
    }
}
