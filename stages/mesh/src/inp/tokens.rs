//! The lexical layer of Abaqus decks (imports nothing from the other `inp` files): the syntax
//! limits ([`MAX_ID`], [`MAX_LINE`], [`MAX_NAME`]), names ([`validate_name`]), the reader's line
//! and token splitting, and the number, id and data-line text of decks: the one formatter every
//! deck writer of the workspace uses (tavr-mesh's mesh writer, tavr-deck's template, study and
//! CalculiX decks). Also at its older path `tavr_mesh::inp_text`.
//!
//! # Coordinates
//! Abaqus' input syntax allows at most 20 characters per floating-point number, and ccx 2.20
//! reads only the first 20 characters of a field (measured: `-1.234567890123457e-10`, 22
//! characters, gives `*ERROR reading *NODE`). [`push_coord`] therefore writes every value as
//! at most 20 characters, without padding (node lines are `id,x,y,z`; blanks would only make
//! the deck larger and slower to write, check, hash and read):
//!
//! - the shortest text that reads back as exactly the same `f64` (zmij, a Schubfach-based
//!   shortest round-trip formatter, in its decimal or exponent form), whenever it fits. This
//!   holds for every value with 0.1 ≤ |x| < 10¹⁵ (at most 17 significant digits, a sign and a
//!   point: 19 characters), i.e. for all but a few per mille of the coordinates of a heart
//!   mesh in millimetres;
//! - otherwise std's shortest exponent form (`1.2345678901234567e-4`) if it fits, else the most
//!   significant digits that fit in exponent form: at least 15 for 10⁻⁹ ≤ |x| < 10¹⁰, at least
//!   13 anywhere (relative error ≤ 5 · 10⁻¹³, [`MAX_REL_ERROR`]).
//!
//! Values must be finite with |x| ≤ [`MAX_ABS`] ([`writable`]): rounding to fewer digits turns
//! values near `f64::MAX` into text that reads back as infinity.
//!
//! # Why not `format!`
//! A 150k-node study deck has 480k numbers; `format!("{x:e}")` plus a padding `write!` cost
//! ≈ 7,800 instructions per node line (callgrind), zmij into the output buffer a few hundred.
//! Ids go through itoa for the same reason.

/// Widest number token a solver reads (see the module docs).
pub const MAX_NUMBER: usize = 20;

/// Largest magnitude written. Nothing in a heart deck is within 30 orders of magnitude of it.
pub const MAX_ABS: f64 = 1e30;

/// Bound on `|read back − x| / |x|` for any [`writable`] `x`: half a unit in the 13th significant
/// digit, plus the rounding of reading the text back into binary.
/// Values with 0.1 ≤ |x| < 10¹⁵ read back exactly.
pub const MAX_REL_ERROR: f64 = 5e-13 + f64::EPSILON;

/// Whether [`push_coord`] may write `x`.
pub fn writable(x: f64) -> bool {
    x.is_finite() && x.abs() <= MAX_ABS
}

/// Appends `x` (which must be [`writable`]) as at most 20 characters.
#[inline]
pub fn push_coord(out: &mut String, x: f64) {
    debug_assert!(writable(x), "{x} is not writable");
    let mut buf = zmij::Buffer::new();
    let s = buf.format(x);
    if s.len() <= MAX_NUMBER {
        out.push_str(s);
    } else {
        push_coord_rounded(out, x);
    }
}

/// The rare values whose shortest decimal form is longer than 20 characters (|x| < 0.1 or
/// ≥ 10¹⁵ with 16–17 significant digits): exponent form, as many digits as fit.
#[cold]
fn push_coord_rounded(out: &mut String, x: f64) {
    let exact = format!("{x:e}");
    let s = if exact.len() <= MAX_NUMBER {
        exact
    } else {
        // 12 digits after the point always fit: sign, digit, point, 12, `e-308` = 20.
        (12..=15)
            .rev()
            .map(|p| format!("{x:.p$e}"))
            .find(|s| s.len() <= MAX_NUMBER)
            .unwrap_or_default()
    };
    out.push_str(&s);
}

/// Appends an id (or any unsigned integer) in decimal.
#[inline]
pub fn push_id(out: &mut String, id: u64) {
    out.push_str(itoa::Buffer::new().format(id));
}

/// Appends a `*NODE` data line `id,x,y,z` (each coordinate at most 20 characters, see
/// [`push_coord`]). The coordinates must be [`writable`].
#[inline]
pub fn push_node_line(out: &mut String, id: u64, x: &[f64; 3]) {
    push_id(out, id);
    for v in x {
        out.push(',');
        push_coord(out, *v);
    }
    out.push('\n');
}

/// Appends an `*ELEMENT` data line `id, n1, n2, …` (one line: the linear solids have at most
/// 8 nodes, so at most 9 of the 16 entries a line may hold).
#[inline]
pub fn push_element_line(out: &mut String, id: u64, nodes: impl IntoIterator<Item = u64>) {
    push_id(out, id);
    for n in nodes {
        out.push_str(", ");
        push_id(out, n);
    }
    out.push('\n');
}

/// Entries per set data line written (Abaqus allows at most 16).
pub const SET_ENTRIES_PER_LINE: usize = 16;

/// Appends an id list, at most [`SET_ENTRIES_PER_LINE`] (16) entries per line,
/// each line ended by a newline (Abaqus input syntax: at most 16 entries per data line; a
/// trailing comma continues the list on the next line).
pub fn push_id_lines(out: &mut String, ids: impl IntoIterator<Item = u64>) {
    let mut k = 0;
    for id in ids {
        if k == SET_ENTRIES_PER_LINE {
            out.push('\n');
            k = 0;
        }
        if k > 0 {
            out.push_str(", ");
        }
        push_id(out, id);
        k += 1;
    }
    if k > 0 {
        out.push('\n');
    }
}

/// The lines of `text` exactly as `str::lines` gives them (split at `\n`, one `\r` before it
/// removed, no empty last line), collected with memchr's vectorised iterator over the whole
/// text: about twice as fast as `str::lines` on deck text (60-byte lines), where line
/// splitting is a tenth of reading.
pub fn lines(text: &str) -> Vec<&str> {
    let mut out = Vec::with_capacity(text.len() / 48 + 1);
    let mut start = 0;
    for k in memchr::memchr_iter(b'\n', text.as_bytes()) {
        let l = &text[start..k];
        out.push(l.strip_suffix('\r').unwrap_or(l));
        start = k + 1;
    }
    // A last line without `\n` keeps a final `\r`, as with `str::lines`.
    if start < text.len() {
        out.push(&text[start..]);
    }
    out
}

/// Largest id Abaqus accepts.
pub const MAX_ID: u64 = 999_999_999;
/// Longest line Abaqus accepts.
pub const MAX_LINE: usize = 256;
/// Longest name Abaqus accepts.
pub const MAX_NAME: usize = 80;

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

/// The ids of a data line made only of 1–9-digit positive integers separated by commas, with
/// blanks around them (the element lines every writer emits), in one pass over its bytes; at
/// most 9 of them (the linear solids). `None` for anything else, which then goes through the
/// general tokeniser and [`id_token`] (signs, leading zeros in long ids, comments, empty
/// fields, non-ASCII, errors): the result is the same as theirs for every line this accepts.
/// Tokenising first and then parsing each token was two thirds of reading an element line.
#[inline]
pub(super) fn plain_ids(raw: &str) -> Option<([u64; 9], usize)> {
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

/// Splits a data line into trimmed tokens in `out`; a trailing comma gives a trailing empty
/// token.
/// Same result as `line.split(',').map(str::trim)` on the ASCII lines it is called with: commas
/// found by memchr's vectorised iterator over the whole line, fields trimmed of the ASCII
/// blanks `str::trim` removes (the std version costs a memchr call per field and a
/// Unicode-aware trim; a byte loop was no faster, callgrind).
pub(super) fn fill_tokens<'a>(line: &'a str, out: &mut Vec<&'a str>) {
    out.clear();
    let mut start = 0;
    for k in memchr::memchr_iter(b',', line.as_bytes()) {
        out.push(trim_blank(&line[start..k]));
        start = k + 1;
    }
    out.push(trim_blank(&line[start..]));
}

#[inline]
pub(super) fn trim_blank(s: &str) -> &str {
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
pub(super) const BLANK: [bool; 256] = {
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
pub(super) fn parse_keyword(text: &str) -> (String, Vec<(String, Option<String>)>) {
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

pub(super) fn trim_trailing_empty(toks: &mut Vec<&str>) {
    while toks.last().is_some_and(|t| t.is_empty()) {
        toks.pop();
    }
    if toks.is_empty() {
        toks.push("");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn coord(x: f64) -> String {
        let mut s = String::new();
        push_coord(&mut s, x);
        s
    }

    #[test]
    fn numbers_are_at_most_20_characters_and_read_back_within_the_bound() {
        for x in [
            0.0,
            -0.0,
            1e-300,
            5e-324,
            1e22,
            -MAX_ABS,
            -f64::MIN_POSITIVE,
            -1.2345678901234567e-300,
            0.012345678901234567,
        ] {
            let s = coord(x);
            assert!(s.len() <= MAX_NUMBER && !s.contains(' '), "{s:?}");
            let back: f64 = s.trim().parse().expect("parses");
            assert!((back - x).abs() <= MAX_REL_ERROR * x.abs(), "{x:e} -> {s}");
        }
        // 22 characters as shortest text: 14 significant digits fit (ccx refused the long form).
        assert_eq!(coord(-1.234567890123457e-10), "-1.2345678901235e-10");
        assert_eq!(coord(-0.012345678901234567), "-1.23456789012346e-2");
    }

    #[test]
    fn millimetre_coordinates_read_back_exactly() {
        // 0.1 ≤ |x| < 1e15 is exact; sweep 17-digit values across that range.
        let mut x = 0.1234567890123456_f64;
        while x < 1e15 {
            for v in [x, -x, x * (1.0 + f64::EPSILON), -x.next_up()] {
                let s = coord(v);
                assert_eq!(
                    s.trim().parse::<f64>().expect("parses").to_bits(),
                    v.to_bits(),
                    "{v:e} -> {s}"
                );
            }
            x *= 1.7;
        }
        assert_eq!(coord(2.779065676536939).trim(), "2.779065676536939");
        assert_eq!(coord(0.1 + 0.2).trim(), "0.30000000000000004");
        assert_eq!(coord(-123.45678901234567).trim(), "-123.45678901234567");
        assert_eq!(coord(12.0).trim(), "12.0");
    }

    #[test]
    fn lines_are_those_of_std() {
        for t in [
            "",
            "\n",
            "a",
            "a\n",
            "a\r\nb",
            "a\r\n\r\n",
            "\r",
            "a\rb\n",
            "x\n\ny\r",
            "é,1\n2",
        ] {
            assert_eq!(super::lines(t), t.lines().collect::<Vec<_>>(), "{t:?}");
        }
    }

    #[test]
    fn data_lines() {
        let mut s = String::new();
        push_node_line(&mut s, 7, &[1.5, -0.25, 100.0]);
        push_element_line(&mut s, 3, [1, 2, 999_999_999]);
        push_id_lines(&mut s, 1..=17);
        let want = "7,1.5,-0.25,100.0\n3, 1, 2, 999999999\n";
        assert!(s.starts_with(want), "{s}");
        let set: Vec<&str> = s.lines().skip(2).collect();
        assert_eq!(
            set,
            [
                "1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16",
                "17"
            ]
        );
    }
}
