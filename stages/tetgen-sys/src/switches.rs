//! Validation of caller switch strings.
//!
//! TetGen only warns about unknown switches, and some switches write files or need inputs we do
//! not pass, so the string is checked against an allow list before it reaches the library.
//!
//! | switch | meaning |
//! |---|---|
//! | `p` | tetrahedralise a piecewise linear complex (our closed triangle surface) |
//! | `q[r][/d]` | quality: radius-edge ratio bound `r` (and min dihedral `d`); adds Steiner points |
//! | `a[v]` | max tet volume `v` |
//! | `A` | region attributes |
//! | `Y` | keep the input surface: no Steiner points on the boundary (stitched nodes stay) |
//! | `d` | detect self-intersections only: no tets, intersecting faces reported |
//! | `Q` / `V` | quiet / verbose |
//! | `T[tol]` | coplanarity tolerance |
//! | `S[n]` | max number of Steiner points |
//! | `M` | no merge of coplanar facets |
//! | `O[level][/scheme]` | mesh optimisation level 0–10 (default 2) and scheme (1 edge/face flips, 2 vertex smoothing, 4 vertex insertion/deletion; default 7) |
//! | `o/[angle]` | max dihedral angle the optimisation aims at (`o2`, second-order tets, is refused) |
//! | `C` | consistency check of the output |
//! | `f` / `e` / `n` | also output faces / edges / neighbours (ignored by this wrapper) |
//!
//! The shim appends `z` (zero-based indexing). Digits, `.`, `/` and `e` (exponents) may follow a
//! switch that takes a number.

/// Why a switch string was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SwitchError {
    #[error(
        "switch `{0}` is not allowed (allowed: p q a A Y d Q V T S M C O f e n, o/ and numbers)"
    )]
    NotAllowed(char),
    #[error("empty switch string (hint: at least `p` is needed for a surface input)")]
    Empty,
    #[error("switches must not start with `-` (pass `pq1.2Y`, not `-pq1.2Y`)")]
    LeadingDash,
}

const ALLOWED: &str = "pqaAYdQVTSMCOfen";

/// Checks a switch string (without the leading `-`).
pub fn validate(switches: &str) -> Result<(), SwitchError> {
    if switches.is_empty() {
        return Err(SwitchError::Empty);
    }
    if switches.starts_with('-') {
        return Err(SwitchError::LeadingDash);
    }
    let chars: Vec<char> = switches.chars().collect();
    for (i, &c) in chars.iter().enumerate() {
        // `o` only as `o/angle`: `o2` would make 10-node tets this wrapper does not read.
        let o_slash = c == 'o' && chars.get(i + 1) == Some(&'/');
        if !(c.is_ascii_digit() || c == '.' || c == '/' || o_slash || ALLOWED.contains(c)) {
            return Err(SwitchError::NotAllowed(c));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validate_works() {
        assert_eq!(validate("pq1.2a0.05YQ"), Ok(()));
        assert_eq!(validate("pq1.414/10AY"), Ok(()));
        assert_eq!(validate("pdQ"), Ok(()));
        assert_eq!(validate("pq1.3/15O7/7o/150YQ"), Ok(()));
    }

    #[test]
    fn validate_captures_some_errors() {
        assert_eq!(validate(""), Err(SwitchError::Empty));
        assert_eq!(validate("-pq"), Err(SwitchError::LeadingDash));
        assert_eq!(validate("pqk"), Err(SwitchError::NotAllowed('k')));
        assert_eq!(validate("pq o2"), Err(SwitchError::NotAllowed(' ')));
        assert_eq!(validate("pz"), Err(SwitchError::NotAllowed('z')));
        assert_eq!(validate("pqo2"), Err(SwitchError::NotAllowed('o')));
    }
}
