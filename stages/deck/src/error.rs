//! Errors of the deck and FEA-check stages. Each names the file, line or field it is about.

use std::path::PathBuf;

use tavr_mesh::inp::{InpError, NameProblem};

/// Everything that can stop a deck from being written or checked.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DeckError {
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
    #[error(
        "template deck `{path}` is not usable: {reason} (hint: regenerate it with `pipeline template deck <bundle dir>`)"
    )]
    Template { path: PathBuf, reason: String },
    #[error("template deck `{path}` line {line}: {reason}")]
    TemplateLine {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("the study mesh does not correspond to the template: {reason}")]
    MeshMismatch { reason: String },
    #[error("invalid {field} name {name:?}: {problem}")]
    BadName {
        field: &'static str,
        name: String,
        problem: NameProblem,
    },
    #[error(
        "{field} names {a:?} and {b:?} collide after upper-casing (ccx merges such sets silently)"
    )]
    NameCollision {
        field: &'static str,
        a: String,
        b: String,
    },
    #[error("{field} {id}: non-finite value {value}")]
    NonFinite {
        field: &'static str,
        id: u64,
        value: f64,
    },
    #[error("{what} id {id} collides with {other} (reserved or already used)")]
    IdCollision {
        what: &'static str,
        id: u64,
        other: &'static str,
    },
    #[error("placement: {reason}")]
    Placement { reason: String },
    #[error(
        "generated deck line {line} breaks rule `{rule}`: {text:?} (this is a bug in the deck generator)"
    )]
    DeckRule {
        line: usize,
        rule: &'static str,
        text: String,
    },
    #[error("generated deck does not read back: {reason} (this is a bug in the deck generator)")]
    SelfCheck { reason: String },
    #[error("deck text did not parse")]
    Inp(#[from] InpError),
    #[error("invalid parameter `{field}`: {reason}")]
    Param { field: &'static str, reason: String },
    #[error(
        "failed to start `{program}` (hint: `apt-get install calculix-ccx`, or run scripts/setup.sh)"
    )]
    Spawn {
        program: String,
        #[source]
        source: std::io::Error,
    },
    #[error("FEA check failed for `{dir}`: {}", reasons.join("; "))]
    NotConverged { dir: PathBuf, reasons: Vec<String> },
    #[error("failed to encode `{path}`")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

impl DeckError {
    /// The failure class ([`tavr_mesh::ErrorClass`]), over every variant.
    pub fn class(&self) -> tavr_mesh::ErrorClass {
        use tavr_mesh::ErrorClass as C;
        match self {
            DeckError::Read { .. } | DeckError::Write { .. } | DeckError::Spawn { .. } => {
                C::External
            }
            DeckError::Template { .. }
            | DeckError::TemplateLine { .. }
            | DeckError::MeshMismatch { .. }
            | DeckError::BadName { .. }
            | DeckError::NameCollision { .. }
            | DeckError::IdCollision { .. }
            | DeckError::Placement { .. }
            | DeckError::Inp(_)
            | DeckError::Param { .. } => C::Input,
            DeckError::NonFinite { .. } | DeckError::NotConverged { .. } => C::Numerical,
            DeckError::DeckRule { .. } | DeckError::SelfCheck { .. } | DeckError::Json { .. } => {
                C::Internal
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tavr_mesh::ErrorClass;

    #[test]
    fn errors_classify_themselves() {
        let io = || std::io::Error::other("disk");
        let cases = [
            (
                DeckError::Read {
                    path: "a".into(),
                    source: io(),
                },
                ErrorClass::External,
            ),
            (
                DeckError::MeshMismatch { reason: "r".into() },
                ErrorClass::Input,
            ),
            (
                DeckError::NotConverged {
                    dir: "d".into(),
                    reasons: vec![],
                },
                ErrorClass::Numerical,
            ),
            (
                DeckError::SelfCheck { reason: "r".into() },
                ErrorClass::Internal,
            ),
        ];
        for (e, want) in cases {
            assert_eq!(e.class(), want, "{e}");
        }
    }
}
