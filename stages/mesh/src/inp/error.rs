//! The errors of the reader and the writer.

use std::path::PathBuf;

use super::tokens::{MAX_ABS, NameProblem};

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
