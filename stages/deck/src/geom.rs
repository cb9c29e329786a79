//! Small 3-vector helpers, plane and ring fits, and the aortic-root frame used to place the
//! stent and the cylindrical boundary conditions.

use serde::{Deserialize, Serialize};

pub type V3 = [f64; 3];

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
/// Unit vector, or `None` for a (near) zero vector.
pub fn unit(a: V3) -> Option<V3> {
    let n = norm(a);
    (n > 1e-12 && n.is_finite()).then(|| scale(a, 1.0 / n))
}

/// Centroid of points.
pub fn centroid(p: &[V3]) -> V3 {
    let mut c = [0.0; 3];
    for q in p {
        c = add(c, *q);
    }
    scale(c, 1.0 / p.len().max(1) as f64)
}

/// Eigen-decomposition of a symmetric 3×3 matrix by cyclic Jacobi rotations: eigenvalues
/// ascending, with unit eigenvectors (columns of the returned matrix, `v[i][k]` = component i of
/// vector k).
pub fn sym_eigen(mut a: [[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    // 50 sweeps is far more than a 3×3 needs (quadratic convergence after a few).
    for _ in 0..50 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        if off < 1e-300 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            #[allow(clippy::needless_range_loop)] // k indexes the matrix's rows, then its columns
            for k in 0..3 {
                let akp = a[k][p];
                let akq = a[k][q];
                a[k][p] = c * akp - s * akq;
                a[k][q] = s * akp + c * akq;
            }
            #[allow(clippy::needless_range_loop)] // k indexes the matrix's rows, then its columns
            for k in 0..3 {
                let apk = a[p][k];
                let aqk = a[q][k];
                a[p][k] = c * apk - s * aqk;
                a[q][k] = s * apk + c * aqk;
            }
            for row in v.iter_mut() {
                let vp = row[p];
                let vq = row[q];
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&i, &j| a[i][i].total_cmp(&a[j][j]));
    let vals = idx.map(|i| a[i][i]);
    let vecs = [0, 1, 2].map(|r| idx.map(|k| v[r][k]));
    (vals, vecs)
}

/// Least-squares plane through points: (centroid, unit normal). The normal's sign is arbitrary.
pub fn fit_plane(p: &[V3]) -> Option<(V3, V3)> {
    if p.len() < 3 {
        return None;
    }
    let c = centroid(p);
    let mut m = [[0.0; 3]; 3];
    for q in p {
        let d = sub(*q, c);
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += d[i] * d[j];
            }
        }
    }
    let (vals, vecs) = sym_eigen(m);
    // A plane needs two clearly non-zero spreads.
    #[allow(clippy::neg_cmp_op_on_partial_ord)] // a NaN spread is refused too, on purpose
    if !(vals[1] > 1e-12) {
        return None;
    }
    let n = [vecs[0][0], vecs[1][0], vecs[2][0]];
    Some((c, unit(n)?))
}

/// Circumcentre and circumradius of a triangle in 3-D.
pub fn circumcircle(a: V3, b: V3, c: V3) -> Option<(V3, f64)> {
    let u = sub(b, a);
    let v = sub(c, a);
    let w = cross(u, v);
    let w2 = dot(w, w);
    #[allow(clippy::neg_cmp_op_on_partial_ord)] // a NaN area is refused too, on purpose
    if !(w2 > 1e-18) {
        return None;
    }
    let num = add(scale(cross(v, w), dot(u, u)), scale(cross(w, u), dot(v, v)));
    let centre = add(a, scale(num, 1.0 / (2.0 * w2)));
    Some((centre, norm(sub(centre, a))))
}

/// The aortic-root frame of one heart: annulus plane through the three hinges, axis along its
/// normal pointing towards the aorta, origin at the hinges' circumcentre, `e1` towards hinge 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RootFrame {
    pub origin: V3,
    pub axis: V3,
    pub e1: V3,
    pub e2: V3,
    /// Diameter of the circle through the three hinges (mm).
    pub annulus_diameter_mm: f64,
}

impl RootFrame {
    /// Frame from the hinges and the commissures (the commissures only orient the axis: they
    /// sit ≈ 18 mm above the annulus, template/procedural.rs `z_commissure`).
    pub fn from_landmarks(hinges: [V3; 3], commissures: [V3; 3]) -> Option<RootFrame> {
        let (origin, r) = circumcircle(hinges[0], hinges[1], hinges[2])?;
        let mut axis = unit(cross(sub(hinges[1], hinges[0]), sub(hinges[2], hinges[0])))?;
        if dot(sub(centroid(&commissures), origin), axis) < 0.0 {
            axis = scale(axis, -1.0);
        }
        let h1 = sub(hinges[0], origin);
        let e1 = unit(sub(h1, scale(axis, dot(h1, axis))))?;
        let e2 = cross(axis, e1);
        Some(RootFrame {
            origin,
            axis,
            e1,
            e2,
            annulus_diameter_mm: 2.0 * r,
        })
    }

    /// Local cylindrical-frame point (x along e1, y along e2, z along the axis) → world.
    pub fn to_world(&self, p: V3) -> V3 {
        add(
            add(add(self.origin, scale(self.e1, p[0])), scale(self.e2, p[1])),
            scale(self.axis, p[2]),
        )
    }

    /// Signed height of a world point above the annulus plane.
    pub fn height(&self, x: V3) -> f64 {
        dot(sub(x, self.origin), self.axis)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eigen_of_diagonalisable_matrix() {
        let (vals, vecs) = sym_eigen([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 5.0]]);
        assert!(
            (vals[0] - 1.0).abs() < 1e-12
                && (vals[1] - 3.0).abs() < 1e-12
                && (vals[2] - 5.0).abs() < 1e-12
        );
        let v0 = [vecs[0][0], vecs[1][0], vecs[2][0]];
        assert!((v0[0].abs() - 0.5f64.sqrt()).abs() < 1e-12 && v0[2].abs() < 1e-12);
    }

    #[test]
    fn plane_and_circle() {
        let pts: Vec<V3> = (0..12)
            .map(|k| {
                let t = k as f64 * std::f64::consts::TAU / 12.0;
                [3.0 + 5.0 * t.cos(), -1.0, 2.0 + 5.0 * t.sin()]
            })
            .collect();
        let (c, n) = fit_plane(&pts).expect("plane");
        assert!(norm(sub(c, [3.0, -1.0, 2.0])) < 1e-12);
        assert!((n[1].abs() - 1.0).abs() < 1e-12);
        let (cc, r) = circumcircle(pts[0], pts[4], pts[7]).expect("circle");
        assert!(norm(sub(cc, [3.0, -1.0, 2.0])) < 1e-9 && (r - 5.0).abs() < 1e-9);
        let f = RootFrame::from_landmarks([pts[0], pts[4], pts[8]], [[3.0, 10.0, 2.0]; 3])
            .expect("frame");
        assert!(
            (f.axis[1] - 1.0).abs() < 1e-12,
            "axis towards the commissures"
        );
        assert!((f.annulus_diameter_mm - 10.0).abs() < 1e-9);
        assert!(f.height(f.to_world([1.0, 2.0, -5.0])) + 5.0 < 1e-12);
    }
}
