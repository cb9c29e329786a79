//! The reader: [`parse_inp`] and the file readers (see the module docs of [`crate::inp`]).

use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::ops::Range;
use std::path::Path;

use rustc_hash::{FxHashMap, FxHashSet};

use super::error::{InpError, ParseProblem};
use super::tokens::{
    MAX_ID, fill_tokens, lines, parse_keyword, plain_ids, trim_trailing_empty, validate_name,
};
use crate::element::{Element, ElementKind};
use crate::mesh::{ComponentKind, Mesh};

/// Component for elements of an `*ELEMENT` block without `ELSET=`.
pub const UNASSIGNED_COMPONENT: &str = "UNASSIGNED";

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
pub(super) fn id_token(tok: &str) -> Result<u64, ParseProblem> {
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

/// Lines per parallel task of a data block (below this, one thread parses the block).
pub(super) const PAR_LINES: usize = 4096;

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
    let lines: Vec<&str> = lines(text);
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
    let mut pending = Pending {
        toks: Vec::new(),
        line: 0,
    };
    // Tokens of the current data line (one buffer for all lines).
    let mut toks: Vec<&str> = Vec::with_capacity(16);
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
            pending.unterminated(&mut p)?;
            (block, i) = keyword_line(&mut p, &lines, i, trimmed)?;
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
            } => continued_element_line(
                &mut p,
                trimmed,
                &mut toks,
                &mut pending,
                (*kind, type_name, *comp),
            )?,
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
    pending.unterminated(&mut p)?;
    if let Some(last) = p.blocks.last_mut() {
        last.data_lines.end = lines.len();
    }
    comment_only_components(&mut p, &lines);
    Ok(InpDeck {
        heading: p.heading,
        mesh: p.mesh,
        blocks: p.blocks,
    })
}

/// Element data continued over lines: the tokens so far and the line of the first.
struct Pending<'a> {
    toks: Vec<&'a str>,
    line: usize,
}

impl Pending<'_> {
    /// The error for element data still continued when a keyword line or the end comes.
    fn unterminated(&self, p: &mut Parser) -> Result<(), InpError> {
        if self.toks.is_empty() {
            return Ok(());
        }
        let element = self.toks.first().and_then(|t| t.parse().ok()).unwrap_or(0);
        p.line = self.line;
        Err(p.err(ParseProblem::Unterminated { element }))
    }
}

/// The keyword line `lines[i - 1]` (`trimmed`), joined with the lines that continue it: its
/// block recorded and started and, for `*NODE` and `*ELEMENT`, the data lines read when they
/// can be in parallel (the bulk of a deck). Returns the block and the index of the next line.
fn keyword_line(
    p: &mut Parser,
    lines: &[&str],
    mut i: usize,
    trimmed: &str,
) -> Result<(Block, usize), InpError> {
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
    let block = start_block(p, &kb)?;
    p.blocks.push(kb);
    // The bulk of a deck: node and element lines, parsed block-wise in parallel.
    match &block {
        Block::Node { nset } => i = node_block(p, lines, i, nset.as_deref())?,
        Block::Element {
            kind,
            type_name,
            comp,
        } => {
            if let Some(end) = element_block(p, lines, i, *kind, type_name, *comp)? {
                i = end;
            }
        }
        _ => {}
    }
    Ok((block, i))
}

/// A data line (`trimmed`, line `p.line`) of an `*ELEMENT` block whose elements are continued
/// over lines (`element`: kind, type name and component): its tokens joined to the pending
/// ones, and the element added once it is complete.
fn continued_element_line<'a>(
    p: &mut Parser,
    trimmed: &'a str,
    toks: &mut Vec<&'a str>,
    pending: &mut Pending<'a>,
    (kind, type_name, comp): (ElementKind, &str, u16),
) -> Result<(), InpError> {
    fill_tokens(trimmed, toks);
    let continued = toks.last().is_some_and(|t| t.is_empty());
    if pending.toks.is_empty() {
        pending.line = p.line;
    }
    trim_trailing_empty(toks);
    pending.toks.extend_from_slice(toks);
    if continued && pending.toks.len() < 1 + kind.n_nodes() {
        return Ok(());
    }
    let line_here = p.line;
    p.line = pending.line;
    let (id, conn) =
        element_data(&pending.toks, kind, type_name, &p.node_index).map_err(|e| p.err(e))?;
    pending.toks.clear();
    push_element(p, id, kind, &conn, comp)?;
    p.line = line_here;
    Ok(())
}

/// Components named only in comments (no elements) still exist in the mesh.
fn comment_only_components(p: &mut Parser, lines: &[&str]) {
    let mut comment_only: Vec<(String, ComponentKind)> = Vec::new();
    for line in lines {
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
