//! Element quality metrics, reproducing Verdict (the library behind VTK's `vtkMeshQuality`).
//!
//! Every metric follows the Verdict source (github.com/sandialabs/verdict 1.4.5: `verdict.h`,
//! `V_TetMetric.cpp`, `V_HexMetric.cpp`), including its sentinels, so numbers here can be
//! compared one-to-one with VTK / PyVista output (a golden test does exactly that, see
//! `tests/fixtures/quality/`):
//!
//! - [`tet_scaled_jacobian`]: edges divided by the bounding-box diagonal first; a tet collapsed to
//!   a segment or a point returns the sentinel [`VERDICT_DBL_MAX`] (1e30).
//! - [`hex_scaled_jacobian`]: minimum over the 8 corners and the centre; any zero-length axis at
//!   any sample returns 1e30 at once, even if an earlier sample was inverted.
//! - [`hex_skew`], [`tet_equiangle_skew`]: 0 is ideal.
//! - [`wedge_scaled_jacobian`]: minimum over the 6 corners, normalised so a right prism over an
//!   equilateral triangle is 1.
//! - [`pyramid_scaled_jacobian`]: from 4 sub-tets; an inverted pyramid returns **0**, never a
//!   negative number.
//!
//! Because of the sentinels, a "good" check must never be `sj >= threshold` alone: use
//! [`is_bad_scaled_jacobian`], which treats `≤ 0`, NaN and anything `≥ 1e29` as bad, and gate
//! the signed volume separately (a collapsed tet or hex gets the 1e30 sentinel, not 0).
//!
//! # Node order
//! All functions take coordinates in **Abaqus** node order ([`crate::element`]), which is also
//! VTK's (and Verdict's) order for these four kinds: VTK 9.7.2 hands the cell's points to
//! Verdict unchanged, and a correctly oriented wedge gets a positive value.
//!
//! # Volumes
//! [`signed_volume`] is the exact volume of the isoparametric element: tets exactly; hexes,
//! wedges and pyramids as the polyhedron whose quad faces are split into 4 triangles about the
//! face centre. That is the decomposition Verdict uses (`hex_volume`: 24 tets, `wedge_volume`:
//! 11 tets, `pyramid_volume`: 4 tets), and for a hex it equals the integral of the trilinear
//! Jacobian (checked against 2×2×2 Gauss quadrature in the tests).
//!
//! # Units
//! Volumes in mm³ and thicknesses in mm when nodes are in mm; the other metrics are
//! dimensionless.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::element::ElementKind;
use crate::mesh::{ComponentKind, Mesh};

/// Verdict's `VERDICT_DBL_MIN` (10 × machine epsilon): lengths below it count as zero.
pub const VERDICT_DBL_MIN: f64 = 2.220446049250313e-15;
/// Verdict's `VERDICT_DBL_MAX`: the sentinel returned for degenerate elements.
pub const VERDICT_DBL_MAX: f64 = 1e30;
/// Values at or above this are Verdict sentinels, i.e. degenerate elements.
pub const DEGENERATE_THRESHOLD: f64 = 1e29;

type P = [f64; 3];

#[inline]
fn sub(a: P, b: P) -> P {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
fn add(a: P, b: P) -> P {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
fn scale(a: P, s: f64) -> P {
    [a[0] * s, a[1] * s, a[2] * s]
}
#[inline]
fn cross(a: P, b: P) -> P {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
#[inline]
fn dot(a: P, b: P) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
fn len_sq(a: P) -> f64 {
    dot(a, a)
}

// C++ `std::min` / `std::max` and Verdict's ternaries keep the *first* argument unless the
// comparison is true, so NaN propagates differently from `f64::min`; mirror them exactly.
#[inline]
fn cmin(a: f64, b: f64) -> f64 {
    if b < a { b } else { a }
}
#[inline]
fn cmax(a: f64, b: f64) -> f64 {
    if a < b { b } else { a }
}

/// Verdict's final clamp of a result into [−1e30, 1e30] (NaN passes through).
#[inline]
fn clamp_range(v: f64) -> f64 {
    if v > 0.0 {
        cmin(v, VERDICT_DBL_MAX)
    } else {
        cmax(v, -VERDICT_DBL_MAX)
    }
}

/// Verdict's `elem_scaling`: the bounding-box diagonal, or 1 when it is (near) zero.
fn bbox_diagonal(x: &[P]) -> f64 {
    let mut lo = [VERDICT_DBL_MAX; 3];
    let mut hi = [-VERDICT_DBL_MAX; 3];
    for p in x {
        for a in 0..3 {
            if p[a] < lo[a] {
                lo[a] = p[a];
            }
            if p[a] > hi[a] {
                hi[a] = p[a];
            }
        }
    }
    let d = len_sq(sub(hi, lo)).sqrt();
    if d < VERDICT_DBL_MIN { 1.0 } else { d }
}

/// Whether a scaled-Jacobian value is bad: `≤ 0`, NaN, or a degenerate sentinel (`≥ 1e29`).
pub fn is_bad_scaled_jacobian(sj: f64) -> bool {
    nonpositive_or_nan(sj) || sj >= DEGENERATE_THRESHOLD
}

/// `v ≤ 0` or NaN (written out so NaN is never mistaken for a good value).
fn nonpositive_or_nan(v: f64) -> bool {
    v.is_nan() || v <= 0.0
}

/// Whether a value is a Verdict degenerate sentinel (`|v| ≥ 1e29`) or NaN.
pub fn is_degenerate(v: f64) -> bool {
    v.is_nan() || v.abs() >= DEGENERATE_THRESHOLD
}

/// Tet scaled Jacobian (Verdict `tet_scaled_jacobian`, 4-node path).
///
/// `√2·J / λmax`, J = 6 × signed volume, λmax the largest product of the three edge lengths at a
/// corner (or |J| if larger); 1 for an equilateral tet, negative when inverted, 1e30 when the
/// tet collapses to a segment or a point.
pub fn tet_scaled_jacobian(x: &[P; 4]) -> f64 {
    let s = 1.0 / bbox_diagonal(x);
    let l0 = scale(sub(x[1], x[0]), s);
    let l1 = scale(sub(x[2], x[1]), s);
    let l2 = scale(sub(x[0], x[2]), s);
    let l3 = scale(sub(x[3], x[0]), s);
    let l4 = scale(sub(x[3], x[1]), s);
    let l5 = scale(sub(x[3], x[2]), s);
    let jac = dot(l3, cross(l2, l0));
    let (q0, q1, q2, q3, q4, q5) = (
        len_sq(l0),
        len_sq(l1),
        len_sq(l2),
        len_sq(l3),
        len_sq(l4),
        len_sq(l5),
    );
    let prods = [q0 * q2 * q3, q0 * q1 * q4, q1 * q2 * q5, q3 * q4 * q5];
    let mut which = 0;
    for k in 1..4 {
        if prods[k] > prods[which] {
            which = k;
        }
    }
    let mut lp = prods[which].sqrt();
    if lp < jac.abs() {
        lp = jac.abs();
    }
    if lp < VERDICT_DBL_MIN {
        return VERDICT_DBL_MAX;
    }
    std::f64::consts::SQRT_2 * jac / lp
}

/// The principal axes of a hex at its centre (Verdict `calc_hex_efg(1..3)`).
fn hex_axes(x: &[P; 8]) -> [P; 3] {
    let e1 = add(
        add(sub(x[1], x[0]), sub(x[2], x[3])),
        add(sub(x[5], x[4]), sub(x[6], x[7])),
    );
    let e2 = add(
        add(sub(x[3], x[0]), sub(x[2], x[1])),
        add(sub(x[7], x[4]), sub(x[6], x[5])),
    );
    let e3 = add(
        add(sub(x[4], x[0]), sub(x[5], x[1])),
        add(sub(x[6], x[2]), sub(x[7], x[3])),
    );
    [e1, e2, e3]
}

/// Corner frames of a hex: (corner, ξ-neighbour, η-neighbour, ζ-neighbour), Verdict order.
const HEX_CORNERS: [[usize; 4]; 8] = [
    [0, 1, 3, 4],
    [1, 2, 0, 5],
    [2, 3, 1, 6],
    [3, 0, 2, 7],
    [4, 7, 5, 0],
    [5, 4, 6, 1],
    [6, 5, 7, 2],
    [7, 6, 4, 3],
];

fn scaled_copy<const N: usize>(x: &[P; N]) -> [P; N] {
    let s = 1.0 / bbox_diagonal(x);
    x.map(|p| scale(p, s))
}

/// Hex scaled Jacobian (Verdict `hex_scaled_jacobian`): minimum over the centre and the 8
/// corners of `det[e1,e2,e3] / (|e1||e2||e3|)`; 1 for a cube; 1e30 if any axis at any sample has
/// (near) zero length.
pub fn hex_scaled_jacobian(x: &[P; 8]) -> f64 {
    let x = scaled_copy(x);
    let mut samples: [[P; 3]; 9] = [[[0.0; 3]; 3]; 9];
    samples[0] = hex_axes(&x);
    for (s, c) in samples[1..].iter_mut().zip(HEX_CORNERS) {
        *s = [
            sub(x[c[1]], x[c[0]]),
            sub(x[c[2]], x[c[0]]),
            sub(x[c[3]], x[c[0]]),
        ];
    }
    let mut min_norm = VERDICT_DBL_MAX;
    for [a, b, c] in samples {
        let jac = dot(a, cross(b, c));
        let (la, lb, lc) = (len_sq(a), len_sq(b), len_sq(c));
        if la <= VERDICT_DBL_MIN || lb <= VERDICT_DBL_MIN || lc <= VERDICT_DBL_MIN {
            return VERDICT_DBL_MAX;
        }
        let norm = jac / (la * lb * lc).sqrt();
        if norm < min_norm {
            min_norm = norm;
        }
    }
    clamp_range(min_norm)
}

/// Hex skew (Verdict `hex_skew`): the largest |cos| between the normalised principal axes;
/// 0 for a cube, 1e30 if an axis is degenerate.
pub fn hex_skew(x: &[P; 8]) -> f64 {
    let x = scaled_copy(x);
    let mut axes = hex_axes(&x);
    for a in &mut axes {
        let l = len_sq(*a).sqrt();
        if l <= VERDICT_DBL_MIN {
            return VERDICT_DBL_MAX;
        }
        *a = scale(*a, 1.0 / l);
    }
    let s1 = dot(axes[0], axes[1]).abs();
    let s2 = dot(axes[0], axes[2]).abs();
    let s3 = dot(axes[1], axes[2]).abs();
    clamp_range(cmax(cmax(s1, s2), s3))
}

/// Verdict's `VerdictVector::normalize`: divides by the length unless it is exactly zero.
fn normalize(a: P) -> P {
    let l = len_sq(a).sqrt();
    if l != 0.0 { scale(a, 1.0 / l) } else { a }
}

/// Tet equiangle skew (Verdict `tet_equiangle_skew`, VTK `TetEquiangleSkew`).
///
/// The larger of the dihedral-angle deviation from arccos(1/3) ≈ 70.53° (normalised by
/// 180° − θe above and θe below) and the face-angle deviation from 60° (normalised by 120° above
/// and 60° below); 0 for a regular tet.
pub fn tet_equiangle_skew(x: &[P; 4]) -> f64 {
    let ab = normalize(sub(x[1], x[0]));
    let ac = normalize(sub(x[2], x[0]));
    let ad = normalize(sub(x[3], x[0]));
    let bc = normalize(sub(x[2], x[1]));
    let bd = normalize(sub(x[3], x[1]));
    let cd = normalize(sub(x[3], x[2]));

    let abc = normalize(cross(bc, ab));
    let abd = normalize(cross(ab, ad));
    let acd = normalize(cross(cd, ad));
    let bcd = normalize(cross(bc, cd));

    let dihedral = [
        (-dot(abc, abd)).acos(),
        (-dot(abc, acd)).acos(),
        (-dot(abc, bcd)).acos(),
        (-dot(abd, acd)).acos(),
        (-dot(abd, bcd)).acos(),
        (-dot(acd, bcd)).acos(),
    ];
    let to_deg = 180.0 * std::f64::consts::FRAC_1_PI;
    // Verdict's running ternaries: `m = m < v ? m : v` (NaN in `v` wins, NaN in `m` sticks).
    let mut dmin = dihedral[0];
    let mut dmax = dihedral[0];
    for &v in &dihedral[1..] {
        dmin = if dmin < v { dmin } else { v };
        dmax = if dmax > v { dmax } else { v };
    }
    let (dmin, dmax) = (dmin * to_deg, dmax * to_deg);
    let theta = (1.0f64 / 3.0).acos() * to_deg;
    let dihedral_skew_max = (dmax - theta) / (180.0 - theta);
    let dihedral_skew_min = (theta - dmin) / theta;

    let face = [
        (-dot(ab, bc)).acos(),
        dot(bc, ac).acos(),
        dot(ac, ab).acos(),
        (-dot(ab, bd)).acos(),
        dot(bd, ad).acos(),
        dot(ad, ab).acos(),
        (-dot(bc, cd)).acos(),
        dot(cd, bd).acos(),
        dot(bd, bc).acos(),
        dot(ad, cd).acos(),
        (-dot(cd, ac)).acos(),
        dot(ac, ad).acos(),
    ];
    let mut fmin = 360.0;
    let mut fmax = 0.0;
    for &v in &face {
        if v < fmin {
            fmin = v;
        }
        if v > fmax {
            fmax = v;
        }
    }
    let (fmin, fmax) = (fmin * to_deg, fmax * to_deg);
    let skew_max = (fmax - 60.0) / 120.0;
    let skew_min = (60.0 - fmin) / 60.0;

    let mut m = dihedral_skew_min;
    for v in [dihedral_skew_max, skew_min, skew_max] {
        m = if m > v { m } else { v };
    }
    m
}

/// Corner frames of a wedge in Abaqus order: (corner, v1, v2, v3) with J = v2 · (v1 × v3)
/// (Verdict `wedge_scaled_jacobian`).
const WEDGE_CORNERS: [[usize; 4]; 6] = [
    [0, 1, 3, 2],
    [1, 2, 4, 0],
    [2, 0, 5, 1],
    [3, 0, 4, 5],
    [4, 1, 5, 3],
    [5, 3, 4, 2],
];

/// Wedge scaled Jacobian (Verdict `wedge_scaled_jacobian`), Abaqus node order: the minimum over
/// the 6 corners of the corner triple product over the three edge lengths, times 2/√3 (a right
/// prism over an equilateral triangle gives 1; over a right isosceles triangle, 2/√3·sin 45°). Negative when inverted; there is no degenerate sentinel (a
/// zero-length edge gives NaN or ±1e30).
pub fn wedge_scaled_jacobian(x: &[P; 6]) -> f64 {
    let mut min_jac = 0.0;
    for (k, c) in WEDGE_CORNERS.iter().enumerate() {
        let v1 = sub(x[c[1]], x[c[0]]);
        let v2 = sub(x[c[2]], x[c[0]]);
        let v3 = sub(x[c[3]], x[c[0]]);
        let lengths = (len_sq(v1) * len_sq(v2) * len_sq(v3)).sqrt();
        let j = dot(v2, cross(v1, v3)) / lengths;
        min_jac = if k == 0 { j } else { cmin(j, min_jac) };
    }
    min_jac *= 2.0 / 3.0f64.sqrt();
    clamp_range(min_jac)
}

/// The 4 sub-tets Verdict uses for a pyramid.
const PYRAMID_TETS: [[usize; 4]; 4] = [[0, 1, 2, 4], [0, 2, 3, 4], [0, 1, 3, 4], [1, 2, 3, 4]];

/// Pyramid scaled Jacobian (Verdict `pyramid_scaled_jacobian`): m = min of the 4 sub-tet scaled
/// Jacobians; **0 if m ≤ 0** (inverted pyramids are not negative); else q = m·√2, folded so
/// q > 1 becomes 2 − q. A square pyramid of height half its base edge gives 1.
pub fn pyramid_scaled_jacobian(x: &[P; 5]) -> f64 {
    let mut m = f64::NAN;
    for (k, t) in PYRAMID_TETS.iter().enumerate() {
        let sj = tet_scaled_jacobian(&[x[t[0]], x[t[1]], x[t[2]], x[t[3]]]);
        // std::min_element: keeps the first minimum under `<`.
        if k == 0 || sj < m {
            m = sj;
        }
    }
    if m <= 0.0 {
        return 0.0;
    }
    let q = m * 2.0 / 2.0f64.sqrt();
    if q < 1.0 { q } else { 1.0 - (q - 1.0) }
}

/// Signed volume of a tet (positive for Abaqus orientation).
pub fn tet_volume(x: &[P; 4]) -> f64 {
    dot(sub(x[3], x[0]), cross(sub(x[1], x[0]), sub(x[2], x[0]))) / 6.0
}

/// Signed volume of any element (Abaqus order; positive when correctly oriented).
///
/// Sum over the outward faces of the tets from the element centroid; quad faces are split into
/// 4 triangles about their centre. This is the exact isoparametric volume (see the module docs)
/// and equals Verdict's `hex_volume` / `wedge_volume` / `pyramid_volume` up to rounding.
pub fn signed_volume(kind: ElementKind, x: &[P]) -> f64 {
    let n = kind.n_nodes();
    if x.len() < n {
        return f64::NAN;
    }
    if kind == ElementKind::Tet4 {
        return tet_volume(&[x[0], x[1], x[2], x[3]]);
    }
    let mut o = [0.0; 3];
    for p in &x[..n] {
        o = add(o, *p);
    }
    let o = scale(o, 1.0 / n as f64);
    let mut v = 0.0;
    for f in kind.faces() {
        let q: Vec<P> = f.iter().map(|&i| sub(x[i], o)).collect();
        if q.len() == 3 {
            v += dot(q[0], cross(q[1], q[2]));
        } else {
            let c = scale(add(add(q[0], q[1]), add(q[2], q[3])), 0.25);
            for k in 0..4 {
                v += dot(c, cross(q[k], q[(k + 1) % 4]));
            }
        }
    }
    v / 6.0
}

/// Scaled Jacobian of any element (Abaqus order), dispatching to the per-kind Verdict metric.
pub fn scaled_jacobian(kind: ElementKind, x: &[P]) -> f64 {
    if x.len() < kind.n_nodes() {
        return f64::NAN;
    }
    match kind {
        ElementKind::Tet4 => tet_scaled_jacobian(&[x[0], x[1], x[2], x[3]]),
        ElementKind::Pyramid5 => pyramid_scaled_jacobian(&[x[0], x[1], x[2], x[3], x[4]]),
        ElementKind::Wedge6 => wedge_scaled_jacobian(&[x[0], x[1], x[2], x[3], x[4], x[5]]),
        ElementKind::Hex8 => hex_scaled_jacobian(&[x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]]),
    }
}

/// Skew of an element: hex skew for hexes, equiangle skew for tets, `None` otherwise.
pub fn skew(kind: ElementKind, x: &[P]) -> Option<f64> {
    match kind {
        ElementKind::Tet4 if x.len() >= 4 => Some(tet_equiangle_skew(&[x[0], x[1], x[2], x[3]])),
        ElementKind::Hex8 if x.len() >= 8 => {
            Some(hex_skew(&[x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]]))
        }
        _ => None,
    }
}

/// Wall thickness of a thin-wall hex (Abaqus order; bottom face nodes 1–4, top face 5–8).
///
/// The length of the mean bottom→top edge vector d = ¼ Σ (x[k+4] − x[k]). With the thickness
/// direction t = d/|d| (as in [`Mesh::thickness_directions`]), this is also the mean of the four
/// edges projected on t, i.e. the distance between the faces measured along t.
pub fn hex_thickness(x: &[P; 8]) -> f64 {
    let mut d = [0.0; 3];
    for k in 0..4 {
        d = add(d, sub(x[k + 4], x[k]));
    }
    len_sq(scale(d, 0.25)).sqrt()
}

/// Quality of one element.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ElementQuality {
    /// Verdict scaled Jacobian (see the module docs for sentinels).
    pub scaled_jacobian: f64,
    /// Signed volume (mm³).
    pub volume: f64,
    /// Hex skew or tet equiangle skew; `None` for wedges and pyramids.
    pub skew: Option<f64>,
    /// Wall thickness (mm) of hexes in [`ComponentKind::Thin`] components, else `None`.
    pub thickness: Option<f64>,
}

impl ElementQuality {
    /// Whether the element fails the basic validity gate: bad scaled Jacobian (≤ 0, NaN or a
    /// sentinel) or non-positive volume.
    pub fn is_bad(&self) -> bool {
        is_bad_scaled_jacobian(self.scaled_jacobian) || nonpositive_or_nan(self.volume)
    }
}

/// Quality of one element of `mesh` (index `e`). Node indices out of range give NaN values
/// rather than a panic; [`Mesh::check`] reports them properly.
pub fn quality_of(mesh: &Mesh, e: usize) -> ElementQuality {
    let el = &mesh.elements[e];
    let mut x = [[f64::NAN; 3]; 8];
    for (o, &n) in x.iter_mut().zip(el.nodes()) {
        if let Some(p) = mesh.nodes.get(n as usize) {
            *o = *p;
        }
    }
    let xs = &x[..el.kind.n_nodes()];
    let thin = mesh
        .element_component
        .get(e)
        .and_then(|&c| mesh.components.get(c as usize))
        .is_some_and(|c| c.kind == ComponentKind::Thin);
    ElementQuality {
        scaled_jacobian: scaled_jacobian(el.kind, xs),
        volume: signed_volume(el.kind, xs),
        skew: skew(el.kind, xs),
        thickness: (thin && el.kind == ElementKind::Hex8).then(|| hex_thickness(&x)),
    }
}

/// Quality of every element, parallel over elements (rayon), in element order.
pub fn element_quality(mesh: &Mesh) -> Vec<ElementQuality> {
    (0..mesh.elements.len())
        .into_par_iter()
        .map(|e| quality_of(mesh, e))
        .collect()
}

/// Per-element arrays, ready for VTU cell data (NaN where a metric does not apply).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QualityArrays {
    pub scaled_jacobian: Vec<f64>,
    pub volume: Vec<f64>,
    pub skew: Vec<f64>,
    pub thickness: Vec<f64>,
}

impl QualityArrays {
    /// Splits per-element qualities into arrays.
    pub fn from_qualities(q: &[ElementQuality]) -> QualityArrays {
        QualityArrays {
            scaled_jacobian: q.iter().map(|q| q.scaled_jacobian).collect(),
            volume: q.iter().map(|q| q.volume).collect(),
            skew: q.iter().map(|q| q.skew.unwrap_or(f64::NAN)).collect(),
            thickness: q.iter().map(|q| q.thickness.unwrap_or(f64::NAN)).collect(),
        }
    }

    /// `(name, values)` pairs in a fixed order: `scaled_jacobian`, `volume`, `skew`,
    /// `thickness`.
    pub fn named(&self) -> [(&'static str, &[f64]); 4] {
        [
            ("scaled_jacobian", &self.scaled_jacobian),
            ("volume", &self.volume),
            ("skew", &self.skew),
            ("thickness", &self.thickness),
        ]
    }
}

/// Aggregated quality of a set of elements.
///
/// Minimum and mean of the scaled Jacobian are over **non-degenerate** values (sentinels and NaN
/// are counted in `n_degenerate` instead, so they cannot make a mesh look good); fields are NaN
/// when there is nothing to aggregate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityStats {
    pub n_elements: usize,
    /// Minimum scaled Jacobian over non-degenerate elements.
    pub min_scaled_jacobian: f64,
    /// Mean scaled Jacobian over non-degenerate elements.
    pub mean_scaled_jacobian: f64,
    /// Elements with a bad scaled Jacobian: `≤ 0`, NaN or sentinel (`≥ 1e29`).
    pub n_nonpositive: usize,
    /// Of those, the degenerate ones (sentinel or NaN).
    pub n_degenerate: usize,
    /// Elements with signed volume `≤ 0` (or NaN).
    pub n_nonpositive_volume: usize,
    /// Minimum signed volume (mm³).
    pub min_volume: f64,
    /// Sum of signed volumes (mm³).
    pub total_volume: f64,
    /// Maximum skew (hex skew / tet equiangle skew) where defined.
    pub max_skew: f64,
    /// Minimum and mean thickness over thin-wall hexes (mm).
    pub min_thickness: f64,
    pub mean_thickness: f64,
}

impl QualityStats {
    /// Aggregates the given element qualities.
    pub fn from_qualities<'a>(q: impl IntoIterator<Item = &'a ElementQuality>) -> QualityStats {
        let mut s = QualityStats {
            n_elements: 0,
            min_scaled_jacobian: f64::NAN,
            mean_scaled_jacobian: f64::NAN,
            n_nonpositive: 0,
            n_degenerate: 0,
            n_nonpositive_volume: 0,
            min_volume: f64::NAN,
            total_volume: 0.0,
            max_skew: f64::NAN,
            min_thickness: f64::NAN,
            mean_thickness: f64::NAN,
        };
        let (mut sj_sum, mut sj_n, mut t_sum, mut t_n) = (0.0, 0usize, 0.0, 0usize);
        for q in q {
            s.n_elements += 1;
            let sj = q.scaled_jacobian;
            if is_bad_scaled_jacobian(sj) {
                s.n_nonpositive += 1;
            }
            if is_degenerate(sj) {
                s.n_degenerate += 1;
            } else {
                sj_sum += sj;
                sj_n += 1;
                s.min_scaled_jacobian = s.min_scaled_jacobian.min(sj);
            }
            if nonpositive_or_nan(q.volume) {
                s.n_nonpositive_volume += 1;
            }
            s.min_volume = s.min_volume.min(q.volume);
            s.total_volume += q.volume;
            if let Some(k) = q.skew {
                s.max_skew = s.max_skew.max(k);
            }
            if let Some(t) = q.thickness {
                t_sum += t;
                t_n += 1;
                s.min_thickness = s.min_thickness.min(t);
            }
        }
        if sj_n > 0 {
            s.mean_scaled_jacobian = sj_sum / sj_n as f64;
        }
        if t_n > 0 {
            s.mean_thickness = t_sum / t_n as f64;
        }
        s
    }
}

/// Quality of one component.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ComponentQuality {
    pub name: String,
    pub kind: ComponentKind,
    pub stats: QualityStats,
}

/// Whole-mesh quality summary with a per-component breakdown.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualitySummary {
    /// Over all elements.
    pub all: QualityStats,
    /// One entry per component, in component order.
    pub per_component: Vec<ComponentQuality>,
}

impl QualitySummary {
    /// Minimum scaled Jacobian over non-degenerate elements.
    pub fn min_scaled_jacobian(&self) -> f64 {
        self.all.min_scaled_jacobian
    }
    /// Mean scaled Jacobian over non-degenerate elements.
    pub fn mean_scaled_jacobian(&self) -> f64 {
        self.all.mean_scaled_jacobian
    }
    /// Elements with scaled Jacobian `≤ 0`, NaN or a degenerate sentinel.
    pub fn n_nonpositive(&self) -> usize {
        self.all.n_nonpositive
    }
    /// Minimum signed volume.
    pub fn min_volume(&self) -> f64 {
        self.all.min_volume
    }
}

/// Summarises precomputed per-element qualities (parallel to `mesh.elements`).
pub fn summarize(mesh: &Mesh, q: &[ElementQuality]) -> QualitySummary {
    let per_component = mesh
        .components
        .iter()
        .enumerate()
        .map(|(c, comp)| ComponentQuality {
            name: comp.name.clone(),
            kind: comp.kind,
            stats: QualityStats::from_qualities(
                q.iter()
                    .zip(&mesh.element_component)
                    .filter(|(_, ec)| **ec as usize == c)
                    .map(|(q, _)| q),
            ),
        })
        .collect();
    QualitySummary {
        all: QualityStats::from_qualities(q),
        per_component,
    }
}

/// Computes the quality of every element and summarises it.
pub fn summary(mesh: &Mesh) -> QualitySummary {
    summarize(mesh, &element_quality(mesh))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::element::Element;
    use proptest::prelude::*;

    const CUBE: [P; 8] = [
        [0., 0., 0.],
        [1., 0., 0.],
        [1., 1., 0.],
        [0., 1., 0.],
        [0., 0., 1.],
        [1., 0., 1.],
        [1., 1., 1.],
        [0., 1., 1.],
    ];

    fn reference(kind: ElementKind) -> Vec<P> {
        let h = 3f64.sqrt() / 2.0;
        match kind {
            ElementKind::Tet4 => {
                vec![
                    [0., 0., 0.],
                    [1., 0., 0.],
                    [0.5, h, 0.],
                    [0.5, h / 3.0, (2.0f64 / 3.0).sqrt()],
                ]
            }
            ElementKind::Pyramid5 => vec![
                [0., 0., 0.],
                [1., 0., 0.],
                [1., 1., 0.],
                [0., 1., 0.],
                [0.5, 0.5, std::f64::consts::FRAC_1_SQRT_2],
            ],
            ElementKind::Wedge6 => {
                vec![
                    [0., 0., 0.],
                    [1., 0., 0.],
                    [0.5, h, 0.],
                    [0., 0., 1.],
                    [1., 0., 1.],
                    [0.5, h, 1.],
                ]
            }
            ElementKind::Hex8 => CUBE.to_vec(),
        }
    }

    /// Renumberings that keep the orientation (rotations of the element onto itself).
    fn rotation_perm(kind: ElementKind) -> Vec<usize> {
        match kind {
            ElementKind::Tet4 => vec![1, 2, 0, 3],
            ElementKind::Pyramid5 => vec![1, 2, 3, 0, 4],
            ElementKind::Wedge6 => vec![1, 2, 0, 4, 5, 3],
            ElementKind::Hex8 => vec![1, 2, 3, 0, 5, 6, 7, 4],
        }
    }

    fn rot(angles: [f64; 3]) -> [[f64; 3]; 3] {
        let (a, b, c) = (angles[0], angles[1], angles[2]);
        let rz = [
            [a.cos(), -a.sin(), 0.],
            [a.sin(), a.cos(), 0.],
            [0., 0., 1.],
        ];
        let ry = [
            [b.cos(), 0., b.sin()],
            [0., 1., 0.],
            [-b.sin(), 0., b.cos()],
        ];
        let rx = [
            [1., 0., 0.],
            [0., c.cos(), -c.sin()],
            [0., c.sin(), c.cos()],
        ];
        let mul = |p: [[f64; 3]; 3], q: [[f64; 3]; 3]| {
            let mut r = [[0.0; 3]; 3];
            for i in 0..3 {
                for j in 0..3 {
                    r[i][j] = (0..3).map(|k| p[i][k] * q[k][j]).sum();
                }
            }
            r
        };
        mul(rz, mul(ry, rx))
    }

    fn apply(x: &[P], r: [[f64; 3]; 3], s: f64, t: P) -> Vec<P> {
        x.iter()
            .map(|p| {
                let mut q = [0.0; 3];
                for i in 0..3 {
                    q[i] = s * (r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2]) + t[i];
                }
                q
            })
            .collect()
    }

    fn kinds() -> impl Strategy<Value = ElementKind> {
        prop::sample::select(ElementKind::ALL.to_vec())
    }

    fn perturbed(kind: ElementKind, amp: f64) -> impl Strategy<Value = Vec<P>> {
        let n = kind.n_nodes();
        prop::collection::vec(prop::array::uniform3(-amp..amp), n).prop_map(move |d| {
            reference(kind)
                .iter()
                .zip(d)
                .map(|(p, d)| [p[0] + d[0], p[1] + d[1], p[2] + d[2]])
                .collect()
        })
    }

    fn element_and_transform() -> impl Strategy<Value = (ElementKind, Vec<P>, [f64; 3], f64, P)> {
        kinds().prop_flat_map(|k| {
            (
                Just(k),
                perturbed(k, 0.2),
                prop::array::uniform3(-3.2f64..3.2),
                0.01f64..200.0,
                prop::array::uniform3(-500.0f64..500.0),
            )
        })
    }

    #[test]
    fn ideal_elements_score_one_and_zero_skew() {
        for kind in ElementKind::ALL {
            let x = reference(kind);
            let sj = scaled_jacobian(kind, &x);
            assert!((sj - 1.0).abs() < 1e-12, "{kind:?}: {sj}");
            if let Some(s) = skew(kind, &x) {
                assert!(s.abs() < 1e-12, "{kind:?} skew {s}");
            }
        }
        let v = signed_volume(ElementKind::Hex8, &CUBE);
        assert!((v - 1.0).abs() < 1e-15);
    }

    #[test]
    fn degenerate_elements_return_sentinels_and_count_as_bad() {
        let seg = [[0., 0., 0.], [0., 0., 0.], [1., 0., 0.], [1., 0., 0.]];
        assert_eq!(tet_scaled_jacobian(&seg), VERDICT_DBL_MAX);
        assert!(is_bad_scaled_jacobian(VERDICT_DBL_MAX));
        let flat = [[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [1., 1., 0.]];
        assert_eq!(tet_scaled_jacobian(&flat), 0.0);
        let mut hex = CUBE;
        hex[1] = hex[0];
        assert_eq!(hex_scaled_jacobian(&hex), VERDICT_DBL_MAX);
        // Inverted elsewhere and degenerate: still the sentinel (Verdict returns at once).
        hex[6] = [0.2, 0.2, 0.2];
        assert_eq!(hex_scaled_jacobian(&hex), VERDICT_DBL_MAX);
        assert!(is_bad_scaled_jacobian(f64::NAN));
        assert!(is_bad_scaled_jacobian(0.0));
        assert!(!is_bad_scaled_jacobian(0.3));
    }

    #[test]
    fn inverted_pyramid_scores_zero_not_negative() {
        let mut x = reference(ElementKind::Pyramid5);
        x[4][2] = -x[4][2];
        assert_eq!(scaled_jacobian(ElementKind::Pyramid5, &x), 0.0);
        assert!(signed_volume(ElementKind::Pyramid5, &x) < 0.0);
    }

    #[test]
    fn hex_volume_equals_trilinear_integral() {
        // 2×2×2 Gauss is exact for det J of a trilinear hex (degree ≤ 2 per variable).
        let x = [
            [0., 0., 0.],
            [1.2, 0.1, -0.1],
            [1.1, 0.9, 0.2],
            [-0.1, 1.0, 0.0],
            [0.1, -0.2, 1.0],
            [0.9, 0.1, 1.3],
            [1.4, 1.2, 0.8],
            [0.0, 0.8, 1.1],
        ];
        let g = 1.0 / 3f64.sqrt();
        let sign = [
            [-1., -1., -1.],
            [1., -1., -1.],
            [1., 1., -1.],
            [-1., 1., -1.],
            [-1., -1., 1.],
            [1., -1., 1.],
            [1., 1., 1.],
            [-1., 1., 1.],
        ];
        let mut vol = 0.0;
        for a in [-g, g] {
            for b in [-g, g] {
                for c in [-g, g] {
                    let mut jm = [[0.0; 3]; 3];
                    for (n, s) in sign.iter().enumerate() {
                        let dn = [
                            s[0] * (1. + s[1] * b) * (1. + s[2] * c) / 8.,
                            s[1] * (1. + s[0] * a) * (1. + s[2] * c) / 8.,
                            s[2] * (1. + s[0] * a) * (1. + s[1] * b) / 8.,
                        ];
                        for i in 0..3 {
                            for j in 0..3 {
                                jm[j][i] += dn[j] * x[n][i];
                            }
                        }
                    }
                    vol += dot(jm[0], cross(jm[1], jm[2]));
                }
            }
        }
        let v = signed_volume(ElementKind::Hex8, &x);
        assert!((v - vol).abs() < 1e-13, "{v} vs {vol}");
    }

    #[test]
    fn thickness_of_thin_hex() {
        let x = CUBE.map(|p| [2.0 * p[0], 1.5 * p[1], 0.12 * p[2]]);
        assert!((hex_thickness(&x) - 0.12).abs() < 1e-15);
        let mut m = Mesh::new();
        for p in x {
            m.add_node(p);
        }
        let c = m.add_component("WALL", ComponentKind::Thin);
        m.add_element(c, Element::hex([0, 1, 2, 3, 4, 5, 6, 7]));
        let q = element_quality(&m);
        assert_eq!(q[0].thickness, Some(hex_thickness(&x)));
        let s = summary(&m);
        assert_eq!(s.per_component[0].stats.n_elements, 1);
        assert!((s.all.min_thickness - 0.12).abs() < 1e-15);
    }

    #[test]
    fn summary_counts_bad_and_degenerate() {
        let mut m = Mesh::new();
        for p in CUBE {
            m.add_node(p);
        }
        let a = m.add_component("A", ComponentKind::Bulk);
        let b = m.add_component("B", ComponentKind::Bulk);
        m.add_element(a, Element::hex([0, 1, 2, 3, 4, 5, 6, 7]));
        m.add_element(a, Element::hex([4, 5, 6, 7, 0, 1, 2, 3])); // inverted
        m.add_element(b, Element::tet([0, 1, 3, 4]));
        m.add_element(b, Element::tet([0, 0, 1, 1])); // degenerate
        let s = summary(&m);
        assert_eq!(s.all.n_elements, 4);
        assert_eq!(s.n_nonpositive(), 2);
        assert_eq!(s.all.n_degenerate, 1);
        assert_eq!(s.all.n_nonpositive_volume, 2);
        assert_eq!(s.min_scaled_jacobian(), -1.0);
        assert!((s.min_volume() + 1.0).abs() < 1e-15);
        assert_eq!(s.per_component[0].stats.n_nonpositive, 1);
        assert_eq!(s.per_component[1].stats.n_degenerate, 1);
        // Mean over non-degenerate values only: (1 - 1 + 1/√2·…)/3, finite.
        assert!(s.mean_scaled_jacobian().is_finite());
        let json = serde_json::to_string(&s).expect("serialise");
        assert!(json.contains("\"per_component\""));
    }

    proptest! {
        #[test]
        fn rigid_motion_and_uniform_scaling_keep_metrics(
            (kind, x, angles, s, t) in element_and_transform()
        ) {
            let y = apply(&x, rot(angles), s, t);
            let (a, b) = (scaled_jacobian(kind, &x), scaled_jacobian(kind, &y));
            prop_assert!((a - b).abs() < 1e-8, "{kind:?}: {a} vs {b}");
            if let (Some(a), Some(b)) = (skew(kind, &x), skew(kind, &y)) {
                prop_assert!((a - b).abs() < 1e-8, "{kind:?} skew: {a} vs {b}");
            }
            let (va, vb) = (signed_volume(kind, &x), signed_volume(kind, &y));
            prop_assert!((va * s.powi(3) - vb).abs() < 1e-9 * vb.abs().max(s.powi(3)), "{va} {vb}");
        }

        #[test]
        fn orientation_keeping_renumbering_keeps_metrics(
            (kind, x) in kinds().prop_flat_map(|k| (Just(k), perturbed(k, 0.2)))
        ) {
            let perm = rotation_perm(kind);
            let mut y = x.clone();
            for _ in 0..perm.len() {
                y = perm.iter().map(|&i| y[i]).collect();
                let (a, b) = (scaled_jacobian(kind, &x), scaled_jacobian(kind, &y));
                prop_assert!((a - b).abs() < 1e-12, "{kind:?}: {a} vs {b}");
                let (va, vb) = (signed_volume(kind, &x), signed_volume(kind, &y));
                prop_assert!((va - vb).abs() < 1e-12);
            }
        }

        #[test]
        fn mirrored_element_flips_sign(
            (kind, x) in kinds().prop_flat_map(|k| (Just(k), perturbed(k, 0.1)))
        ) {
            let m: Vec<P> = x.iter().map(|p| [-p[0], p[1], p[2]]).collect();
            let (a, b) = (scaled_jacobian(kind, &x), scaled_jacobian(kind, &m));
            prop_assert!(a > 0.0);
            match kind {
                // Tets: exactly the negative.
                ElementKind::Tet4 => prop_assert!((a + b).abs() < 1e-12, "{a} {b}"),
                // Verdict reports 0 for every inverted pyramid.
                ElementKind::Pyramid5 => prop_assert_eq!(b, 0.0),
                _ => prop_assert!(b < 0.0, "{kind:?}: {a} -> {b}"),
            }
            let (va, vb) = (signed_volume(kind, &x), signed_volume(kind, &m));
            prop_assert!((va + vb).abs() < 1e-12);
        }
    }
}
