//! Number, id and data-line text of Abaqus decks: the one formatter every deck writer of the
//! workspace uses (tavr-mesh's mesh writer, tavr-deck's template, study and CalculiX decks).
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
