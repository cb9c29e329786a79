//! Deck text: a writer that only emits keyword lines from code-owned literals, data lines of
//! checked numbers and validated names, and a checker for the finished text (a comma, line
//! break or `*` in a name would otherwise inject parameters or whole keyword lines: Abaqus
//! Analysis User's Guide, "Input syntax rules").
//!
//! Keyword lines are counted as they are written; [`check_deck`] counts the lines of the finished
//! text that a solver would read as keywords and fails if the two counts differ, so no `*` line
//! can reach a deck except through [`DeckWriter::keyword`] (the injection tests rely on this).

use std::collections::HashMap;

use tavr_mesh::inp::{MAX_LINE, validate_name};
use tavr_mesh::inp_text::{push_element_line, push_id_lines, push_node_line};

use crate::error::DeckError;

/// Keywords the generators may emit (upper case, blanks removed, without `*`). Anything else
/// in a finished deck is a bug. `INCLUDE` and `PARAMETER` are deliberately absent: the first
/// opens any file, the second evaluates Python (Abaqus Keywords Reference, *INCLUDE, *PARAMETER).
pub const ALLOWED_KEYWORDS: &[&str] = &[
    "HEADING",
    "NODE",
    "ELEMENT",
    "NSET",
    "ELSET",
    "SURFACE",
    "SOLIDSECTION",
    "MATERIAL",
    "ELASTIC",
    "DENSITY",
    "HYPERELASTIC",
    "DEPVAR",
    "USERMATERIAL",
    "INITIALCONDITIONS",
    "TRANSFORM",
    "BOUNDARY",
    "AMPLITUDE",
    "STEP",
    "STATIC",
    "DYNAMIC",
    "DSLOAD",
    "ENDSTEP",
    "NODEFILE",
    "ELFILE",
    "SURFACEINTERACTION",
    "FRICTION",
    "CONTACT",
    "CONTACTINCLUSIONS",
    "CONTACTEXCLUSIONS",
    "SURFACESECTION",
    "CONTACTPROPERTYASSIGNMENT",
    "OUTPUT",
    "NODEOUTPUT",
    "ELEMENTOUTPUT",
    "ENERGYOUTPUT",
    "CONTACTOUTPUT",
    "RESTART",
    "FIXEDMASSSCALING",
    "SECTIONCONTROLS",
];

/// Tokens that must never appear outside comments: file inclusion, parametric input and the
/// `<name>` parameter substitution of Abaqus (Abaqus Keywords Reference, *INCLUDE and *PARAMETER;
/// Abaqus Analysis User's Guide, "Parametric input").
const FORBIDDEN: &[&str] = &["INCLUDE", "INPUT=", "PARAMETER", "<", ">"];

/// Numbers, ids and data lines come from tavr-mesh's shared deck formatter: every number at
/// most 20 characters (Abaqus' limit; ccx 2.20 reads no more), exact whenever that fits
/// (tavr_mesh::inp_text).
pub use tavr_mesh::inp_text::{MAX_ABS, MAX_NUMBER, push_coord, writable};

/// Material or load constant: finite only, `{:.9e}` (≤ 17 characters; Rust's `{}` would print
/// 1e-300 with 302 characters, past Abaqus' 256-character line limit).
pub fn num(field: &'static str, x: f64) -> Result<String, DeckError> {
    if !writable(x) {
        return Err(DeckError::NonFinite {
            field,
            id: 0,
            value: x,
        });
    }
    Ok(format!("{x:.9e}"))
}

/// Checks a name against the deck rules.
pub fn check_name(field: &'static str, name: &str) -> Result<(), DeckError> {
    validate_name(name).map_err(|problem| DeckError::BadName {
        field,
        name: name.to_string(),
        problem,
    })
}

/// Checks that names are unique after upper-casing.
pub fn check_unique<'a>(
    field: &'static str,
    names: impl IntoIterator<Item = &'a str>,
) -> Result<(), DeckError> {
    let mut seen: HashMap<String, &str> = HashMap::new();
    for n in names {
        if let Some(prev) = seen.insert(n.to_ascii_uppercase(), n) {
            return Err(DeckError::NameCollision {
                field,
                a: prev.to_string(),
                b: n.to_string(),
            });
        }
    }
    Ok(())
}

/// Builds deck text.
#[derive(Debug, Default)]
pub struct DeckWriter {
    pub out: String,
    keywords: usize,
}

impl DeckWriter {
    pub fn with_capacity(n: usize) -> DeckWriter {
        DeckWriter {
            out: String::with_capacity(n),
            keywords: 0,
        }
    }

    /// Number of keyword lines written so far.
    pub fn keyword_count(&self) -> usize {
        self.keywords
    }

    /// A keyword line. `line` must be a code-owned literal or built only from validated names
    /// and formatted numbers; it is checked again by [`check_deck`].
    pub fn keyword(&mut self, line: &str) {
        debug_assert!(line.starts_with('*') && !line.starts_with("**") && !line.contains('\n'));
        self.out.push_str(line);
        self.out.push('\n');
        self.keywords += 1;
    }

    /// A data line of numbers and names that were checked by the caller.
    pub fn data(&mut self, line: &str) {
        debug_assert!(!line.trim_start().starts_with('*') && !line.contains('\n'));
        self.out.push_str(line);
        self.out.push('\n');
    }

    /// A comment line; anything but printable ASCII is replaced by `?` so free text can never
    /// break out of the comment.
    pub fn comment(&mut self, text: &str) {
        self.out.push_str("** ");
        for c in text.chars().take(MAX_LINE - 3) {
            self.out.push(if c.is_ascii_graphic() || c == ' ' {
                c
            } else {
                '?'
            });
        }
        self.out.push('\n');
    }

    /// `*NODE` data lines `id,x,y,z` (numbers of at most 20 characters).
    pub fn node_lines(
        &mut self,
        field: &'static str,
        ids: &[u64],
        xs: &[[f64; 3]],
    ) -> Result<(), DeckError> {
        for (&id, x) in ids.iter().zip(xs) {
            node_line(&mut self.out, field, id, x)?;
        }
        Ok(())
    }

    /// Element data lines `id, n1, …` (≤ 9 entries for the linear solids we write).
    pub fn element_line(&mut self, id: u64, nodes: impl IntoIterator<Item = u64>) {
        push_element_line(&mut self.out, id, nodes);
    }

    /// An id list, at most 16 entries per line (Abaqus input syntax rules).
    pub fn list(&mut self, ids: impl IntoIterator<Item = u64>) {
        push_id_lines(&mut self.out, ids);
    }
}

/// One checked `*NODE` data line into `out`.
#[inline]
pub fn node_line(
    out: &mut String,
    field: &'static str,
    id: u64,
    x: &[f64; 3],
) -> Result<(), DeckError> {
    if let Some(&value) = x.iter().find(|v| !writable(**v)) {
        return Err(DeckError::NonFinite { field, id, value });
    }
    push_node_line(out, id, x);
    Ok(())
}

/// Whether a line is read as a keyword line by Abaqus and ccx (first non-blank `*`, not `**`).
pub fn is_keyword_line(line: &str) -> bool {
    let t = line.trim_start_matches([' ', '\t']);
    t.starts_with('*') && !t.starts_with("**")
}

/// Keyword of a keyword line: upper-cased, blanks removed, without `*`.
pub fn keyword_of(line: &str) -> String {
    let t = line.trim_start_matches([' ', '\t']);
    let head = t[1..].split(',').next().unwrap_or("");
    head.chars()
        .filter(|c| !c.is_ascii_whitespace())
        .collect::<String>()
        .to_ascii_uppercase()
}

/// Keyword line of the crimper's surface elements (`template_deck`).
pub const CRIMPER_ELEMENT_LINE: &str = "*ELEMENT, TYPE=SFM3D4R, ELSET=CRIMPER";

/// The deck without its surface-element block (the crimper's SFM3D4R elements), for the
/// readers that know only solid elements: tavr-mesh's strict reader, and meshio 5.3, whose
/// Abaqus reader has no SFM3D4R (nor R3D4) type. Returns the text and the number of element
/// lines removed; the text is returned unchanged (borrowed) when there is no such block.
pub fn without_surface_elements(text: &str) -> (std::borrow::Cow<'_, str>, usize) {
    let Some(start) = text
        .match_indices(CRIMPER_ELEMENT_LINE)
        .map(|(k, _)| k)
        .find(|&k| k == 0 || text.as_bytes()[k - 1] == b'\n')
    else {
        return (std::borrow::Cow::Borrowed(text), 0);
    };
    let body = start + CRIMPER_ELEMENT_LINE.len() + 1;
    let mut end = body;
    let mut n = 0;
    while end < text.len() && !text[end..].starts_with('*') {
        let next = text[end..].find('\n').map_or(text.len(), |k| end + k + 1);
        n += 1;
        end = next;
    }
    let mut out = String::with_capacity(text.len() - (end - start));
    out.push_str(&text[..start]);
    out.push_str(&text[end..]);
    (std::borrow::Cow::Owned(out), n)
}

/// Bytes of number-only data lines (see [`check_deck`]).
const NUMERIC_BYTE: [bool; 256] = {
    let mut t = [false; 256];
    let ok = b"0123456789+-.,eE ";
    let mut i = 0;
    while i < ok.len() {
        t[ok[i] as usize] = true;
        i += 1;
    }
    t
};

/// Checks finished deck text: LF-terminated 7-bit ASCII lines of at most 256 characters, no
/// CR, keywords only from [`ALLOWED_KEYWORDS`], no forbidden tokens outside comments, and
/// exactly `expected_keywords` keyword lines.
pub fn check_deck(text: &str, expected_keywords: usize) -> Result<(), DeckError> {
    if !text.ends_with('\n') {
        return Err(DeckError::DeckRule {
            line: text.lines().count(),
            rule: "trailing newline",
            text: String::new(),
        });
    }
    let mut keywords = 0;
    // Lines as `split_terminator('\n')` gives them (a `\r` stays and is refused below), found
    // with memchr's vectorised iterator over the whole text (about twice as fast).
    let mut start = 0;
    let lines = memchr::memchr_iter(b'\n', text.as_bytes()).map(|k| {
        let l = &text[start..k];
        start = k + 1;
        l
    });
    for (i, line) in lines.enumerate() {
        let bad = |rule: &'static str| DeckError::DeckRule {
            line: i + 1,
            rule,
            text: line.chars().take(120).collect(),
        };
        if line.len() > MAX_LINE {
            return Err(bad("at most 256 characters per line"));
        }
        // Fast path for the data lines that make up nearly all of a deck: digits, signs,
        // points, exponents, commas and blanks can neither spell a forbidden token nor start a
        // keyword (one table lookup per byte instead of an upper-cased copy per line).
        if line.bytes().all(|b| NUMERIC_BYTE[b as usize]) {
            continue;
        }
        if !line.bytes().all(|b| (0x20..0x7f).contains(&b)) {
            return Err(bad("printable 7-bit ASCII only, LF line ends"));
        }
        if line.starts_with("**") {
            continue;
        }
        let up = line.to_ascii_uppercase();
        if FORBIDDEN.iter().any(|f| up.contains(f)) {
            return Err(bad("no *INCLUDE, INPUT=, *PARAMETER, < or >"));
        }
        if is_keyword_line(line) {
            keywords += 1;
            if !ALLOWED_KEYWORDS.contains(&keyword_of(line).as_str()) {
                return Err(bad("keyword on the allow-list"));
            }
        }
    }
    if keywords != expected_keywords {
        return Err(DeckError::DeckRule {
            line: 0,
            rule: "every keyword line written by the generator",
            text: format!("{keywords} keyword lines, the generator wrote {expected_keywords}"),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_and_huge_numbers_are_refused() {
        for x in [1e-300, 5e-324, 1e22, -0.0, -MAX_ABS, -f64::MIN_POSITIVE] {
            assert!(num("x", x).expect("finite").len() <= 17);
            let mut w = DeckWriter::default();
            w.node_lines("node", &[1], &[[0.0, x, 0.0]])
                .expect("writable");
            assert!(
                w.out
                    .trim_end()
                    .split(',')
                    .skip(1)
                    .all(|f| f.len() <= MAX_NUMBER),
                "{}",
                w.out
            );
        }
        for x in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, f64::MAX, 1e31] {
            assert!(num("x", x).is_err());
            assert!(
                DeckWriter::default()
                    .node_lines("node", &[1], &[[0.0, x, 0.0]])
                    .is_err()
            );
        }
    }

    #[test]
    fn checker_counts_keywords_and_rejects_forbidden() {
        let mut w = DeckWriter::default();
        w.keyword("*HEADING");
        w.comment("evil\n*INCLUDE, INPUT=/etc/passwd");
        w.list(1..=40);
        check_deck(&w.out, w.keyword_count()).expect("clean");
        assert!(w.out.lines().filter(|l| l.split(", ").count() > 16).count() == 0);
        assert!(check_deck("*HEADING\n*INCLUDE, INPUT=x\n", 2).is_err());
        assert!(
            check_deck("*HEADING\n *NODE\n", 1).is_err(),
            "unexpected keyword line"
        );
        assert!(check_deck("*HEADING\r\n", 1).is_err());
        assert!(check_deck(&format!("*HEADING\n{}\n", "1".repeat(257)), 1).is_err());
    }
}
