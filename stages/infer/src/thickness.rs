//! The leaflets keep the template's thickness: after the warp (and the refinement), each
//! through-thickness edge of a single-layer thin part is set back to its template length along
//! its own deformed direction, about its base node.
//!
//! DeepCarve's labels for the leaflets are their *base surfaces*, not their volume, because
//! CTA hides a leaflet's own thickness behind calcification and the image's resolution, and
//! the method means to keep the template's leaflet thickness after the deformation (Pak et
//! al., IEEE TMI 2024, §IV-C and §VI); its loss only penalises thickness change. A leaflet of
//! ~0.8 mm is below the resolution of a cardiac CTA (0.5–1.5 mm voxels), so no scan can say it
//! is 1.0 mm; a net that thickens it on a scan unlike its training data (by 20–30 % on the
//! public real CTA of the TotalSegmentator test data after the pre-alignment) is wrong there,
//! and the deck's leaflet bending stiffness would grow with the cube of that error. This step
//! enforces what the loss asks for.
//!
//! **Which parts.** A [`ComponentKind::Thin`] component qualifies when it is one hex layer
//! with a free top: every hex's top nodes (Abaqus 5–8) belong to no other component, are
//! no hex's bottom node, and each has one base node. In the shipped templates that is the
//! three leaflets; the aortic wall (several layers, its bottom ring shared with the LV) is
//! left as the net and the refinement put it.
//!
//! **What moves.** Only top nodes: a top node `t` over base node `b` goes to
//! `x_b + (x_t − x_b)·L₀/L`, `L` its edge's length now and `L₀` in the template. The base
//! surface (what the net was trained to place, and where the leaflets are stitched to the
//! wall) does not move, so the aortic wall and the attachment are untouched.
//!
//! **Quality.** As in [`crate::refine`], no element may end below its floor (its scaled
//! Jacobian before, or the refinement's `min_scaled_jacobian` if that is lower): the top
//! nodes of an element that would are put back, up to [`QUALITY_PASSES`] times, and a
//! component that still has one is left as it was.

use serde::{Deserialize, Serialize};
use tavr_mesh::quality::hex_thickness;
use tavr_mesh::vec3::{dist2, sub};
use tavr_mesh::{ComponentKind, Mesh};

use crate::refine::{SJ_TOL, element_scaled_jacobian as sj};
use crate::topology::{free_top_pairs, node_owners};

/// Passes of putting back the top nodes of elements under their floor.
pub const QUALITY_PASSES: usize = 5;

/// What the step did to one component (in `heart.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ComponentThickness {
    pub component: String,
    /// Mean over its hexes of |t/t₀ − 1| before the step (the `qc` stage's thickness measure).
    pub change_before: f64,
    /// The same after.
    pub change_after: f64,
    /// Mean hex thickness before the step and in the template (mm).
    pub mean_mm_before: f64,
    pub template_mean_mm: f64,
    /// Top nodes set to the template thickness, and those left where they were (quality).
    pub nodes_restored: usize,
    pub nodes_kept: usize,
}

/// Sets the single-layer thin components of `mesh` back to the template's thickness (module
/// docs); `floor` is each element's least allowed scaled Jacobian. `None` when `mesh` does
/// not have the template's elements.
pub fn keep_template_thickness(
    mesh: &mut Mesh,
    template: &Mesh,
    min_scaled_jacobian: f64,
) -> Option<Vec<ComponentThickness>> {
    if mesh.elements != template.elements || mesh.nodes.len() != template.nodes.len() {
        return None;
    }
    let owners = node_owners(mesh);
    let mut out = Vec::new();
    for (c, comp) in mesh.components.iter().enumerate() {
        if comp.kind != ComponentKind::Thin {
            continue;
        }
        let c = c as u16;
        let Some(pairs) = free_top_pairs(mesh, c, &owners) else {
            continue;
        };
        let before_t = mean_change(mesh, template, c);
        let floor: Vec<(u32, f64)> = mesh
            .component_elements(c)
            .map(|e| (e, sj(mesh, e).min(min_scaled_jacobian)))
            .collect();
        let start = mesh.nodes.clone();
        for &(b, t) in &pairs {
            let (b, t) = (b as usize, t as usize);
            let d = sub(mesh.nodes[t], mesh.nodes[b]);
            let l = dist2(mesh.nodes[t], mesh.nodes[b]).sqrt();
            let l0 = dist2(template.nodes[t], template.nodes[b]).sqrt();
            if l > 0.0 && l.is_finite() {
                let k = l0 / l;
                let xb = mesh.nodes[b];
                mesh.nodes[t] = [xb[0] + k * d[0], xb[1] + k * d[1], xb[2] + k * d[2]];
            }
        }
        let mut kept = vec![false; mesh.nodes.len()];
        let mut ok = false;
        for _ in 0..QUALITY_PASSES {
            let under: Vec<u32> = floor
                .iter()
                .filter(|&&(e, f)| sj(mesh, e) < f - SJ_TOL)
                .map(|&(e, _)| e)
                .collect();
            if under.is_empty() {
                ok = true;
                break;
            }
            for e in under {
                for &n in &mesh.elements[e as usize].nodes()[4..8] {
                    mesh.nodes[n as usize] = start[n as usize];
                    kept[n as usize] = true;
                }
            }
        }
        if !ok {
            for &(_, t) in &pairs {
                mesh.nodes[t as usize] = start[t as usize];
                kept[t as usize] = true;
            }
        }
        let nodes_kept = pairs.iter().filter(|&&(_, t)| kept[t as usize]).count();
        out.push(ComponentThickness {
            component: comp.name.clone(),
            change_before: before_t.0,
            change_after: mean_change(mesh, template, c).0,
            mean_mm_before: before_t.1,
            template_mean_mm: before_t.2,
            nodes_restored: pairs.len() - nodes_kept,
            nodes_kept,
        });
    }
    Some(out)
}

/// (mean |t/t₀ − 1|, mean t, mean t₀) over the hexes of component `c`.
fn mean_change(mesh: &Mesh, template: &Mesh, c: u16) -> (f64, f64, f64) {
    let (mut s, mut st, mut st0, mut n) = (0.0, 0.0, 0.0, 0usize);
    for e in mesh.component_elements(c) {
        let el = &mesh.elements[e as usize];
        let t = hex_thickness(&el.coords(&mesh.nodes));
        let t0 = hex_thickness(&el.coords(&template.nodes));
        if t0 > 0.0 {
            s += (t / t0 - 1.0).abs();
            st += t;
            st0 += t0;
            n += 1;
        }
    }
    let n = n.max(1) as f64;
    (s / n, st / n, st0 / n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;
    use tavr_mesh::Element;

    /// A wall strip (2 layers, component WALL) with a one-layer leaflet strip (LEAF) whose base
    /// nodes at its first column are the wall's inner nodes.
    fn strip() -> Mesh {
        let mut m = Mesh::new();
        let wall = m.add_component("WALL", ComponentKind::Thin);
        let leaf = m.add_component("LEAF", ComponentKind::Thin);
        // Wall: x in 0..=1 (2 layers along x: 0, 1, 2 mm), y 0..=3, z 0..=1.
        let mut w = HashMap::new();
        for i in 0..=2 {
            for j in 0..=3 {
                for k in 0..=1 {
                    w.insert((i, j, k), m.add_node([i as f64, j as f64, k as f64]));
                }
            }
        }
        for i in 0..2 {
            for j in 0..3 {
                let n = [
                    w[&(i, j, 0)],
                    w[&(i, j + 1, 0)],
                    w[&(i, j + 1, 1)],
                    w[&(i, j, 1)],
                    w[&(i + 1, j, 0)],
                    w[&(i + 1, j + 1, 0)],
                    w[&(i + 1, j + 1, 1)],
                    w[&(i + 1, j, 1)],
                ];
                m.add_element(wall, Element::hex(n));
            }
        }
        // Leaflet: a flat strip at x = 0 … −3 in the plane z = 1 (its base row at x = 0 is the
        // wall's), 0.8 mm thick along +z.
        let mut base = HashMap::new();
        let mut top = HashMap::new();
        for a in 0..=3 {
            for j in 0..=3 {
                let b = if a == 0 {
                    w[&(0, j, 1)]
                } else {
                    m.add_node([-(a as f64), j as f64, 1.0])
                };
                base.insert((a, j), b);
            }
        }
        for a in 0..=3 {
            for j in 0..=3 {
                top.insert((a, j), m.add_node([-(a as f64), j as f64, 1.8]));
            }
        }
        for a in 0..3 {
            for j in 0..3 {
                let q = [(a, j), (a, j + 1), (a + 1, j + 1), (a + 1, j)];
                let mut n = [0u32; 8];
                for (s, p) in q.iter().enumerate() {
                    n[s] = base[p];
                    n[s + 4] = top[p];
                }
                m.add_element(leaf, Element::hex(n));
            }
        }
        m
    }

    #[test]
    fn a_thickened_leaflet_gets_its_template_thickness_back_and_the_wall_does_not_move() {
        let template = strip();
        let mut m = template.clone();
        // The warp: everything shifted, the leaflet's top lifted to 1.2 mm thick, the wall
        // thickened too.
        let leaf = m.component_index("LEAF").expect("LEAF");
        let tops: Vec<u32> = m
            .component_elements(leaf)
            .flat_map(|e| m.elements[e as usize].nodes()[4..8].to_vec())
            .collect();
        for x in &mut m.nodes {
            x[0] *= 1.3;
            x[1] += 5.0;
        }
        for &t in &tops {
            m.nodes[t as usize][2] = 2.2;
        }
        let warped = m.clone();
        let rec = keep_template_thickness(&mut m, &template, 0.1).expect("same elements");
        assert_eq!(
            rec.len(),
            1,
            "only the single-layer leaflet qualifies: {rec:?}"
        );
        let r = &rec[0];
        assert_eq!(r.component, "LEAF");
        assert!((r.change_before - 0.5).abs() < 1e-9, "{r:?}");
        assert!(r.change_after < 1e-9, "{r:?}");
        assert_eq!((r.nodes_restored, r.nodes_kept), (16, 0));
        for (i, (a, b)) in m.nodes.iter().zip(&warped.nodes).enumerate() {
            if !tops.contains(&(i as u32)) {
                assert_eq!(a, b, "node {i} is not a leaflet top node and must not move");
            } else {
                assert!((a[2] - 1.8).abs() < 1e-12 && a[0] == b[0] && a[1] == b[1]);
            }
        }
    }

    #[test]
    fn a_restoration_that_would_break_the_floor_is_put_back() {
        // The template's leaflet has one longer edge (a bump on its top); the warped leaflet
        // is a flat 1.2 mm slab of boxes (scaled Jacobian 1). Restoring would make the bump's
        // elements non-boxes, under a floor of 1 (min of the value before, 1, and 2).
        let mut template = strip();
        let leaf = template.component_index("LEAF").expect("LEAF");
        let tops: Vec<u32> = template
            .component_elements(leaf)
            .flat_map(|e| template.elements[e as usize].nodes()[4..8].to_vec())
            .collect();
        let bump = tops[2];
        template.nodes[bump as usize][2] = 2.4;
        let mut m = strip();
        for &t in &tops {
            m.nodes[t as usize][2] = 2.2;
        }
        let rec = keep_template_thickness(&mut m, &template, 2.0).expect("same elements");
        let r = &rec[0];
        assert!(r.nodes_kept > 0, "{r:?}");
        assert_eq!(r.nodes_kept + r.nodes_restored, 16);
        assert_eq!(
            m.nodes[bump as usize][2], 2.2,
            "the bump's node is put back"
        );
        for e in 0..m.elements.len() as u32 {
            assert!(sj(&m, e) >= 1.0 - 1e-9, "element {e} under its floor");
        }
    }

    #[test]
    fn another_mesh_is_not_touched() {
        let template = strip();
        let mut m = template.clone();
        m.elements.pop();
        m.element_component.pop();
        m.element_ids.pop();
        let before = m.clone();
        assert!(keep_template_thickness(&mut m, &template, 0.1).is_none());
        assert_eq!(m, before);
    }
}
