//! Abaqus `.inp` writer and strict reader for **flat** decks (no `*PART` / `*INSTANCE`).
//!
//! # Writing
//! [`write_inp`] / [`to_inp_string`] emit `*HEADING`, `*NODE`, one
//! `*ELEMENT, TYPE=…, ELSET=<component>` block per component × element kind, then the extra
//! element sets (`*ELSET`) and node sets (`*NSET`), keeping [`Mesh::node_ids`] and
//! [`Mesh::element_ids`]. Component kinds (thin/bulk) travel in comment lines
//! (`** component <NAME> thin`), which solvers ignore and [`parse_inp`] reads back.
//!
//! Before writing, the writer enforces the limits of the Abaqus input syntax (Abaqus Analysis
//! User's Guide, "Input syntax rules": 7-bit ASCII, lines of at most 256 characters, names of at
//! most 80 characters starting with a letter, at most 16 entries per data line; "Node definition"
//! and "Element definition": ids positive, at most 999,999,999) plus our own stricter rules: set
//! names `[A-Za-z0-9_]` only (`-` is not allowed either) and unique after upper-casing (CalculiX
//! upper-cases names, so `lv` and `LV` would merge) across components, element sets and node sets;
//! ids unique; finite coordinates. It then re-parses its own output and compares it with the mesh.
//!
//! # Number format
//! Node lines are `id,x,y,z` with each coordinate at most 20 characters, from the shared
//! formatter [`crate::inp_text`]: the shortest text that reads back exactly whenever it fits in
//! 20 characters (always for 0.1 ≤ |x| < 10¹⁵), else the most digits that fit (≥ 13
//! significant digits, relative error ≤ [`crate::inp_text::MAX_REL_ERROR`] ≈ 5 · 10⁻¹³).
//! Abaqus allows at most 20 characters per number and ccx 2.20 reads no more. Coordinates must
//! be finite with |x| ≤ 10³⁰. The self-check and the tests assert these bounds.
//!
//! # Reading
//! [`parse_inp`] understands `*HEADING`, `*NODE` (optional `NSET=`), `*ELEMENT` (`TYPE=`
//! required, `ELSET=` optional, data continued over several lines when a line ends with a
//! comma), `*ELSET` / `*NSET` (ids, names of earlier sets, or `GENERATE` triples), `**` comments,
//! keywords and parameters in any case and with blanks. Every other keyword is skipped with its
//! data lines, so template decks with `*MATERIAL`, `*STEP`, … can be read for their mesh; all
//! keyword blocks are listed in [`InpDeck::blocks`] with their line ranges, so a caller can
//! later rewrite only the `*NODE` data lines of a template.
//!
//! Malformed input is an [`InpError::Parse`] naming the line and keyword, never a panic:
//! bad numbers or ids, wrong node counts, unknown node ids in elements or sets, duplicate node
//! or element ids (Abaqus would silently keep the last), unknown element types, and the
//! constructs a flat deck must not contain (`*INCLUDE`, `*PARAMETER`, `*PART`, `*INSTANCE`,
//! `*ASSEMBLY`). Sets must refer to nodes and elements defined above them.
//!
//! Elements of an `*ELEMENT` block without `ELSET=` go to the component
//! [`UNASSIGNED_COMPONENT`]. Integration variants (C3D8R, C3D8I, C3D4H, …) are read as their
//! node layout and written back as the plain type (C3D8, C3D4, …).

use std::collections::hash_map::Entry;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt::Write as _;
use std::ops::Range;
use std::path::{Path, PathBuf};

use rustc_hash::{FxHashMap, FxHashSet};

use crate::element::{Element, ElementKind};
use crate::fsutil::atomic_write;
use crate::inp_text::{
    MAX_ABS, MAX_REL_ERROR, push_element_line, push_id_lines, push_node_line, writable,
};
use crate::mesh::{ComponentKind, Mesh};

/// Largest id Abaqus accepts.
pub const MAX_ID: u64 = 999_999_999;
/// Longest line Abaqus accepts.
pub const MAX_LINE: usize = 256;
/// Longest name Abaqus accepts.
pub const MAX_NAME: usize = 80;
// Defined beside the id-line formatter that uses it (inp_text imports nothing from this module).
pub use crate::inp_text::SET_ENTRIES_PER_LINE;
/// Component for elements of an `*ELEMENT` block without `ELSET=`.
pub const UNASSIGNED_COMPONENT: &str = "UNASSIGNED";

/// Why a name cannot be used in a deck.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum NameProblem {
    #[error("it is empty")]
    Empty,
    #[error("it has {len} characters (at most {MAX_NAME})")]
    TooLong { len: usize },
    #[error("it does not start with an ASCII letter")]
    BadStart,
    #[error("it contains {ch:?} (only A-Z, a-z, 0-9, `_` and `-` are allowed)")]
    BadChar { ch: char },
}

/// What went wrong in a parsed line (see [`InpError::Parse`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ParseProblem {
    #[error("`{token}` is not a finite number")]
    BadNumber { token: String },
    #[error("`{token}` is not an id in 1..=999999999")]
    BadId { token: String },
    #[error("node {node} has {found} coordinates (expected 3)")]
    CoordinateCount { node: u64, found: usize },
    #[error("element {element} of type {element_type} has {found} nodes (expected {expected})")]
    NodeCount {
        element: u64,
        element_type: String,
        expected: usize,
        found: usize,
    },
    #[error("element {element} refers to undefined node {node}")]
    UnknownNode { element: u64, node: u64 },
    #[error("node {id} is defined twice (first on line {first_line})")]
    DuplicateNode { id: u64, first_line: usize },
    #[error("element {id} is defined twice (first on line {first_line})")]
    DuplicateElement { id: u64, first_line: usize },
    #[error(
        "unknown or unsupported element type `{name}` (supported: C3D4, C3D5, C3D6, C3D8 and variants)"
    )]
    UnknownElementType { name: String },
    #[error("missing parameter {parameter}=")]
    MissingParameter { parameter: &'static str },
    #[error(
        "*{keyword} is not allowed in a flat deck (hint: flatten the deck; includes, parameters, parts and instances are refused)"
    )]
    Forbidden { keyword: String },
    #[error("data line before any keyword")]
    DataBeforeKeyword,
    #[error("non-ASCII character (decks must be 7-bit ASCII)")]
    NonAscii,
    #[error("set {set} refers to undefined {what} {id}")]
    UnknownSetMember {
        set: String,
        what: &'static str,
        id: u64,
    },
    #[error("set {set} refers to undefined set `{name}`")]
    UnknownSet { set: String, name: String },
    #[error("bad GENERATE line: {reason}")]
    BadGenerate { reason: String },
    #[error("element {element} is continued (line ends with a comma) but its data never ends")]
    Unterminated { element: u64 },
    #[error("invalid name `{name}`: {problem}")]
    BadName { name: String, problem: NameProblem },
    #[error("more than 65535 components")]
    TooManyComponents,
}

/// Errors of the `.inp` reader and writer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum InpError {
    #[error("failed to read `{path}`")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("failed to write `{path}`")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("line {line} ({}): {problem}", keyword_label(keyword))]
    Parse {
        line: usize,
        keyword: String,
        problem: ParseProblem,
    },
    #[error("invalid {what} name `{name}`: {problem}")]
    InvalidName {
        what: &'static str,
        name: String,
        problem: NameProblem,
    },
    #[error(
        "{what} name `{name}` collides with {other_what} `{other}` (names must be unique after upper-casing)"
    )]
    DuplicateName {
        what: &'static str,
        name: String,
        other_what: &'static str,
        other: String,
    },
    #[error("{what} id {id} is outside 1..=999999999")]
    IdOutOfRange { what: &'static str, id: u64 },
    #[error("{what} id {id} is used twice")]
    DuplicateId { what: &'static str, id: u64 },
    #[error(
        "node {node_id} has a coordinate that cannot be written ({value}; finite values with |x| <= {MAX_ABS:e} only)"
    )]
    NonFinite { node_id: u64, value: f64 },
    #[error("invalid heading: {reason}")]
    BadHeading { reason: String },
    #[error("mesh is inconsistent: {reason}")]
    InvalidMesh { reason: String },
    #[error(
        "the written deck does not read back as the mesh: {reason} (this is a bug in the writer)"
    )]
    SelfCheck { reason: String },
}

fn keyword_label(k: &str) -> String {
    if k.is_empty() {
        "before any keyword".to_string()
    } else {
        format!("*{k}")
    }
}

/// Checks a set / component name against the deck rules (ASCII letter first, then
/// `[A-Za-z0-9_]`, at most 80 characters).
pub fn validate_name(name: &str) -> Result<(), NameProblem> {
    let Some(first) = name.chars().next() else {
        return Err(NameProblem::Empty);
    };
    if name.chars().count() > MAX_NAME {
        return Err(NameProblem::TooLong {
            len: name.chars().count(),
        });
    }
    if !first.is_ascii_alphabetic() {
        return Err(NameProblem::BadStart);
    }
    if let Some(ch) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '_'))
    {
        return Err(NameProblem::BadChar { ch });
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------------------------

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

// ---------------------------------------------------------------------------------------------
// Reader
// ---------------------------------------------------------------------------------------------

/// One keyword block of a parsed deck.
#[derive(Debug, Clone, PartialEq)]
pub struct KeywordBlock {
    /// Keyword upper-cased with blanks removed, without the `*` (`NODE`, `SOLIDSECTION`, …).
    pub keyword: String,
    /// Parameters: names upper-cased without blanks; values as written (blanks removed).
    pub params: Vec<(String, Option<String>)>,
    /// 1-based line number of the keyword line.
    pub line: usize,
    /// 0-based range of the lines after the keyword line(s) up to the next keyword (data and
    /// comment lines), as indices into `text.lines()`.
    pub data_lines: Range<usize>,
}

impl KeywordBlock {
    /// Value of parameter `name` (case-insensitive).
    pub fn param(&self, name: &str) -> Option<&str> {
        self.params
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .and_then(|(_, v)| v.as_deref())
    }
    /// Whether flag parameter `name` is present (case-insensitive).
    pub fn has_param(&self, name: &str) -> bool {
        self.params
            .iter()
            .any(|(k, _)| k.eq_ignore_ascii_case(name))
    }
}

/// A parsed flat deck.
#[derive(Debug, Clone, PartialEq)]
pub struct InpDeck {
    /// The `*HEADING` data lines.
    pub heading: Vec<String>,
    /// The mesh (nodes, elements, components, sets).
    pub mesh: Mesh,
    /// Every keyword block in file order, including the mesh ones.
    pub blocks: Vec<KeywordBlock>,
}

/// Reads a flat deck's mesh from a file (see [`parse_inp`]).
pub fn read_inp(path: &Path) -> Result<Mesh, InpError> {
    Ok(read_inp_deck(path)?.mesh)
}

/// Reads a flat deck from a file, keeping the heading and keyword blocks.
pub fn read_inp_deck(path: &Path) -> Result<InpDeck, InpError> {
    let bytes = std::fs::read(path).map_err(|source| InpError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    // Non-UTF-8 input is non-ASCII input; report the first such line instead of an io error.
    match String::from_utf8(bytes) {
        Ok(text) => parse_inp(&text),
        Err(e) => {
            let upto = &e.as_bytes()[..e.utf8_error().valid_up_to()];
            let line = upto.iter().filter(|&&b| b == b'\n').count() + 1;
            Err(InpError::Parse {
                line,
                keyword: String::new(),
                problem: ParseProblem::NonAscii,
            })
        }
    }
}

enum Block {
    None,
    Heading,
    Node {
        nset: Option<String>,
    },
    Element {
        kind: ElementKind,
        type_name: String,
        comp: u16,
    },
    Set {
        node: bool,
        name: String,
        generate: bool,
    },
    Skip,
}

struct Parser {
    mesh: Mesh,
    heading: Vec<String>,
    blocks: Vec<KeywordBlock>,
    node_index: FxHashMap<u64, (u32, usize)>,
    element_index: FxHashMap<u64, (u32, usize)>,
    comp_kinds: HashMap<String, ComponentKind>,
    /// Members of each set so far (by the set's key in the mesh), for dropping repeats.
    node_set_members: FxHashMap<String, FxHashSet<u32>>,
    element_set_members: FxHashMap<String, FxHashSet<u32>>,
    line: usize,
    keyword: String,
}

impl Parser {
    fn err(&self, problem: ParseProblem) -> InpError {
        InpError::Parse {
            line: self.line,
            keyword: self.keyword.clone(),
            problem,
        }
    }

    fn component(&mut self, name: &str) -> Result<u16, InpError> {
        if let Some(c) = self.mesh.component_index(name) {
            return Ok(c);
        }
        if self.mesh.components.len() >= u16::MAX as usize {
            return Err(self.err(ParseProblem::TooManyComponents));
        }
        let kind = self
            .comp_kinds
            .get(&name.to_ascii_uppercase())
            .copied()
            .unwrap_or(ComponentKind::Bulk);
        Ok(self.mesh.add_component(name, kind))
    }

    fn parse_id(&self, tok: &str) -> Result<u64, InpError> {
        id_token(tok).map_err(|problem| self.err(problem))
    }

    fn set_name(&self, v: Option<&str>, parameter: &'static str) -> Result<String, InpError> {
        let name = v.ok_or_else(|| self.err(ParseProblem::MissingParameter { parameter }))?;
        validate_name(name).map_err(|problem| {
            self.err(ParseProblem::BadName {
                name: name.to_string(),
                problem,
            })
        })?;
        Ok(name.to_string())
    }

    /// Adds members to a node or element set (extending an existing one, as Abaqus does),
    /// dropping repeats. Each set keeps a hash set of its members while parsing, so a member
    /// costs one lookup however long the set is.
    fn add_to_set(&mut self, node: bool, name: &str, members: impl IntoIterator<Item = u32>) {
        let (sets, seen) = if node {
            (&mut self.mesh.node_sets, &mut self.node_set_members)
        } else {
            (&mut self.mesh.element_sets, &mut self.element_set_members)
        };
        let key = if sets.contains_key(name) {
            name.to_string()
        } else {
            sets.keys()
                .find(|k| k.eq_ignore_ascii_case(name))
                .cloned()
                .unwrap_or_else(|| name.to_string())
        };
        let set = sets.entry(key.clone()).or_default();
        let seen = seen.entry(key).or_default();
        set.extend(members.into_iter().filter(|m| seen.insert(*m)));
    }

    fn set_data(
        &mut self,
        node: bool,
        name: &str,
        generate: bool,
        toks: &[&str],
    ) -> Result<(), InpError> {
        let what = if node { "node" } else { "element" };
        let lookup = |p: &Parser, id: u64| -> Result<u32, InpError> {
            let idx = if node {
                p.node_index.get(&id)
            } else {
                p.element_index.get(&id)
            };
            idx.map(|v| v.0).ok_or_else(|| {
                p.err(ParseProblem::UnknownSetMember {
                    set: name.to_string(),
                    what,
                    id,
                })
            })
        };
        let mut members = Vec::new();
        if generate {
            if toks.len() < 2 || toks.len() > 3 {
                return Err(self.err(ParseProblem::BadGenerate {
                    reason: format!("expected start, end[, step], found {} values", toks.len()),
                }));
            }
            let a = self.parse_id(toks[0])?;
            let b = self.parse_id(toks[1])?;
            let step = if toks.len() == 3 {
                self.parse_id(toks[2])?
            } else {
                1
            };
            if b < a {
                return Err(self.err(ParseProblem::BadGenerate {
                    reason: format!("end {b} < start {a}"),
                }));
            }
            // A range longer than the number of defined ids must name an undefined one; checking
            // this first bounds the work on hostile input (e.g. 1, 999999999, 1).
            let count = (b - a) / step + 1;
            let defined = if node {
                self.node_index.len()
            } else {
                self.element_index.len()
            };
            if count as usize > defined {
                let missing = (0..count).map(|k| a + k * step).find(|id| {
                    !(if node {
                        self.node_index.contains_key(id)
                    } else {
                        self.element_index.contains_key(id)
                    })
                });
                let id = missing.unwrap_or(a);
                return Err(self.err(ParseProblem::UnknownSetMember {
                    set: name.to_string(),
                    what,
                    id,
                }));
            }
            let mut id = a;
            while id <= b {
                members.push(lookup(self, id)?);
                id += step;
            }
        } else {
            for t in toks {
                if t.starts_with(|c: char| c.is_ascii_alphabetic()) {
                    members.extend(self.named_set_members(node, name, t)?);
                } else {
                    let id = self.parse_id(t)?;
                    members.push(lookup(self, id)?);
                }
            }
        }
        self.add_to_set(node, name, members);
        Ok(())
    }

    fn named_set_members(&self, node: bool, set: &str, other: &str) -> Result<Vec<u32>, InpError> {
        let sets = if node {
            &self.mesh.node_sets
        } else {
            &self.mesh.element_sets
        };
        if let Some((_, m)) = sets.iter().find(|(k, _)| k.eq_ignore_ascii_case(other)) {
            return Ok(m.clone());
        }
        if let Some(c) = self.mesh.component_index(other).filter(|_| !node) {
            return Ok(self.mesh.component_elements(c).collect());
        }
        Err(self.err(ParseProblem::UnknownSet {
            set: set.to_string(),
            name: other.to_string(),
        }))
    }
}

/// An id in 1..=[`MAX_ID`].
#[inline]
fn id_token(tok: &str) -> Result<u64, ParseProblem> {
    // Fast path for the common 1–9 plain digits (at most MAX_ID); anything else goes through
    // `parse`, which also accepts a `+` and leading zeros.
    let b = tok.as_bytes();
    if !b.is_empty() && b.len() <= 9 && b.iter().all(u8::is_ascii_digit) {
        let v = b.iter().fold(0u64, |v, &c| v * 10 + u64::from(c - b'0'));
        if v >= 1 {
            return Ok(v);
        }
    }
    match tok.parse::<u64>() {
        Ok(v) if (1..=MAX_ID).contains(&v) => Ok(v),
        _ => Err(ParseProblem::BadId {
            token: tok.to_string(),
        }),
    }
}

/// A finite number.
#[inline]
fn f64_token(tok: &str) -> Result<f64, ParseProblem> {
    // Only digits, signs, points and exponents (no `inf`, `NaN`); Fortran exponents (1.0D+3)
    // are valid Abaqus input. One pass for both checks.
    let mut ok = !tok.is_empty();
    let mut fortran = false;
    for b in tok.bytes() {
        match b {
            b'0'..=b'9' | b'+' | b'-' | b'.' | b'e' | b'E' => {}
            b'd' | b'D' => fortran = true,
            _ => ok = false,
        }
    }
    let replaced;
    let t = if fortran {
        replaced = tok.replace(['d', 'D'], "e");
        replaced.as_str()
    } else {
        tok
    };
    match t.parse::<f64>() {
        Ok(v) if ok && v.is_finite() => Ok(v),
        _ => Err(ParseProblem::BadNumber {
            token: tok.to_string(),
        }),
    }
}

/// What one line of a `*NODE` or `*ELEMENT` block holds (parsed in parallel, applied in order).
enum DataLine<T> {
    /// Empty line.
    Skip,
    /// `**` comment (may carry a component kind).
    Comment,
    Data(T),
    Bad(ParseProblem),
}

/// Classifies a raw line of a data block as the sequential reader does: comments first (they
/// may hold any bytes), then the 7-bit check, then empty lines.
fn data_line<'a, T>(
    raw: &'a str,
    toks: &mut Vec<&'a str>,
    parse: impl FnOnce(&[&str]) -> Result<T, ParseProblem>,
) -> DataLine<T> {
    let trimmed = raw.trim();
    if trimmed.starts_with("**") {
        return DataLine::Comment;
    }
    if !raw.is_ascii() {
        return DataLine::Bad(ParseProblem::NonAscii);
    }
    if trimmed.is_empty() {
        return DataLine::Skip;
    }
    fill_tokens(trimmed, toks);
    trim_trailing_empty(toks);
    match parse(toks) {
        Ok(v) => DataLine::Data(v),
        Err(e) => DataLine::Bad(e),
    }
}

/// `id, x, y, z[, direction cosines]` of a `*NODE` data line.
fn node_data(toks: &[&str]) -> Result<(u64, [f64; 3]), ParseProblem> {
    let id = id_token(toks[0])?;
    let coords = &toks[1..];
    if coords.len() < 3 || coords.len() > 6 {
        return Err(ParseProblem::CoordinateCount {
            node: id,
            found: coords.len(),
        });
    }
    let mut x = [0.0; 3];
    for (k, t) in coords.iter().enumerate() {
        // Values after the three coordinates are direction cosines: checked, unused.
        let v = f64_token(t)?;
        if k < 3 {
            x[k] = v;
        }
    }
    Ok((id, x))
}

/// `id, n1, …` of a complete element (all its tokens, continuation lines joined).
fn element_data(
    toks: &[&str],
    kind: ElementKind,
    type_name: &str,
    node_index: &FxHashMap<u64, (u32, usize)>,
) -> Result<(u64, [u32; 8]), ParseProblem> {
    let id = id_token(toks[0])?;
    if toks.len() != 1 + kind.n_nodes() {
        return Err(ParseProblem::NodeCount {
            element: id,
            element_type: type_name.to_string(),
            expected: kind.n_nodes(),
            found: toks.len() - 1,
        });
    }
    let mut conn = [0u32; 8];
    for (c, t) in conn.iter_mut().zip(&toks[1..]) {
        let nid = id_token(t)?;
        let &(idx, _) = node_index.get(&nid).ok_or(ParseProblem::UnknownNode {
            element: id,
            node: nid,
        })?;
        *c = idx;
    }
    Ok((id, conn))
}

/// Element connectivity from its ids (`id, n1, …`), as [`element_data`] checks it.
fn element_conn(
    ids: &[u64],
    kind: ElementKind,
    type_name: &str,
    node_index: &FxHashMap<u64, (u32, usize)>,
) -> Result<(u64, [u32; 8]), ParseProblem> {
    let id = ids[0];
    if ids.len() != 1 + kind.n_nodes() {
        return Err(ParseProblem::NodeCount {
            element: id,
            element_type: type_name.to_string(),
            expected: kind.n_nodes(),
            found: ids.len() - 1,
        });
    }
    let mut conn = [0u32; 8];
    for (c, &nid) in conn.iter_mut().zip(&ids[1..]) {
        let &(idx, _) = node_index.get(&nid).ok_or(ParseProblem::UnknownNode {
            element: id,
            node: nid,
        })?;
        *c = idx;
    }
    Ok((id, conn))
}

/// The ids of a data line made only of 1–9-digit positive integers separated by commas, with
/// blanks around them (the element lines every writer emits), in one pass over its bytes; at
/// most 9 of them (the linear solids). `None` for anything else, which then goes through the
/// general tokeniser and [`id_token`] (signs, leading zeros in long ids, comments, empty
/// fields, non-ASCII, errors): the result is the same as theirs for every line this accepts.
/// Tokenising first and then parsing each token was two thirds of reading an element line.
#[inline]
fn plain_ids(raw: &str) -> Option<([u64; 9], usize)> {
    let mut ids = [0u64; 9];
    let mut n = 0;
    let b = raw.as_bytes();
    let mut i = 0;
    loop {
        while i < b.len() && BLANK[b[i] as usize] {
            i += 1;
        }
        let start = i;
        let mut v = 0u64;
        while i < b.len() && b[i].is_ascii_digit() {
            v = v * 10 + u64::from(b[i] - b'0');
            i += 1;
        }
        if i == start || i - start > 9 || v == 0 || n == ids.len() {
            return None;
        }
        ids[n] = v;
        n += 1;
        while i < b.len() && BLANK[b[i] as usize] {
            i += 1;
        }
        if i == b.len() {
            return Some((ids, n));
        }
        if b[i] != b',' {
            return None;
        }
        i += 1;
    }
}

/// Lines per parallel task of a data block (below this, one thread parses the block).
const PAR_LINES: usize = 4096;

/// Parses the data lines `lines[from..]` of a block up to the next keyword line in parallel
/// and returns them with the index of that keyword line.
fn par_data_lines<T: Send>(
    lines: &[&str],
    from: usize,
    parse: impl Fn(&[&str]) -> Result<T, ParseProblem> + Sync,
) -> (Vec<DataLine<T>>, usize) {
    par_lines(lines, from, |raw, toks| data_line(raw, toks, &parse))
}

/// [`par_data_lines`] with a classifier of whole raw lines.
fn par_lines<'a, T: Send>(
    lines: &[&'a str],
    from: usize,
    classify: impl Fn(&'a str, &mut Vec<&'a str>) -> DataLine<T> + Sync,
) -> (Vec<DataLine<T>>, usize) {
    use rayon::prelude::*;
    let end = lines[from..]
        .iter()
        .position(|l| {
            let t = l.trim_start();
            t.starts_with('*') && !t.starts_with("**")
        })
        .map_or(lines.len(), |k| from + k);
    let out = lines[from..end]
        .par_iter()
        .with_min_len(PAR_LINES)
        .map_init(|| Vec::with_capacity(16), |toks, raw| classify(raw, toks))
        .collect();
    (out, end)
}

/// Splits a data line into trimmed tokens in `out`; a trailing comma gives a trailing empty
/// token.
/// Same result as `line.split(',').map(str::trim)` on the ASCII lines it is called with: commas
/// found by memchr's vectorised iterator over the whole line, fields trimmed of the ASCII
/// blanks `str::trim` removes (the std version costs a memchr call per field and a
/// Unicode-aware trim; a byte loop was no faster, callgrind).
fn fill_tokens<'a>(line: &'a str, out: &mut Vec<&'a str>) {
    out.clear();
    let mut start = 0;
    for k in memchr::memchr_iter(b',', line.as_bytes()) {
        out.push(trim_blank(&line[start..k]));
        start = k + 1;
    }
    out.push(trim_blank(&line[start..]));
}

#[inline]
fn trim_blank(s: &str) -> &str {
    let b = s.as_bytes();
    let (mut i, mut j) = (0, b.len());
    while i < j && BLANK[b[i] as usize] {
        i += 1;
    }
    while j > i && BLANK[b[j - 1] as usize] {
        j -= 1;
    }
    // Only ASCII bytes were removed, so the slice is on char boundaries.
    &s[i..j]
}

/// The ASCII bytes `str::trim` removes.
const BLANK: [bool; 256] = {
    let mut t = [false; 256];
    t[b' ' as usize] = true;
    t[b'\t' as usize] = true;
    t[b'\n' as usize] = true;
    t[b'\r' as usize] = true;
    t[0x0b] = true;
    t[0x0c] = true;
    t
};

/// Parses keyword text (possibly joined continuation lines) into keyword and parameters.
fn parse_keyword(text: &str) -> (String, Vec<(String, Option<String>)>) {
    let compact: String = text
        .trim_start()
        .trim_start_matches('*')
        .chars()
        .filter(|c| !c.is_whitespace())
        .collect();
    let mut parts = compact.split(',');
    let keyword = parts.next().unwrap_or("").to_ascii_uppercase();
    let params = parts
        .filter(|p| !p.is_empty())
        .map(|p| match p.split_once('=') {
            Some((k, v)) => (k.to_ascii_uppercase(), Some(v.to_string())),
            None => (p.to_ascii_uppercase(), None),
        })
        .collect();
    (keyword, params)
}

/// A `**` comment line: our writer's component comments carry the thin/bulk kind.
fn comment_line(p: &mut Parser, trimmed: &str) {
    let mut w = trimmed.trim_start_matches('*').split_whitespace();
    if let (Some("component"), Some(name), Some(kind), None) =
        (w.next(), w.next(), w.next(), w.next())
    {
        let kind = match kind {
            "thin" => Some(ComponentKind::Thin),
            "bulk" => Some(ComponentKind::Bulk),
            _ => None,
        };
        if let Some(kind) = kind {
            p.comp_kinds.insert(name.to_ascii_uppercase(), kind);
        }
    }
}

/// Applies the parsed lines of a data block (from line index `from`) in file order: comments
/// and empty lines as the sequential reader treats them, the first bad line as the error.
fn apply_data_lines<T>(
    p: &mut Parser,
    lines: &[&str],
    from: usize,
    items: Vec<DataLine<T>>,
    mut apply: impl FnMut(&mut Parser, T) -> Result<(), InpError>,
) -> Result<(), InpError> {
    for (k, item) in items.into_iter().enumerate() {
        p.line = from + k + 1;
        match item {
            DataLine::Skip => {}
            DataLine::Comment => comment_line(p, lines[from + k].trim()),
            DataLine::Bad(problem) => return Err(p.err(problem)),
            DataLine::Data(v) => apply(p, v)?,
        }
    }
    Ok(())
}

/// The data lines of a `*NODE` block from line index `from`, parsed in parallel and applied
/// in file order (first error by line, duplicates against everything before). Returns the
/// index of the next keyword line.
fn node_block(
    p: &mut Parser,
    lines: &[&str],
    from: usize,
    nset: Option<&str>,
) -> Result<usize, InpError> {
    let (items, end) = par_data_lines(lines, from, node_data);
    p.mesh.nodes.reserve(items.len());
    p.mesh.node_ids.reserve(items.len());
    apply_data_lines(p, lines, from, items, |p, (id, x)| {
        let idx = p.mesh.nodes.len() as u32;
        match p.node_index.entry(id) {
            Entry::Occupied(e) => {
                let first_line = e.get().1;
                return Err(p.err(ParseProblem::DuplicateNode { id, first_line }));
            }
            Entry::Vacant(e) => {
                e.insert((idx, p.line));
            }
        }
        p.mesh.nodes.push(x);
        p.mesh.node_ids.push(id);
        if let Some(n) = nset {
            p.add_to_set(true, n, [idx]);
        }
        Ok(())
    })?;
    Ok(end)
}

/// Adds a parsed element (its first line is `p.line`), refusing a duplicate id.
fn push_element(
    p: &mut Parser,
    id: u64,
    kind: ElementKind,
    conn: &[u32; 8],
    comp: u16,
) -> Result<(), InpError> {
    let idx = p.mesh.elements.len() as u32;
    match p.element_index.entry(id) {
        Entry::Occupied(e) => {
            let first_line = e.get().1;
            return Err(p.err(ParseProblem::DuplicateElement { id, first_line }));
        }
        Entry::Vacant(e) => {
            e.insert((idx, p.line));
        }
    }
    p.mesh
        .elements
        .push(Element::new(kind, &conn[..kind.n_nodes()]));
    p.mesh.element_ids.push(id);
    p.mesh.element_component.push(comp);
    Ok(())
}

/// The data lines of an `*ELEMENT` block from line index `from` when no element is continued
/// over lines (then every line is one element): parsed in parallel, applied in file order.
/// `None` when a data line ends with a comma (the sequential reader joins those).
fn element_block(
    p: &mut Parser,
    lines: &[&str],
    from: usize,
    kind: ElementKind,
    type_name: &str,
    comp: u16,
) -> Result<Option<usize>, InpError> {
    let continued = lines[from..]
        .iter()
        .map(|l| l.trim())
        .take_while(|t| !t.starts_with('*') || t.starts_with("**"))
        .any(|t| !t.starts_with("**") && t.ends_with(','));
    if continued {
        return Ok(None);
    }
    let index = &p.node_index;
    let (items, end) = par_lines(lines, from, |raw, toks| match plain_ids(raw) {
        Some((ids, n)) => match element_conn(&ids[..n], kind, type_name, index) {
            Ok(v) => DataLine::Data(v),
            Err(e) => DataLine::Bad(e),
        },
        None => data_line(raw, toks, |toks| element_data(toks, kind, type_name, index)),
    });
    p.mesh.elements.reserve(items.len());
    apply_data_lines(p, lines, from, items, |p, (id, conn)| {
        push_element(p, id, kind, &conn, comp)
    })?;
    Ok(Some(end))
}

/// Parses a flat deck (see the module docs for what is accepted and refused).
pub fn parse_inp(text: &str) -> Result<InpDeck, InpError> {
    let lines: Vec<&str> = crate::inp_text::lines(text);
    let mut p = Parser {
        mesh: Mesh::new(),
        heading: Vec::new(),
        blocks: Vec::new(),
        node_index: FxHashMap::with_capacity_and_hasher(text.len() / 80, Default::default()),
        element_index: FxHashMap::with_capacity_and_hasher(text.len() / 80, Default::default()),
        comp_kinds: HashMap::new(),
        node_set_members: FxHashMap::default(),
        element_set_members: FxHashMap::default(),
        line: 0,
        keyword: String::new(),
    };
    let mut block = Block::None;
    // Pending element data continued over lines: (first line, tokens so far).
    let mut pending: Vec<&str> = Vec::new();
    // Tokens of the current data line (one buffer for all lines).
    let mut toks: Vec<&str> = Vec::with_capacity(16);
    let mut pending_line = 0usize;
    let mut i = 0usize;
    while i < lines.len() {
        let raw = lines[i];
        p.line = i + 1;
        i += 1;
        let trimmed = raw.trim();
        if trimmed.starts_with("**") {
            comment_line(&mut p, trimmed);
            continue;
        }
        if !raw.is_ascii() {
            return Err(p.err(ParseProblem::NonAscii));
        }
        if trimmed.is_empty() {
            continue;
        }
        if trimmed.starts_with('*') {
            if !pending.is_empty() {
                let element = pending.first().and_then(|t| t.parse().ok()).unwrap_or(0);
                p.line = pending_line;
                return Err(p.err(ParseProblem::Unterminated { element }));
            }
            let first_line = i; // 1-based number of this keyword line
            // A keyword line ending with a comma continues on the next line.
            let mut text = trimmed.to_string();
            while text.ends_with(',') && i < lines.len() && !lines[i].trim().starts_with('*') {
                if !lines[i].is_ascii() {
                    p.line = i + 1;
                    return Err(p.err(ParseProblem::NonAscii));
                }
                text.push_str(lines[i].trim());
                i += 1;
            }
            let (keyword, params) = parse_keyword(&text);
            p.keyword = keyword.clone();
            p.line = first_line;
            if let Some(last) = p.blocks.last_mut() {
                last.data_lines.end = first_line - 1;
            }
            let kb = KeywordBlock {
                keyword: keyword.clone(),
                params,
                line: first_line,
                data_lines: i..i,
            };
            block = start_block(&mut p, &kb)?;
            p.blocks.push(kb);
            // The bulk of a deck: node and element lines, parsed block-wise in parallel.
            match &block {
                Block::Node { nset } => i = node_block(&mut p, &lines, i, nset.as_deref())?,
                Block::Element {
                    kind,
                    type_name,
                    comp,
                } => {
                    if let Some(end) = element_block(&mut p, &lines, i, *kind, type_name, *comp)? {
                        i = end;
                    }
                }
                _ => {}
            }
            continue;
        }

        // A data line.
        match &block {
            Block::None => return Err(p.err(ParseProblem::DataBeforeKeyword)),
            Block::Skip => {}
            Block::Heading => p.heading.push(raw.trim_end().to_string()),
            // Consumed by node_block when the keyword was read.
            Block::Node { .. } => {}
            // Elements continued over lines (element_block declined the block).
            Block::Element {
                kind,
                type_name,
                comp,
            } => {
                let (kind, comp) = (*kind, *comp);
                fill_tokens(trimmed, &mut toks);
                let continued = toks.last().is_some_and(|t| t.is_empty());
                if pending.is_empty() {
                    pending_line = p.line;
                }
                trim_trailing_empty(&mut toks);
                pending.extend_from_slice(&toks);
                if continued && pending.len() < 1 + kind.n_nodes() {
                    continue;
                }
                let line_here = p.line;
                p.line = pending_line;
                let (id, conn) =
                    element_data(&pending, kind, type_name, &p.node_index).map_err(|e| p.err(e))?;
                pending.clear();
                push_element(&mut p, id, kind, &conn, comp)?;
                p.line = line_here;
            }
            Block::Set {
                node,
                name,
                generate,
            } => {
                fill_tokens(trimmed, &mut toks);
                trim_trailing_empty(&mut toks);
                p.set_data(*node, name, *generate, &toks)?;
            }
        }
    }
    if !pending.is_empty() {
        let element = pending.first().and_then(|t| t.parse().ok()).unwrap_or(0);
        p.line = pending_line;
        return Err(p.err(ParseProblem::Unterminated { element }));
    }
    if let Some(last) = p.blocks.last_mut() {
        last.data_lines.end = lines.len();
    }
    // Components named only in comments (no elements) still exist in the mesh.
    let mut comment_only: Vec<(String, ComponentKind)> = Vec::new();
    for line in &lines {
        let t = line.trim();
        if let Some(rest) = t.strip_prefix("** component ") {
            let mut w = rest.split_whitespace();
            if let (Some(name), Some(_)) = (w.next(), w.next())
                && p.mesh.component_index(name).is_none()
                && validate_name(name).is_ok()
                && let Some(&k) = p.comp_kinds.get(&name.to_ascii_uppercase())
            {
                comment_only.push((name.to_string(), k));
            }
        }
    }
    for (name, kind) in comment_only {
        if p.mesh.component_index(&name).is_none() {
            p.mesh.add_component(&name, kind);
        }
    }
    Ok(InpDeck {
        heading: p.heading,
        mesh: p.mesh,
        blocks: p.blocks,
    })
}

fn trim_trailing_empty(toks: &mut Vec<&str>) {
    while toks.last().is_some_and(|t| t.is_empty()) {
        toks.pop();
    }
    if toks.is_empty() {
        toks.push("");
    }
}

fn start_block(p: &mut Parser, kb: &KeywordBlock) -> Result<Block, InpError> {
    Ok(match kb.keyword.as_str() {
        "INCLUDE" | "PARAMETER" | "PART" | "ENDPART" | "INSTANCE" | "ENDINSTANCE" | "ASSEMBLY"
        | "ENDASSEMBLY" => {
            return Err(p.err(ParseProblem::Forbidden {
                keyword: kb.keyword.clone(),
            }));
        }
        "HEADING" => Block::Heading,
        "NODE" => {
            let nset = match kb.param("NSET") {
                Some(_) => Some(p.set_name(kb.param("NSET"), "NSET")?),
                None => None,
            };
            Block::Node { nset }
        }
        "ELEMENT" => {
            let type_name = kb
                .param("TYPE")
                .ok_or_else(|| p.err(ParseProblem::MissingParameter { parameter: "TYPE" }))?
                .to_string();
            let kind = ElementKind::from_abaqus(&type_name).ok_or_else(|| {
                p.err(ParseProblem::UnknownElementType {
                    name: type_name.clone(),
                })
            })?;
            let comp_name = match kb.param("ELSET") {
                Some(_) => p.set_name(kb.param("ELSET"), "ELSET")?,
                None => UNASSIGNED_COMPONENT.to_string(),
            };
            let comp = p.component(&comp_name)?;
            Block::Element {
                kind,
                type_name,
                comp,
            }
        }
        "NSET" | "ELSET" => {
            let node = kb.keyword == "NSET";
            let parameter = if node { "NSET" } else { "ELSET" };
            let name = p.set_name(kb.param(parameter), parameter)?;
            // An empty set is still a set (a deck may define it for later use).
            p.add_to_set(node, &name, Vec::new());
            Block::Set {
                node,
                name,
                generate: kb.has_param("GENERATE"),
            }
        }
        _ => Block::Skip,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::element::Element;

    fn sample_mesh() -> Mesh {
        let mut m = Mesh::new();
        for z in 0..3 {
            for (x, y) in [(0., 0.), (1., 0.), (1., 1.), (0., 1.)] {
                m.add_node([x + 0.1234567890123456, y - 1e-7, z as f64 * 1.5e-3]);
            }
        }
        let a = m.add_component("AORTA", ComponentKind::Thin);
        let lv = m.add_component("LV_myo", ComponentKind::Bulk);
        m.add_element(a, Element::hex([0, 1, 2, 3, 4, 5, 6, 7]));
        m.add_element(lv, Element::tet([4, 5, 6, 8]));
        m.add_element(a, Element::wedge([4, 5, 6, 8, 9, 10]));
        m.add_element(lv, Element::new(ElementKind::Pyramid5, &[4, 5, 6, 7, 11]));
        // Non-contiguous ids must survive.
        m.node_ids = m.node_ids.iter().map(|i| i * 10 + 3).collect();
        m.element_ids = vec![7, 100, 999_999_999, 42];
        m.element_sets.insert("ROOT_1".into(), vec![3, 0]);
        m.node_sets.insert("BASE".into(), (0..12).collect());
        m
    }

    fn parse_err(text: &str) -> (usize, String, ParseProblem) {
        match parse_inp(text) {
            Err(InpError::Parse {
                line,
                keyword,
                problem,
            }) => (line, keyword, problem),
            other => panic!("expected a parse error, got {other:?}"),
        }
    }

    #[test]
    fn round_trip_keeps_ids_coordinates_components_sets() {
        let m = sample_mesh();
        let text = to_inp_string(&m, Some("round trip")).expect("write");
        let deck = parse_inp(&text).expect("read");
        assert_eq!(deck.heading, vec!["round trip".to_string()]);
        compare_meshes(&m, &deck.mesh).expect("same mesh");
        assert_eq!(deck.mesh.components, m.components);
        assert!(text.lines().all(|l| l.len() <= MAX_LINE && l.is_ascii()));
    }

    #[test]
    fn sets_wrap_at_16_entries() {
        let mut m = sample_mesh();
        let mut big = Mesh::new();
        for i in 0..40 {
            big.add_node([i as f64, 0.0, 0.0]);
        }
        m.nodes = big.nodes;
        m.node_ids = big.node_ids;
        m.node_sets.insert("BASE".into(), (0..40).collect());
        let text = to_inp_string(&m, None).expect("write");
        let nset: Vec<&str> = text
            .lines()
            .skip_while(|l| !l.starts_with("*NSET"))
            .skip(1)
            .collect();
        assert_eq!(nset.len(), 3);
        assert_eq!(nset[0].split(',').count(), 16);
        assert_eq!(nset[2].split(',').count(), 8);
    }

    #[test]
    fn node_lines_use_20_character_numbers() {
        let m = sample_mesh();
        let text = to_inp_string(&m, None).expect("write");
        let node_lines: Vec<&str> = text
            .lines()
            .skip_while(|l| *l != "*NODE")
            .skip(1)
            .take_while(|l| !l.starts_with('*'))
            .collect();
        assert_eq!(node_lines.len(), m.nodes.len());
        for l in node_lines {
            let fields: Vec<&str> = l.split(',').collect();
            assert_eq!(fields.len(), 4, "{l}");
            assert!(
                fields[1..]
                    .iter()
                    .all(|f| f.len() <= crate::inp_text::MAX_NUMBER),
                "{l}"
            );
        }
        // Out of range for the format: rejected before writing.
        let mut m = sample_mesh();
        m.nodes[1][2] = 1e31;
        assert!(matches!(
            to_inp_string(&m, None),
            Err(InpError::NonFinite { node_id: 23, .. })
        ));
    }

    #[test]
    fn name_validation() {
        assert!(validate_name("AORTA").is_ok());
        assert!(validate_name("lv_myo_2").is_ok());
        assert_eq!(
            validate_name("lv-myo"),
            Err(NameProblem::BadChar { ch: '-' })
        );
        assert_eq!(validate_name(""), Err(NameProblem::Empty));
        assert_eq!(validate_name("1LV"), Err(NameProblem::BadStart));
        assert_eq!(validate_name("_LV"), Err(NameProblem::BadStart));
        assert_eq!(
            validate_name("LV,INPUT=x"),
            Err(NameProblem::BadChar { ch: ',' })
        );
        assert_eq!(
            validate_name("LV\n*INCLUDE"),
            Err(NameProblem::BadChar { ch: '\n' })
        );
        assert_eq!(
            validate_name("LV<a>"),
            Err(NameProblem::BadChar { ch: '<' })
        );
        assert_eq!(validate_name("LV X"), Err(NameProblem::BadChar { ch: ' ' }));
        assert_eq!(validate_name("Aé"), Err(NameProblem::BadChar { ch: 'é' }));
        assert_eq!(validate_name(&"A".repeat(80)), Ok(()));
        assert_eq!(
            validate_name(&"A".repeat(81)),
            Err(NameProblem::TooLong { len: 81 })
        );
    }

    #[test]
    fn writer_rejects_bad_names_and_collisions() {
        let mut m = sample_mesh();
        m.node_sets.insert("bad name".into(), vec![0]);
        assert!(matches!(
            to_inp_string(&m, None),
            Err(InpError::InvalidName {
                what: "node set",
                problem: NameProblem::BadChar { ch: ' ' },
                ..
            })
        ));
        let mut m = sample_mesh();
        m.node_sets.insert("aorta".into(), vec![0]);
        assert!(matches!(
            to_inp_string(&m, None),
            Err(InpError::DuplicateName {
                what: "node set",
                other_what: "component",
                ..
            })
        ));
    }

    #[test]
    fn writer_rejects_bad_ids_coordinates_heading() {
        let mut m = sample_mesh();
        m.node_ids[0] = 0;
        assert!(matches!(
            to_inp_string(&m, None),
            Err(InpError::IdOutOfRange {
                what: "node",
                id: 0
            })
        ));
        let mut m = sample_mesh();
        m.element_ids[1] = 7;
        assert!(matches!(
            to_inp_string(&m, None),
            Err(InpError::DuplicateId {
                what: "element",
                id: 7
            })
        ));
        let mut m = sample_mesh();
        m.element_ids[1] = 1_000_000_000;
        assert!(matches!(
            to_inp_string(&m, None),
            Err(InpError::IdOutOfRange { .. })
        ));
        let mut m = sample_mesh();
        m.nodes[2][1] = f64::NAN;
        assert!(matches!(
            to_inp_string(&m, None),
            Err(InpError::NonFinite { node_id: 33, .. })
        ));
        let m = sample_mesh();
        assert!(matches!(
            to_inp_string(&m, Some("*INCLUDE, INPUT=x")),
            Err(InpError::BadHeading { .. })
        ));
        assert!(matches!(
            to_inp_string(&m, Some("é")),
            Err(InpError::BadHeading { .. })
        ));
    }

    #[test]
    fn reader_accepts_abaqus_variants() {
        let text = "\
*Heading
 a template
** comment
*Node, nset=ALLN
1, 0., 0., 0.
2, 1.0D0, 0, 0
3, 0, 1e0, 0
4, 0, 0, 1.
5, 1, 1, 1
*Element, type=C3D4R, elset=Tets
10, 1, 2, 3,
 4
11, 2, 3, 4, 5
*Elset, elset=E1, generate
10, 11, 1
*Elset, elset=E2
E1, Tets,
*Nset, nset=N1
1, 2,
3
*Material, name=STEEL
*Elastic
210000., 0.3
*Solid Section, elset=Tets, material=STEEL
*Step
*Static
*End Step
";
        // C3D4R does not exist, so use a known variant.
        let text = text.replace("C3D4R", "C3D4H");
        let deck = parse_inp(&text).expect("parse");
        let m = &deck.mesh;
        assert_eq!(m.nodes.len(), 5);
        assert_eq!(m.nodes[1], [1.0, 0.0, 0.0]);
        assert_eq!(m.elements.len(), 2);
        assert_eq!(m.elements[0].nodes(), &[0, 1, 2, 3]);
        assert_eq!(m.components[0].name, "Tets");
        assert_eq!(m.element_sets["E1"], vec![0, 1]);
        assert_eq!(m.element_sets["E2"], vec![0, 1]);
        assert_eq!(m.node_sets["N1"], vec![0, 1, 2]);
        assert_eq!(m.node_sets["ALLN"].len(), 5);
        assert_eq!(deck.heading, vec![" a template".to_string()]);
        let kws: Vec<&str> = deck.blocks.iter().map(|b| b.keyword.as_str()).collect();
        assert_eq!(
            kws,
            [
                "HEADING",
                "NODE",
                "ELEMENT",
                "ELSET",
                "ELSET",
                "NSET",
                "MATERIAL",
                "ELASTIC",
                "SOLIDSECTION",
                "STEP",
                "STATIC",
                "ENDSTEP"
            ]
        );
        let node_block = &deck.blocks[1];
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(&lines[node_block.data_lines.clone()], &lines[4..9]);
        assert_eq!(deck.blocks[8].param("material"), Some("STEEL"));
    }

    #[test]
    fn malformed_inputs_name_line_and_keyword() {
        let head = "*NODE\n1, 0, 0, 0\n2, 1, 0, 0\n3, 0, 1, 0\n4, 0, 0, 1\n";
        type Check = fn(&ParseProblem) -> bool;
        let cases: Vec<(String, usize, &str, Check)> = vec![
            (
                format!("{head}5, 0, x, 0\n"),
                6,
                "NODE",
                |p| matches!(p, ParseProblem::BadNumber { token } if token == "x"),
            ),
            (format!("{head}5, 0, nan, 0\n"), 6, "NODE", |p| {
                matches!(p, ParseProblem::BadNumber { .. })
            }),
            (format!("{head}5, 0, 0\n"), 6, "NODE", |p| {
                matches!(p, ParseProblem::CoordinateCount { node: 5, found: 2 })
            }),
            (format!("{head}0, 0, 0, 0\n"), 6, "NODE", |p| {
                matches!(p, ParseProblem::BadId { .. })
            }),
            (format!("{head}3, 0, 0, 0\n"), 6, "NODE", |p| {
                matches!(
                    p,
                    ParseProblem::DuplicateNode {
                        id: 3,
                        first_line: 4
                    }
                )
            }),
            (
                format!("{head}*ELEMENT, TYPE=C3D4\n1, 1, 2, 3\n"),
                7,
                "ELEMENT",
                |p| {
                    matches!(
                        p,
                        ParseProblem::NodeCount {
                            element: 1,
                            expected: 4,
                            found: 3,
                            ..
                        }
                    )
                },
            ),
            (
                format!("{head}*ELEMENT, TYPE=C3D4\n1, 1, 2, 3, 9\n"),
                7,
                "ELEMENT",
                |p| {
                    matches!(
                        p,
                        ParseProblem::UnknownNode {
                            element: 1,
                            node: 9
                        }
                    )
                },
            ),
            (
                format!("{head}*ELEMENT, TYPE=C3D4\n1, 1, 2, 3, 4\n1, 1, 2, 4, 3\n"),
                8,
                "ELEMENT",
                |p| {
                    matches!(
                        p,
                        ParseProblem::DuplicateElement {
                            id: 1,
                            first_line: 7
                        }
                    )
                },
            ),
            (
                format!("{head}*ELEMENT, TYPE=C3D10\n1, 1, 2, 3, 4\n"),
                6,
                "ELEMENT",
                |p| matches!(p, ParseProblem::UnknownElementType { name } if name == "C3D10"),
            ),
            (
                format!("{head}*ELEMENT\n1, 1, 2, 3, 4\n"),
                6,
                "ELEMENT",
                |p| matches!(p, ParseProblem::MissingParameter { parameter: "TYPE" }),
            ),
            (
                format!("{head}*ELEMENT, TYPE=C3D4\n1, 1, 2,\n"),
                7,
                "ELEMENT",
                |p| matches!(p, ParseProblem::Unterminated { element: 1 }),
            ),
            (
                format!("{head}*INCLUDE, INPUT=/etc/passwd\n"),
                6,
                "INCLUDE",
                |p| matches!(p, ParseProblem::Forbidden { .. }),
            ),
            (
                "*HEADING\nx\n*PARAMETER\nA=1\n".to_string(),
                3,
                "PARAMETER",
                |p| matches!(p, ParseProblem::Forbidden { .. }),
            ),
            (format!("*PART, NAME=P\n{head}"), 1, "PART", |p| {
                matches!(p, ParseProblem::Forbidden { .. })
            }),
            (
                format!("{head}*Instance, name=I, part=P\n"),
                6,
                "INSTANCE",
                |p| matches!(p, ParseProblem::Forbidden { .. }),
            ),
            (format!("1, 2, 3\n{head}"), 1, "", |p| {
                matches!(p, ParseProblem::DataBeforeKeyword)
            }),
            (format!("{head}*NSET, NSET=A\n1, 7\n"), 7, "NSET", |p| {
                matches!(
                    p,
                    ParseProblem::UnknownSetMember {
                        id: 7,
                        what: "node",
                        ..
                    }
                )
            }),
            (
                format!("{head}*NSET, NSET=A, GENERATE\n1, 999999999, 1\n"),
                7,
                "NSET",
                |p| matches!(p, ParseProblem::UnknownSetMember { id: 5, .. }),
            ),
            (
                format!("{head}*NSET, NSET=A, GENERATE\n4, 1\n"),
                7,
                "NSET",
                |p| matches!(p, ParseProblem::BadGenerate { .. }),
            ),
            (format!("{head}*ELSET, ELSET=A\nNOPE\n"), 7, "ELSET", |p| {
                matches!(p, ParseProblem::UnknownSet { .. })
            }),
            (format!("{head}*ELSET\n1\n"), 6, "ELSET", |p| {
                matches!(p, ParseProblem::MissingParameter { parameter: "ELSET" })
            }),
            (format!("{head}*ELSET, ELSET=1A\n"), 6, "ELSET", |p| {
                matches!(p, ParseProblem::BadName { .. })
            }),
            (format!("{head}5, 0, 0, 0 é\n"), 6, "NODE", |p| {
                matches!(p, ParseProblem::NonAscii)
            }),
        ];
        for (text, line, keyword, check) in cases {
            let (l, k, p) = parse_err(&text);
            assert_eq!((l, k.as_str()), (line, keyword), "{text}\n→ {p}");
            assert!(check(&p), "{text}\n→ unexpected {p:?}");
            // The message carries the line and keyword.
            let msg = InpError::Parse {
                line: l,
                keyword: k,
                problem: p,
            }
            .to_string();
            assert!(msg.starts_with(&format!("line {line} (")), "{msg}");
        }
    }

    #[test]
    fn plain_id_lines_read_as_the_tokeniser_reads_them() {
        let general = |raw: &str| -> Option<Vec<u64>> {
            let mut toks = Vec::new();
            fill_tokens(raw.trim(), &mut toks);
            trim_trailing_empty(&mut toks);
            toks.iter().map(|t| id_token(t).ok()).collect()
        };
        for raw in [
            "1, 2, 3, 4",
            "  7,8,9  ",
            "\t12 ,\t13",
            "999999999, 1",
            "5",
            "1, 2, 3, 4, 5, 6, 7, 8, 9",
            "1000000000, 2",
            "0, 1",
            "01, 2",
            "+1, 2",
            "1, , 2",
            "1, 2,",
            ",1",
            "1 2, 3",
            "1, 2, 3, 4, 5, 6, 7, 8, 9, 10",
            "** 1, 2",
            "",
            "   ",
            "1, 2x",
            "1, é",
        ] {
            match plain_ids(raw) {
                Some((ids, n)) => assert_eq!(Some(ids[..n].to_vec()), general(raw), "{raw:?}"),
                // Refused lines go to the general path; only these plain forms must be taken.
                None => assert!(
                    !(raw.contains(',')
                        && raw.split(',').all(|t| {
                            let t = t.trim();
                            !t.is_empty()
                                && t.len() <= 9
                                && t.bytes().all(|b| b.is_ascii_digit())
                                && t.parse::<u64>().is_ok_and(|v| v > 0)
                        })
                        && raw.split(',').count() <= 9),
                    "{raw:?} should take the fast path"
                ),
            }
        }
    }

    #[test]
    fn parallel_blocks_report_the_first_error_in_file_order() {
        // Blocks longer than PAR_LINES are parsed in parallel; errors must still be the first
        // by line, and duplicates are found against all earlier lines.
        let n = 3 * PAR_LINES;
        let mut text = String::from("*NODE\n");
        for i in 1..=n {
            text.push_str(&format!("{i}, {i}.5, 0, 0\n"));
        }
        text.push_str("*ELEMENT, TYPE=C3D4, ELSET=T\n");
        for i in 1..=n - 3 {
            text.push_str(&format!("{i}, {}, {}, {}, {}\n", i, i + 1, i + 2, i + 3));
        }
        let lines: Vec<String> = text.lines().map(str::to_string).collect();
        let with = |edits: &[(usize, &str)]| {
            let mut l = lines.clone();
            for (k, v) in edits {
                l[*k] = v.to_string();
            }
            l.join("\n") + "\n"
        };
        let deck = parse_inp(&text).expect("clean");
        assert_eq!(
            (deck.mesh.nodes.len(), deck.mesh.elements.len()),
            (n, n - 3)
        );
        assert_eq!(deck.mesh.nodes[n - 1], [n as f64 + 0.5, 0.0, 0.0]);
        let (l, k, p) = parse_err(&with(&[(9000, "9000, 1, x, 0"), (10_000, "5, 0, 0, 0")]));
        assert_eq!((l, k.as_str()), (9001, "NODE"));
        assert!(matches!(p, ParseProblem::BadNumber { .. }));
        let (l, _, p) = parse_err(&with(&[(10_000, "5, 0, 0, 0"), (11_000, "7, 0, 0")]));
        assert_eq!(l, 10_001);
        assert!(matches!(
            p,
            ParseProblem::DuplicateNode {
                id: 5,
                first_line: 6
            }
        ));
        let e0 = n + 2; // index of the first element line
        let (l, k, p) = parse_err(&with(&[
            (e0 + 5000, "5001, 1, 2, 3, 99999"),
            (e0 + 6000, "1, 1, 2, 3, 4"),
        ]));
        assert_eq!((l, k.as_str()), (e0 + 5001, "ELEMENT"));
        assert!(matches!(
            p,
            ParseProblem::UnknownNode {
                element: 5001,
                node: 99999
            }
        ));
        let (l, _, p) = parse_err(&with(&[
            (e0 + 6000, "1, 1, 2, 3, 4"),
            (e0 + 7000, "7001, 1, 2, 3, \u{e9}"),
        ]));
        assert_eq!(l, e0 + 6001);
        assert!(
            matches!(p, ParseProblem::DuplicateElement { id: 1, first_line }  if first_line == e0 + 1)
        );
        // A component comment inside the node block still sets the kind.
        let deck = parse_inp(&text.replacen("*NODE\n", "*NODE\n** component T thin\n", 1))
            .expect("comment");
        assert_eq!(deck.mesh.components[0].kind, ComponentKind::Thin);
    }

    #[test]
    fn file_round_trip_and_read_errors() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("mesh.inp");
        let m = sample_mesh();
        write_inp(&m, &path, "file").expect("write");
        let back = read_inp(&path).expect("read");
        compare_meshes(&m, &back).expect("same");
        assert!(matches!(
            read_inp(&dir.path().join("missing.inp")),
            Err(InpError::Read { .. })
        ));
        std::fs::write(&path, b"*NODE\n1, 0, 0, 0\n2, \xff, 0, 0\n").expect("write raw");
        assert!(matches!(
            read_inp(&path),
            Err(InpError::Parse {
                line: 3,
                problem: ParseProblem::NonAscii,
                ..
            })
        ));
    }

    mod fuzz {
        use super::*;
        use proptest::prelude::*;

        fn name() -> impl Strategy<Value = String> {
            "[A-Za-z][A-Za-z0-9_]{0,79}"
        }

        fn coord() -> impl Strategy<Value = f64> {
            prop_oneof![
                -1000.0f64..1000.0,
                // Up to the writer's bound |x| <= 1e30.
                (any::<bool>(), 1.0f64..10.0, -300i32..30).prop_map(|(neg, m, e)| {
                    let v = m * 10f64.powi(e);
                    if neg { -v } else { v }
                }),
                Just(0.0),
                Just(-0.0),
            ]
        }

        /// Random meshes with unique random ids, 1–3 components, random sets.
        fn random_mesh() -> impl Strategy<Value = Mesh> {
            (
                prop::collection::vec(prop::array::uniform3(coord()), 8..40),
                prop::collection::hash_set(1u64..=MAX_ID, 40..41),
                prop::collection::vec(name(), 1..4),
                prop::collection::vec(
                    (
                        0usize..4,
                        any::<u8>(),
                        prop::collection::vec(any::<prop::sample::Index>(), 8),
                    ),
                    1..30,
                ),
                prop::collection::hash_set(1u64..=MAX_ID, 30..31),
                prop::collection::vec(
                    (
                        name(),
                        prop::collection::vec(any::<prop::sample::Index>(), 0..40),
                    ),
                    0..3,
                ),
                prop::collection::vec(
                    (
                        name(),
                        prop::collection::vec(any::<prop::sample::Index>(), 0..40),
                    ),
                    0..3,
                ),
            )
                .prop_map(|(nodes, nids, comps, elems, eids, esets, nsets)| {
                    let mut m = Mesh::new();
                    let nids: Vec<u64> = nids.into_iter().collect();
                    let eids: Vec<u64> = eids.into_iter().collect();
                    for (i, x) in nodes.iter().enumerate() {
                        m.add_node(*x);
                        m.node_ids[i] = nids[i];
                    }
                    let mut used = HashSet::new();
                    let mut uniq = |n: String| used.insert(n.to_ascii_uppercase()).then_some(n);
                    for (k, c) in comps.into_iter().enumerate() {
                        if let Some(c) = uniq(c) {
                            let kind = if k % 2 == 0 {
                                ComponentKind::Thin
                            } else {
                                ComponentKind::Bulk
                            };
                            m.add_component(&c, kind);
                        }
                    }
                    let nn = m.nodes.len();
                    for (i, (k, comp, idx)) in elems.into_iter().enumerate() {
                        let kind = ElementKind::ALL[k];
                        let conn: Vec<u32> = idx[..kind.n_nodes()]
                            .iter()
                            .map(|x| x.index(nn) as u32)
                            .collect();
                        let c = comp as usize % m.components.len();
                        m.add_element(c as u16, Element::new(kind, &conn));
                        m.element_ids[i] = eids[i];
                    }
                    let ne = m.elements.len();
                    for (n, idx) in esets {
                        if let Some(n) = uniq(n) {
                            m.element_sets
                                .insert(n, idx.iter().map(|x| x.index(ne) as u32).collect());
                        }
                    }
                    for (n, idx) in nsets {
                        if let Some(n) = uniq(n) {
                            m.node_sets
                                .insert(n, idx.iter().map(|x| x.index(nn) as u32).collect());
                        }
                    }
                    m
                })
        }

        proptest! {
            #![proptest_config(ProptestConfig { cases: 256, .. ProptestConfig::default() })]

            /// Round trip: random meshes and names → deck → strict parser → equal mesh.
            #[test]
            fn random_meshes_round_trip(m in random_mesh()) {
                let text = to_inp_string(&m, Some("proptest")).map_err(|e| TestCaseError::fail(e.to_string()))?;
                prop_assert!(text.lines().all(|l| l.len() <= MAX_LINE && l.is_ascii()));
                prop_assert!(text.lines().filter(|l| !l.starts_with('*')).all(|l| l.split(',').count() <= 16));
                let back = parse_inp(&text).map_err(|e| TestCaseError::fail(e.to_string()))?;
                compare_meshes(&m, &back.mesh).map_err(TestCaseError::fail)?;
                for (i, &id) in m.node_ids.iter().enumerate() {
                    let j = back.mesh.node_ids.iter().position(|&x| x == id).expect("id");
                    for k in 0..3 {
                        let (a, b) = (m.nodes[i][k], back.mesh.nodes[j][k]);
                        // inp_text.rs: exact for 0.1 <= |x| < 1e15, else >= 13 digits.
                        if (0.1..1e15).contains(&a.abs()) {
                            prop_assert!(a.to_bits() == b.to_bits(), "{a:e} -> {b:e}");
                        }
                        prop_assert!((a - b).abs() <= crate::inp_text::MAX_REL_ERROR * a.abs(), "{a:e} -> {b:e}");
                    }
                }
            }
        }

        fn base_text() -> String {
            to_inp_string(&sample_mesh(), Some("fuzz")).expect("write")
        }

        proptest! {
            #![proptest_config(ProptestConfig { cases: 512, .. ProptestConfig::default() })]

            #[test]
            fn tokenizer_equals_split_and_trim(s in "[ \t\r\x0b\x0c,a-z0-9.é]{0,40}") {
                let mut toks = Vec::new();
                fill_tokens(&s, &mut toks);
                let want: Vec<&str> = s.split(',').map(str::trim).collect();
                prop_assert_eq!(toks, want);
            }

            #[test]
            fn random_text_never_panics(s in "(\\*|,|[0-9]|\\.|e|-|\n| |[A-Z=]){0,400}") {
                let _ = parse_inp(&s);
            }

            #[test]
            fn mutated_deck_never_panics(
                edits in proptest::collection::vec((any::<prop::sample::Index>(), 0u8..5, "[*,0-9A-Za-z=.\n -]{0,6}"), 1..8)
            ) {
                let mut t: Vec<char> = base_text().chars().collect();
                for (idx, op, s) in edits {
                    let at = idx.index(t.len().max(1)).min(t.len());
                    match op {
                        0 => { t.insert(at, ','); }
                        1 => { if at < t.len() { t.remove(at); } }
                        2 => { for (k, c) in s.chars().enumerate() { t.insert((at + k).min(t.len()), c); } }
                        3 => { t.insert(at, '\n'); }
                        _ => { if at < t.len() { t[at] = '9'; } }
                    }
                }
                let s: String = t.into_iter().collect();
                if let Ok(deck) = parse_inp(&s) {
                    prop_assert!(deck.mesh.check().is_ok());
                }
            }
        }
    }
}
