//! Surface clean-up: Taubin smoothing and isotropic remeshing (Botsch & Kobbelt 2004: edge
//! splits and collapses towards a target length, flips, tangential relaxation, projection back
//! onto a reference surface), all keeping a closed 2-manifold closed and manifold. Vertices
//! flagged `fixed` never move and are never removed. Hand-written: no maintained Rust crate
//! offers isotropic remeshing with fixed vertices (meshopt and friends only simplify).
//!
//! Flips maximise the smallest angle of the two triangles (the local Delaunay criterion)
//! rather than equalising valences: the surface goes to TetGen with `Y`, so its smallest
//! triangle angles bound the quality of the boundary tets.

use crate::bvh::Bvh;
use crate::geom::{P, add, dist, dot, normalize, scale, sub, tri_normal, vertex_normals};

/// A triangle surface under edit.
#[derive(Debug, Clone)]
pub struct Surface {
    pub points: Vec<P>,
    pub tris: Vec<[u32; 3]>,
}

fn neighbours(tris: &[[u32; 3]], n: usize) -> Vec<Vec<u32>> {
    let mut nb = vec![Vec::new(); n];
    for t in tris {
        for k in 0..3 {
            nb[t[k] as usize].push(t[(k + 1) % 3]);
            nb[t[k] as usize].push(t[(k + 2) % 3]);
        }
    }
    for v in &mut nb {
        v.sort_unstable();
        v.dedup();
    }
    nb
}

/// Taubin λ|μ smoothing (no shrinkage to first order), `iters` pairs of steps.
pub fn taubin(s: &mut Surface, iters: usize, fixed: &[bool]) {
    let nb = neighbours(&s.tris, s.points.len());
    let (lambda, mu) = (0.5, -0.53);
    for _ in 0..iters {
        for f in [lambda, mu] {
            let new: Vec<P> = (0..s.points.len())
                .map(|i| {
                    if fixed.get(i).copied().unwrap_or(false) || nb[i].is_empty() {
                        return s.points[i];
                    }
                    let mut c = [0.0; 3];
                    for &j in &nb[i] {
                        c = add(c, s.points[j as usize]);
                    }
                    let c = scale(c, 1.0 / nb[i].len() as f64);
                    add(s.points[i], scale(sub(c, s.points[i]), f))
                })
                .collect();
            s.points = new;
        }
    }
}

struct Editor<'a> {
    p: Vec<P>,
    /// Input vertex each vertex came from (`u32::MAX` for split vertices).
    origin: Vec<u32>,
    t: Vec<[u32; 3]>,
    alive: Vec<bool>,
    vt: Vec<Vec<u32>>,
    fixed: &'a [bool],
}

impl<'a> Editor<'a> {
    fn new(s: &Surface, fixed: &'a [bool]) -> Editor<'a> {
        let mut vt = vec![Vec::new(); s.points.len()];
        for (i, t) in s.tris.iter().enumerate() {
            for &v in t {
                vt[v as usize].push(i as u32);
            }
        }
        Editor {
            p: s.points.clone(),
            origin: (0..s.points.len() as u32).collect(),
            t: s.tris.clone(),
            alive: vec![true; s.tris.len()],
            vt,
            fixed,
        }
    }

    fn tris_of(&self, v: u32) -> impl Iterator<Item = u32> + '_ {
        self.vt[v as usize]
            .iter()
            .copied()
            .filter(|&t| self.alive[t as usize])
    }
    fn nbrs(&self, v: u32) -> Vec<u32> {
        let mut n: Vec<u32> = self
            .tris_of(v)
            .flat_map(|t| self.t[t as usize])
            .filter(|&x| x != v)
            .collect();
        n.sort_unstable();
        n.dedup();
        n
    }
    fn edge_tris(&self, a: u32, b: u32) -> Vec<u32> {
        self.tris_of(a)
            .filter(|&t| self.t[t as usize].contains(&b))
            .collect()
    }
    fn is_fixed(&self, v: u32) -> bool {
        self.fixed.get(v as usize).copied().unwrap_or(false)
    }
    fn normal(&self, t: &[u32; 3]) -> P {
        tri_normal(
            self.p[t[0] as usize],
            self.p[t[1] as usize],
            self.p[t[2] as usize],
        )
    }

    /// Collapses edge (a, b): onto its midpoint, or onto the fixed end if one is fixed.
    fn try_collapse(&mut self, a: u32, b: u32, high: f64) -> bool {
        let (a, b, m) = match (self.is_fixed(a), self.is_fixed(b)) {
            (true, true) => return false,
            (true, false) => (a, b, self.p[a as usize]),
            (false, true) => (b, a, self.p[b as usize]),
            (false, false) => (
                a,
                b,
                scale(add(self.p[a as usize], self.p[b as usize]), 0.5),
            ),
        };
        let et = self.edge_tris(a, b);
        if et.len() != 2 {
            return false;
        }
        let na = self.nbrs(a);
        let nb = self.nbrs(b);
        let common: Vec<u32> = na
            .iter()
            .copied()
            .filter(|x| nb.binary_search(x).is_ok())
            .collect();
        if common.len() != 2 {
            return false; // link condition
        }
        if common.iter().any(|&c| self.nbrs(c).len() <= 3) || na.len() + nb.len() < 8 {
            return false;
        }
        for &v in na.iter().chain(nb.iter()) {
            if v != a && v != b && dist(m, self.p[v as usize]) > high {
                return false;
            }
        }
        for v in [a, b] {
            for t in self.tris_of(v).collect::<Vec<_>>() {
                if et.contains(&t) {
                    continue;
                }
                let old = self.t[t as usize];
                let n0 = normalize(self.normal(&old));
                let pts = old.map(|x| {
                    if x == a || x == b {
                        m
                    } else {
                        self.p[x as usize]
                    }
                });
                let n1 = tri_normal(pts[0], pts[1], pts[2]);
                let l = crate::geom::norm(n1);
                if l < 1e-12 || dot(n0, scale(n1, 1.0 / l)) < 0.5 || min_angle(pts) < 0.1 {
                    return false;
                }
            }
        }
        self.p[a as usize] = m;
        for &t in &et {
            self.alive[t as usize] = false;
        }
        let bt: Vec<u32> = self.tris_of(b).collect();
        for t in bt {
            for x in &mut self.t[t as usize] {
                if *x == b {
                    *x = a;
                }
            }
            self.vt[a as usize].push(t);
        }
        self.vt[b as usize].clear();
        true
    }

    /// Splits edge (a, b) at its midpoint (a new free vertex).
    fn split(&mut self, a: u32, b: u32) -> bool {
        let mid = scale(add(self.p[a as usize], self.p[b as usize]), 0.5);
        self.split_at(a, b, mid).is_some()
    }

    /// Splits triangle `t` into three at `x` (inside it); returns the new vertex.
    fn split_tri(&mut self, t: u32, x: P) -> u32 {
        let [a, b, c] = self.t[t as usize];
        let m = self.p.len() as u32;
        self.p.push(x);
        self.vt.push(Vec::new());
        self.origin.push(u32::MAX);
        self.t[t as usize] = [a, b, m];
        let t2 = self.t.len() as u32;
        self.t.push([b, c, m]);
        let t3 = t2 + 1;
        self.t.push([c, a, m]);
        self.alive.push(true);
        self.alive.push(true);
        self.vt[a as usize].push(t3);
        self.vt[b as usize].push(t2);
        self.vt[c as usize].retain(|&x| x != t);
        self.vt[c as usize].extend([t2, t3]);
        self.vt[m as usize].extend([t, t2, t3]);
        m
    }

    /// Splits edge (a, b) at `x` (on it); returns the new vertex.
    fn split_at(&mut self, a: u32, b: u32, x: P) -> Option<u32> {
        let et = self.edge_tris(a, b);
        if et.len() != 2 {
            return None;
        }
        let m = self.p.len() as u32;
        self.p.push(x);
        self.vt.push(Vec::new());
        self.origin.push(u32::MAX);
        for t in et {
            let tri = self.t[t as usize];
            // Rotate so the triangle reads (u, v, w) with edge u→v being {a, b}.
            let k = (0..3)
                .find(|&k| {
                    let (u, v) = (tri[k], tri[(k + 1) % 3]);
                    (u == a && v == b) || (u == b && v == a)
                })
                .unwrap_or(0);
            let (u, v, w) = (tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]);
            self.t[t as usize] = [u, m, w];
            let nt = self.t.len() as u32;
            self.t.push([m, v, w]);
            self.alive.push(true);
            self.vt[v as usize].retain(|&x| x != t);
            self.vt[v as usize].push(nt);
            self.vt[w as usize].push(nt);
            self.vt[m as usize].push(t);
            self.vt[m as usize].push(nt);
        }
        Some(m)
    }

    /// Moves `v` to `x` and drags the untagged vertices within `2 |x − v|` (through surface
    /// edges) along by `(1 − d / r)` of the same displacement, so a long snap bends the
    /// surface instead of folding one triangle. Reverted when any incident triangle of a moved
    /// vertex would turn by more than 60° or get a corner below `min_ang`.
    fn soft_move(&mut self, v: u32, x: P, tag: &[Option<u32>], min_ang: f64) -> bool {
        let disp = sub(x, self.p[v as usize]);
        let r = 2.0 * crate::geom::norm(disp);
        let o = self.p[v as usize];
        let mut moved: Vec<(u32, P)> = vec![(v, o)];
        let mut seen = std::collections::HashSet::from([v]);
        let mut stack = vec![v];
        while let Some(u) = stack.pop() {
            for w in self.nbrs(u) {
                if !seen.insert(w) || tag.get(w as usize).copied().flatten().is_some() {
                    continue;
                }
                let d = dist(self.p[w as usize], o);
                if d < r {
                    moved.push((w, self.p[w as usize]));
                    stack.push(w);
                }
            }
        }
        let before: Vec<(u32, P)> = moved
            .iter()
            .flat_map(|&(u, _)| self.tris_of(u).collect::<Vec<_>>())
            .map(|t| (t, normalize(self.normal(&self.t[t as usize]))))
            .collect();
        for &(u, p0) in &moved {
            let w = if u == v { 1.0 } else { 1.0 - dist(p0, o) / r };
            self.p[u as usize] = add(p0, scale(disp, w));
        }
        let ok = before.iter().all(|&(t, n0)| {
            let tri = self.t[t as usize];
            let q = tri.map(|u| self.p[u as usize]);
            dot(n0, normalize(tri_normal(q[0], q[1], q[2]))) > 0.5 && min_angle(q) > min_ang
        });
        if !ok {
            for &(u, p0) in &moved {
                self.p[u as usize] = p0;
            }
        }
        ok
    }

    fn live(&self) -> (Vec<[u32; 3]>, Vec<u32>) {
        let idx: Vec<u32> = (0..self.t.len() as u32)
            .filter(|&t| self.alive[t as usize])
            .collect();
        (idx.iter().map(|&t| self.t[t as usize]).collect(), idx)
    }

    fn try_flip(&mut self, a: u32, b: u32) -> bool {
        let et = self.edge_tris(a, b);
        if et.len() != 2 {
            return false;
        }
        // t1 has the directed edge a→b, t2 has b→a.
        let dir = |t: &[u32; 3], u: u32, v: u32| (0..3).any(|k| t[k] == u && t[(k + 1) % 3] == v);
        let (t1, t2) = if dir(&self.t[et[0] as usize], a, b) {
            (et[0], et[1])
        } else {
            (et[1], et[0])
        };
        if !dir(&self.t[t1 as usize], a, b) || !dir(&self.t[t2 as usize], b, a) {
            return false;
        }
        let c = self.t[t1 as usize]
            .iter()
            .copied()
            .find(|&x| x != a && x != b);
        let d = self.t[t2 as usize]
            .iter()
            .copied()
            .find(|&x| x != a && x != b);
        let (Some(c), Some(d)) = (c, d) else {
            return false;
        };
        if c == d || self.nbrs(c).contains(&d) {
            return false;
        }
        if self.nbrs(a).len() <= 3 || self.nbrs(b).len() <= 3 {
            return false;
        }
        let p = |v: u32| self.p[v as usize];
        let before = min_angle([p(a), p(b), p(c)]).min(min_angle([p(b), p(a), p(d)]));
        let after = min_angle([p(a), p(d), p(c)]).min(min_angle([p(d), p(b), p(c)]));
        if after <= before + 1e-3 {
            return false;
        }
        let new1 = [a, d, c];
        let new2 = [d, b, c];
        let n_old = normalize(add(
            normalize(self.normal(&self.t[t1 as usize])),
            normalize(self.normal(&self.t[t2 as usize])),
        ));
        for nt in [new1, new2] {
            let n = self.normal(&nt);
            let l = crate::geom::norm(n);
            if l < 1e-12 || dot(n_old, scale(n, 1.0 / l)) < 0.7 {
                return false;
            }
        }
        self.t[t1 as usize] = new1;
        self.t[t2 as usize] = new2;
        // a loses t2, b loses t1, c gains t1..., d gains t1: fix the vertex lists.
        self.vt[a as usize].retain(|&t| t != t2);
        self.vt[b as usize].retain(|&t| t != t1);
        self.vt[c as usize].push(t1);
        self.vt[c as usize].push(t2);
        self.vt[d as usize].push(t1);
        self.vt[d as usize].push(t2);
        for v in [c, d] {
            self.vt[v as usize].sort_unstable();
            self.vt[v as usize].dedup();
        }
        true
    }

    fn edges(&self) -> Vec<(u32, u32)> {
        let mut e: Vec<(u32, u32)> = Vec::new();
        for (i, t) in self.t.iter().enumerate() {
            if !self.alive[i] {
                continue;
            }
            for k in 0..3 {
                let (u, v) = (t[k], t[(k + 1) % 3]);
                if u < v {
                    e.push((u, v));
                }
            }
        }
        e
    }
}

/// Isotropic remeshing towards edge length `target`, `iters` rounds of splits (> 4/3 target),
/// collapses (< 4/5 target), angle-improving flips and tangential relaxation. Free vertices are
/// projected back onto `reference` (when given) after each relaxation; `fixed` vertices keep
/// their position and survive. Returns the compacted surface and, per output vertex, the input
/// vertex it came from (`u32::MAX` for vertices made by splits).
pub fn remesh(
    s: &Surface,
    target: f64,
    iters: usize,
    fixed: &[bool],
    reference: Option<&Bvh>,
) -> (Surface, Vec<u32>) {
    let mut fixed = fixed.to_vec();
    fixed.resize(s.points.len(), false);
    let mut ed = Editor::new(s, &fixed);
    let (low, high) = (0.8 * target, 4.0 / 3.0 * target);
    for _ in 0..iters {
        // Splits, longest first.
        let mut e: Vec<(f64, u32, u32)> = ed
            .edges()
            .into_iter()
            .map(|(a, b)| (dist(ed.p[a as usize], ed.p[b as usize]), a, b))
            .filter(|x| x.0 > high)
            .collect();
        e.sort_by(|x, y| y.0.total_cmp(&x.0));
        for (_, a, b) in e {
            ed.split(a, b);
        }
        // Collapses, shortest first.
        let mut e: Vec<(f64, u32, u32)> = ed
            .edges()
            .into_iter()
            .map(|(a, b)| (dist(ed.p[a as usize], ed.p[b as usize]), a, b))
            .filter(|x| x.0 < low)
            .collect();
        e.sort_by(|x, y| x.0.total_cmp(&y.0));
        for (_, a, b) in e {
            if ed.vt[a as usize].is_empty() || ed.vt[b as usize].is_empty() {
                continue;
            }
            if dist(ed.p[a as usize], ed.p[b as usize]) >= low {
                continue;
            }
            ed.try_collapse(a, b, high);
        }
        flip_all(&mut ed);
        relax(&mut ed, reference);
    }
    flip_all(&mut ed);
    let keep = ed.origin.clone();
    let out = compact(
        &ed.p,
        ed.t.iter()
            .zip(&ed.alive)
            .filter(|(_, a)| **a)
            .map(|(t, _)| *t),
    );
    let origin = out.1.iter().map(|&v| keep[v as usize]).collect();
    (out.0, origin)
}

/// Makes each target point a vertex of the surface: the closest surface point (within `max_d`,
/// and only where `accept(target index, triangle normal)` agrees) becomes a vertex — an
/// existing free vertex when one is near, else a new one splitting the edge or triangle — that
/// is then moved onto the target, unless the move would fold a triangle or give it a corner
/// below 3°. Targets are taken nearest first; each vertex takes at most one target. Then
/// angle-improving flips. Returns the surface and, per vertex, the index of the target it now
/// sits on.
pub fn insert_targets(
    s: &Surface,
    targets: &[P],
    max_d: f64,
    accept: impl Fn(usize, P, P) -> bool,
) -> (Surface, Vec<Option<u32>>) {
    let mut tag: Vec<Option<u32>> = vec![None; s.points.len()];
    let none: Vec<bool> = Vec::new();
    let mut ed = Editor::new(s, &none);
    let mut pending: Vec<usize> = (0..targets.len()).collect();
    for _round in 0..6 {
        if pending.is_empty() {
            break;
        }
        let (live, idx) = ed.live();
        let bvh = Bvh::new(ed.p.clone(), live);
        let mut found: Vec<(f64, usize, u32, P)> = pending
            .iter()
            .filter_map(|&k| {
                let (t, q, d) = bvh.closest(targets[k], max_d)?;
                let tri = ed.t[idx[t as usize] as usize];
                let n = normalize(ed.normal(&tri));
                (d < max_d && accept(k, n, q)).then_some((d, k, idx[t as usize], q))
            })
            .collect();
        found.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut touched = vec![false; ed.t.len()];
        let mut next = Vec::new();
        for (_, k, t, q) in found {
            if touched.get(t as usize).copied().unwrap_or(true) || !ed.alive[t as usize] {
                next.push(k);
                continue;
            }
            let tri = ed.t[t as usize];
            let x = tri.map(|v| ed.p[v as usize]);
            let scale_len = (dist(x[0], x[1]) + dist(x[1], x[2]) + dist(x[2], x[0])) / 3.0;
            let bary = barycentric(q, x);
            let (near_k, near_d) = (0..3)
                .map(|i| (i, dist(q, x[i])))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap_or((0, f64::INFINITY));
            let v = if near_d < 0.3 * scale_len {
                let v = tri[near_k];
                if (v as usize) < tag.len() && tag[v as usize].is_some() {
                    continue;
                }
                v
            } else if let Some(i) = (0..3).find(|&i| bary[i] < 0.15) {
                let (a, b) = (tri[(i + 1) % 3], tri[(i + 2) % 3]);
                let (pa, pb) = (ed.p[a as usize], ed.p[b as usize]);
                let e = sub(pb, pa);
                let u = (dot(sub(q, pa), e) / dot(e, e).max(1e-300)).clamp(0.2, 0.8);
                match ed.split_at(a, b, add(pa, scale(e, u))) {
                    Some(m) => m,
                    None => continue,
                }
            } else {
                ed.split_tri(t, q)
            };
            tag.resize(ed.p.len(), None);
            for tt in ed.tris_of(v).collect::<Vec<_>>() {
                if let Some(x) = touched.get_mut(tt as usize) {
                    *x = true;
                }
            }
            touched.resize(ed.t.len(), true);
            if ed.soft_move(v, targets[k], &tag, 3f64.to_radians()) {
                tag[v as usize] = Some(k as u32);
            }
        }
        pending = next;
    }
    tag.resize(ed.p.len(), None);
    let fixed: Vec<bool> = tag.iter().map(|t| t.is_some()).collect();
    ed.fixed = &fixed;
    flip_all(&mut ed);
    let (out, from) = compact(
        &ed.p,
        ed.t.iter()
            .zip(&ed.alive)
            .filter(|(_, a)| **a)
            .map(|(t, _)| *t),
    );
    let tags = from.iter().map(|&v| tag[v as usize]).collect();
    (out, tags)
}

/// Barycentric coordinates of `q` (in or near the plane) in triangle `x`.
fn barycentric(q: P, x: [P; 3]) -> [f64; 3] {
    let n = tri_normal(x[0], x[1], x[2]);
    let nn = dot(n, n).max(1e-300);
    let w = |a: P, b: P| dot(tri_normal(a, b, q), n) / nn;
    [w(x[1], x[2]), w(x[2], x[0]), w(x[0], x[1])]
}

/// Angle-improving flips until none applies (at most 5 sweeps).
fn flip_all(ed: &mut Editor<'_>) {
    for _ in 0..5 {
        let mut any = false;
        for (a, b) in ed.edges() {
            any |= ed.try_flip(a, b);
        }
        if !any {
            break;
        }
    }
}

/// Tangential relaxation of the free vertices (half a step to the neighbour centroid, normal
/// component removed), then projection onto `reference`. A move that would flip or squash an
/// incident triangle is skipped.
fn relax(ed: &mut Editor<'_>, reference: Option<&Bvh>) {
    let live: Vec<[u32; 3]> =
        ed.t.iter()
            .zip(&ed.alive)
            .filter(|(_, a)| **a)
            .map(|(t, _)| *t)
            .collect();
    let nrm = vertex_normals(&ed.p, &live);
    let nb = neighbours(&live, ed.p.len());
    let newp: Vec<P> = (0..ed.p.len())
        .map(|i| {
            if nb[i].is_empty() || ed.is_fixed(i as u32) {
                return ed.p[i];
            }
            let mut c = [0.0; 3];
            for &j in &nb[i] {
                c = add(c, ed.p[j as usize]);
            }
            let d = sub(scale(c, 1.0 / nb[i].len() as f64), ed.p[i]);
            let d = sub(d, scale(nrm[i], dot(d, nrm[i])));
            let mut x = add(ed.p[i], scale(d, 0.5));
            if let Some((_, q, _)) = reference.and_then(|r| r.closest(x, 1.0)) {
                x = q;
            }
            x
        })
        .collect();
    #[allow(clippy::needless_range_loop)] // i is the node id, also compared inside the closure
    for i in 0..ed.p.len() {
        if newp[i] == ed.p[i] {
            continue;
        }
        let ok = ed.tris_of(i as u32).all(|t| {
            let tri = ed.t[t as usize];
            let n0 = normalize(ed.normal(&tri));
            let q = tri.map(|v| {
                if v as usize == i {
                    newp[i]
                } else {
                    ed.p[v as usize]
                }
            });
            let n1 = normalize(tri_normal(q[0], q[1], q[2]));
            dot(n0, n1) > 0.5 && min_angle(q) > 0.05
        });
        if ok {
            ed.p[i] = newp[i];
        }
    }
}

/// Smallest corner angle of a triangle (radians; 0 when degenerate).
pub fn min_angle(t: [P; 3]) -> f64 {
    let mut m = std::f64::consts::PI;
    for k in 0..3 {
        let u = sub(t[(k + 1) % 3], t[k]);
        let v = sub(t[(k + 2) % 3], t[k]);
        let l = crate::geom::norm(u) * crate::geom::norm(v);
        if l < 1e-300 {
            return 0.0;
        }
        m = m.min((dot(u, v) / l).clamp(-1.0, 1.0).acos());
    }
    m
}

/// Drops unused points and renumbers; also returns, per kept point, its input index.
pub fn compact(points: &[P], tris: impl Iterator<Item = [u32; 3]>) -> (Surface, Vec<u32>) {
    let tris: Vec<[u32; 3]> = tris.collect();
    let mut map = vec![u32::MAX; points.len()];
    let mut out = Vec::new();
    let mut from = Vec::new();
    let tris = tris
        .into_iter()
        .map(|t| {
            t.map(|v| {
                if map[v as usize] == u32::MAX {
                    map[v as usize] = out.len() as u32;
                    out.push(points[v as usize]);
                    from.push(v);
                }
                map[v as usize]
            })
        })
        .collect();
    (Surface { points: out, tris }, from)
}

/// Triangle-connected pieces: label per triangle, and the count.
pub fn pieces(s: &Surface) -> (Vec<u32>, usize) {
    let n = s.points.len();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(p: &mut [u32], mut x: u32) -> u32 {
        while p[x as usize] != x {
            p[x as usize] = p[p[x as usize] as usize];
            x = p[x as usize];
        }
        x
    }
    for t in &s.tris {
        for k in 1..3 {
            let (a, b) = (find(&mut parent, t[0]), find(&mut parent, t[k]));
            if a != b {
                parent[a as usize] = b;
            }
        }
    }
    let mut label = vec![u32::MAX; n];
    let mut count = 0;
    let tl = s
        .tris
        .iter()
        .map(|t| {
            let r = find(&mut parent, t[0]) as usize;
            if label[r] == u32::MAX {
                label[r] = count;
                count += 1;
            }
            label[r]
        })
        .collect();
    (tl, count as usize)
}
