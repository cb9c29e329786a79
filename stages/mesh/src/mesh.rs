//! The volumetric mesh model: nodes, typed elements, components, element and node sets.
//!
//! # Frames
//! Node coordinates are RAS millimetres (NIfTI scanner frame) wherever a mesh crosses a stage
//! boundary. (The template may also be expressed in crop-voxel units inside a stage.)
//!
//! # Ids
//! Node and element *indices* are 0-based positions in [`Mesh::nodes`] and [`Mesh::elements`].
//! External *ids* (Abaqus) are kept in [`Mesh::node_ids`] / [`Mesh::element_ids`] so a deck read
//! and written again keeps its numbering; a mesh built in code uses `index + 1`.

use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};

use crate::element::{Element, ElementKind, FaceNodes};

/// What a component is, which decides the surface its losses and quality checks use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ComponentKind {
    /// Thin-walled layered hex part (aortic wall, leaflets): its *base surface* is the bottom
    /// face (Abaqus S1, nodes 1–4) of its hexes, and its thickness direction runs bottom→top.
    Thin,
    /// Bulk part (LV myocardium): its outer surface is used.
    Bulk,
}

/// A named component: one element set with a kind. Every element belongs to exactly one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Component {
    pub name: String,
    pub kind: ComponentKind,
}

/// A volumetric mesh.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Mesh {
    /// Node coordinates (f64, RAS mm).
    pub nodes: Vec<[f64; 3]>,
    /// External node ids, parallel to `nodes`.
    pub node_ids: Vec<u64>,
    /// Elements.
    pub elements: Vec<Element>,
    /// External element ids, parallel to `elements`.
    pub element_ids: Vec<u64>,
    /// Component index of each element, parallel to `elements`.
    pub element_component: Vec<u16>,
    /// Components (element sets that partition the mesh).
    pub components: Vec<Component>,
    /// Extra element sets (element indices), beyond the components.
    pub element_sets: BTreeMap<String, Vec<u32>>,
    /// Node sets (node indices).
    pub node_sets: BTreeMap<String, Vec<u32>>,
}

impl Mesh {
    /// An empty mesh.
    pub fn new() -> Mesh {
        Mesh::default()
    }

    /// Appends a node with id `index + 1`; returns its index.
    pub fn add_node(&mut self, x: [f64; 3]) -> u32 {
        let i = self.nodes.len();
        self.nodes.push(x);
        self.node_ids.push(i as u64 + 1);
        i as u32
    }

    /// Adds a component; returns its index.
    pub fn add_component(&mut self, name: &str, kind: ComponentKind) -> u16 {
        self.components.push(Component {
            name: name.to_string(),
            kind,
        });
        (self.components.len() - 1) as u16
    }

    /// Appends an element of component `comp` with id `index + 1`; returns its index.
    pub fn add_element(&mut self, comp: u16, e: Element) -> u32 {
        let i = self.elements.len();
        self.elements.push(e);
        self.element_ids.push(i as u64 + 1);
        self.element_component.push(comp);
        i as u32
    }

    /// Index of the component called `name` (case-insensitive, as Abaqus names are).
    pub fn component_index(&self, name: &str) -> Option<u16> {
        self.components
            .iter()
            .position(|c| c.name.eq_ignore_ascii_case(name))
            .map(|i| i as u16)
    }

    /// Element indices of component `comp`.
    pub fn component_elements(&self, comp: u16) -> impl Iterator<Item = u32> + '_ {
        self.element_component
            .iter()
            .enumerate()
            .filter(move |(_, c)| **c == comp)
            .map(|(i, _)| i as u32)
    }

    /// Sorted, unique node indices used by component `comp`.
    pub fn component_nodes(&self, comp: u16) -> Vec<u32> {
        let mut v: Vec<u32> = self
            .component_elements(comp)
            .flat_map(|e| self.elements[e as usize].nodes().to_vec())
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Checks internal consistency: parallel arrays, node indices in range, component indices
    /// valid, set members in range. Returns a description of the first problem.
    pub fn check(&self) -> Result<(), String> {
        let nn = self.nodes.len();
        let ne = self.elements.len();
        if self.node_ids.len() != nn {
            return Err(format!("{} node ids for {nn} nodes", self.node_ids.len()));
        }
        if self.element_ids.len() != ne || self.element_component.len() != ne {
            return Err(format!("element arrays disagree: {ne} elements"));
        }
        for (i, e) in self.elements.iter().enumerate() {
            if let Some(&n) = e.nodes().iter().find(|&&n| n as usize >= nn) {
                return Err(format!(
                    "element {} refers to node index {n} of {nn}",
                    self.element_ids[i]
                ));
            }
            if self.element_component[i] as usize >= self.components.len() {
                return Err(format!("element {} has no component", self.element_ids[i]));
            }
        }
        for (name, s) in &self.element_sets {
            if s.iter().any(|&e| e as usize >= ne) {
                return Err(format!("element set {name} refers to a missing element"));
            }
        }
        for (name, s) in &self.node_sets {
            if s.iter().any(|&n| n as usize >= nn) {
                return Err(format!("node set {name} refers to a missing node"));
            }
        }
        Ok(())
    }

    /// Boundary faces of the elements selected by `filter` (faces not shared by two selected
    /// elements), outward-oriented, each with the element index it belongs to.
    pub fn boundary_faces(&self, filter: impl Fn(u32) -> bool) -> Vec<(u32, FaceNodes)> {
        let mut count: HashMap<[u32; 4], (u32, u32, FaceNodes)> = HashMap::new();
        for (i, e) in self.elements.iter().enumerate() {
            if !filter(i as u32) {
                continue;
            }
            for f in e.face_nodes() {
                count
                    .entry(f.key())
                    .and_modify(|c| c.0 += 1)
                    .or_insert((1, i as u32, f));
            }
        }
        let mut out: Vec<(u32, FaceNodes)> = count
            .into_values()
            .filter(|c| c.0 == 1)
            .map(|(_, e, f)| (e, f))
            .collect();
        out.sort_unstable_by_key(|(e, f)| (*e, f.n));
        out
    }

    /// Outer surface of component `comp` (or of the whole mesh if `None`) as outward triangles
    /// (quads split along their 0–2 diagonal).
    pub fn outer_surface(&self, comp: Option<u16>) -> Vec<[u32; 3]> {
        let faces =
            self.boundary_faces(|e| comp.is_none_or(|c| self.element_component[e as usize] == c));
        triangulate(faces.iter().map(|(_, f)| f))
    }

    /// Base surface of a thin hex component: the bottom face (nodes 1–4, Abaqus S1, oriented
    /// with its right-hand normal along the thickness direction) of each hex of the bottom
    /// layer, split into two triangles. With several hex layers through the wall only the
    /// bottom faces that lie on the component's boundary count (the others are interior
    /// layer interfaces). Non-hex elements of the component are skipped.
    pub fn base_surface(&self, comp: u16) -> Vec<[u32; 3]> {
        let mut out = Vec::new();
        for e in self.base_hexes(comp) {
            let n = self.elements[e as usize].nodes();
            out.push([n[0], n[1], n[2]]);
            out.push([n[0], n[2], n[3]]);
        }
        out
    }

    /// Hexes of component `comp` whose bottom face (nodes 1–4, Abaqus S1) lies on the
    /// component's boundary: the hexes that carry the base surface, in element order.
    pub fn base_hexes(&self, comp: u16) -> Vec<u32> {
        self.boundary_layer_hexes(comp, 0)
    }

    /// Hexes of component `comp` whose top face (nodes 5–8, Abaqus S2) lies on the component's
    /// boundary: the outermost layer (an LV's epicardium), in element order.
    pub fn top_hexes(&self, comp: u16) -> Vec<u32> {
        self.boundary_layer_hexes(comp, 4)
    }

    /// Hexes of `comp` whose face of nodes `first..first + 4` is used by no other of its
    /// elements.
    fn boundary_layer_hexes(&self, comp: u16, first: usize) -> Vec<u32> {
        let mut used: HashMap<[u32; 4], u32> = HashMap::new();
        for e in self.component_elements(comp) {
            for f in self.elements[e as usize].face_nodes() {
                *used.entry(f.key()).or_insert(0) += 1;
            }
        }
        self.component_elements(comp)
            .filter(|&e| {
                let el = &self.elements[e as usize];
                if el.kind != ElementKind::Hex8 {
                    return false;
                }
                let n = &el.nodes()[first..first + 4];
                let mut key = [n[0], n[1], n[2], n[3]];
                key.sort_unstable();
                used.get(&key) == Some(&1)
            })
            .collect()
    }

    /// Thickness direction of each hex of a thin component: the mean of the four bottom→top
    /// edge vectors (1→5, 2→6, 3→7, 4→8), normalised. `None` for non-hex elements or a
    /// degenerate hex.
    pub fn thickness_directions(&self, comp: u16) -> Vec<(u32, Option<[f64; 3]>)> {
        self.component_elements(comp)
            .map(|e| {
                let el = &self.elements[e as usize];
                (
                    e,
                    (el.kind == ElementKind::Hex8)
                        .then(|| hex_thickness(&el.coords(&self.nodes)))
                        .flatten(),
                )
            })
            .collect()
    }

    /// Splits every element into tets (see [`ElementKind::tet_split`]); returns the tets and,
    /// for each, the index of the element it came from.
    pub fn tet_split(&self) -> (Vec<[u32; 4]>, Vec<u32>) {
        let mut tets = Vec::new();
        let mut parent = Vec::new();
        for (i, e) in self.elements.iter().enumerate() {
            let n = e.nodes();
            for t in e.kind.tet_split() {
                tets.push([n[t[0]], n[t[1]], n[t[2]], n[t[3]]]);
                parent.push(i as u32);
            }
        }
        (tets, parent)
    }

    /// Number of connected pieces of the elements selected by `filter` (elements touching
    /// through at least one node are connected).
    pub fn connected_pieces(&self, filter: impl Fn(u32) -> bool) -> usize {
        let mut uf = UnionFind::new(self.nodes.len());
        let mut used = vec![false; self.nodes.len()];
        for (i, e) in self.elements.iter().enumerate() {
            if !filter(i as u32) {
                continue;
            }
            let n = e.nodes();
            for &a in n {
                used[a as usize] = true;
                uf.union(n[0] as usize, a as usize);
            }
        }
        let mut roots: Vec<usize> = (0..self.nodes.len())
            .filter(|&i| used[i])
            .map(|i| uf.find(i))
            .collect();
        roots.sort_unstable();
        roots.dedup();
        roots.len()
    }

    /// Applies `f` to every node coordinate.
    pub fn map_nodes(&mut self, f: impl Fn([f64; 3]) -> [f64; 3]) {
        for x in &mut self.nodes {
            *x = f(*x);
        }
    }
}

/// Thickness direction of one hex (Abaqus order coordinates).
pub fn hex_thickness(x: &[[f64; 3]; 8]) -> Option<[f64; 3]> {
    let mut d = [0.0; 3];
    for k in 0..4 {
        for a in 0..3 {
            d[a] += (x[k + 4][a] - x[k][a]) / 4.0;
        }
    }
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    (len > 0.0 && len.is_finite()).then(|| [d[0] / len, d[1] / len, d[2] / len])
}

/// Splits outward faces into outward triangles (quads along their 0–2 diagonal).
pub fn triangulate<'a>(faces: impl IntoIterator<Item = &'a FaceNodes>) -> Vec<[u32; 3]> {
    let mut out = Vec::new();
    for f in faces {
        let n = f.nodes();
        out.push([n[0], n[1], n[2]]);
        if n.len() == 4 {
            out.push([n[0], n[2], n[3]]);
        }
    }
    out
}

/// Path-halving union–find over node indices.
struct UnionFind {
    parent: Vec<usize>,
}

impl UnionFind {
    fn new(n: usize) -> UnionFind {
        UnionFind {
            parent: (0..n).collect(),
        }
    }
    fn find(&mut self, mut i: usize) -> usize {
        while self.parent[i] != i {
            self.parent[i] = self.parent[self.parent[i]];
            i = self.parent[i];
        }
        i
    }
    fn union(&mut self, a: usize, b: usize) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.parent[ra.max(rb)] = ra.min(rb);
        }
    }
}

/// Axis-aligned bounding box `(min, max)` of `points` (world mm); `None` when empty.
pub fn bbox(points: &[[f64; 3]]) -> Option<([f64; 3], [f64; 3])> {
    let first = *points.first()?;
    Some(points.iter().fold((first, first), |(lo, hi), x| {
        (
            [0, 1, 2].map(|a| lo[a].min(x[a])),
            [0, 1, 2].map(|a| hi[a].max(x[a])),
        )
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two unit hexes stacked in z sharing the face z = 1.
    pub(crate) fn two_hexes() -> Mesh {
        let mut m = Mesh::new();
        for z in 0..3 {
            for (x, y) in [(0., 0.), (1., 0.), (1., 1.), (0., 1.)] {
                m.add_node([x, y, z as f64]);
            }
        }
        let c = m.add_component("AORTA", ComponentKind::Thin);
        m.add_element(c, Element::hex([0, 1, 2, 3, 4, 5, 6, 7]));
        m.add_element(c, Element::hex([4, 5, 6, 7, 8, 9, 10, 11]));
        m
    }

    #[test]
    fn outer_surface_of_two_hexes_is_closed() {
        let m = two_hexes();
        assert!(m.check().is_ok());
        let tris = m.outer_surface(None);
        assert_eq!(tris.len(), 10 * 2);
        // Every edge of a closed oriented surface is used once in each direction.
        let mut edges = HashMap::new();
        for t in &tris {
            for k in 0..3 {
                *edges.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
            }
        }
        for (&(a, b), &c) in &edges {
            assert_eq!(c, 1);
            assert_eq!(edges.get(&(b, a)), Some(&1), "edge {a}-{b} unmatched");
        }
    }

    #[test]
    fn base_surface_and_thickness() {
        let m = two_hexes();
        // The bottom face of the upper hex is the interface between the two layers.
        assert_eq!(m.base_surface(0), vec![[0, 1, 2], [0, 2, 3]]);
        for (_, d) in m.thickness_directions(0) {
            let d = d.expect("regular hex");
            assert!((d[2] - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn connected_pieces_counts() {
        let mut m = two_hexes();
        assert_eq!(m.connected_pieces(|_| true), 1);
        let base = m.nodes.len() as u32;
        for p in [[5., 5., 5.], [6., 5., 5.], [5., 6., 5.], [5., 5., 6.]] {
            m.add_node(p);
        }
        m.add_element(0, Element::tet([base, base + 1, base + 2, base + 3]));
        assert_eq!(m.connected_pieces(|_| true), 2);
        let (tets, parent) = m.tet_split();
        assert_eq!(tets.len(), 13);
        assert_eq!(parent[12], 2);
    }
}
