//! Marching tetrahedra on a binary voxel mask (Freudenthal split of each cube into 6 tets
//! around the 0–7 diagonal, consistent across cubes). With the iso-value strictly between the
//! two voxel values and background outside the grid, the result is a closed, oriented
//! 2-manifold: the piecewise-linear level set of a regular value.

use std::collections::HashMap;

use crate::geom::{P, dot, sub, tri_normal};
use crate::grid::Grid;

const TETS: [[usize; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 3, 2, 7],
    [0, 2, 6, 7],
    [0, 6, 4, 7],
    [0, 4, 5, 7],
    [0, 5, 1, 7],
];

/// Surface of the set voxels, in world coordinates, outward oriented.
pub fn march(mask: &[bool], g: &Grid) -> (Vec<P>, Vec<[u32; 3]>) {
    let (points, tris, _) = march_with_inside(mask, g);
    (points, tris)
}

/// [`march`], and per vertex the index of the set voxel at the inside end of the grid edge it
/// lies on (so each sheet can be told which voxel component it bounds,
/// [`crate::grid::marching_components`]).
pub fn march_with_inside(mask: &[bool], g: &Grid) -> (Vec<P>, Vec<[u32; 3]>, Vec<usize>) {
    let [nx, ny, nz] = g.dims;
    let at = |i: i64, j: i64, k: i64| -> bool {
        i >= 0
            && j >= 0
            && k >= 0
            && i < nx as i64
            && j < ny as i64
            && k < nz as i64
            && mask[g.idx(i as usize, j as usize, k as usize)]
    };
    // Bounding box of the set voxels.
    let mut lo = [i64::MAX; 3];
    let mut hi = [i64::MIN; 3];
    for (n, &m) in mask.iter().enumerate() {
        if m {
            let ijk = g.ijk(n);
            for a in 0..3 {
                lo[a] = lo[a].min(ijk[a] as i64);
                hi[a] = hi[a].max(ijk[a] as i64);
            }
        }
    }
    let mut points: Vec<P> = Vec::new();
    let mut tris: Vec<[u32; 3]> = Vec::new();
    let mut inside: Vec<usize> = Vec::new();
    if lo[0] > hi[0] {
        return (points, tris, inside);
    }
    let mut edge_vertex: HashMap<([i64; 3], [i64; 3]), u32> = HashMap::new();
    // Every edge `vertex` is called with has one set and one unset end.
    let mut vertex = |a: [i64; 3], b: [i64; 3], points: &mut Vec<P>| -> u32 {
        let key = if a < b { (a, b) } else { (b, a) };
        *edge_vertex.entry(key).or_insert_with(|| {
            let m = [0, 1, 2].map(|c| (a[c] + b[c]) as f64 / 2.0);
            points.push(g.world(m));
            let v = if at(a[0], a[1], a[2]) { a } else { b };
            inside.push(g.idx(v[0] as usize, v[1] as usize, v[2] as usize));
            (points.len() - 1) as u32
        })
    };
    for k in lo[2] - 1..=hi[2] {
        for j in lo[1] - 1..=hi[1] {
            for i in lo[0] - 1..=hi[0] {
                let corner = |c: usize| {
                    [
                        i + (c & 1) as i64,
                        j + ((c >> 1) & 1) as i64,
                        k + ((c >> 2) & 1) as i64,
                    ]
                };
                let vals: [bool; 8] = std::array::from_fn(|c| {
                    let p = corner(c);
                    at(p[0], p[1], p[2])
                });
                if vals.iter().all(|&v| v) || vals.iter().all(|&v| !v) {
                    continue;
                }
                for t in TETS {
                    let ins: Vec<usize> = t.iter().copied().filter(|&c| vals[c]).collect();
                    let outs: Vec<usize> = t.iter().copied().filter(|&c| !vals[c]).collect();
                    let faces: Vec<[u32; 3]> = match ins.len() {
                        1 | 3 => {
                            let (apex, others) = if ins.len() == 1 {
                                (ins[0], &outs)
                            } else {
                                (outs[0], &ins)
                            };
                            let v = others
                                .iter()
                                .map(|&o| vertex(corner(apex), corner(o), &mut points))
                                .collect::<Vec<_>>();
                            vec![[v[0], v[1], v[2]]]
                        }
                        2 => {
                            let (a, b, c, d) = (ins[0], ins[1], outs[0], outs[1]);
                            let ac = vertex(corner(a), corner(c), &mut points);
                            let ad = vertex(corner(a), corner(d), &mut points);
                            let bd = vertex(corner(b), corner(d), &mut points);
                            let bc = vertex(corner(b), corner(c), &mut points);
                            vec![[ac, ad, bd], [ac, bd, bc]]
                        }
                        _ => continue,
                    };
                    // Orient outward: from the inside corners towards the outside corners.
                    let cen = |cs: &[usize]| {
                        let mut s = [0.0; 3];
                        for &c in cs {
                            let p = g.world(corner(c).map(|x| x as f64));
                            s = [s[0] + p[0], s[1] + p[1], s[2] + p[2]];
                        }
                        s.map(|x| x / cs.len() as f64)
                    };
                    let out_dir = sub(cen(&outs), cen(&ins));
                    for mut f in faces {
                        let nrm = tri_normal(
                            points[f[0] as usize],
                            points[f[1] as usize],
                            points[f[2] as usize],
                        );
                        if dot(nrm, out_dir) < 0.0 {
                            f.swap(1, 2);
                        }
                        tris.push(f);
                    }
                }
            }
        }
    }
    (points, tris, inside)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tavr_volume::affine::Affine;

    #[test]
    fn march_works() {
        let g = Grid::new(
            [12, 12, 12],
            Affine::scale_translate([0.5; 3], [1.0, 2.0, 3.0]),
        )
        .expect("grid");
        let mut m = vec![false; g.len()];
        for (n, mn) in m.iter_mut().enumerate() {
            let [i, j, k] = g.ijk(n);
            let d = [i as f64 - 5.5, j as f64 - 5.5, k as f64 - 5.5];
            *mn = d.iter().map(|x| x * x).sum::<f64>() < 16.0;
        }
        m[g.idx(0, 0, 0)] = true; // a corner voxel: its own closed piece
        let (p, t) = march(&m, &g);
        let input = tavr_tetgen_sys::TetInput {
            points: p,
            triangles: t,
            ..Default::default()
        };
        let r = tavr_tetgen_sys::check_surface(&input);
        assert_eq!(
            (r.open_edges, r.nonmanifold_edges, r.degenerate_triangles),
            (0, 0, 0),
            "{r:?}"
        );
        let n_vox = m.iter().filter(|b| **b).count() as f64 * g.voxel_volume();
        assert!(
            r.volume > 0.0 && (r.volume - n_vox).abs() < 0.3 * n_vox,
            "{} vs {n_vox}",
            r.volume
        );
    }

    /// Each marching component has one sheet of the marching surface, and each sheet's
    /// vertices lie on edges from voxels of one component. Voxels meeting across the (1, 1, 1)
    /// diagonal join (one sheet), across (1, −1, 0) they do not (two sheets, though
    /// 26-connected).
    #[test]
    fn marching_components_are_the_sheets() {
        let g = Grid::new([10, 8, 8], Affine::scale_translate([0.5; 3], [0.0; 3])).expect("grid");
        let mut m = vec![false; g.len()];
        for [i, j, k] in [[2, 2, 2], [3, 3, 3], [6, 3, 2], [7, 2, 2]] {
            m[g.idx(i, j, k)] = true;
        }
        let (p, t, inside) = march_with_inside(&m, &g);
        let (tp, sheets) = crate::remesh::pieces(&crate::remesh::Surface {
            points: p,
            tris: t.clone(),
        });
        let (label, sizes) = crate::grid::marching_components(&m, &g);
        assert_eq!((sheets, sizes.len()), (3, 3));
        assert_eq!(crate::grid::components(&m, &g).1.len(), 2);
        let mut sheet_label = vec![0u32; sheets];
        for (tri, &k) in t.iter().zip(&tp) {
            for &v in tri {
                let l = label[inside[v as usize]];
                assert!(l > 0);
                assert!(sheet_label[k as usize] == 0 || sheet_label[k as usize] == l);
                sheet_label[k as usize] = l;
            }
        }
        sheet_label.sort_unstable();
        assert_eq!(sheet_label, vec![1, 2, 3]);
    }
}
