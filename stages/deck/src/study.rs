//! Splitting a study mesh into the template heart (same node and element ids as the bundle's
//! template, study coordinates) and the calcification part (extra tets, sharing node ids with
//! the heart where stitched).

use rustc_hash::{FxHashMap as HashMap, FxHashSet as HashSet};

use tavr_mesh::{ElementKind, Mesh};
use tavr_template::bundle::Bundle;

use crate::error::DeckError;
use crate::geom::{RootFrame, V3};

/// Element-set name given to all calcification elements in our decks. User or upstream
/// component names never reach a deck: decks carry only generated names, so no label can
/// inject deck syntax or identify a patient.
pub const CA_ELSET: &str = "CA";

/// Calcification elements of a study.
#[derive(Debug, Clone, Default)]
pub struct CaPart {
    /// Nodes used only by calcification (id, coordinates), in study order.
    pub nodes: Vec<(u64, V3)>,
    /// Tets (element id, node ids in C3D4 order).
    pub tets: Vec<(u64, [u64; 4])>,
    /// Calcification nodes that are heart nodes (stitched), counted once.
    pub shared_nodes: usize,
}

/// A study mesh matched against its template.
#[derive(Debug, Clone)]
pub struct Split {
    /// Study coordinates of template node `i` (template order).
    pub heart_nodes: Vec<V3>,
    pub ca: CaPart,
}

/// Matches `mesh` against `bundle.mesh`: every template node id must be present, every
/// template element id must have the same kind and node ids, and every other element must be a
/// tet of a non-template component (calcification).
pub fn split(mesh: &Mesh, bundle: &Bundle) -> Result<Split, DeckError> {
    mesh.check()
        .map_err(|reason| DeckError::MeshMismatch { reason })?;
    if let Some(s) = split_in_template_order(mesh, bundle) {
        return s;
    }
    let t = &bundle.mesh;
    let mm = |reason: String| DeckError::MeshMismatch { reason };
    let index: HashMap<u64, u32> = mesh
        .node_ids
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i as u32))
        .collect();
    if index.len() != mesh.node_ids.len() {
        return Err(mm("duplicate node ids".into()));
    }
    let mut heart_nodes = Vec::with_capacity(t.nodes.len());
    for &id in &t.node_ids {
        let i = *index
            .get(&id)
            .ok_or_else(|| mm(format!("template node id {id} is missing")))?;
        let x = mesh.nodes[i as usize];
        if x.iter().any(|v| !v.is_finite()) {
            return Err(DeckError::NonFinite {
                field: "node",
                id,
                value: x.into_iter().find(|v| !v.is_finite()).unwrap_or(f64::NAN),
            });
        }
        heart_nodes.push(x);
    }
    let heart_ids: HashSet<u64> = t.node_ids.iter().copied().collect();
    let template_comp: HashSet<String> = t
        .components
        .iter()
        .map(|c| c.name.to_ascii_uppercase())
        .collect();
    let study_elem: HashMap<u64, usize> = mesh
        .element_ids
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i))
        .collect();
    // Same connectivity for every template element.
    for (k, e) in t.elements.iter().enumerate() {
        let id = t.element_ids[k];
        let &i = study_elem
            .get(&id)
            .ok_or_else(|| mm(format!("template element id {id} is missing")))?;
        let s = &mesh.elements[i];
        let same = s.kind == e.kind
            && s.nodes()
                .iter()
                .zip(e.nodes())
                .all(|(&a, &b)| mesh.node_ids[a as usize] == t.node_ids[b as usize]);
        if !same {
            return Err(mm(format!(
                "element {id} differs from the template (kind or nodes)"
            )));
        }
        let comp = &mesh.components[mesh.element_component[i] as usize].name;
        if !comp.eq_ignore_ascii_case(&t.components[t.element_component[k] as usize].name) {
            return Err(mm(format!(
                "element {id} is in component `{comp}`, not the template's"
            )));
        }
    }
    let template_elem: HashSet<u64> = t.element_ids.iter().copied().collect();
    let mut ca = CaPart::default();
    let mut ca_nodes: Vec<u32> = Vec::new();
    let mut shared: HashSet<u64> = HashSet::default();
    for (i, e) in mesh.elements.iter().enumerate() {
        let id = mesh.element_ids[i];
        if template_elem.contains(&id) {
            continue;
        }
        let comp = &mesh.components[mesh.element_component[i] as usize].name;
        if template_comp.contains(&comp.to_ascii_uppercase()) {
            return Err(mm(format!(
                "element {id} of template component `{comp}` is not in the template"
            )));
        }
        if e.kind != ElementKind::Tet4 {
            return Err(mm(format!(
                "calcification element {id} is a {:?}; only tets (C3D4) are supported",
                e.kind
            )));
        }
        let n = e.nodes();
        let ids = [0, 1, 2, 3].map(|k| mesh.node_ids[n[k] as usize]);
        for (&ni, &nid) in n.iter().zip(&ids) {
            if heart_ids.contains(&nid) {
                shared.insert(nid);
            } else {
                ca_nodes.push(ni);
            }
        }
        ca.tets.push((id, ids));
    }
    ca_nodes.sort_unstable();
    ca_nodes.dedup();
    for ni in ca_nodes {
        let id = mesh.node_ids[ni as usize];
        let x = mesh.nodes[ni as usize];
        if let Some(v) = x.iter().find(|v| !v.is_finite()) {
            return Err(DeckError::NonFinite {
                field: "node",
                id,
                value: *v,
            });
        }
        ca.nodes.push((id, x));
    }
    ca.shared_nodes = shared.len();
    let used = t.nodes.len() + ca.nodes.len();
    if used != mesh.nodes.len() {
        return Err(mm(format!(
            "{} nodes are neither template nor calcification nodes",
            mesh.nodes.len() - used
        )));
    }
    Ok(Split { heart_nodes, ca })
}

/// Whether `id` is in `ids`, which is sorted ascending when `sorted` (binary search), else
/// searched linearly; called only for the few nodes and elements a study adds.
fn contains_id(ids: &[u64], sorted: bool, id: u64) -> bool {
    if sorted {
        ids.binary_search(&id).is_ok()
    } else {
        ids.contains(&id)
    }
}

/// [`split`] for the usual study mesh, which starts with the template's nodes and elements in
/// the template's order (the heart stage moves the template's nodes and appends
/// calcification): the same checks as the general path, with index comparisons instead of
/// id maps (the general path's hash maps were a tenth of the deck stage's time on a 160k-node
/// deck, issue 9). `None` when the mesh is not in that order.
fn split_in_template_order(mesh: &Mesh, bundle: &Bundle) -> Option<Result<Split, DeckError>> {
    let t = &bundle.mesh;
    let (n, m) = (t.nodes.len(), t.elements.len());
    if mesh.nodes.len() < n
        || mesh.elements.len() < m
        || mesh.node_ids[..n] != t.node_ids[..]
        || mesh.element_ids[..m] != t.element_ids[..]
    {
        return None;
    }
    Some((|| {
        let mm = |reason: String| DeckError::MeshMismatch { reason };
        let mut heart_nodes = Vec::with_capacity(n);
        for (&id, &x) in t.node_ids.iter().zip(&mesh.nodes[..n]) {
            if let Some(&value) = x.iter().find(|v| !v.is_finite()) {
                return Err(DeckError::NonFinite {
                    field: "node",
                    id,
                    value,
                });
            }
            heart_nodes.push(x);
        }
        // Added nodes and elements must not reuse a template id (the template's are unique).
        let nodes_sorted = t.node_ids.is_sorted();
        let extra_ids = &mesh.node_ids[n..];
        let mut seen: HashSet<u64> = HashSet::default();
        for &id in extra_ids {
            if !seen.insert(id) || contains_id(&t.node_ids, nodes_sorted, id) {
                return Err(mm("duplicate node ids".into()));
            }
        }
        // Component of study component `c` equals that of template component `k`.
        let same_comp: Vec<Vec<bool>> = mesh
            .components
            .iter()
            .map(|c| {
                t.components
                    .iter()
                    .map(|tc| c.name.eq_ignore_ascii_case(&tc.name))
                    .collect()
            })
            .collect();
        // Both meshes index the template nodes identically, so equal ids are equal indices.
        for (k, (e, s)) in t.elements.iter().zip(&mesh.elements[..m]).enumerate() {
            if s.kind != e.kind || s.nodes() != e.nodes() {
                return Err(mm(format!(
                    "element {} differs from the template (kind or nodes)",
                    t.element_ids[k]
                )));
            }
            let c = mesh.element_component[k] as usize;
            if !same_comp[c][t.element_component[k] as usize] {
                let comp = &mesh.components[c].name;
                return Err(mm(format!(
                    "element {} is in component `{comp}`, not the template's",
                    t.element_ids[k]
                )));
            }
        }
        let elems_sorted = t.element_ids.is_sorted();
        let template_comp = |c: usize| same_comp[c].iter().any(|&b| b);
        let mut ca = CaPart::default();
        let mut ca_nodes: Vec<u32> = Vec::new();
        let mut shared: HashSet<u32> = HashSet::default();
        let mut seen_elems: HashSet<u64> = HashSet::default();
        for (i, e) in mesh.elements.iter().enumerate().skip(m) {
            let id = mesh.element_ids[i];
            if !seen_elems.insert(id) || contains_id(&t.element_ids, elems_sorted, id) {
                return Err(mm(format!("element id {id} is used twice")));
            }
            let c = mesh.element_component[i] as usize;
            if template_comp(c) {
                return Err(mm(format!(
                    "element {id} of template component `{}` is not in the template",
                    mesh.components[c].name
                )));
            }
            if e.kind != ElementKind::Tet4 {
                return Err(mm(format!(
                    "calcification element {id} is a {:?}; only tets (C3D4) are supported",
                    e.kind
                )));
            }
            let nodes = e.nodes();
            for &ni in nodes {
                if (ni as usize) < n {
                    shared.insert(ni);
                } else {
                    ca_nodes.push(ni);
                }
            }
            ca.tets
                .push((id, [0, 1, 2, 3].map(|k| mesh.node_ids[nodes[k] as usize])));
        }
        ca_nodes.sort_unstable();
        ca_nodes.dedup();
        for ni in ca_nodes {
            let (id, x) = (mesh.node_ids[ni as usize], mesh.nodes[ni as usize]);
            if let Some(&value) = x.iter().find(|v| !v.is_finite()) {
                return Err(DeckError::NonFinite {
                    field: "node",
                    id,
                    value,
                });
            }
            ca.nodes.push((id, x));
        }
        ca.shared_nodes = shared.len();
        let used = n + ca.nodes.len();
        if used != mesh.nodes.len() {
            return Err(mm(format!(
                "{} nodes are neither template nor calcification nodes",
                mesh.nodes.len() - used
            )));
        }
        Ok(Split { heart_nodes, ca })
    })())
}

/// Aortic-root frame of the study from the template's landmark nodes.
pub fn root_frame(split: &Split, bundle: &Bundle) -> Result<RootFrame, DeckError> {
    let lm = &bundle.landmark_indices;
    let at = |i: u32| split.heart_nodes[i as usize];
    RootFrame::from_landmarks(lm.hinges.map(at), lm.commissures.map(at)).ok_or_else(|| {
        DeckError::Placement {
            reason: "the three hinges are (nearly) collinear: no annulus plane".into(),
        }
    })
}

/// Node indices (template order) of a template node set.
pub fn template_set<'a>(bundle: &'a Bundle, name: &str) -> Result<&'a [u32], DeckError> {
    bundle
        .mesh
        .node_sets
        .get(name)
        .map(Vec::as_slice)
        .ok_or_else(|| DeckError::Template {
            path: bundle.dir.clone(),
            reason: format!("template has no node set `{name}`"),
        })
}
