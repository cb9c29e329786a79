//! Which nodes belong to which component, and the single-layer thin parts with a free top
//! (the leaflets of the shipped templates): the topology both the refinement's leaflet passes
//! and the leaflet thickness step work on.

use std::collections::HashMap;

use tavr_mesh::{ElementKind, Mesh};

/// For each node, the component using it, or `u16::MAX` when several do.
pub(crate) fn node_owners(mesh: &Mesh) -> Vec<u16> {
    const NONE: u16 = u16::MAX - 1;
    let mut owner = vec![NONE; mesh.nodes.len()];
    for (el, &c) in mesh.elements.iter().zip(&mesh.element_component) {
        for &n in el.nodes() {
            let o = &mut owner[n as usize];
            if *o == NONE {
                *o = c;
            } else if *o != c {
                *o = u16::MAX;
            }
        }
    }
    owner
}

/// The (base, top) node pairs of component `c` when it is one hex layer with a free top
/// ([`crate::thickness`]'s module docs), in first-seen order; `None` otherwise.
pub(crate) fn free_top_pairs(mesh: &Mesh, c: u16, owners: &[u16]) -> Option<Vec<(u32, u32)>> {
    let mut bottoms = std::collections::HashSet::new();
    let mut base_of: HashMap<u32, u32> = HashMap::new();
    let mut pairs = Vec::new();
    let mut any = false;
    for e in mesh.component_elements(c) {
        let el = &mesh.elements[e as usize];
        if el.kind != ElementKind::Hex8 {
            return None;
        }
        any = true;
        let n = el.nodes();
        bottoms.extend(n[..4].iter().copied());
        for k in 0..4 {
            let (b, t) = (n[k], n[k + 4]);
            if owners[t as usize] != c {
                return None;
            }
            match base_of.insert(t, b) {
                None => pairs.push((b, t)),
                Some(prev) if prev != b => return None,
                Some(_) => {}
            }
        }
    }
    (any && pairs.iter().all(|(_, t)| !bottoms.contains(t))).then_some(pairs)
}
