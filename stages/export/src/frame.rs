//! The valve frame every view is placed by: the hinges' centroid, the root axis and the
//! commissures of a mesh with the template's connectivity, and the planes through them.

use tavr_mesh::Mesh;
use tavr_mesh::vec3::{cross, dot, sub};

use crate::error::ExportError;
use crate::slice::{Plane, normalize};
use crate::snapshot;

/// Landmark positions of a mesh with the template's connectivity.
#[derive(Debug, Clone, Copy)]
pub struct ValveFrame {
    /// Centroid of the hinges.
    pub centre: [f64; 3],
    /// Root axis: normal of the hinge plane, pointing towards the commissures.
    pub axis: [f64; 3],
    /// First commissure.
    pub commissure: [f64; 3],
}

impl ValveFrame {
    /// From landmark node indices.
    pub fn from_landmarks(
        mesh: &Mesh,
        lm: &tavr_template::Landmarks,
    ) -> Result<ValveFrame, ExportError> {
        let at = |i: u32| -> Result<[f64; 3], ExportError> {
            mesh.nodes
                .get(i as usize)
                .copied()
                .ok_or_else(|| ExportError::Landmarks(format!("node index {i} out of range")))
        };
        let h = [at(lm.hinges[0])?, at(lm.hinges[1])?, at(lm.hinges[2])?];
        let c = [
            at(lm.commissures[0])?,
            at(lm.commissures[1])?,
            at(lm.commissures[2])?,
        ];
        let centre = [0, 1, 2].map(|a| (h[0][a] + h[1][a] + h[2][a]) / 3.0);
        let mut axis = normalize(cross(sub(h[1], h[0]), sub(h[2], h[0])));
        let cc = [0, 1, 2].map(|a| (c[0][a] + c[1][a] + c[2][a]) / 3.0);
        if dot(sub(cc, centre), axis) < 0.0 {
            axis = [-axis[0], -axis[1], -axis[2]];
        }
        Ok(ValveFrame {
            centre,
            axis,
            commissure: c[0],
        })
    }

    /// The in-plane direction towards the first commissure (orthogonal to the axis).
    fn commissural_direction(&self) -> [f64; 3] {
        let n = self.axis;
        let u = sub(self.commissure, self.centre);
        let k = dot(u, n);
        normalize(sub(u, [n[0] * k, n[1] * k, n[2] * k]))
    }

    /// The 3D snapshot's camera: face-on to the commissural plane, oriented as the commissural
    /// slice (commissure right, root axis up), the near half cut away at that plane.
    pub fn snapshot_view(&self) -> snapshot::View {
        snapshot::View {
            centre: self.centre,
            right: self.commissural_direction(),
            up: self.axis,
            cut: true,
        }
    }

    /// A short-axis plane at the height of the largest calcification piece (most elements;
    /// pieces are Ca elements joined through shared nodes; height of the mean of its nodes), centred on the root axis and
    /// oriented as the annulus view, so one slice surely cuts calcium; `None` without any.
    /// (The five standard views go through the valve centre and often miss every nodule.)
    pub fn calcium_view(&self, mesh: &Mesh) -> Option<Plane> {
        let ca = mesh.component_index("CA")?;
        let elems: Vec<u32> = mesh.component_elements(ca).collect();
        // Union-find over the Ca elements through their nodes.
        let mut parent: Vec<usize> = (0..elems.len()).collect();
        fn find(p: &mut [usize], mut i: usize) -> usize {
            while p[i] != i {
                p[i] = p[p[i]];
                i = p[i];
            }
            i
        }
        let mut owner: std::collections::HashMap<u32, usize> = std::collections::HashMap::new();
        for (k, &e) in elems.iter().enumerate() {
            for &v in mesh.elements[e as usize].nodes() {
                if let Some(&o) = owner.get(&v) {
                    let (a, b) = (find(&mut parent, o), find(&mut parent, k));
                    parent[a] = b;
                } else {
                    owner.insert(v, k);
                }
            }
        }
        let mut size = vec![0usize; elems.len()];
        for k in 0..elems.len() {
            let r = find(&mut parent, k);
            size[r] += 1;
        }
        let root = (0..elems.len()).max_by_key(|&k| (size[k], std::cmp::Reverse(k)))?;
        // Mean of the piece's nodes.
        let mut nodes: Vec<u32> = Vec::new();
        for (k, &e) in elems.iter().enumerate() {
            if find(&mut parent, k) == root {
                nodes.extend_from_slice(mesh.elements[e as usize].nodes());
            }
        }
        nodes.sort_unstable();
        nodes.dedup();
        let n = nodes.len() as f64;
        let c = [0, 1, 2].map(|a| {
            nodes
                .iter()
                .map(|&v| mesh.nodes[v as usize][a])
                .sum::<f64>()
                / n
        });
        let h = dot(sub(c, self.centre), self.axis);
        let u = self.commissural_direction();
        Some(Plane {
            origin: [0, 1, 2].map(|a| self.centre[a] + h * self.axis[a]),
            right: u,
            up: cross(self.axis, u),
        })
    }

    /// The five standard views, by name.
    pub fn views(&self) -> Vec<(&'static str, Plane)> {
        let n = self.axis;
        let u = self.commissural_direction();
        let v = cross(n, u);
        let o = self.centre;
        // Annulus view slightly above the hinges shows the leaflets' bellies.
        let above = [o[0] + 4.0 * n[0], o[1] + 4.0 * n[1], o[2] + 4.0 * n[2]];
        vec![
            (
                "annulus",
                Plane {
                    origin: above,
                    right: u,
                    up: v,
                },
            ),
            (
                "commissural",
                Plane {
                    origin: o,
                    right: u,
                    up: n,
                },
            ),
            // Radiological convention: patient left on the image right.
            (
                "axial",
                Plane {
                    origin: o,
                    right: [-1.0, 0.0, 0.0],
                    up: [0.0, 1.0, 0.0],
                },
            ),
            (
                "coronal",
                Plane {
                    origin: o,
                    right: [-1.0, 0.0, 0.0],
                    up: [0.0, 0.0, 1.0],
                },
            ),
            (
                "sagittal",
                Plane {
                    origin: o,
                    right: [0.0, 1.0, 0.0],
                    up: [0.0, 0.0, 1.0],
                },
            ),
        ]
    }
}
