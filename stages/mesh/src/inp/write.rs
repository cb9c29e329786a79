//! The writer: [`to_inp_string`] and [`write_inp`] (see the module docs of [`crate::inp`]).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt::Write as _;
use std::path::Path;

use rustc_hash::{FxHashMap, FxHashSet};

use super::error::InpError;
use super::read::parse_inp;
use super::tokens::{
    MAX_ID, MAX_LINE, MAX_REL_ERROR, push_element_line, push_id_lines, push_node_line,
    validate_name, writable,
};
use crate::element::ElementKind;
use crate::fsutil::atomic_write;
use crate::mesh::{ComponentKind, Mesh};

/// Writes `mesh` as a flat deck with a `*HEADING`, atomically (see [`to_inp_string`]).
pub fn write_inp(mesh: &Mesh, path: &Path, heading: &str) -> Result<(), InpError> {
    let text = to_inp_string(mesh, Some(heading))?;
    atomic_write(path, text.as_bytes()).map_err(|source| InpError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// Renders `mesh` as deck text: with `Some(heading)` a whole deck starting with `*HEADING`,
/// with `None` only the mesh blocks (`*NODE`, `*ELEMENT`, `*ELSET`, `*NSET`), e.g. to splice
/// into a template. Validates first and re-parses the result.
pub fn to_inp_string(mesh: &Mesh, heading: Option<&str>) -> Result<String, InpError> {
    validate_for_write(mesh)?;
    let mut out = String::with_capacity(64 + mesh.nodes.len() * 80 + mesh.elements.len() * 60);
    if let Some(h) = heading {
        let lines = check_heading(h)?;
        out.push_str("*HEADING\n");
        for l in lines {
            out.push_str(l);
            out.push('\n');
        }
    }
    out.push_str("** written by tavr-mesh; coordinates in mm, ids preserved\n");
    for c in &mesh.components {
        let kind = match c.kind {
            ComponentKind::Thin => "thin",
            ComponentKind::Bulk => "bulk",
        };
        let _ = writeln!(out, "** component {} {kind}", c.name);
    }

    out.push_str("*NODE\n");
    for (x, id) in mesh.nodes.iter().zip(&mesh.node_ids) {
        push_node_line(&mut out, *id, x);
    }

    // One block per component × kind, components in order, kinds in a fixed order.
    let mut blocks: BTreeMap<(u16, ElementKind), Vec<usize>> = BTreeMap::new();
    for (i, e) in mesh.elements.iter().enumerate() {
        blocks
            .entry((mesh.element_component[i], e.kind))
            .or_default()
            .push(i);
    }
    for ((comp, kind), elems) in &blocks {
        let name = &mesh.components[*comp as usize].name;
        let _ = writeln!(out, "*ELEMENT, TYPE={}, ELSET={name}", kind.abaqus_name());
        for &i in elems {
            push_element_line(
                &mut out,
                mesh.element_ids[i],
                mesh.elements[i]
                    .nodes()
                    .iter()
                    .map(|&n| mesh.node_ids[n as usize]),
            );
        }
    }

    for (name, members) in &mesh.element_sets {
        let _ = writeln!(out, "*ELSET, ELSET={name}");
        push_id_lines(
            &mut out,
            members.iter().map(|&e| mesh.element_ids[e as usize]),
        );
    }
    for (name, members) in &mesh.node_sets {
        let _ = writeln!(out, "*NSET, NSET={name}");
        push_id_lines(&mut out, members.iter().map(|&n| mesh.node_ids[n as usize]));
    }

    if let Some(bad) = out
        .lines()
        .position(|l| l.len() > MAX_LINE || !l.is_ascii())
    {
        return Err(InpError::SelfCheck {
            reason: format!("line {} is too long or not ASCII", bad + 1),
        });
    }
    let back = parse_inp(&out).map_err(|e| InpError::SelfCheck {
        reason: e.to_string(),
    })?;
    compare_meshes(mesh, &back.mesh).map_err(|reason| InpError::SelfCheck { reason })?;
    Ok(out)
}

fn check_heading(h: &str) -> Result<Vec<&str>, InpError> {
    let bad = |reason: &str| InpError::BadHeading {
        reason: reason.to_string(),
    };
    let lines: Vec<&str> = h.lines().collect();
    for l in &lines {
        if !l.chars().all(|c| c.is_ascii() && !c.is_ascii_control()) {
            return Err(bad("only printable ASCII is allowed"));
        }
        if l.trim_start().starts_with('*') {
            return Err(bad("a heading line must not start with `*`"));
        }
        if l.len() > MAX_LINE {
            return Err(bad("a heading line is longer than 256 characters"));
        }
    }
    Ok(lines)
}

fn validate_for_write(mesh: &Mesh) -> Result<(), InpError> {
    mesh.check()
        .map_err(|reason| InpError::InvalidMesh { reason })?;
    let mut names: HashMap<String, (&'static str, &str)> = HashMap::new();
    let all_names = mesh
        .components
        .iter()
        .map(|c| ("component", c.name.as_str()))
        .chain(
            mesh.element_sets
                .keys()
                .map(|n| ("element set", n.as_str())),
        )
        .chain(mesh.node_sets.keys().map(|n| ("node set", n.as_str())));
    for (what, name) in all_names {
        validate_name(name).map_err(|problem| InpError::InvalidName {
            what,
            name: name.to_string(),
            problem,
        })?;
        if let Some((other_what, other)) = names.insert(name.to_ascii_uppercase(), (what, name)) {
            return Err(InpError::DuplicateName {
                what,
                name: name.to_string(),
                other_what,
                other: other.to_string(),
            });
        }
    }
    for (what, ids) in [("node", &mesh.node_ids), ("element", &mesh.element_ids)] {
        let mut seen = FxHashSet::with_capacity_and_hasher(ids.len(), Default::default());
        for &id in ids {
            if id == 0 || id > MAX_ID {
                return Err(InpError::IdOutOfRange { what, id });
            }
            if !seen.insert(id) {
                return Err(InpError::DuplicateId { what, id });
            }
        }
    }
    for (x, &id) in mesh.nodes.iter().zip(&mesh.node_ids) {
        if let Some(&value) = x.iter().find(|v| !writable(**v)) {
            return Err(InpError::NonFinite { node_id: id, value });
        }
    }
    Ok(())
}

/// Compares a mesh with its re-read deck by ids: coordinates to the number format's bound
/// ([`MAX_REL_ERROR`] relative; exact for 0.1 ≤ |x| < 10¹⁵), connectivity,
/// components, kinds and sets exactly (sets as ordered lists after dropping repeats).
pub(crate) fn compare_meshes(a: &Mesh, b: &Mesh) -> Result<(), String> {
    if a.nodes.len() != b.nodes.len() || a.elements.len() != b.elements.len() {
        return Err(format!(
            "{} nodes / {} elements became {} / {}",
            a.nodes.len(),
            a.elements.len(),
            b.nodes.len(),
            b.elements.len()
        ));
    }
    let bn: FxHashMap<u64, usize> = b
        .node_ids
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i))
        .collect();
    let be: FxHashMap<u64, usize> = b
        .element_ids
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i))
        .collect();
    for (i, &id) in a.node_ids.iter().enumerate() {
        let j = *bn.get(&id).ok_or(format!("node {id} is missing"))?;
        for k in 0..3 {
            let (u, v) = (a.nodes[i][k], b.nodes[j][k]);
            if (u - v).abs() > MAX_REL_ERROR * u.abs() {
                return Err(format!("node {id} coordinate {k}: {u:e} became {v:e}"));
            }
        }
    }
    for (i, &id) in a.element_ids.iter().enumerate() {
        let j = *be.get(&id).ok_or(format!("element {id} is missing"))?;
        let (ea, eb) = (&a.elements[i], &b.elements[j]);
        let same_nodes = ea.kind == eb.kind
            && ea
                .nodes()
                .iter()
                .zip(eb.nodes())
                .all(|(&p, &q)| a.node_ids[p as usize] == b.node_ids[q as usize]);
        if !same_nodes {
            return Err(format!("element {id} changed"));
        }
        let ca = &a.components[a.element_component[i] as usize];
        let cb = &b.components[b.element_component[j] as usize];
        if ca != cb {
            return Err(format!(
                "element {id} moved from component {} to {}",
                ca.name, cb.name
            ));
        }
    }
    for c in &a.components {
        if b.component_index(&c.name)
            .and_then(|i| b.components.get(i as usize))
            != Some(c)
        {
            return Err(format!("component {} is missing or changed kind", c.name));
        }
    }
    let set_ids = |ids: &[u64], members: &[u32]| -> Vec<u64> {
        let mut seen = HashSet::new();
        members
            .iter()
            .map(|&m| ids[m as usize])
            .filter(|id| seen.insert(*id))
            .collect()
    };
    for (what, sa, sb, ia, ib) in [
        (
            "element set",
            &a.element_sets,
            &b.element_sets,
            &a.element_ids,
            &b.element_ids,
        ),
        (
            "node set",
            &a.node_sets,
            &b.node_sets,
            &a.node_ids,
            &b.node_ids,
        ),
    ] {
        if sa.len() != sb.len() {
            return Err(format!("{} {what}s became {}", sa.len(), sb.len()));
        }
        for (name, ma) in sa {
            let mb = sb.get(name).ok_or(format!("{what} {name} is missing"))?;
            if set_ids(ia, ma) != set_ids(ib, mb) {
                return Err(format!("{what} {name} changed"));
            }
        }
    }
    Ok(())
}
