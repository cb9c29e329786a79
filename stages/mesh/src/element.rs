//! Element kinds, node ordering and face tables.
//!
//! Node order is Abaqus' (`C3D4`, `C3D5`, `C3D6`, `C3D8`); a positively oriented element has a
//! positive signed volume. Face tables list each face's nodes so that the right-hand rule gives
//! the **outward** normal of a positively oriented element, in Abaqus face order (S1, S2, …).
//!
//! VTK uses the same order for all four kinds, see [`ElementKind::vtk_order`]. (VTK's wedge
//! documentation reads as if the base triangle ran the other way, but VTK 9.7.2's
//! `vtkCellValidator` and `vtkCellSizeFilter` accept the Abaqus order as a positive wedge and flag
//! the reversed one as wrongly ordered with negative volume; meshio maps C3D6 to a VTK wedge
//! without reordering too. The golden fixture in `tests/fixtures/quality/` records this.)

use serde::{Deserialize, Serialize};

/// The element types of the volumetric mesh.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum ElementKind {
    /// 4-node tetrahedron (Abaqus C3D4, VTK 10).
    Tet4,
    /// 5-node pyramid (Abaqus C3D5, VTK 14). CalculiX 2.20 rejects C3D5 ("unknown element type":
    /// it is not among the element types of the CalculiX 2.20 User's Manual, §6.2).
    Pyramid5,
    /// 6-node wedge (Abaqus C3D6, VTK 13).
    Wedge6,
    /// 8-node hexahedron (Abaqus C3D8, VTK 12).
    Hex8,
}

// Outward face tables, 0-based, Abaqus face order.
// Tet: S1 = 1-2-3 (reversed: its 1-2-3 normal points at node 4), S2 = 1-4-2, S3 = 2-4-3, S4 = 3-4-1.
const TET_FACES: [&[usize]; 4] = [&[0, 2, 1], &[0, 1, 3], &[1, 2, 3], &[2, 0, 3]];
// Pyramid: S1 = base 1-2-3-4 (reversed), then the four side triangles.
const PYR_FACES: [&[usize]; 5] = [
    &[0, 3, 2, 1],
    &[0, 1, 4],
    &[1, 2, 4],
    &[2, 3, 4],
    &[3, 0, 4],
];
// Wedge: S1 = 1-2-3 (reversed), S2 = 4-5-6, S3 = 1-2-5-4, S4 = 2-3-6-5, S5 = 3-1-4-6.
const WEDGE_FACES: [&[usize]; 5] = [
    &[0, 2, 1],
    &[3, 4, 5],
    &[0, 1, 4, 3],
    &[1, 2, 5, 4],
    &[2, 0, 3, 5],
];
// Hex: S1 = 1-2-3-4 (reversed), S2 = 5-8-7-6 (reversed), S3 = 1-5-6-2 …; all outward.
const HEX_FACES: [&[usize]; 6] = [
    &[0, 3, 2, 1],
    &[4, 5, 6, 7],
    &[0, 1, 5, 4],
    &[1, 2, 6, 5],
    &[2, 3, 7, 6],
    &[3, 0, 4, 7],
];

impl ElementKind {
    /// All kinds, in VTK code order.
    pub const ALL: [ElementKind; 4] = [
        ElementKind::Tet4,
        ElementKind::Hex8,
        ElementKind::Wedge6,
        ElementKind::Pyramid5,
    ];

    /// Number of nodes.
    pub const fn n_nodes(self) -> usize {
        match self {
            ElementKind::Tet4 => 4,
            ElementKind::Pyramid5 => 5,
            ElementKind::Wedge6 => 6,
            ElementKind::Hex8 => 8,
        }
    }

    /// Abaqus element type name.
    pub const fn abaqus_name(self) -> &'static str {
        match self {
            ElementKind::Tet4 => "C3D4",
            ElementKind::Pyramid5 => "C3D5",
            ElementKind::Wedge6 => "C3D6",
            ElementKind::Hex8 => "C3D8",
        }
    }

    /// Parses an Abaqus element type. Variants with the same node layout and different
    /// integration (C3D8R, C3D8I, C3D4H, …) map to the same kind; quadratic types are refused.
    pub fn from_abaqus(name: &str) -> Option<ElementKind> {
        let up = name.trim().to_ascii_uppercase();
        let kind = match up.as_str() {
            "C3D4" | "C3D4H" => ElementKind::Tet4,
            "C3D5" | "C3D5H" => ElementKind::Pyramid5,
            "C3D6" | "C3D6H" => ElementKind::Wedge6,
            "C3D8" | "C3D8R" | "C3D8I" | "C3D8H" | "C3D8RH" | "C3D8IH" => ElementKind::Hex8,
            _ => return None,
        };
        Some(kind)
    }

    /// VTK cell type code.
    pub const fn vtk_code(self) -> u8 {
        match self {
            ElementKind::Tet4 => 10,
            ElementKind::Hex8 => 12,
            ElementKind::Wedge6 => 13,
            ElementKind::Pyramid5 => 14,
        }
    }

    /// Permutation from Abaqus order to VTK order: `vtk[i] = abaqus[perm[i]]`.
    pub const fn vtk_order(self) -> &'static [usize] {
        match self {
            ElementKind::Tet4 => &[0, 1, 2, 3],
            ElementKind::Pyramid5 => &[0, 1, 2, 3, 4],
            // Same as Abaqus: VTK 9.7.2 validates (0,1,2) with its normal towards (3,4,5).
            ElementKind::Wedge6 => &[0, 1, 2, 3, 4, 5],
            ElementKind::Hex8 => &[0, 1, 2, 3, 4, 5, 6, 7],
        }
    }

    /// Outward-oriented faces, in Abaqus face order (S1 is index 0).
    pub const fn faces(self) -> &'static [&'static [usize]] {
        match self {
            ElementKind::Tet4 => &TET_FACES,
            ElementKind::Pyramid5 => &PYR_FACES,
            ElementKind::Wedge6 => &WEDGE_FACES,
            ElementKind::Hex8 => &HEX_FACES,
        }
    }

    /// Tets (local node indices) that split this element, with matching diagonals on shared
    /// faces when neighbours use the same local orientation.
    ///
    /// The hex split is the 6-tet split around the body diagonal 0–6 (our choice: the DeepCarve
    /// reference implementation has no hex split, its training template already holds tets):
    /// every tet has positive volume when the hex does.
    pub const fn tet_split(self) -> &'static [[usize; 4]] {
        match self {
            ElementKind::Tet4 => &[[0, 1, 2, 3]],
            ElementKind::Pyramid5 => &[[0, 1, 2, 4], [0, 2, 3, 4]],
            ElementKind::Wedge6 => &[[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5]],
            ElementKind::Hex8 => &[
                [0, 1, 2, 6],
                [0, 2, 3, 6],
                [0, 3, 7, 6],
                [0, 7, 4, 6],
                [0, 4, 5, 6],
                [0, 5, 1, 6],
            ],
        }
    }
}

/// One element: its kind and node indices (0-based into [`crate::Mesh::nodes`]).
///
/// Nodes are stored inline (unused slots are `u32::MAX`) so a mesh of 10⁵ elements is one
/// allocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Element {
    pub kind: ElementKind,
    conn: [u32; 8],
}

impl Element {
    /// Builds an element; `nodes.len()` must equal `kind.n_nodes()`.
    ///
    /// # Panics
    /// On a wrong node count: callers build elements from their own tables or after checking
    /// the count of parsed data (the `.inp` reader reports it as an error first).
    pub fn new(kind: ElementKind, nodes: &[u32]) -> Element {
        assert_eq!(
            nodes.len(),
            kind.n_nodes(),
            "{kind:?} needs {} nodes",
            kind.n_nodes()
        );
        let mut conn = [u32::MAX; 8];
        conn[..nodes.len()].copy_from_slice(nodes);
        Element { kind, conn }
    }

    /// Shorthand for a hex.
    pub fn hex(n: [u32; 8]) -> Element {
        Element::new(ElementKind::Hex8, &n)
    }

    /// Shorthand for a tet.
    pub fn tet(n: [u32; 4]) -> Element {
        Element::new(ElementKind::Tet4, &n)
    }

    /// Shorthand for a wedge.
    pub fn wedge(n: [u32; 6]) -> Element {
        Element::new(ElementKind::Wedge6, &n)
    }

    /// Node indices, in Abaqus order.
    pub fn nodes(&self) -> &[u32] {
        &self.conn[..self.kind.n_nodes()]
    }

    /// Mutable node indices.
    pub fn nodes_mut(&mut self) -> &mut [u32] {
        let n = self.kind.n_nodes();
        &mut self.conn[..n]
    }

    /// Node coordinates, in Abaqus order (up to 8; the rest is zero).
    pub fn coords(&self, nodes: &[[f64; 3]]) -> [[f64; 3]; 8] {
        let mut out = [[0.0; 3]; 8];
        for (o, &n) in out.iter_mut().zip(self.nodes()) {
            *o = nodes[n as usize];
        }
        out
    }

    /// Outward faces as node-index lists (global indices).
    pub fn face_nodes(&self) -> impl Iterator<Item = FaceNodes> + '_ {
        self.kind
            .faces()
            .iter()
            .map(move |f| FaceNodes::from_local(self, f))
    }
}

/// A face of an element: 3 or 4 global node indices, outward order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FaceNodes {
    pub len: u8,
    pub n: [u32; 4],
}

impl FaceNodes {
    fn from_local(e: &Element, local: &[usize]) -> FaceNodes {
        let mut n = [u32::MAX; 4];
        for (o, &l) in n.iter_mut().zip(local) {
            *o = e.nodes()[l];
        }
        FaceNodes {
            len: local.len() as u8,
            n,
        }
    }

    /// The node indices.
    pub fn nodes(&self) -> &[u32] {
        &self.n[..self.len as usize]
    }

    /// An orientation-independent key: the sorted node indices.
    pub fn key(&self) -> [u32; 4] {
        let mut k = self.n;
        k[..self.len as usize].sort_unstable();
        k
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
    }
    fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    }
    fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
        a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    }

    fn unit_element(kind: ElementKind) -> Vec<[f64; 3]> {
        match kind {
            ElementKind::Tet4 => vec![[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]],
            ElementKind::Pyramid5 => {
                vec![
                    [0., 0., 0.],
                    [1., 0., 0.],
                    [1., 1., 0.],
                    [0., 1., 0.],
                    [0.5, 0.5, 1.],
                ]
            }
            ElementKind::Wedge6 => vec![
                [0., 0., 0.],
                [1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.],
                [1., 0., 1.],
                [0., 1., 1.],
            ],
            ElementKind::Hex8 => vec![
                [0., 0., 0.],
                [1., 0., 0.],
                [1., 1., 0.],
                [0., 1., 0.],
                [0., 0., 1.],
                [1., 0., 1.],
                [1., 1., 1.],
                [0., 1., 1.],
            ],
        }
    }

    #[test]
    fn face_tables_point_outward() {
        for kind in ElementKind::ALL {
            let x = unit_element(kind);
            let n = x.len() as f64;
            let c = x.iter().fold([0.0; 3], |a, p| {
                [a[0] + p[0] / n, a[1] + p[1] / n, a[2] + p[2] / n]
            });
            for f in kind.faces() {
                let nrm = cross(sub(x[f[1]], x[f[0]]), sub(x[f[2]], x[f[0]]));
                let fc = f.iter().fold([0.0; 3], |a, &i| {
                    [a[0] + x[i][0], a[1] + x[i][1], a[2] + x[i][2]]
                });
                let fc = [
                    fc[0] / f.len() as f64,
                    fc[1] / f.len() as f64,
                    fc[2] / f.len() as f64,
                ];
                assert!(
                    dot(nrm, sub(fc, c)) > 0.0,
                    "{kind:?} face {f:?} points inward"
                );
            }
        }
    }

    #[test]
    fn tet_split_keeps_orientation() {
        for kind in ElementKind::ALL {
            let x = unit_element(kind);
            let mut total = 0.0;
            for t in kind.tet_split() {
                let v = dot(
                    sub(x[t[3]], x[t[0]]),
                    cross(sub(x[t[1]], x[t[0]]), sub(x[t[2]], x[t[0]])),
                ) / 6.0;
                assert!(v > 0.0, "{kind:?} split tet {t:?} inverted");
                total += v;
            }
            let expect = match kind {
                ElementKind::Tet4 => 1.0 / 6.0,
                ElementKind::Pyramid5 => 1.0 / 3.0,
                ElementKind::Wedge6 => 0.5,
                ElementKind::Hex8 => 1.0,
            };
            assert!(
                (total - expect).abs() < 1e-12,
                "{kind:?} split volume {total}"
            );
        }
    }

    #[test]
    fn abaqus_names_round_trip() {
        for kind in ElementKind::ALL {
            assert_eq!(ElementKind::from_abaqus(kind.abaqus_name()), Some(kind));
        }
        assert_eq!(ElementKind::from_abaqus("c3d8r"), Some(ElementKind::Hex8));
        assert_eq!(ElementKind::from_abaqus("C3D10"), None);
    }
}
