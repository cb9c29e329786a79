//! Slice geometry of one DICOM series: ordering along the slice normal and the rules that
//! refuse a series that is not one regular 3-D grid (see the module docs of
//! [`crate::dicom`] for each rule and its reason).
//!
//! Everything here works on header values only (no pixel data), so `read_header` and the
//! planner apply the same rules as `read_volume`.

use std::path::{Path, PathBuf};

use crate::affine::Affine;
use crate::error::ReadError;

/// Tolerance on direction cosines: each ImageOrientationPatient triple must be a unit vector
/// and the two must be orthogonal to within this (DS values carry ~6 significant digits).
pub const COSINE_TOLERANCE: f64 = 1e-3;
/// Two slices whose ImageOrientationPatient differ by more than this (any component) are
/// "mixed orientations" (dcm2niix likewise splits series whose orientation differs).
pub const ORIENTATION_TOLERANCE: f64 = 1e-4;
/// Two positions closer than this along the normal are duplicates.
pub const DUPLICATE_TOLERANCE_MM: f64 = 1e-3;
/// A step at least this many times the median step is a missing slice.
pub const GAP_FACTOR: f64 = 1.5;

/// The header values of one slice that geometry needs.
#[derive(Clone, Debug, PartialEq)]
pub struct SliceGeom {
    pub path: PathBuf,
    /// ImagePositionPatient (0020,0032), LPS mm: centre of the first transmitted voxel.
    pub ipp: [f64; 3],
    /// ImageOrientationPatient (0020,0037): row direction cosine then column direction cosine.
    pub iop: [f64; 6],
    /// PixelSpacing (0028,0030): row spacing (between rows), column spacing (between columns).
    pub pixel_spacing: [f64; 2],
    pub rows: usize,
    pub columns: usize,
}

impl SliceGeom {
    /// From the attributes as read: ImagePositionPatient (3 values), ImageOrientationPatient
    /// (6), PixelSpacing (2); the readers check the counts.
    pub(super) fn from_values(
        path: &std::path::Path,
        ipp: &[f64],
        iop: &[f64],
        ps: &[f64],
        rows: usize,
        columns: usize,
    ) -> SliceGeom {
        SliceGeom {
            path: path.to_owned(),
            ipp: [ipp[0], ipp[1], ipp[2]],
            iop: [iop[0], iop[1], iop[2], iop[3], iop[4], iop[5]],
            pixel_spacing: [ps[0], ps[1]],
            rows,
            columns,
        }
    }
}

/// The result: slice order, voxel→RAS affine, and facts for the record.
#[derive(Clone, Debug, PartialEq)]
pub struct SeriesGeom {
    /// Indices into the input, in increasing position along the slice normal (voxel k).
    pub order: Vec<usize>,
    /// Voxel (column i, row j, slice k) → RAS mm.
    pub affine: Affine,
    /// Mean step between consecutive slices along the normal (mm, > 0).
    pub slice_step_mm: f64,
    /// Largest minus smallest step (mm).
    pub step_spread_mm: f64,
    /// Largest distance of a slice from the uniform grid the affine assumes (mm).
    pub grid_deviation_mm: f64,
    pub warnings: Vec<String>,
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// Validates one slice's orientation (unit, orthogonal cosines) and spacing.
pub fn check_slice(s: &SliceGeom, pixdim_range_mm: [f64; 2]) -> Result<(), ReadError> {
    let bad = |tag: &'static str, reason: String| ReadError::DicomBadTag {
        path: s.path.clone(),
        tag,
        reason,
    };
    const IOP: &str = "ImageOrientationPatient (0020,0037)";
    let r = [s.iop[0], s.iop[1], s.iop[2]];
    let c = [s.iop[3], s.iop[4], s.iop[5]];
    for (name, v) in [("row", r), ("column", c)] {
        let n = norm(v);
        if !n.is_finite() || (n - 1.0).abs() > COSINE_TOLERANCE {
            return Err(bad(
                IOP,
                format!("the {name} direction cosine {v:?} has length {n}, not 1"),
            ));
        }
    }
    let d = dot(r, c);
    if d.abs() > COSINE_TOLERANCE {
        return Err(bad(
            IOP,
            format!("the row and column cosines are not orthogonal (dot product {d:.2e})"),
        ));
    }
    for (k, v) in s.pixel_spacing.iter().enumerate() {
        if !v.is_finite() || *v < pixdim_range_mm[0] || *v > pixdim_range_mm[1] {
            return Err(bad(
                "PixelSpacing (0028,0030)",
                format!(
                    "value {} = {v} mm is outside the plausible range {:?} mm",
                    k + 1,
                    pixdim_range_mm
                ),
            ));
        }
    }
    if s.ipp.iter().any(|v| !v.is_finite() || v.abs() > 1e6) {
        return Err(bad(
            "ImagePositionPatient (0020,0032)",
            format!("{:?} is not a finite position within 1 km", s.ipp),
        ));
    }
    Ok(())
}

/// Orders the slices and applies the series rules (module docs of [`crate::dicom`]).
/// `tolerance_mm` bounds the step spread and the tilt offset. The rules, one function each:
/// every slice's ([`check_slice`]), one orientation and in-plane grid (`check_one_grid`), no
/// two slices at one position (`order_along`), no missing slice and an even spacing
/// (`check_spacing`), no gantry tilt (`check_tilt`); then the affine (`lps_affine`).
pub fn series_geometry(
    dir: &Path,
    slices: &[SliceGeom],
    tolerance_mm: f64,
    pixdim_range_mm: [f64; 2],
) -> Result<SeriesGeom, ReadError> {
    let first = slices.first().ok_or_else(|| ReadError::DicomTooFewSlices {
        dir: dir.to_owned(),
        slices: 0,
    })?;
    for s in slices {
        check_slice(s, pixdim_range_mm)?;
    }
    if slices.len() < 2 {
        return Err(ReadError::DicomTooFewSlices {
            dir: dir.to_owned(),
            slices: slices.len(),
        });
    }
    check_one_grid(slices, first)?;
    let r = [first.iop[0], first.iop[1], first.iop[2]];
    let c = [first.iop[3], first.iop[4], first.iop[5]];
    let n = cross(r, c);
    let nn = norm(n);
    let n = [n[0] / nn, n[1] / nn, n[2] / nn];

    let Ordered { order, proj, steps } = order_along(slices, n)?;
    let (sorted, deviation) = check_spacing(dir, slices, &order, &proj, &steps, tolerance_mm)?;
    let spread = sorted[sorted.len() - 1] - sorted[0];
    // Gantry tilt: positions must lie on the line through the first slice along the normal.
    check_tilt(slices, &order, n, tolerance_mm)?;
    let (affine, step_vec) = lps_affine(slices, &order, first, r, c);
    let mut warnings = Vec::new();
    if deviation > DUPLICATE_TOLERANCE_MM {
        warnings.push(format!(
            "slice steps vary from {:.4} to {:.4} mm; slices lie up to {deviation:.4} mm off the uniform grid \
             (within the {tolerance_mm} mm tolerance)",
            sorted[0],
            sorted[sorted.len() - 1]
        ));
    }
    Ok(SeriesGeom {
        order,
        affine,
        slice_step_mm: norm(step_vec),
        step_spread_mm: spread,
        grid_deviation_mm: deviation,
        warnings,
    })
}

/// One orientation, one in-plane grid: every slice's as `first`'s.
fn check_one_grid(slices: &[SliceGeom], first: &SliceGeom) -> Result<(), ReadError> {
    for s in &slices[1..] {
        if let Some(k) = (0..6).find(|&k| (s.iop[k] - first.iop[k]).abs() > ORIENTATION_TOLERANCE) {
            return Err(ReadError::DicomMixedOrientation {
                path: s.path.clone(),
                other: first.path.clone(),
                this_iop: Box::new(s.iop),
                other_iop: Box::new(first.iop),
                component: k + 1,
            });
        }
        let inconsistent =
            |tag: &'static str, this: String, other: String| ReadError::DicomInconsistent {
                path: s.path.clone(),
                other: first.path.clone(),
                tag,
                values: Box::new((this, other)),
            };
        if (s.rows, s.columns) != (first.rows, first.columns) {
            return Err(inconsistent(
                "Rows (0028,0010) / Columns (0028,0011)",
                format!("{}×{}", s.rows, s.columns),
                format!("{}×{}", first.rows, first.columns),
            ));
        }
        if (0..2).any(|k| (s.pixel_spacing[k] - first.pixel_spacing[k]).abs() > 1e-4) {
            return Err(inconsistent(
                "PixelSpacing (0028,0030)",
                format!("{:?}", s.pixel_spacing),
                format!("{:?}", first.pixel_spacing),
            ));
        }
    }
    Ok(())
}

/// The slices in order along the normal.
struct Ordered {
    /// Slice indices by position along the normal.
    order: Vec<usize>,
    /// Each slice's position along the normal (by slice index).
    proj: Vec<f64>,
    /// Steps between neighbours in `order`.
    steps: Vec<f64>,
}

/// The slices ordered by position along the normal `n`, each one's position along it, and the
/// steps between neighbours in that order; two slices at one position are refused.
fn order_along(slices: &[SliceGeom], n: [f64; 3]) -> Result<Ordered, ReadError> {
    // Order by position along the normal (PS3.3 C.7.6.2.1.1), never by file name or
    // InstanceNumber.
    let mut order: Vec<usize> = (0..slices.len()).collect();
    let proj: Vec<f64> = slices.iter().map(|s| dot(s.ipp, n)).collect();
    order.sort_by(|&a, &b| proj[a].total_cmp(&proj[b]));

    let mut steps = Vec::with_capacity(order.len() - 1);
    for w in order.windows(2) {
        let (a, b) = (w[0], w[1]);
        let step = proj[b] - proj[a];
        if step < DUPLICATE_TOLERANCE_MM {
            return Err(ReadError::DicomDuplicatePosition {
                path: slices[b].path.clone(),
                other: slices[a].path.clone(),
                positions_mm: Box::new([slices[b].ipp, slices[a].ipp]),
            });
        }
        steps.push(step);
    }
    Ok(Ordered { order, proj, steps })
}

/// No missing slice (a step of [`GAP_FACTOR`] × the median or more) and every slice within
/// `tolerance_mm` of the uniform grid from the first to the last. Returns the steps sorted and
/// the largest distance from that grid.
fn check_spacing(
    dir: &Path,
    slices: &[SliceGeom],
    order: &[usize],
    proj: &[f64],
    steps: &[f64],
    tolerance_mm: f64,
) -> Result<(Vec<f64>, f64), ReadError> {
    let mut sorted = steps.to_vec();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    for (k, &step) in steps.iter().enumerate() {
        if step >= GAP_FACTOR * median {
            return Err(ReadError::DicomMissingSlice {
                dir: dir.to_owned(),
                before: slices[order[k]].path.clone(),
                after: slices[order[k + 1]].path.clone(),
                gap_mm: step,
                median_mm: median,
            });
        }
    }
    // Uniform grid from the first to the last slice: the affine puts slice k at
    // first + k·mean_step, so each slice's distance from that is exactly the placement error.
    let nk = (order.len() - 1) as f64;
    let mean = (proj[order[order.len() - 1]] - proj[order[0]]) / nk;
    let (worst, deviation) = order
        .iter()
        .enumerate()
        .map(|(k, &i)| (i, (proj[i] - proj[order[0]] - k as f64 * mean).abs()))
        .fold((order[0], 0.0f64), |a, b| if b.1 > a.1 { b } else { a });
    if deviation > tolerance_mm {
        return Err(ReadError::DicomUnevenSpacing {
            dir: dir.to_owned(),
            path: slices[worst].path.clone(),
            deviation_mm: deviation,
            min_mm: sorted[0],
            max_mm: sorted[sorted.len() - 1],
            tolerance_mm,
        });
    }
    Ok((sorted, deviation))
}

/// Gantry tilt: every slice position within `tolerance_mm` of the line through the first slice
/// (in `order`) along the normal `n`.
fn check_tilt(
    slices: &[SliceGeom],
    order: &[usize],
    n: [f64; 3],
    tolerance_mm: f64,
) -> Result<(), ReadError> {
    let p0 = slices[order[0]].ipp;
    for &i in &order[1..] {
        let d = sub(slices[i].ipp, p0);
        let along = dot(d, n);
        let lateral = sub(d, [n[0] * along, n[1] * along, n[2] * along]);
        let off = norm(lateral);
        if off > tolerance_mm {
            return Err(ReadError::DicomGantryTilt {
                path: slices[i].path.clone(),
                offset_mm: off,
                angle_deg: off.atan2(along).to_degrees(),
            });
        }
    }
    Ok(())
}

/// The voxel→RAS affine of the ordered slices (`first`'s row and column cosines `r`, `c` and
/// pixel spacing), and the mean slice step vector (LPS).
fn lps_affine(
    slices: &[SliceGeom],
    order: &[usize],
    first: &SliceGeom,
    r: [f64; 3],
    c: [f64; 3],
) -> (Affine, [f64; 3]) {
    // Affine in LPS (PS3.3 C.7.6.2.1.1): column i steps by the column spacing along the row
    // cosine, row j by the row spacing along the column cosine, slice k by the mean step along
    // the normal (dcm2niix likewise uses the distance between the first and last slice).
    let p0 = slices[order[0]].ipp;
    let nk = (order.len() - 1) as f64;
    let last = slices[order[order.len() - 1]].ipp;
    let step_vec = [
        (last[0] - p0[0]) / nk,
        (last[1] - p0[1]) / nk,
        (last[2] - p0[2]) / nk,
    ];
    let [dr, dc] = first.pixel_spacing;
    let lps = [
        [r[0] * dc, c[0] * dr, step_vec[0], p0[0]],
        [r[1] * dc, c[1] * dr, step_vec[1], p0[1]],
        [r[2] * dc, c[2] * dr, step_vec[2], p0[2]],
    ];
    // LPS → RAS: negate x and y.
    let m = [
        [-lps[0][0], -lps[0][1], -lps[0][2], -lps[0][3]],
        [-lps[1][0], -lps[1][1], -lps[1][2], -lps[1][3]],
        [lps[2][0], lps[2][1], lps[2][2], lps[2][3]],
        [0.0, 0.0, 0.0, 1.0],
    ];
    (Affine(m), step_vec)
}

/// Facts of a stack of slices that hold even where [`series_geometry`] refuses it (for
/// listings such as `pipeline dicom ls`), from the first slice's orientation and all positions.
#[derive(Clone, Debug, PartialEq)]
pub struct StackFacts {
    /// The anatomical direction each voxel axis (column i, row j, slice k) increases towards,
    /// as [`Affine::axis_codes`] gives it (`"LPS"` for a usual axial series).
    pub axis_codes: String,
    /// `axial`, `coronal` or `sagittal` when the slice normal is within about 25° of the
    /// S, A or L axis (its largest component ≥ 0.9), else `oblique`.
    pub plane: &'static str,
    /// Median distance between consecutive slice positions along the normal (mm), over
    /// distinct positions; `None` with fewer than two.
    pub median_step_mm: Option<f64>,
    /// Angle (degrees) between the slice normal and the line from the first to the last
    /// slice position: 0 for an untilted stack, the gantry tilt for a sheared one.
    pub tilt_deg: Option<f64>,
}

/// [`StackFacts`] of `slices` (any order); `None` for no slices.
pub fn stack_facts(slices: &[SliceGeom]) -> Option<StackFacts> {
    let first = slices.first()?;
    let r = [first.iop[0], first.iop[1], first.iop[2]];
    let c = [first.iop[3], first.iop[4], first.iop[5]];
    let n = cross(r, c);
    let nn = norm(n);
    if !nn.is_finite() || nn < 1e-6 {
        return None;
    }
    let n = [n[0] / nn, n[1] / nn, n[2] / nn];
    // LPS → RAS as in series_geometry (x and y negated); unit steps suffice for the codes.
    let m = [
        [-r[0], -c[0], -n[0], 0.0],
        [-r[1], -c[1], -n[1], 0.0],
        [r[2], c[2], n[2], 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let axis_codes = Affine(m).axis_codes();
    let big = (0..3)
        .max_by(|&a, &b| n[a].abs().total_cmp(&n[b].abs()))
        .unwrap_or(2);
    let plane = match (big, n[big].abs() >= 0.9) {
        (0, true) => "sagittal",
        (1, true) => "coronal",
        (2, true) => "axial",
        _ => "oblique",
    };
    let mut order: Vec<(f64, usize)> = slices
        .iter()
        .enumerate()
        .map(|(i, s)| (dot(s.ipp, n), i))
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut steps: Vec<f64> = order
        .windows(2)
        .map(|w| w[1].0 - w[0].0)
        .filter(|&d| d >= DUPLICATE_TOLERANCE_MM)
        .collect();
    steps.sort_by(f64::total_cmp);
    let median_step_mm = steps.get(steps.len() / 2).copied();
    let tilt_deg = match (order.first(), order.last()) {
        (Some(a), Some(b)) if order.len() >= 2 && b.0 - a.0 >= DUPLICATE_TOLERANCE_MM => {
            let d = sub(slices[b.1].ipp, slices[a.1].ipp);
            let along = dot(d, n);
            let lateral = norm(sub(d, [n[0] * along, n[1] * along, n[2] * along]));
            Some(lateral.atan2(along).to_degrees())
        }
        _ => None,
    };
    Some(StackFacts {
        axis_codes,
        plane,
        median_step_mm,
        tilt_deg,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slice(name: &str, z: f64) -> SliceGeom {
        SliceGeom {
            path: PathBuf::from(name),
            ipp: [-100.0, -120.0, z],
            iop: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            pixel_spacing: [0.5, 0.7],
            rows: 4,
            columns: 3,
        }
    }

    #[test]
    fn orders_by_position_and_builds_ras_affine() {
        let s = vec![slice("b", 2.0), slice("a", 6.0), slice("c", 4.0)];
        let g = series_geometry(Path::new("d"), &s, 0.1, [0.05, 20.0]).expect("geometry");
        assert_eq!(g.order, vec![0, 2, 1]);
        let m = g.affine.0;
        assert_eq!(m[0], [-0.7, -0.0, -0.0, 100.0]);
        assert_eq!(m[1], [-0.0, -0.5, -0.0, 120.0]);
        assert_eq!(m[2], [0.0, 0.0, 2.0, 2.0]);
    }

    #[test]
    fn stack_facts_of_axial_and_tilted_stacks() {
        let s = vec![slice("b", 2.0), slice("a", 6.0), slice("c", 4.0)];
        let f = stack_facts(&s).expect("facts");
        assert_eq!((f.axis_codes.as_str(), f.plane), ("LPS", "axial"));
        assert_eq!(f.median_step_mm, Some(2.0));
        assert_eq!(f.tilt_deg, Some(0.0));
        let mut s = vec![slice("a", 0.0), slice("b", 1.0), slice("c", 2.0)];
        for (k, x) in s.iter_mut().enumerate() {
            x.ipp[1] += k as f64 * 15f64.to_radians().tan();
        }
        let t = stack_facts(&s).expect("facts").tilt_deg.expect("tilt");
        assert!((t - 15.0).abs() < 1e-9, "{t}");
    }

    #[test]
    fn refuses_gap_duplicate_uneven_tilt_mixed() {
        let d = Path::new("d");
        let r = [0.05, 20.0];
        let s = vec![
            slice("a", 0.0),
            slice("b", 1.0),
            slice("c", 2.0),
            slice("e", 4.0),
        ];
        assert_eq!(
            series_geometry(d, &s, 0.1, r).map_err(|e| e.kind()).err(),
            Some("dicom_missing_slice")
        );
        let s = vec![slice("a", 0.0), slice("b", 1.0), slice("c", 1.0)];
        assert_eq!(
            series_geometry(d, &s, 0.1, r).map_err(|e| e.kind()).err(),
            Some("dicom_duplicate_position")
        );
        let s = vec![slice("a", 0.0), slice("b", 1.0), slice("c", 2.3)];
        assert_eq!(
            series_geometry(d, &s, 0.1, r).map_err(|e| e.kind()).err(),
            Some("dicom_uneven_spacing")
        );
        let mut s = vec![slice("a", 0.0), slice("b", 1.0), slice("c", 2.0)];
        s[2].ipp[1] += 0.5;
        assert_eq!(
            series_geometry(d, &s, 0.1, r).map_err(|e| e.kind()).err(),
            Some("dicom_gantry_tilt")
        );
        let mut s = vec![slice("a", 0.0), slice("b", 1.0)];
        s[1].iop = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        assert_eq!(
            series_geometry(d, &s, 0.1, r).map_err(|e| e.kind()).err(),
            Some("dicom_mixed_orientation")
        );
    }
}
