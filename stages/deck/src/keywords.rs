//! A strict checker of Abaqus input decks against the keyword reference: every keyword line
//! must name a keyword, and only parameters of that keyword, that the Abaqus Keywords
//! Reference (Abaqus 2016–2022 editions, the keyword's own page: "Products", "Required
//! parameters", "Optional parameters") documents for the product the deck is for; parameter
//! values must be of the documented kind; and the data lines of the keywords whose layout a
//! misread would silently change (`*ELASTIC`, `*DENSITY`, `*DEPVAR`, `*USER MATERIAL`,
//! `*INITIAL CONDITIONS, TYPE=TEMPERATURE`, `*SURFACE SECTION`, `*SOLID SECTION`) must have the
//! documented counts and order ([`check_layout`]).
//!
//! The table covers the keywords our decks write plus those of the public Abaqus/CAE-written
//! Nitinol deck we compare structure with (Confluent Medical, nitinol-design-concepts,
//! `115-open-frame-shape-set/shape-set.inp`, an Abaqus/Standard deck); it is not a complete
//! copy of the reference, and a keyword missing from it is refused, not waved through.
//! It was compiled from the reference by hand and cannot be run against Abaqus here (no
//! licence): `abaqus datacheck` remains the final word.
//!
//! [`text::check_deck`](crate::text::check_deck) is the other, always-on check (allow-list,
//! ASCII, line length, keyword count); this one is stricter and slower and runs on every
//! template deck when it is generated and in the tests on study decks.

use std::fmt;

/// The Abaqus product a deck is written for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Product {
    Standard,
    Explicit,
}

/// Product mask bits.
const STD: u8 = 1;
const EXP: u8 = 2;
const BOTH: u8 = STD | EXP;

/// Kind of a parameter's value.
#[derive(Debug, Clone, Copy)]
enum Value {
    /// No value (`*RESTART, WRITE`).
    Flag,
    /// A label (set, surface, material, … name).
    Name,
    /// A non-negative integer.
    Int,
    /// A real number.
    Real,
    /// One of these words (upper case, blanks kept).
    Words(&'static [&'static str]),
}

#[derive(Debug)]
struct Param {
    /// Upper case, single blanks (`NUMBER INTERVAL`).
    name: &'static str,
    products: u8,
    value: Value,
    required: bool,
}

const fn p(name: &'static str, products: u8, value: Value) -> Param {
    Param {
        name,
        products,
        value,
        required: false,
    }
}

const fn req(name: &'static str, products: u8, value: Value) -> Param {
    Param {
        name,
        products,
        value,
        required: true,
    }
}

#[derive(Debug)]
struct Keyword {
    /// Upper case, single blanks (`SOLID SECTION`).
    name: &'static str,
    products: u8,
    params: &'static [Param],
}

const YES_NO: Value = Value::Words(&["YES", "NO"]);

/// The keyword table. Each entry: the keyword, the products its reference page lists, and the
/// parameters that page documents (only those we or the Confluent deck use, with the
/// products the page gives each of them).
static KEYWORDS: &[Keyword] = &[
    // *HEADING: no parameters; the data lines are the title.
    Keyword {
        name: "HEADING",
        products: BOTH,
        params: &[],
    },
    Keyword {
        name: "PREPRINT",
        products: BOTH,
        params: &[
            p("ECHO", BOTH, YES_NO),
            p("MODEL", BOTH, YES_NO),
            p("HISTORY", BOTH, YES_NO),
            p("CONTACT", BOTH, YES_NO),
        ],
    },
    Keyword {
        name: "PART",
        products: BOTH,
        params: &[req("NAME", BOTH, Value::Name)],
    },
    Keyword {
        name: "END PART",
        products: BOTH,
        params: &[],
    },
    Keyword {
        name: "ASSEMBLY",
        products: BOTH,
        params: &[req("NAME", BOTH, Value::Name)],
    },
    Keyword {
        name: "END ASSEMBLY",
        products: BOTH,
        params: &[],
    },
    Keyword {
        name: "INSTANCE",
        products: BOTH,
        params: &[req("NAME", BOTH, Value::Name), p("PART", BOTH, Value::Name)],
    },
    Keyword {
        name: "END INSTANCE",
        products: BOTH,
        params: &[],
    },
    Keyword {
        name: "NODE",
        products: BOTH,
        params: &[p("NSET", BOTH, Value::Name)],
    },
    Keyword {
        name: "ELEMENT",
        products: BOTH,
        params: &[
            // Element types are checked against ELEMENT_TYPES.
            req("TYPE", BOTH, Value::Name),
            p("ELSET", BOTH, Value::Name),
        ],
    },
    Keyword {
        name: "NSET",
        products: BOTH,
        params: &[
            req("NSET", BOTH, Value::Name),
            p("ELSET", BOTH, Value::Name),
            p("GENERATE", BOTH, Value::Flag),
            p("INSTANCE", BOTH, Value::Name),
            p("INTERNAL", BOTH, Value::Flag),
        ],
    },
    Keyword {
        name: "ELSET",
        products: BOTH,
        params: &[
            req("ELSET", BOTH, Value::Name),
            p("GENERATE", BOTH, Value::Flag),
            p("INSTANCE", BOTH, Value::Name),
            p("INTERNAL", BOTH, Value::Flag),
        ],
    },
    Keyword {
        name: "SURFACE",
        products: BOTH,
        params: &[
            req("NAME", BOTH, Value::Name),
            p(
                "TYPE",
                BOTH,
                Value::Words(&["ELEMENT", "NODE", "REVOLUTION", "CYLINDER", "SEGMENTS"]),
            ),
            p("INTERNAL", BOTH, Value::Flag),
        ],
    },
    Keyword {
        name: "RIGID BODY",
        products: BOTH,
        params: &[
            req("REF NODE", BOTH, Value::Name),
            p("ELSET", BOTH, Value::Name),
            p("ANALYTICAL SURFACE", BOTH, Value::Name),
        ],
    },
    Keyword {
        name: "SOLID SECTION",
        products: BOTH,
        params: &[
            req("ELSET", BOTH, Value::Name),
            req("MATERIAL", BOTH, Value::Name),
            p("CONTROLS", BOTH, Value::Name),
            p("ORIENTATION", BOTH, Value::Name),
        ],
    },
    // Surface elements (SFM3D*): section with an optional mass per unit area.
    Keyword {
        name: "SURFACE SECTION",
        products: BOTH,
        params: &[
            req("ELSET", BOTH, Value::Name),
            p("DENSITY", BOTH, Value::Real),
        ],
    },
    Keyword {
        name: "SECTION CONTROLS",
        products: BOTH,
        params: &[
            req("NAME", BOTH, Value::Name),
            p(
                "HOURGLASS",
                BOTH,
                Value::Words(&[
                    "ENHANCED",
                    "RELAX STIFFNESS",
                    "STIFFNESS",
                    "VISCOUS",
                    "COMBINED",
                ]),
            ),
        ],
    },
    Keyword {
        name: "MATERIAL",
        products: BOTH,
        params: &[req("NAME", BOTH, Value::Name)],
    },
    Keyword {
        name: "DENSITY",
        products: BOTH,
        params: &[],
    },
    Keyword {
        name: "ELASTIC",
        products: BOTH,
        params: &[p("TYPE", BOTH, Value::Words(&["ISOTROPIC"]))],
    },
    Keyword {
        name: "HYPERELASTIC",
        products: BOTH,
        params: &[p("NEO HOOKE", BOTH, Value::Flag)],
    },
    Keyword {
        name: "DEPVAR",
        products: BOTH,
        params: &[],
    },
    Keyword {
        name: "USER MATERIAL",
        products: BOTH,
        params: &[
            req("CONSTANTS", BOTH, Value::Int),
            // Unsymmetric material Jacobian: Abaqus/Standard only.
            p("UNSYMM", STD, Value::Flag),
        ],
    },
    Keyword {
        name: "INITIAL CONDITIONS",
        products: BOTH,
        params: &[req("TYPE", BOTH, Value::Words(&["TEMPERATURE"]))],
    },
    Keyword {
        name: "TRANSFORM",
        products: BOTH,
        params: &[
            req("NSET", BOTH, Value::Name),
            p("TYPE", BOTH, Value::Words(&["R", "C", "S"])),
        ],
    },
    Keyword {
        name: "AMPLITUDE",
        products: BOTH,
        params: &[
            req("NAME", BOTH, Value::Name),
            p(
                "DEFINITION",
                BOTH,
                Value::Words(&["TABULAR", "SMOOTH STEP"]),
            ),
        ],
    },
    Keyword {
        name: "SURFACE INTERACTION",
        products: BOTH,
        params: &[req("NAME", BOTH, Value::Name)],
    },
    Keyword {
        name: "FRICTION",
        products: BOTH,
        params: &[],
    },
    Keyword {
        name: "SURFACE BEHAVIOR",
        products: BOTH,
        params: &[p("AUGMENTED LAGRANGE", STD, Value::Flag)],
    },
    Keyword {
        name: "SURFACE SMOOTHING",
        products: STD,
        params: &[req("NAME", STD, Value::Name)],
    },
    Keyword {
        name: "CONTACT PAIR",
        products: BOTH,
        params: &[
            req("INTERACTION", BOTH, Value::Name),
            p(
                "TYPE",
                STD,
                Value::Words(&["SURFACE TO SURFACE", "NODE TO SURFACE"]),
            ),
            p("GEOMETRIC CORRECTION", STD, Value::Name),
        ],
    },
    // General contact.
    Keyword {
        name: "CONTACT",
        products: BOTH,
        params: &[p("OP", BOTH, Value::Words(&["NEW", "MOD"]))],
    },
    Keyword {
        name: "CONTACT INCLUSIONS",
        products: BOTH,
        params: &[p("ALL EXTERIOR", BOTH, Value::Flag)],
    },
    Keyword {
        name: "CONTACT EXCLUSIONS",
        products: BOTH,
        params: &[],
    },
    Keyword {
        name: "CONTACT PROPERTY ASSIGNMENT",
        products: BOTH,
        params: &[],
    },
    Keyword {
        name: "BOUNDARY",
        products: BOTH,
        params: &[
            p("OP", BOTH, Value::Words(&["NEW", "MOD"])),
            p("AMPLITUDE", BOTH, Value::Name),
            p("FIXED", STD, Value::Flag),
        ],
    },
    Keyword {
        name: "STEP",
        products: BOTH,
        params: &[
            p("NAME", BOTH, Value::Name),
            p("NLGEOM", BOTH, YES_NO),
            p("INC", STD, Value::Int),
            p("UNSYMM", STD, YES_NO),
        ],
    },
    Keyword {
        name: "STATIC",
        products: STD,
        params: &[],
    },
    Keyword {
        name: "DYNAMIC",
        products: BOTH,
        params: &[p("EXPLICIT", EXP, Value::Flag)],
    },
    Keyword {
        name: "FIXED MASS SCALING",
        products: EXP,
        params: &[
            p("DT", EXP, Value::Real),
            p(
                "TYPE",
                EXP,
                Value::Words(&["BELOW MIN", "UNIFORM", "NONUNIFORM", "SET EQUAL DT"]),
            ),
            p("FACTOR", EXP, Value::Real),
            p("ELSET", EXP, Value::Name),
        ],
    },
    Keyword {
        name: "MODEL CHANGE",
        products: STD,
        params: &[
            p("TYPE", STD, Value::Words(&["ELEMENT", "CONTACT PAIR"])),
            p("ADD", STD, Value::Flag),
            p("REMOVE", STD, Value::Flag),
        ],
    },
    Keyword {
        name: "RESTART",
        products: BOTH,
        params: &[
            p("WRITE", BOTH, Value::Flag),
            p("NUMBER INTERVAL", BOTH, Value::Int),
            p("TIME MARKS", BOTH, YES_NO),
        ],
    },
    Keyword {
        name: "OUTPUT",
        products: BOTH,
        params: &[
            p("FIELD", BOTH, Value::Flag),
            p("HISTORY", BOTH, Value::Flag),
            p("NUMBER INTERVAL", BOTH, Value::Int),
            p("TIME INTERVAL", BOTH, Value::Real),
            p("VARIABLE", BOTH, Value::Words(&["PRESELECT", "ALL"])),
        ],
    },
    Keyword {
        name: "NODE OUTPUT",
        products: BOTH,
        params: &[p("NSET", BOTH, Value::Name)],
    },
    Keyword {
        name: "ELEMENT OUTPUT",
        products: BOTH,
        params: &[p("ELSET", BOTH, Value::Name), p("DIRECTIONS", BOTH, YES_NO)],
    },
    Keyword {
        name: "ENERGY OUTPUT",
        products: BOTH,
        params: &[p("ELSET", BOTH, Value::Name)],
    },
    Keyword {
        name: "CONTACT OUTPUT",
        products: BOTH,
        params: &[
            // Output for the general contact domain: Abaqus/Explicit.
            p("GENERAL CONTACT", EXP, Value::Flag),
            p("SURFACE", BOTH, Value::Name),
            p("NSET", BOTH, Value::Name),
        ],
    },
    Keyword {
        name: "END STEP",
        products: BOTH,
        params: &[],
    },
];

/// Element types (Abaqus Analysis User's Guide, element libraries: solid, surface and rigid
/// elements), with the products that offer them.
static ELEMENT_TYPES: &[(&str, u8)] = &[
    ("C3D8R", BOTH),
    ("C3D8", STD),
    ("C3D4", BOTH),
    ("C3D6", BOTH),
    ("C3D5", STD),
    ("SFM3D4R", BOTH),
    ("R3D4", BOTH),
];

/// One thing the checker refuses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Violation {
    /// 1-based line of the keyword (or data) line.
    pub line: usize,
    pub what: String,
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}: {}", self.line, self.what)
    }
}

/// What the checker saw: keyword occurrences (normalised name) in deck order.
#[derive(Debug, Default, Clone)]
pub struct Report {
    pub keywords: Vec<String>,
}

/// Upper case with runs of blanks collapsed to one and trimmed.
fn norm(s: &str) -> String {
    s.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_ascii_uppercase()
}

/// Whether `s` is an Abaqus label: a letter or `_` first, then letters, digits, `_`, `-`, `.`
/// (instance-qualified names), at most 80 characters; or a double-quoted label.
fn is_label(s: &str) -> bool {
    if s.len() >= 2 && s.starts_with('"') && s.ends_with('"') {
        return !s[1..s.len() - 1].contains('"');
    }
    let mut c = s.chars();
    matches!(c.next(), Some(f) if f.is_ascii_alphabetic() || f == '_')
        && s.len() <= 80
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

fn is_real(s: &str) -> bool {
    !s.is_empty() && s.parse::<f64>().is_ok_and(f64::is_finite)
}

fn fits(products: u8, product: Product) -> bool {
    products
        & match product {
            Product::Standard => STD,
            Product::Explicit => EXP,
        }
        != 0
}

/// Fields of a data line: split at commas, trimmed, with the one empty field a trailing comma
/// leaves removed (`24,` has one field).
pub fn fields(line: &str) -> Vec<&str> {
    let mut f: Vec<&str> = line.split(',').map(str::trim).collect();
    if f.len() > 1 && f.last() == Some(&"") {
        f.pop();
    }
    f
}

/// A keyword block: the keyword line (1-based number), its name and parameters, its data lines.
struct Block<'a> {
    line: usize,
    name: String,
    params: Vec<(String, Option<String>)>,
    data: Vec<(usize, &'a str)>,
}

/// Splits deck text into keyword blocks (comments `**` and blank lines skipped).
fn blocks(text: &str) -> (Vec<Block<'_>>, Vec<Violation>) {
    let mut out: Vec<Block> = Vec::new();
    let mut bad = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let l = raw.trim_end_matches('\r');
        let t = l.trim_start();
        if t.starts_with("**") || t.trim().is_empty() {
            continue;
        }
        if let Some(rest) = t.strip_prefix('*') {
            let mut parts = rest.split(',');
            let name = norm(parts.next().unwrap_or(""));
            let mut params = Vec::new();
            for q in parts {
                if q.trim().is_empty() {
                    continue;
                }
                match q.split_once('=') {
                    Some((k, v)) => params.push((norm(k), Some(v.trim().to_string()))),
                    None => params.push((norm(q), None)),
                }
            }
            out.push(Block {
                line: i + 1,
                name,
                params,
                data: Vec::new(),
            });
        } else if let Some(b) = out.last_mut() {
            b.data.push((i + 1, l));
        } else {
            bad.push(Violation {
                line: i + 1,
                what: "data line before the first keyword".into(),
            });
        }
    }
    (out, bad)
}

/// Checks deck text for `product`. Returns the keyword sequence, or every violation found.
pub fn check(text: &str, product: Product) -> Result<Report, Vec<Violation>> {
    let (blocks, mut bad) = blocks(text);
    let mut report = Report::default();
    for b in &blocks {
        let v = |what: String| Violation { line: b.line, what };
        report.keywords.push(b.name.clone());
        let Some(k) = KEYWORDS.iter().find(|k| k.name == b.name) else {
            bad.push(v(format!("*{} is not in the keyword table", b.name)));
            continue;
        };
        if !fits(k.products, product) {
            bad.push(v(format!("*{} is not an {product:?} keyword", b.name)));
        }
        for (name, value) in &b.params {
            let Some(par) = k.params.iter().find(|q| q.name == *name) else {
                bad.push(v(format!("*{}: unknown parameter {name}", k.name)));
                continue;
            };
            if !fits(par.products, product) {
                bad.push(v(format!(
                    "*{}: parameter {name} is not documented for {product:?}",
                    k.name
                )));
            }
            let ok = match (par.value, value.as_deref()) {
                (Value::Flag, None) => true,
                (Value::Flag, Some(_)) | (_, None) => false,
                (Value::Name, Some(x)) => is_label(x),
                (Value::Int, Some(x)) => x.parse::<u64>().is_ok(),
                (Value::Real, Some(x)) => is_real(x),
                (Value::Words(w), Some(x)) => w.contains(&norm(x).as_str()),
            };
            if !ok {
                bad.push(v(format!(
                    "*{}: parameter {name}{} has the wrong kind of value ({:?} expected)",
                    k.name,
                    value
                        .as_deref()
                        .map(|x| format!("={x}"))
                        .unwrap_or_default(),
                    par.value
                )));
            }
        }
        for par in k.params.iter().filter(|q| q.required) {
            if !b.params.iter().any(|(n, _)| n == par.name) {
                bad.push(v(format!(
                    "*{}: required parameter {} missing",
                    k.name, par.name
                )));
            }
        }
        let element_type = (k.name == "ELEMENT")
            .then(|| b.params.iter().find(|(n, _)| n == "TYPE"))
            .flatten()
            .and_then(|(_, t)| t.as_deref());
        if let Some(t) = element_type {
            match ELEMENT_TYPES
                .iter()
                .find(|(e, _)| e.eq_ignore_ascii_case(t))
            {
                Some((_, pr)) if fits(*pr, product) => {}
                Some(_) => bad.push(v(format!("element type {t} is not in {product:?}"))),
                None => bad.push(v(format!("element type {t} is not in the table"))),
            }
        }
        if let Err(what) = check_layout(&b.name, &b.params, &b.data) {
            bad.push(v(format!("*{}: {what}", b.name)));
        }
    }
    if bad.is_empty() { Ok(report) } else { Err(bad) }
}

fn param<'a>(params: &'a [(String, Option<String>)], name: &str) -> Option<&'a str> {
    params
        .iter()
        .find(|(n, _)| n == name)
        .and_then(|(_, v)| v.as_deref())
}

/// The documented data-line layouts (Abaqus Keywords Reference, "Data lines" of each page):
///
/// - `*ELASTIC` (TYPE=ISOTROPIC, the default): one line per temperature: 1. Young's modulus,
///   2. Poisson's ratio, 3. temperature (optional); we accept 2 or 3 values, ν in (−1, 0.5).
/// - `*DENSITY`: one line per temperature: 1. mass density, 2. temperature (optional).
/// - `*DEPVAR`: first line: 1. number of solution-dependent state variables (an integer ≥ 1);
///   optional further lines: 1. index of a variable, 2. its output name.
/// - `*USER MATERIAL, CONSTANTS=n`: the n constants, eight per line (every line but the last
///   holds exactly eight values).
/// - `*INITIAL CONDITIONS, TYPE=TEMPERATURE`: one line per node or node set: 1. node number or
///   node set label, 2. initial temperature (further values only for shells and beams, whose
///   temperature varies through the section; not here).
/// - `*SURFACE SECTION`: no data lines for three-dimensional surface elements (the section
///   takes only its parameters).
/// - `*SOLID SECTION`: for three-dimensional solids at most one line (blank, or the
///   thickness/area fields of other element families).
///
/// Other keywords' data lines are not checked here.
pub fn check_layout(
    keyword: &str,
    params: &[(String, Option<String>)],
    data: &[(usize, &str)],
) -> Result<(), String> {
    let lines: Vec<Vec<&str>> = data.iter().map(|(_, l)| fields(l)).collect();
    let reals = |f: &[&str]| f.iter().all(|x| is_real(x));
    match keyword {
        "ELASTIC" => {
            if lines.is_empty() {
                return Err("no data line".into());
            }
            for f in &lines {
                if !(2..=3).contains(&f.len()) || !reals(f) {
                    return Err(format!("data line {f:?} is not E, nu[, T]"));
                }
                let nu: f64 = f[1].parse().unwrap_or(f64::NAN);
                if !(nu > -1.0 && nu < 0.5) {
                    return Err(format!("Poisson's ratio {nu} outside (-1, 0.5)"));
                }
            }
        }
        "DENSITY"
            if lines.is_empty()
                || lines
                    .iter()
                    .any(|f| !(1..=2).contains(&f.len()) || !reals(f)) =>
        {
            return Err("data lines are not density[, T]".into());
        }
        "DEPVAR" => {
            let Some(first) = lines.first() else {
                return Err("no data line".into());
            };
            if first.len() != 1 || !first[0].parse::<u32>().is_ok_and(|n| n >= 1) {
                return Err(format!("first data line {first:?} is not one integer >= 1"));
            }
            for f in &lines[1..] {
                if f.len() != 2 || f[0].parse::<u32>().is_err() || !is_label(f[1]) {
                    return Err(format!("data line {f:?} is not index, name"));
                }
            }
        }
        "USER MATERIAL" => {
            let n: usize = param(params, "CONSTANTS")
                .and_then(|v| v.parse().ok())
                .ok_or("CONSTANTS missing")?;
            let got: usize = lines.iter().map(Vec::len).sum();
            if got != n {
                return Err(format!("{got} constants for CONSTANTS={n}"));
            }
            let k = lines.len();
            if lines.iter().any(|f| !reals(f) || f.len() > 8)
                || lines[..k.saturating_sub(1)].iter().any(|f| f.len() != 8)
            {
                return Err("constants are not eight reals per line".into());
            }
        }
        "INITIAL CONDITIONS"
            if param(params, "TYPE").map(norm).as_deref() == Some("TEMPERATURE") =>
        {
            if lines.is_empty() {
                return Err("no data line".into());
            }
            for f in &lines {
                let target = f[0].parse::<u64>().is_ok() || is_label(f[0]);
                if f.len() != 2 || !target || !is_real(f[1]) {
                    return Err(format!(
                        "data line {f:?} is not node or node set, temperature"
                    ));
                }
            }
        }
        "SURFACE SECTION" if !lines.is_empty() => {
            return Err(format!(
                "{} data line(s); none are read for 3-D surface elements",
                lines.len()
            ));
        }
        "SOLID SECTION" if lines.len() > 1 => {
            return Err(format!("{} data lines (at most 1)", lines.len()));
        }
        _ => {}
    }
    Ok(())
}
